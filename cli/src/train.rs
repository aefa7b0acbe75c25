//! `avery train`: trains the built-in model (seeded, resumable) with progress bars.

use std::path::PathBuf;

use anyhow::Context;
use avery_model::ModelConfig;
use avery_train::{Progress, TrainConfig};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

/// Flags of `avery train`.
#[derive(Args)]
pub struct TrainArgs {
    /// Run folder: checkpoints, final weights and the report (resumes if it holds a checkpoint).
    #[arg(long, default_value = "target/avery-train")]
    out: PathBuf,
    /// Model configuration.
    #[arg(long, default_value = "avery-tiny")]
    config: String,
    /// Seed of initialisation and data.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Scenes per batch.
    #[arg(long, default_value_t = TrainConfig::default().batch)]
    batch: usize,
    /// Scenes per batch of every phase after stage 0 (the mask phase, stage 1, the answers and
    /// every-path phases), e.g. 4; by default `--batch`.
    #[arg(long, value_name = "SCENES")]
    later_batch: Option<usize>,
    /// Stage-0 (end-to-end) steps.
    #[arg(long, default_value_t = TrainConfig::default().stage0_steps)]
    stage0_steps: u64,
    /// Bottleneck distillation steps per tier.
    #[arg(long, default_value_t = TrainConfig::default().distill_steps)]
    distill_steps: u64,
    /// Bottleneck-decoder fine-tuning steps per tier.
    #[arg(long, default_value_t = TrainConfig::default().finetune_steps)]
    finetune_steps: u64,
    /// Peak learning rate of stage 0.
    #[arg(long, default_value_t = TrainConfig::default().lr)]
    lr: f64,
    /// Peak learning rate of stage 1 (distillation; fine-tuning uses 0.3 times it).
    #[arg(long, default_value_t = TrainConfig::default().lr_bottleneck)]
    lr_bottleneck: f64,
    /// Validation scenes scored at the end.
    #[arg(long, default_value_t = TrainConfig::default().eval_scenes)]
    eval_scenes: usize,
    /// Insight requests and Context questions drawn from each scene of a batch (the encoders run
    /// once per scene).
    #[arg(long, default_value_t = TrainConfig::default().per_scene)]
    per_scene: usize,
    /// Shards of a batch trained in parallel, their gradients averaged (part of the recipe: a
    /// run's numbers depend on it, not on the number of cores).
    #[arg(long, default_value_t = TrainConfig::default().shards)]
    shards: usize,
    /// A tier that distills for another number of steps, as `NAME=STEPS` (repeatable).
    #[arg(long, value_parser = tier_steps, value_name = "TIER=STEPS")]
    tier_distill_steps: Vec<(String, u64)>,
    /// A tier that fine-tunes for another number of steps, as `NAME=STEPS` (repeatable).
    #[arg(long, value_parser = tier_steps, value_name = "TIER=STEPS")]
    tier_finetune_steps: Vec<(String, u64)>,
    /// Decay of a moving average of stage 0's weights that replaces them when stage 0 ends, e.g.
    /// 0.998 (about the last 500 steps); 0 keeps the last step's weights.
    #[arg(long, default_value_t = 0.0)]
    ema: f64,
    /// Compute the per-pixel mask losses in one fused pass each way (CPU f32), about a quarter
    /// of a stage-0 step faster. The same loss, rounded differently: a run follows another
    /// trajectory with it, so it is part of the recipe (off: candle's composed ops).
    #[arg(long)]
    fused_mask_loss: bool,
    /// Steps of an answers phase after stage 1 (0: none): the Context encoder, text encoder and
    /// reasoner train on the Context answers while their `<SEG>` embeddings are held to where
    /// the phase started, so the masks stay as stage 1 left them.
    #[arg(long, default_value_t = 0)]
    answer_steps: u64,
    /// Peak learning rate of the answers phase.
    #[arg(long, default_value_t = 5e-4)]
    answer_lr: f64,
    /// Weight of the answers phase's `<SEG>` MSE.
    #[arg(long, default_value_t = 10.0)]
    answer_seg_weight: f64,
    /// Weight of the answers phase's per-cell Context loss.
    #[arg(long, default_value_t = 1.0)]
    answer_cell_weight: f64,
    /// Steps of a mask phase right after stage 0 (0: none): the mask decoder alone trains on the
    /// mask loss, on the frozen encoders' outputs; a decoder with a refining convolution gains
    /// it there, so a configuration with one needs this.
    #[arg(long, default_value_t = 0)]
    mask_steps: u64,
    /// Peak learning rate of the mask phase.
    #[arg(long, default_value_t = 5e-4)]
    mask_lr: f64,
    /// Steps of a last phase (0: none) in which the mask decoder and the shared encoder tail
    /// train on every path's masks in turn: the uncompressed split and each tier's restored
    /// latent. Being last, it extends a run folder of the same command without it (finished or
    /// not): rerun that command with this flag added.
    #[arg(long, default_value_t = 0)]
    mask_paths_steps: u64,
    /// Peak learning rate of the every-path mask phase.
    #[arg(long, default_value_t = 5e-4)]
    mask_paths_lr: f64,
    /// How many batches of each turn of the every-path mask phase a path takes, as `PATH=N`
    /// (repeatable; `uncompressed` or a tier's name; a path not named takes 1).
    #[arg(long = "mask-paths-weight", value_parser = tier_steps, value_name = "PATH=N")]
    mask_paths_weights: Vec<(String, u64)>,
    /// Insight requests drawn from each scene in the every-path mask phase (default: the
    /// `--per-scene` number). A scene lists 3 to 6 of its own; above 6 it draws that many.
    #[arg(long, value_name = "N")]
    mask_paths_requests: Option<usize>,
    /// Insight requests drawn from each scene in the answers phase (default: the `--per-scene`
    /// number): fewer make its steps cheaper, the `<SEG>` hold then covering fewer requests.
    #[arg(long, value_name = "N")]
    answer_requests: Option<usize>,
    /// Context questions drawn from each scene in the answers phase (default: the `--per-scene`
    /// number). A scene lists 3 to 6 of its own; above 6 it asks more while it has any left.
    #[arg(long, value_name = "N")]
    answer_questions: Option<usize>,
    /// Start from a finished model's weights (e.g. model/weights/avery-tiny.safetensors) and
    /// run the answers phase and the every-path mask phase only (those given steps): every
    /// other phase is the base model's, so their flags do not apply.
    #[arg(long, value_name = "WEIGHTS", conflicts_with_all = [
        "stage0_steps", "distill_steps", "finetune_steps", "lr", "lr_bottleneck", "tier_distill_steps",
        "tier_finetune_steps", "ema", "mask_steps", "mask_lr",
    ])]
    from: Option<PathBuf>,
    /// Print the final report as one JSON object.
    #[arg(long)]
    json: bool,
}

