//! Would the summaries be better as counts? For the shipped weights (or WEIGHTS) on val scenes
//! `0..SCENES`: each sector summary answered by the summary head, and by asking the reasoner one
//! count question per summary subject in the sector the head parsed (what
//! `AveryModel::context_answers` now does); each "where" question by the head, and by a presence
//! or a count question per quadrant. Exact answers and per-slot accuracy, no annotation used.
//!
//! `cargo run --release -p avery-probes --bin summary_by_counts -- [SCENES] [WEIGHTS]`
use avery_model::{decode_answers, AveryModel, ContextFeatures, ModelConfig};
use candle_core::{Device, Tensor};
use flood_synth::{scene_seed, QuestionKind, Scene, SceneConfig, Split};

fn repeat(t: &Tensor, n: usize) -> candle_core::Result<Tensor> {
    Tensor::cat(&vec![t; n], 0)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let scenes: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(300);
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let path = std::path::PathBuf::from(
        args.get(2)
            .map_or("model/weights/avery-tiny.safetensors", String::as_str),
    );
    let (model, _) = AveryModel::load_partial(&cfg, std::slice::from_ref(&path), &dev, 0)?;
    let s = cfg.image.img_size as u32;
    let nouns = [
        "people",
        "partially submerged vehicles",
        "boats",
        "flooded buildings",
    ];
    let (mut wn, mut w_native, mut w_presence, mut w_count) = (0, 0, 0, 0);
    let (mut n, mut native, mut by_counts, mut slots_native, mut slots_counts) = (0, 0, 0, 0, 0);
    for index in 0..scenes {
        let scene = Scene::generate(
            scene_seed(Split::Val, 0, index),
            &SceneConfig {
                width: s,
                height: s,
            },
        );
        let ctx = model.context_features(&scene.image)?;
        for q in scene.context_questions() {
            if q.answer.kind == QuestionKind::Where {
                let c1 = ContextFeatures {
                    pooled: ctx.pooled.clone(),
                    tokens: ctx.tokens.clone(),
                };
                let d0 = decode_answers(
                    &model.reasoner().layout(),
                    &model.reason(&[q.prompt.as_str()], &c1)?.answer_logits,
                )?
                .remove(0);
                let p = d0
                    .answer
                    .query
                    .subject
                    .phrase(true, d0.answer.query.roof_colour);
                let mut prompts: Vec<String> = flood_synth::Quadrant::ALL
                    .iter()
                    .map(|r| format!("are there any {p} in the {} quadrant?", r.name()))
                    .collect();
                prompts.extend(
                    flood_synth::Quadrant::ALL
                        .iter()
                        .map(|r| format!("how many {p} are there in the {} quadrant?", r.name())),
                );
                let c = ContextFeatures {
                    pooled: repeat(&ctx.pooled, 8)?,
                    tokens: repeat(&ctx.tokens, 8)?,
                };
                let refs: Vec<&str> = prompts.iter().map(String::as_str).collect();
                let d = decode_answers(
                    &model.reasoner().layout(),
                    &model.reason(&refs, &c)?.answer_logits,
                )?;
                let by_presence: Vec<bool> = d[..4].iter().map(|a| a.answer.count > 0).collect();
                let by_count: Vec<bool> = d[4..].iter().map(|a| a.answer.count > 0).collect();
                wn += 1;
                w_native += (d0.answer.quadrants == q.answer.quadrants) as u32;
                w_presence += (by_presence.as_slice() == q.answer.quadrants.as_slice()) as u32;
                w_count += (by_count.as_slice() == q.answer.quadrants.as_slice()) as u32;
                continue;
            }
            if q.answer.kind != QuestionKind::Summary {
                continue;
            }
            let c1 = ContextFeatures {
                pooled: ctx.pooled.clone(),
                tokens: ctx.tokens.clone(),
            };
            let d0 = decode_answers(
                &model.reasoner().layout(),
                &model.reason(&[q.prompt.as_str()], &c1)?.answer_logits,
            )?
            .remove(0);
            let suffix = d0
                .answer
                .query
                .region
                .map(|r| format!(" in the {} quadrant", r.name()))
                .unwrap_or_default();
            let mut prompts: Vec<String> = vec![q.prompt.clone()];
            prompts.extend(
                nouns
                    .iter()
                    .map(|p| format!("how many {p} are there{suffix}?")),
            );
            let m = prompts.len();
            let c = ContextFeatures {
                pooled: repeat(&ctx.pooled, m)?,
                tokens: repeat(&ctx.tokens, m)?,
            };
            let refs: Vec<&str> = prompts.iter().map(String::as_str).collect();
            let out = model.reason(&refs, &c)?;
            let d = decode_answers(&model.reasoner().layout(), &out.answer_logits)?;
            let counts: Vec<u8> = d[1..].iter().map(|a| a.answer.count).collect();
            n += 1;
            native += (d[0].answer.summary == q.answer.summary) as u32;
            by_counts += (counts.as_slice() == q.answer.summary.as_slice()) as u32;
            slots_native += d[0]
                .answer
                .summary
                .iter()
                .zip(&q.answer.summary)
                .filter(|(a, b)| a == b)
                .count();
            slots_counts += counts
                .iter()
                .zip(&q.answer.summary)
                .filter(|(a, b)| a == b)
                .count();
        }
    }
    println!(
        "summary {n}: native {:.3} (slots {:.3}), by counts {:.3} (slots {:.3})",
        native as f64 / n as f64,
        slots_native as f64 / (4 * n) as f64,
        by_counts as f64 / n as f64,
        slots_counts as f64 / (4 * n) as f64
    );
    println!(
        "where {wn}: native {:.3}, by presence {:.3}, by counts {:.3}",
        w_native as f64 / wn as f64,
        w_presence as f64 / wn as f64,
        w_count as f64 / wn as f64
    );
    Ok(())
}
