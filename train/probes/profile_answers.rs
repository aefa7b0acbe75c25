//! Times the parts of one answers-phase shard (4 scenes, 6 requests and questions each), to find
//! why a step of a phase that trains only the Context path costs 40% of a stage-0 step.
use std::time::{Duration, Instant};

use avery_model::losses::{answer_loss, MaskLossKernel};
use avery_model::weights::SeededVarMap;
use avery_model::{AveryModel, ModelConfig};
use avery_train::{AuxHeads, ANSWER_PATH};
use candle_core::Device;

fn median(mut xs: Vec<Duration>) -> f64 {
    xs.sort();
    xs[xs.len() / 2].as_secs_f64() * 1e3
}

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let vars = SeededVarMap::new(0);
    AveryModel::new(&cfg, vars.builder(&dev))?;
    let aux = AuxHeads::new(&cfg, vars.builder(&dev))?;
    // As `avery train` builds the phase: the Context path variables, every other weight detached.
    let model = AveryModel::new(
        &cfg,
        vars.partly_frozen(&dev, |k| ANSWER_PATH.iter().any(|p| k.starts_with(p)))?,
    )?;
    let teacher = AveryModel::new(&cfg, vars.frozen(&dev)?)?;
    let kernel = MaskLossKernel::Fused;
    let names = [
        "batch",
        "teacher context",
        "teacher reasoner",
        "context",
        "reasoner",
        "losses",
        "backward",
    ];
    let mut times: Vec<Vec<Duration>> = vec![vec![]; names.len()];
    for step in 0..12u64 {
        let mut lap = Instant::now();
        let mut mark = |i: usize, times: &mut Vec<Vec<Duration>>| {
            if step >= 2 {
                times[i].push(lap.elapsed());
            }
            lap = Instant::now();
        };
        let batch = avery_train::train_batch(&cfg, 1, 50_000, step, 4, 6, &dev)?;
        let r = batch.requests;
        let prompts: Vec<&str> = batch.prompts.iter().map(String::as_str).collect();
        mark(0, &mut times);
        let held_ctx = teacher.context_encoder().forward(&batch.context_pixels)?;
        mark(1, &mut times);
        let held = teacher
            .reason_grouped(&prompts[..r], &held_ctx, &batch.request_scene)?
            .seg_embedding;
        mark(2, &mut times);
        let ctx = model.context_encoder().forward(&batch.context_pixels)?;
        mark(3, &mut times);
        let out = model.reason_grouped(&prompts, &ctx, &batch.prompt_scene)?;
        mark(4, &mut times);
        let answers = answer_loss(
            &model.reasoner().layout(),
            &out.answer_logits,
            &batch.answers,
        )?;
        let cells = aux.context_loss(&ctx.tokens, &batch.cells, kernel)?;
        let seg = (out.seg_embedding.narrow(0, 0, r)? - held.detach())?
            .sqr()?
            .mean_all()?;
        let loss = ((answers + cells)? + (seg * 10.0)?)?;
        loss.to_scalar::<f32>()?;
        mark(5, &mut times);
        loss.backward()?;
        mark(6, &mut times);
    }
    let total: f64 = times.iter().map(|t| median(t.clone())).sum();
    for (name, t) in names.iter().zip(&times) {
        let ms = median(t.clone());
        println!("{name:>17}: {ms:7.2} ms ({:4.1}%)", 100.0 * ms / total);
    }
    println!(
        "{:>17}: {total:7.2} ms (one shard, one thread; medians of 10)",
        "sum"
    );
    Ok(())
}
