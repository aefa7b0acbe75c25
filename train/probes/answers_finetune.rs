//! Can the Context path learn to answer better without moving the masks? From the shipped
//! weights, trains the Context encoder, the text encoder and the reasoner (everything the answers
//! depend on) on the answer loss and the auxiliary per-cell loss, while an MSE to the shipped
//! model's `<SEG>` embeddings of the same Insight requests holds what the mask decoder is given.
//! The image encoder, decoder and bottlenecks stay frozen, so a step costs a fraction of stage 0's.
//! Scores answers and uncompressed masks on val scenes 0..SCENES before and after.
//!
//! `cargo run --release -p avery-probes --bin answers_finetune -- [STEPS] [LR] [SEG_WEIGHT] [SCENES] [OUT]`
use std::time::Instant;

use avery_model::losses::{answer_loss, MaskLossKernel};
use avery_model::weights::SeededVarMap;
use avery_model::{AveryModel, ModelConfig};
use avery_train::{evaluate, learning_rate, train_batch, AdamW, AuxHeads, EvalReport};
use candle_core::{DType, Device, Var};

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
    let steps: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1000);
    let lr: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5e-4);
    let seg_weight: f64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(10.0);
    let scenes: usize = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(300);
    let out = args.get(5).map(std::path::PathBuf::from);
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let shipped = avery_model::default_weights_path("avery-tiny");
    let teacher = AveryModel::load(&cfg, std::slice::from_ref(&shipped), &dev)?;
    let vars = SeededVarMap::new(0);
    AveryModel::new(&cfg, vars.builder(&dev))?;
    AuxHeads::new(&cfg, vars.builder(&dev))?;
    let tensors = avery_model::weights::read_checkpoints(std::slice::from_ref(&shipped), &dev)?;
    let trainable: Vec<(String, Var)> = {
        let data = vars.varmap().data().lock().expect("var map lock");
        for (name, var) in data.iter() {
            if let Some(t) = tensors.get(name) {
                var.set(&t.to_dtype(DType::F32)?)?;
            }
        }
        let keep = |k: &str| {
            [
                "vision_model.",
                "visual_projection.",
                "text.",
                "reasoner.",
                "aux.context.",
            ]
            .iter()
            .any(|p| k.starts_with(p))
        };
        let mut v: Vec<_> = data
            .iter()
            .filter(|(k, _)| keep(k))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let before = evaluate(&teacher, flood_synth::Split::Val, 0, scenes, false)?;
    summary("shipped", &before);
    let names: std::collections::HashSet<String> =
        trainable.iter().map(|(k, _)| k.clone()).collect();
    let view = vars.partly_frozen(&dev, |k| names.contains(k))?;
    let (model, aux) = (
        AveryModel::new(&cfg, view.clone())?,
        AuxHeads::new(&cfg, view)?,
    );
    let mut opt = AdamW::new(trainable, 0.01)?;
    let started = Instant::now();
    let mut recent: Vec<[f32; 3]> = vec![];
    for step in 0..steps {
        // Past stage 0's batches (4500 steps of 2 shards of 4 scenes).
        let batch = train_batch(&cfg, 0, 50_000, 30_000 + step, 8, 6, &dev)?;
        let prompts: Vec<&str> = batch.prompts.iter().map(String::as_str).collect();
        let r = batch.requests;
        let target = teacher
            .reason_grouped(
                &prompts[..r],
                &teacher.context_encoder().forward(&batch.context_pixels)?,
                &batch.request_scene,
            )?
            .seg_embedding;
        let ctx = model.context_encoder().forward(&batch.context_pixels)?;
        let reasoned = model.reason_grouped(&prompts, &ctx, &batch.prompt_scene)?;
        let answers = answer_loss(
            &model.reasoner().layout(),
            &reasoned.answer_logits,
            &batch.answers,
        )?;
        let cells = aux.context_loss(&ctx.tokens, &batch.cells, MaskLossKernel::Fused)?;
        let seg = (reasoned.seg_embedding.narrow(0, 0, r)? - target.detach())?
            .sqr()?
            .mean_all()?;
        let loss = ((&answers + &cells)? + (&seg * seg_weight)?)?;
        recent.push([answers.to_scalar()?, cells.to_scalar()?, seg.to_scalar()?]);
        opt.step(
            &loss.backward()?,
            learning_rate(step, steps, steps / 10, lr),
            1.0,
        )?;
        if (step + 1) % 100 == 0 {
            let tail = &recent[recent.len().saturating_sub(100)..];
            let mean = |i: usize| tail.iter().map(|t| t[i]).sum::<f32>() / tail.len() as f32;
            println!(
                "step {}: answers {:.4}, cells {:.4}, seg mse {:.6} (last 100), {:.0} s",
                step + 1,
                mean(0),
                mean(1),
                mean(2),
                started.elapsed().as_secs_f64()
            );
        }
    }
    let tuned = AveryModel::new(&cfg, vars.frozen(&dev)?)?;
    let after = evaluate(&tuned, flood_synth::Split::Val, 0, scenes, false)?;
    summary(
        &format!("after {steps} Context-path steps at lr {lr}, seg weight {seg_weight}"),
        &after,
    );
    if let Some(out) = out {
        avery_model::weights::save_where(vars.varmap(), &out, DType::F32, |k| {
            !k.starts_with("aux.")
        })?;
        println!("weights: {}", out.display());
    }
    Ok(())
}
