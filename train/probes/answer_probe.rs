//! Where the Context answers go wrong: for the shipped weights on the first scenes of a split,
//! how often the reasoner parses the question (kind, subject), and per kind how close the
//! answer is (count off by one, each quadrant / roof-colour bit, each summary slot), next to the
//! accuracy of always giving the most common answer. For choosing what to change in the
//! Context path without a full retrain.
//!
//! `cargo run --release -p avery-probes --bin answer_probe -- [val|train] [SCENES]`
use std::collections::HashMap;

use avery_model::{decode_answers, AveryModel, ContextFeatures, ModelConfig};
use candle_core::{Device, Tensor};
use flood_synth::{scene_seed, QuestionKind, Scene, SceneConfig, Split};

fn repeat(t: &Tensor, n: usize) -> candle_core::Result<Tensor> {
    Tensor::cat(&vec![t; n], 0)
}

#[derive(Default)]
struct Tally {
    n: u64,
    exact: u64,
    kind_ok: u64,
    subject_ok: u64,
    near: u64,
    bits_ok: u64,
    bits: u64,
    truths: HashMap<String, u64>,
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let split = if args.get(1).map(String::as_str) == Some("train") {
        Split::Train
    } else {
        Split::Val
    };
    let scenes: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(200);
    let dev = Device::Cpu;
    let mut cfg = ModelConfig::avery_tiny();
    let path = std::path::PathBuf::from("model/weights/avery-tiny.safetensors");
    if !candle_core::safetensors::load(&path, &dev)?
        .contains_key("vision_model.embeddings.stem.0.weight")
    {
        cfg.context.stem_channels.clear(); // weights from before the Context stem
    }
    // Partial: answers do not depend on any tier, so weights from before a tier change still do.
    let (model, _) = AveryModel::load_partial(&cfg, std::slice::from_ref(&path), &dev, 0)?;
    let s = cfg.image.img_size as u32;
    let mut tallies: Vec<Tally> = QuestionKind::ALL.iter().map(|_| Tally::default()).collect();
    for index in 0..scenes {
        let scene = Scene::generate(
            scene_seed(split, 0, index),
            &SceneConfig {
                width: s,
                height: s,
            },
        );
        let questions = scene.context_questions();
        if questions.is_empty() {
            continue;
        }
        let ctx = model.context_features(&scene.image)?;
        let n = questions.len();
        let ctx = ContextFeatures {
            pooled: repeat(&ctx.pooled, n)?,
            tokens: repeat(&ctx.tokens, n)?,
        };
        let prompts: Vec<&str> = questions.iter().map(|q| q.prompt.as_str()).collect();
        let out = model.reason(&prompts, &ctx)?;
        for (q, d) in questions.iter().zip(decode_answers(
            &model.reasoner().layout(),
            &out.answer_logits,
        )?) {
            let (t, p) = (&q.answer, &d.answer);
            let tally = &mut tallies[t.kind.index()];
            tally.n += 1;
            tally.exact += t.key_matches(p) as u64;
            tally.kind_ok += (t.kind == p.kind) as u64;
            tally.subject_ok += (t.query.subject == p.query.subject) as u64;
            let (bits_ok, bits, near, key) = match t.kind {
                QuestionKind::Presence => (0, 0, 0, format!("{}", t.count > 0)),
                QuestionKind::Count => (
                    0,
                    0,
                    ((t.count as i32 - p.count as i32).abs() <= 1) as u64,
                    t.count.to_string(),
                ),
                QuestionKind::Where => {
                    let ok = t
                        .quadrants
                        .iter()
                        .zip(&p.quadrants)
                        .filter(|(a, b)| a == b)
                        .count();
                    (ok as u64, 4, 0, format!("{:?}", t.quadrants))
                }
                QuestionKind::WhichRoof => {
                    let ok = t
                        .roof_colours
                        .iter()
                        .zip(&p.roof_colours)
                        .filter(|(a, b)| a == b)
                        .count();
                    (ok as u64, 5, 0, format!("{:?}", t.roof_colours))
                }
                QuestionKind::Summary => {
                    let ok = t
                        .summary
                        .iter()
                        .zip(&p.summary)
                        .filter(|(a, b)| a == b)
                        .count();
                    let near = t
                        .summary
                        .iter()
                        .zip(&p.summary)
                        .all(|(a, b)| (*a as i32 - *b as i32).abs() <= 1);
                    (ok as u64, 4, near as u64, format!("{:?}", t.summary))
                }
            };
            tally.bits_ok += bits_ok;
            tally.bits += bits;
            tally.near += near;
            *tally.truths.entry(key).or_default() += 1;
        }
    }
    println!("{scenes} {split:?} scenes");
    println!(
        "{:<11} {:>5} {:>6} {:>6} {:>6} {:>7} {:>7} {:>9}",
        "kind", "n", "exact", "kind", "subj", "near", "bits", "majority"
    );
    for (k, t) in QuestionKind::ALL.iter().zip(&tallies) {
        let n = t.n.max(1) as f64;
        let majority = t.truths.values().max().copied().unwrap_or(0) as f64 / n;
        let bits = if t.bits == 0 {
            f64::NAN
        } else {
            t.bits_ok as f64 / t.bits as f64
        };
        println!(
            "{:<11} {:>5} {:>6.3} {:>6.3} {:>6.3} {:>7.3} {:>7.3} {:>9.3}",
            k.name(),
            t.n,
            t.exact as f64 / n,
            t.kind_ok as f64 / n,
            t.subject_ok as f64 / n,
            t.near as f64 / n,
            bits,
            majority
        );
    }
    Ok(())
}
