//! Trains the built-in model on flood-synth, seeded and resumable, on CPU.
//!
//! Phases run in order and each is checkpointed: stage 0 trains everything but the bottlenecks
//! end to end (LISA's mask loss plus the answer loss); then, per tier (BottleFit), the tier's
//! bottleneck is distilled with the rest frozen (MSE to the uncompressed split activation and
//! to the image embedding the unsplit tail gives), and its decoder is fine-tuned on the task loss
//! with the bottleneck encoder and the rest frozen. Each tier has its own copy of the first tail
//! block (trained in both of its phases, started from the shared block); the rest of the tail is
//! shared by every tier.

mod aux;
mod batch;
mod config;
mod eval;
mod loss;
mod optim;
mod parallel;
mod pca;
mod phases;
mod profile;
mod recipe;
mod report;
mod run;
mod shards;
mod timing;

use std::path::{Path, PathBuf};
use std::time::Instant;

use avery_model::losses::{answer_loss, MaskLossKernel};
use avery_model::weights::{self, SeededVarMap};
use avery_model::{bottleneck_prefix, AveryModel, ModelConfig};
use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

pub use aux::{AuxHeads, AUX_PREFIX};
pub use batch::{train_batch, train_batch_drawing, Batch, SCENE_PROMPTS};
pub use config::{AnswersPhase, MaskPathsPhase, MaskPhase, TrainConfig};
pub use eval::{evaluate, EvalReport, KindAccuracy, SegScores, SubjectScores, TierScores};
use loss::*;
pub use optim::{learning_rate, AdamW, Ema};
pub use pca::{eigen_symmetric, pca_init};
use phases::*;
pub use phases::{
    copy_tail_block, mask_phase_trains, path_schedule, ANSWER_PATH, MASK_PATH, UNCOMPRESSED_PATH,
};
pub use profile::{profile_lut, verify_lut, LutCheck, TierCheck};
pub use recipe::Recipe;
pub use report::{
    edge_cost, edge_cost_csv, equal_bytes_baseline, equal_bytes_csv, frame_masks,
    jpeg_counted_bytes, jpeg_smallest, jpeg_within, psnr, repeat_features, split_sweep,
    split_sweep_csv, EdgeCost, EqualBytesRow, JpegCount, SplitRow,
};
pub use run::{train, train_for};
use shards::*;
pub use timing::{
    time_candle_patches, time_phase_views, time_stage0_shards, time_stage0_steps, CandlePatch,
    ShardTimes,
};

/// Errors of training.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The model failed.
    #[error(transparent)]
    Model(#[from] avery_model::Error),
    /// A tensor op failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// Reading or writing the run folder failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A checkpoint belongs to another configuration.
    #[error("cannot resume from {0}: it was written with a different training configuration (delete it or use the same flags)")]
    Mismatch(PathBuf),
    /// The decoder has a refining convolution and the run no mask phase to train it in.
    #[error("the decoder's refining convolution (refine_kernel {0}) trains in the mask phase only: give the run mask steps and a mask learning rate")]
    NoMaskPhase(usize),
    /// A bounded run stopped before the end (resume it to finish).
    #[error("training stopped before the end; run it again to resume")]
    Stopped,
    /// A phase index past the run's phases.
    #[error("phase {phase} does not exist: the run has {phases} (0 is stage 0, then the mask phase if the run has one, each tier's distillation and fine-tuning, then the answers phase if the run has one)")]
    NoPhase {
        /// The index asked for.
        phase: usize,
        /// How many there are.
        phases: usize,
    },
    /// A phase's partly frozen view computed something the full model did not.
    #[error("the frozen view of phase {phase} disagrees with the full model: {what}")]
    ViewMismatch {
        /// The phase.
        phase: usize,
        /// What differed.
        what: String,
    },
    /// Upstream candle's arithmetic (some of its AVERY patches switched off) and the patched one
    /// gave different results.
    #[error("phase {phase}: patched candle and upstream candle disagree: {what}")]
    PatchMismatch {
        /// The phase.
        phase: usize,
        /// What differed.
        what: String,
    },
    /// The recipe cannot run as given.
    #[error("{0}")]
    Recipe(String),
    /// The weights a run starts from ([`TrainConfig::from`]) do not fit the model.
    #[error("cannot start from {path}: {what}")]
    Base {
        /// The weights file.
        path: PathBuf,
        /// What does not fit.
        what: String,
    },
    /// The loss stopped being a number.
    #[error("loss became {loss} at phase {phase} step {step}: lower the learning rate")]
    Diverged {
        /// Phase name.
        phase: String,
        /// Step.
        step: u64,
        /// The value.
        loss: f32,
    },
}

