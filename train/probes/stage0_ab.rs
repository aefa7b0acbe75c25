//! A short stage-0 A/B of one model change: trains `avery-tiny` as configured, or with a change
//! (`nostem`: no convolutional stem on the Context encoder; `noprefix`: every reasoner token sees
//! every token; `frame=N`: N frame-feature channels in the mask decoder), for STEPS stage-0 steps
//! (cosine over those steps, stage 1 reduced to a step per phase, `per_scene=N` requests and
//! questions per scene, default 3), then prints the mean training loss of the last 50 steps and
//! the scores on the first 100 val scenes.
//!
//! `RAYON_NUM_THREADS=1 cargo run --release -p avery-probes --bin stage0_ab -- DIR STEPS [nostem] [noprefix] [frame=N] [per_scene=N] [shards=N]`
use avery_model::ModelConfig;
use avery_train::{NoProgress, TrainConfig};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(args.get(1).ok_or_else(|| {
        anyhow::anyhow!("usage: DIR STEPS [nostem] [noprefix] [frame=N] [per_scene=N] [shards=N]")
    })?);
    let steps: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(400);
    let option = |key: &str| {
        args.iter()
            .find_map(|a| a.strip_prefix(key).and_then(|v| v.parse::<usize>().ok()))
    };
    let mut model = ModelConfig::avery_tiny();
    if args.iter().any(|a| a == "nostem") {
        model.context.stem_channels.clear();
    }
    if args.iter().any(|a| a == "noprefix") {
        model.reasoner.vision_prefix = false;
    }
    if let Some(n) = option("frame=") {
        model.decoder.frame_channels = n;
    }
    let per_scene = option("per_scene=").unwrap_or(3);
    let shards = option("shards=").unwrap_or(TrainConfig::default().shards);
    let cfg = TrainConfig {
        stage0_steps: steps,
        distill_steps: 1,
        finetune_steps: 1,
        lr: 0.0015,
        per_scene,
        shards,
        eval_scenes: 100,
        ..TrainConfig::default()
    };
    let started = std::time::Instant::now();
    let report = avery_train::train(&model, &cfg, &dir, &NoProgress)?;
    let by_kind: Vec<String> = report
        .eval
        .answers_by_kind
        .iter()
        .map(|k| format!("{} {:.3}", k.kind, k.accuracy))
        .collect();
    println!(
        "stem {:?}, prefix {}, frame channels {}, per scene {per_scene}: {steps} steps in {:.0} s; stage-0 loss (last 50) {:.4}; answers {:.4} ({}); uncompressed Average IoU {:.4}",
        model.context.stem_channels,
        model.reasoner.vision_prefix,
        model.decoder.frame_channels,
        started.elapsed().as_secs_f64(),
        report.final_losses[0].1,
        report.eval.answer_accuracy,
        by_kind.join(", "),
        report.eval.uncompressed.avg_iou
    );
    Ok(())
}
