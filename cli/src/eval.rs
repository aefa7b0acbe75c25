//! `avery eval`: scores weights on a slice of a flood-synth split, as LISA scores.

use std::path::PathBuf;

use avery_model::AveryModel;
use candle_core::Device;
use clap::Args;
use flood_synth::Split;

/// Flags of `avery eval`.
#[derive(Args)]
pub struct EvalArgs {
    /// Weights (default: the shipped built-in weights).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Model configuration.
    #[arg(long, default_value = "avery-tiny")]
    config: String,
    /// Split to score.
    #[arg(long, default_value = "val")]
    split: Split,
    /// Scenes `0..N` of the split.
    #[arg(long, default_value_t = 100)]
    scenes: usize,
    /// Base seed of the split.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Skip the bottleneck tiers (uncompressed split only).
    #[arg(long)]
    no_tiers: bool,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Runs `avery eval`.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let weights: Vec<_> = args.weights.iter().cloned().collect();
    let (model, _) = AveryModel::load_named(&args.config, &weights, false, &Device::Cpu)?;
    let report = avery_train::evaluate(&model, args.split, args.seed, args.scenes, !args.no_tiers)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        let u = &report.uncompressed;
        println!(
            "{} scenes of {}: uncompressed Average IoU {:.4} (gIoU {:.4}, cIoU {:.4}, {} requests); answer accuracy {:.4} ({} questions); intent accuracy {:.4}",
            report.scenes, report.split, u.avg_iou, u.giou, u.ciou, u.samples, report.answer_accuracy, report.answer_questions, report.intent_accuracy
        );
        for t in &report.tiers {
            println!(
                "  {:<16} r={:.2}: Average IoU {:.4} (gIoU {:.4}, cIoU {:.4}); latent {:.0} B mean, {} B max",
                t.name, t.ratio, t.scores.avg_iou, t.scores.giou, t.scores.ciou, t.latent_bytes_mean, t.latent_bytes_max
            );
        }
    }
    Ok(())
}