/// Result of training.
pub type Result<T> = std::result::Result<T, Error>;

/// The models one training step runs: the phase's view, its auxiliary heads and, in the answers
/// phase, the frozen copy of the weights it started from whose `<SEG>` embeddings it holds.
#[derive(Clone, Copy)]
struct Nets<'a> {
    model: &'a AveryModel,
    aux: &'a AuxHeads,
    teacher: Option<&'a AveryModel>,
}

/// Where a run stands; written next to the checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RunState {
    config: TrainConfig,
    model: ModelConfig,
    phase: usize,
    step: u64,
    optimizer_t: u64,
    losses: Vec<(String, u64, f32)>,
}

/// What a finished run reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainReport {
    /// The hyper-parameters.
    pub config: TrainConfig,
    /// Final weights (f16 safetensors).
    pub weights: PathBuf,
    /// Scores of the final weights, as saved, on the validation slice.
    pub eval: EvalReport,
    /// Wall-clock seconds of this invocation.
    pub seconds: f64,
    /// Mean loss of the last 50 steps of each phase.
    pub final_losses: Vec<(String, f32)>,
    /// The CPU this invocation ran on ([`cpu_description`]); empty in reports written before it.
    #[serde(default)]
    pub cpu: String,
}

/// The CPU's model name, core count and the SIMD features kernels choose by, e.g. "AMD EPYC (2
/// cores; avx2 fma)". The same program can round differently on another CPU, and a training run
/// then follows another trajectory, so a run's report says where it ran.
pub fn cpu_description() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        info.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let model = field("model name").unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let flags = field("flags").unwrap_or_default();
    let simd: Vec<&str> = flags
        .split_whitespace()
        .filter(|f| ["avx2", "fma", "avx512f"].contains(f))
        .collect();
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!(
        "{model} ({cores} cores; {})",
        if simd.is_empty() {
            "no avx2, fma or avx512f".to_string()
        } else {
            simd.join(" ")
        }
    )
}

