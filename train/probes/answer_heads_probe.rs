//! Are the answer heads under-trained? From a run's final checkpoint (f32, `checkpoint.safetensors`),
//! trains only the reasoner's answer head and counting readout (`reasoner.answer_head.*`,
//! `reasoner.counter.*`) on the answer loss for STEPS more steps, everything else frozen (so the
//! masks cannot change), and scores the answers on val scenes 0..SCENES before and after. The
//! batches continue the train split past stage 0's.
//!
//! `cargo run --release -p avery-probes --bin answer_heads_probe -- RUN_DIR [STEPS] [LR] [SCENES]`
use std::time::Instant;

use avery_model::losses::answer_loss;
use avery_model::weights::SeededVarMap;
use avery_model::{AveryModel, ModelConfig};
use avery_train::{evaluate, learning_rate, train_batch, AdamW, AuxHeads, EvalReport};
use candle_core::{Device, Var};
use flood_synth::Split;

fn summary(label: &str, r: &EvalReport) {
    let kinds: Vec<String> = r
        .answers_by_kind
        .iter()
        .map(|k| format!("{} {:.3}", k.kind, k.accuracy))
        .collect();
    println!(
        "{label}: answers {:.4} ({}), uncompressed Average IoU {:.4}",
        r.answer_accuracy,
        kinds.join(", "),
        r.uncompressed.avg_iou
    );
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(
        args.get(1)
            .ok_or_else(|| anyhow::anyhow!("usage: RUN_DIR [STEPS] [LR] [SCENES]"))?,
    );
    let steps: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1000);
    let lr: f64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(5e-4);
    let scenes: usize = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(300);
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let vars = SeededVarMap::new(0);
    AveryModel::new(&cfg, vars.builder(&dev))?;
    AuxHeads::new(&cfg, vars.builder(&dev))?;
    vars.varmap()
        .clone()
        .load(dir.join("checkpoint.safetensors"))?;
    let before = evaluate(
        &AveryModel::new(&cfg, vars.frozen(&dev)?)?,
        Split::Val,
        0,
        scenes,
        false,
    )?;
    summary("before", &before);
    let trainable: Vec<(String, Var)> = {
        let data = vars.varmap().data().lock().expect("var map lock");
        let mut v: Vec<_> = data
            .iter()
            .filter(|(k, _)| {
                k.starts_with("reasoner.answer_head.") || k.starts_with("reasoner.counter.")
            })
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let names: std::collections::HashSet<String> =
        trainable.iter().map(|(k, _)| k.clone()).collect();
    let model = AveryModel::new(&cfg, vars.partly_frozen(&dev, |k| names.contains(k))?)?;
    let mut opt = AdamW::new(trainable.clone(), 0.01)?;
    let started = Instant::now();
    let mut recent = vec![];
    for step in 0..steps {
        // Past stage 0's batches (4500 steps of 2 shards of 4 scenes).
        let batch = train_batch(&cfg, 0, 50_000, 20_000 + step, 8, 6, &dev)?;
        let ctx = model.context_encoder().forward(&batch.context_pixels)?;
        let prompts: Vec<&str> = batch.prompts.iter().map(String::as_str).collect();
        let out = model.reason_grouped(&prompts, &ctx, &batch.prompt_scene)?;
        let loss = answer_loss(
            &model.reasoner().layout(),
            &out.answer_logits,
            &batch.answers,
        )?;
        recent.push(loss.to_scalar::<f32>()?);
        opt.step(
            &loss.backward()?,
            learning_rate(step, steps, steps / 10, lr),
            1.0,
        )?;
        if (step + 1) % 100 == 0 {
            let tail = &recent[recent.len().saturating_sub(100)..];
            println!(
                "step {}: answer loss (last 100) {:.4}, {:.0} s",
                step + 1,
                tail.iter().sum::<f32>() / tail.len() as f32,
                started.elapsed().as_secs_f64()
            );
        }
    }
    let after = evaluate(
        &AveryModel::new(&cfg, vars.frozen(&dev)?)?,
        Split::Val,
        0,
        scenes,
        false,
    )?;
    summary(&format!("after {steps} head-only steps at lr {lr}"), &after);
    Ok(())
}
