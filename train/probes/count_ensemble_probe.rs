//! Do paraphrases count better together? For the shipped weights (or WEIGHTS) on val scenes
//! `0..SCENES`: each count question answered by the model, and by the mean of the count head's
//! log-probabilities over flood-synth's five count templates with the subject and region the
//! model parsed (with and without the question itself), by true count; the model's by subject.
//!
//! `cargo run --release -p avery-probes --bin count_ensemble_probe -- [SCENES] [WEIGHTS]`
use avery_model::{decode_answers, head_log_softmax, AveryModel, ContextFeatures, ModelConfig};
use candle_core::{Device, Tensor, D};
use flood_synth::{scene_seed, QuestionKind, Scene, SceneConfig, Split};

fn repeat(t: &Tensor, n: usize) -> candle_core::Result<Tensor> {
    Tensor::cat(&vec![t; n], 0)
}

/// flood-synth's count templates (`text::COUNT`, crate-private there).
const COUNT: &[&str] = &[
    "how many {p} are there{r}?",
    "count the {p}{r}",
    "how many {p} can you see{r}?",
    "what is the number of {p}{r}?",
    "give me a count of the {p}{r}",
];

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let scenes: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(300);
    let weights = args
        .get(2)
        .cloned()
        .unwrap_or("model/weights/avery-tiny.safetensors".into());
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let path = std::path::PathBuf::from(weights);
    let (model, _) = AveryModel::load_partial(&cfg, std::slice::from_ref(&path), &dev, 0)?;
    let layout = model.reasoner().layout();
    let r = layout.ranges();
    let s = cfg.image.img_size as u32;
    let (mut n, mut native, mut ens, mut ens_orig, mut differ) = (0, 0, 0, 0, 0);
    let mut by_true = [(0u32, 0u32, 0u32); 9];
    let mut by_subject = vec![(0u32, 0u32); flood_synth::SubjectKind::COUNT];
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
            if q.answer.kind != QuestionKind::Count {
                continue;
            }
            let c1 = ContextFeatures {
                pooled: ctx.pooled.clone(),
                tokens: ctx.tokens.clone(),
            };
            let out0 = model.reason(&[q.prompt.as_str()], &c1)?;
            let d0 = decode_answers(&layout, &out0.answer_logits)?.remove(0);
            let place = d0
                .answer
                .query
                .region
                .map(|r| format!(" in the {} quadrant", r.name()))
                .unwrap_or_default();
            let p = d0
                .answer
                .query
                .subject
                .phrase(true, d0.answer.query.roof_colour);
            let prompts: Vec<String> = COUNT
                .iter()
                .map(|t| t.replace("{p}", &p).replace("{r}", &place))
                .collect();
            let m = prompts.len();
            let c = ContextFeatures {
                pooled: repeat(&ctx.pooled, m)?,
                tokens: repeat(&ctx.tokens, m)?,
            };
            let refs: Vec<&str> = prompts.iter().map(String::as_str).collect();
            let out = model.reason(&refs, &c)?;
            let lp = head_log_softmax(&out.answer_logits, r.count)?;
            let lp0 = head_log_softmax(&out0.answer_logits, r.count)?;
            let mean = lp.mean(0)?;
            let k = mean.argmax(D::Minus1)?.to_scalar::<u32>()? as u8;
            let k2 = ((lp.sum(0)? + lp0.squeeze(0)?)?)
                .argmax(D::Minus1)?
                .to_scalar::<u32>()? as u8;
            n += 1;
            let t = q.answer.count;
            native += (d0.answer.count == t) as u32;
            ens += (k == t) as u32;
            differ += (k != d0.answer.count) as u32;
            ens_orig += (k2 == t) as u32;
            let e = &mut by_subject[q.answer.query.subject.index()];
            e.0 += 1;
            e.1 += (d0.answer.count == t) as u32;
            let e = &mut by_true[t as usize];
            e.0 += 1;
            e.1 += (d0.answer.count == t) as u32;
            e.2 += (k2 == t) as u32;
        }
    }
    println!(
        "count {n}: native {:.3}, ensemble {:.3}, ensemble+original {:.3}; the ensemble changes {differ} answers",
        native as f64 / n as f64,
        ens as f64 / n as f64,
        ens_orig as f64 / n as f64
    );
    for (t, e) in by_true.iter().enumerate().filter(|(_, e)| e.0 > 0) {
        println!(
            "  true {t}: {} questions, native {:.3}, ensemble {:.3}",
            e.0,
            e.1 as f64 / e.0 as f64,
            e.2 as f64 / e.0 as f64
        );
    }
    for (s, e) in flood_synth::SubjectKind::ALL
        .iter()
        .zip(&by_subject)
        .filter(|(_, e)| e.0 > 0)
    {
        println!(
            "  {:<36} {:>3} questions, native {:.3}",
            s.name(),
            e.0,
            e.1 as f64 / e.0 as f64
        );
    }
    Ok(())
}