fn io<T>(path: &Path, r: std::io::Result<T>) -> Result<T> {
    r.map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Observes training; the CLI draws progress bars with it.
pub trait Progress {
    /// A phase starts (`done` steps already taken of `total`).
    fn phase(&self, name: &str, done: u64, total: u64);
    /// A step finished with this loss.
    fn step(&self, loss: f32);
    /// The current phase ended.
    fn finish_phase(&self);
}

/// A silent observer.
pub struct NoProgress;
impl Progress for NoProgress {
    fn phase(&self, _: &str, _: u64, _: u64) {}
    fn step(&self, _: f32) {}
    fn finish_phase(&self) {}
}

#[cfg(test)]
mod tests {
    use super::*;

    /// avery-tiny on seed 0's weights, with its auxiliary heads, over the variables.
    fn seeded() -> (ModelConfig, Device, SeededVarMap, AveryModel, AuxHeads) {
        let (model_cfg, device, vars) =
            (ModelConfig::avery_tiny(), Device::Cpu, SeededVarMap::new(0));
        let model = AveryModel::new(&model_cfg, vars.builder(&device)).unwrap();
        let aux = AuxHeads::new(&model_cfg, vars.builder(&device)).unwrap();
        (model_cfg, device, vars, model, aux)
    }

    #[test]
    fn copied_tail_blocks_compute_the_shared_tail() {
        for owned in [1, 3] {
            let cfg = ModelConfig {
                tier_tail_blocks: owned,
                ..ModelConfig::avery_tiny()
            };
            let device = Device::Cpu;
            let vars = SeededVarMap::new(0);
            let model = AveryModel::new(&cfg, vars.builder(&device)).unwrap();
            let (g, _, c) = model.image_encoder().activation_shape();
            let act = Tensor::randn(0f32, 1.0, (1, g, g, c), &device).unwrap();
            let tier = &cfg.tiers[2];
            let shared = model.image_encoder().tail(&act, cfg.split_block).unwrap();
            let gap = |t: &Tensor| {
                (t - &shared)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .max(0)
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            };
            // Seeded on their own, the tier's blocks differ from the shared ones...
            assert!(gap(&model.tier_tail(&act, &tier.name).unwrap()) > 1e-3);
            let prefix = format!("{}.", bottleneck_prefix(cfg.split_block, tier.ratio));
            let copied = copy_tail_block(vars.varmap(), &prefix, cfg.split_block).unwrap();
            let per_block = vars
                .varmap()
                .data()
                .lock()
                .unwrap()
                .keys()
                .filter(|n| n.starts_with("image_encoder.blocks.1."))
                .count();
            assert_eq!(copied, owned * per_block, "{owned} owned blocks");
            // ...and once copied they compute exactly the shared tail.
            assert!(
                gap(&model.tier_tail(&act, &tier.name).unwrap()) < 1e-6,
                "{owned} owned blocks"
            );
        }
    }

    /// Consecutive batches of the every-path mask phase take the uncompressed split and each tier
    /// in turn, wherever the phase's batch numbers start.
    #[test]
    fn the_every_path_mask_phase_takes_every_path_in_turn() {
        let cfg = ModelConfig::avery_tiny();
        let schedule = path_schedule(&cfg, &[]);
        // The turn runs before the weights had: batch g took path g mod 4.
        assert_eq!(schedule, [None, Some(0), Some(1), Some(2)]);
        let paths = cfg.tiers.len() as u64 + 1;
        for start in [0, 9_000_000, 7] {
            let mut seen: Vec<Option<usize>> = (start..start + paths)
                .map(|g| mask_path(&schedule, g))
                .collect();
            seen.sort();
            assert_eq!(
                seen,
                [None, Some(0), Some(1), Some(2)],
                "from batch {start}"
            );
        }
    }

    /// Weighted, each path takes its weight's batches per turn, interleaved: a path of weight 3
    /// in a turn of 6 never runs twice in a row within it, and a path weighed 0 never runs.
    #[test]
    fn weighted_paths_take_their_share_of_each_turn_interleaved() {
        let model = ModelConfig::avery_tiny();
        let weigh = |w: &[(&str, u64)]| TrainConfig {
            mask_paths: Some(MaskPathsPhase {
                weights: w.iter().map(|(n, k)| (n.to_string(), *k)).collect(),
                ..MaskPathsPhase::new(10, 0.0)
            }),
            ..TrainConfig::default()
        };
        let weights = |cfg: &TrainConfig| cfg.mask_paths.clone().unwrap().weights;
        let cfg = weigh(&[("high_throughput", 3)]);
        let turn = path_schedule(&model, &weights(&cfg));
        assert_eq!(turn.len(), 6);
        let count = |p: Option<usize>| turn.iter().filter(|&&q| q == p).count();
        assert_eq!(
            [count(None), count(Some(0)), count(Some(1)), count(Some(2))],
            [1, 1, 1, 3]
        );
        for (g, pair) in turn.windows(2).enumerate() {
            assert!(
                !(pair[0] == Some(2) && pair[1] == Some(2)),
                "high_throughput twice in a row at batch {g}: {turn:?}"
            );
        }
        let skipped = path_schedule(
            &model,
            &weights(&weigh(&[("uncompressed", 0), ("balanced", 2)])),
        );
        assert_eq!(skipped.len(), 4);
        assert!(
            !skipped.contains(&None) && skipped.iter().filter(|&&p| p == Some(1)).count() == 2,
            "{skipped:?}"
        );
        // What cannot run is refused before any step.
        assert!(matches!(
            weigh(&[
                ("uncompressed", 0),
                ("high_accuracy", 0),
                ("balanced", 0),
                ("high_throughput", 0)
            ])
            .check(&model),
            Err(Error::Recipe(_))
        ));
        assert!(matches!(
            weigh(&[("hight_throughput", 2)]).check(&model),
            Err(Error::Recipe(_))
        ));
        assert!(matches!(
            TrainConfig {
                from: Some("base.safetensors".into()),
                ..TrainConfig::default()
            }
            .check(&model),
            Err(Error::Recipe(_))
        ));
        assert!(cfg.check(&model).is_ok());
    }

    #[test]
    fn the_slowest_shard_is_paired_with_its_own_repeat() {
        let times = ShardTimes {
            sharded: vec![1.0, 2.0],
            alone: vec![vec![0.5, 0.4], vec![0.8, 1.0]],
        };
        assert_eq!(times.slowest_shares(), vec![0.8, 0.5]);
    }

    /// Stage 1's view: the same loss and trainable gradients as the model over variables, and no
    /// gradient at all for the frozen weights (the work it saves).
    #[test]
    fn a_phase_view_computes_no_gradient_for_frozen_weights() {
        let model_cfg = ModelConfig::avery_tiny();
        let cfg = TrainConfig {
            batch: 1,
            shards: 1,
            per_scene: 1,
            train_scenes: 16,
            ..TrainConfig::default()
        };
        for phase in [1, 2] {
            let [full, view] = time_phase_views(&model_cfg, &cfg, phase, 1).unwrap();
            assert_eq!((full.len(), view.len()), (1, 1));
        }
        // The answers phase, last of the run's eight.
        let answers = TrainConfig {
            answers: Some(AnswersPhase::new(1, 1e-3, 10.0)),
            ..cfg.clone()
        };
        assert_eq!(phases(&model_cfg, &answers).last(), Some(&Phase::Answers));
        time_phase_views(&model_cfg, &answers, 7, 1).unwrap();
        let device = Device::Cpu;
        let vars = SeededVarMap::new(0);
        AveryModel::new(&model_cfg, vars.builder(&device)).unwrap();
        AuxHeads::new(&model_cfg, vars.builder(&device)).unwrap();
        let phase = Phase::Distill(0);
        let trainable = phase_vars(&vars, &model_cfg, &phase);
        let (view, aux) = phase_view(&vars, &model_cfg, &phase, &trainable, &device).unwrap();
        let (_, grads) = sharded_step(
            Nets {
                model: &view,
                aux: &aux,
                teacher: None,
            },
            &phase,
            &trainable,
            &model_cfg,
            &cfg,
            0,
            &device,
        )
        .unwrap();
        let frozen = vars_where(&vars, |k| k.starts_with("image_encoder.blocks.2."));
        assert!(!frozen.is_empty());
        for (name, var) in &frozen {
            assert!(
                grads.get(var.as_tensor()).is_none(),
                "{name} got a gradient"
            );
        }
        assert!(trainable
            .iter()
            .any(|(_, v)| grads.get(v.as_tensor()).is_some()));
    }

    #[test]
    fn sharded_gradients_are_the_mean_of_the_shards() {
        let (model_cfg, device, vars, model, aux) = seeded();
        let trainable = phase_vars(&vars, &model_cfg, &Phase::Stage0);
        let sharded = TrainConfig {
            batch: 2,
            shards: 2,
            train_scenes: 16,
            ..TrainConfig::default()
        };
        let single = TrainConfig {
            batch: 1,
            shards: 1,
            ..sharded.clone()
        };
        let nets = Nets {
            model: &model,
            aux: &aux,
            teacher: None,
        };
        let (loss, grads) = sharded_step(
            nets,
            &Phase::Stage0,
            &trainable,
            &model_cfg,
            &sharded,
            3,
            &device,
        )
        .unwrap();
        let (l0, g0) = sharded_step(
            nets,
            &Phase::Stage0,
            &trainable,
            &model_cfg,
            &single,
            6,
            &device,
        )
        .unwrap();
        let (l1, g1) = sharded_step(
            nets,
            &Phase::Stage0,
            &trainable,
            &model_cfg,
            &single,
            7,
            &device,
        )
        .unwrap();
        assert!(
            (loss - (l0 + l1) / 2.0).abs() < 1e-5,
            "{loss} against {l0} and {l1}"
        );
        assert_ne!(l0, l1, "the two shards must be different batches");
        let mut compared = 0;
        for (name, var) in &trainable {
            let (Some(g), Some(a), Some(b)) = (grads.get(var), g0.get(var), g1.get(var)) else {
                continue;
            };
            let mean = ((a + b).unwrap() * 0.5).unwrap();
            let d = (g - mean)
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(d < 1e-5, "{name} differs by {d}");
            compared += 1;
        }
        assert!(
            compared > trainable.len() / 2,
            "only {compared} of {} gradients compared",
            trainable.len()
        );
    }

    /// The answers phase's per-cell term scales with its weight, and a configuration at the
    /// default weight saves as runs before the field did, so they resume.
    #[test]
    fn the_answers_phase_weighs_its_cell_loss() {
        let (model_cfg, device, vars, model, aux) = seeded();
        let batch = train_batch(&model_cfg, 0, 16, 0, 1, 3, &device).unwrap();
        let teacher = AveryModel::new(&model_cfg, vars.frozen(&device).unwrap()).unwrap();
        let loss = |weight: f64| {
            let cfg = TrainConfig {
                answers: Some(AnswersPhase {
                    cell_weight: weight,
                    ..AnswersPhase::new(1, 1e-3, 0.0)
                }),
                ..TrainConfig::default()
            };
            phase_loss(
                Nets {
                    model: &model,
                    aux: &aux,
                    teacher: Some(&teacher),
                },
                &Phase::Answers,
                &batch,
                &cfg,
                0,
            )
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
        };
        let cells = aux
            .context_loss(
                &model
                    .context_encoder()
                    .forward(&batch.context_pixels)
                    .unwrap()
                    .tokens,
                &batch.cells,
                MaskLossKernel::Composed,
            )
            .unwrap();
        let cells = cells.to_scalar::<f32>().unwrap();
        assert!(cells > 1e-3);
        let (l0, l1, l3) = (loss(0.0), loss(1.0), loss(3.0));
        assert!(
            (l1 - l0 - cells).abs() < 1e-4 * l1.abs().max(1.0),
            "{l1} - {l0} against {cells}"
        );
        assert!(
            (l3 - l0 - 3.0 * cells).abs() < 1e-4 * l3.abs().max(1.0),
            "{l3} - {l0} against 3 x {cells}"
        );
        let with_answers = TrainConfig {
            answers: Some(AnswersPhase::new(1, 1e-3, 10.0)),
            ..TrainConfig::default()
        };
        let saved = serde_json::to_value(&with_answers).unwrap();
        assert!(saved.get("answer_cell_weight").is_none());
        let old: TrainConfig = serde_json::from_value(saved).unwrap();
        assert_eq!(old.answers.unwrap().cell_weight, 1.0);
        let mut set = with_answers.clone();
        set.answers.as_mut().unwrap().cell_weight = 4.0;
        assert_eq!(
            serde_json::to_value(set).unwrap()["answer_cell_weight"],
            4.0
        );
    }

    /// The answers phase trains the Context path only, and its `<SEG>` term is the distance to the
    /// starting weights' embeddings of the same requests: nothing while the two agree.
    #[test]
    fn the_answers_phase_holds_the_seg_embeddings_it_started_from() {
        let (model_cfg, device, vars, model, aux) = seeded();
        let batch = train_batch(&model_cfg, 0, 16, 0, 1, 3, &device).unwrap();
        assert!(batch.requests > 0 && batch.prompts.len() > batch.requests);
        let loss = |weight: f64, teacher: &AveryModel| {
            let cfg = TrainConfig {
                answers: Some(AnswersPhase::new(1, 1e-3, weight)),
                ..TrainConfig::default()
            };
            phase_loss(
                Nets {
                    model: &model,
                    aux: &aux,
                    teacher: Some(teacher),
                },
                &Phase::Answers,
                &batch,
                &cfg,
                0,
            )
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
        };
        let same = AveryModel::new(&model_cfg, vars.frozen(&device).unwrap()).unwrap();
        assert_eq!(loss(0.0, &same), loss(100.0, &same));
        let other = SeededVarMap::new(1);
        let moved = AveryModel::new(&model_cfg, other.builder(&device)).unwrap();
        assert!(loss(100.0, &moved) > loss(0.0, &moved) + 1e-3);
        let trainable = phase_vars(&vars, &model_cfg, &Phase::Answers);
        assert!(
            trainable
                .iter()
                .any(|(k, _)| k.starts_with("vision_model."))
                && trainable.iter().any(|(k, _)| k.starts_with("reasoner."))
        );
        for (k, _) in &trainable {
            assert!(
                ![
                    "image_encoder.",
                    "mask_decoder.",
                    "prompt_encoder.",
                    "bottleneck.",
                    "aux.insight",
                    "aux.frame"
                ]
                .iter()
                .any(|p| k.starts_with(p)),
                "{k} trains"
            );
        }
    }
}