fn tier_steps(s: &str) -> Result<(String, u64), String> {
    let (name, steps) = s
        .split_once('=')
        .ok_or_else(|| format!("{s:?} is not TIER=STEPS"))?;
    let steps = steps
        .parse()
        .map_err(|_| format!("{steps:?} is not a number of steps"))?;
    Ok((name.to_string(), steps))
}

struct Bars {
    bar: std::cell::RefCell<Option<ProgressBar>>,
    smoothed: std::cell::Cell<f32>,
}

impl Progress for Bars {
    fn phase(&self, name: &str, done: u64, total: u64) {
        let bar = ProgressBar::new(total)
            .with_position(done)
            .with_message(name.to_string());
        bar.set_style(
            ProgressStyle::with_template(
                "{msg:>24} [{bar:30}] {pos}/{len} {per_sec} eta {eta} {prefix}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        tracing::info!(phase = name, done, total, "phase");
        self.smoothed.set(f32::NAN);
        *self.bar.borrow_mut() = Some(bar);
    }
    fn step(&self, loss: f32) {
        let s = self.smoothed.get();
        let s = if s.is_nan() {
            loss
        } else {
            0.95 * s + 0.05 * loss
        };
        self.smoothed.set(s);
        if let Some(bar) = self.bar.borrow().as_ref() {
            bar.set_prefix(format!("loss {s:.4}"));
            bar.inc(1);
            if bar.position() % 100 == 0 {
                tracing::info!(step = bar.position(), loss = s, "training");
            }
        }
    }
    fn finish_phase(&self) {
        if let Some(bar) = self.bar.borrow_mut().take() {
            bar.finish();
        }
    }
}

/// Runs `avery train`.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let model = ModelConfig::by_name(&args.config)
        .with_context(|| format!("unknown --config {:?}", args.config))?;
    let cfg = avery_train::Recipe {
        seed: args.seed,
        batch: args.batch,
        later_batch: args.later_batch,
        stage0_steps: args.stage0_steps,
        distill_steps: args.distill_steps,
        finetune_steps: args.finetune_steps,
        lr: args.lr,
        lr_bottleneck: args.lr_bottleneck,
        eval_scenes: args.eval_scenes,
        per_scene: args.per_scene,
        shards: args.shards,
        tier_distill_steps: args.tier_distill_steps,
        tier_finetune_steps: args.tier_finetune_steps,
        ema: args.ema,
        fused_mask_loss: args.fused_mask_loss,
        answer_steps: args.answer_steps,
        answer_lr: args.answer_lr,
        answer_seg_weight: args.answer_seg_weight,
        answer_cell_weight: args.answer_cell_weight,
        mask_steps: args.mask_steps,
        mask_lr: args.mask_lr,
        mask_paths_steps: args.mask_paths_steps,
        mask_paths_lr: args.mask_paths_lr,
        mask_paths_weights: args.mask_paths_weights,
        mask_paths_requests: args.mask_paths_requests,
        answer_requests: args.answer_requests,
        answer_questions: args.answer_questions,
        from: args.from,
    }
    .into_config(&model)?;
    let bars = Bars {
        bar: Default::default(),
        smoothed: std::cell::Cell::new(f32::NAN),
    };
    let report = avery_train::train(&model, &cfg, &args.out, &bars)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        let e = &report.eval;
        println!("weights: {}", report.weights.display());
        println!(
            "val ({} scenes): uncompressed Average IoU {:.4} (gIoU {:.4}, cIoU {:.4}); answer accuracy {:.4} over {}; intent accuracy {:.4}",
            e.scenes, e.uncompressed.avg_iou, e.uncompressed.giou, e.uncompressed.ciou, e.answer_accuracy, e.answer_questions, e.intent_accuracy
        );
        for t in &e.tiers {
            println!(
                "  {:<16} r={:.2} Average IoU {:.4}, {:.0} B per latent",
                t.name, t.ratio, t.scores.avg_iou, t.latent_bytes_mean
            );
        }
        println!("{:.0} s", report.seconds);
    }
    Ok(())
}
