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
mod eval;
mod optim;
mod parallel;
mod pca;
mod profile;
mod recipe;
mod report;

use std::path::{Path, PathBuf};
use std::time::Instant;

use avery_model::losses::{answer_loss, MaskLossKernel};
use avery_model::weights::{self, SeededVarMap};
use avery_model::{bottleneck_prefix, AveryModel, ModelConfig};
use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

pub use aux::{AuxHeads, AUX_PREFIX};
pub use batch::{train_batch, train_batch_drawing, Batch, SCENE_PROMPTS};
pub use eval::{evaluate, EvalReport, KindAccuracy, SegScores, SubjectScores, TierScores};
pub use optim::{learning_rate, AdamW, Ema};
pub use pca::{eigen_symmetric, pca_init};
pub use profile::{profile_lut, verify_lut, LutCheck, TierCheck};
pub use recipe::Recipe;
pub use report::{
    edge_cost, edge_cost_csv, equal_bytes_baseline, equal_bytes_csv, frame_masks,
    jpeg_counted_bytes, jpeg_smallest, jpeg_within, psnr, repeat_features, split_sweep,
    split_sweep_csv, EdgeCost, EqualBytesRow, JpegCount, SplitRow,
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

/// Hyper-parameters of a run. Part of the checkpoint: a resumed run must use the same.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Seed of initialisation and data order; also the train split's base seed.
    pub seed: u64,
    /// Scenes per batch (of stage 0, and of every later phase unless `later_batch` says otherwise).
    pub batch: usize,
    /// Scenes per batch of every phase after stage 0 (0: `batch`). Stage 0 learns from scratch and
    /// needs its larger batches; the later phases start from a trained model and learn about as
    /// much per scene at half the batch, in half the time (EXPERIMENTS.md, x-mp-b4 and x-b4-chain).
    #[serde(default, skip_serializing_if = "is_zero_size")]
    pub later_batch: usize,
    /// Stage-0 steps.
    pub stage0_steps: u64,
    /// Bottleneck distillation steps per tier.
    pub distill_steps: u64,
    /// Bottleneck-decoder fine-tuning steps per tier.
    pub finetune_steps: u64,
    /// Peak learning rate of stage 0.
    pub lr: f64,
    /// Peak learning rate of stage 1.
    pub lr_bottleneck: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Warm-up steps of each phase (at most a tenth of it).
    pub warmup: u64,
    /// Size of the train split (scenes `0..train_scenes`).
    pub train_scenes: u64,
    /// Checkpoint every this many steps.
    pub checkpoint_every: u64,
    /// Validation scenes scored at the end.
    pub eval_scenes: usize,
    /// Insight requests and Context questions drawn from each scene of a batch.
    #[serde(default = "one")]
    pub per_scene: usize,
    /// Each batch is split into this many equal shards whose forward and backward passes run in
    /// parallel (candle runs most CPU ops on one thread); their gradients are averaged.
    #[serde(default = "one")]
    pub shards: usize,
    /// Tiers that distill for another number of steps than `distill_steps`, by name.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tier_distill_steps: Vec<(String, u64)>,
    /// Tiers that fine-tune for another number of steps than `finetune_steps`, by name.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tier_finetune_steps: Vec<(String, u64)>,
    /// Decay of an exponential moving average of stage 0's weights, which replace the last
    /// step's when stage 0 ends (0: no average). The last step's are kept as
    /// `stage0-last.safetensors` in the run folder.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ema: f64,
    /// How the per-pixel mask losses (requests and dense labels) are computed. The kernels give
    /// the same loss and round differently, so this is part of the recipe; runs before the
    /// field used [`MaskLossKernel::Composed`].
    #[serde(default, skip_serializing_if = "is_composed")]
    pub mask_loss: MaskLossKernel,
    /// Steps of the answers phase, after stage 1 (0: none): the Context path (Context encoder,
    /// text encoder, reasoner) trains on the answer and per-cell losses while an MSE holds each
    /// Insight request's `<SEG>` embedding to the one the phase started with, so the masks stay
    /// where stage 0 and stage 1 left them.
    #[serde(default, skip_serializing_if = "is_zero_steps")]
    pub answer_steps: u64,
    /// Peak learning rate of the answers phase.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub answer_lr: f64,
    /// Weight of the `<SEG>` MSE in the answers phase.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub answer_seg_weight: f64,
    /// Weight of the per-cell Context loss in the answers phase (1 in stage 0). Left out of a
    /// saved configuration at 1, so runs from before the field resume unchanged.
    #[serde(default = "one_f64", skip_serializing_if = "is_one")]
    pub answer_cell_weight: f64,
    /// Steps of a mask phase right after stage 0 (0: none): the mask decoder and the shared
    /// encoder tail ([`mask_phase_trains`]) train on the mask loss and the IoU-head MSE, on the
    /// frozen encoder head's split activations and the frozen reasoner's `<SEG>` embeddings. A decoder with a
    /// refining convolution (`MaskDecoderConfig::refine_kernel`) gains it here: stage 0 trains
    /// the decoder without it.
    #[serde(default, skip_serializing_if = "is_zero_steps")]
    pub mask_steps: u64,
    /// Peak learning rate of the mask phase.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub mask_lr: f64,
    /// Steps of a last phase, after every other (0: none), in which the mask decoder and the
    /// shared encoder tail ([`mask_phase_trains`]) train on the masks of every path in turn: the
    /// uncompressed split and each tier's restored latent (its bottleneck and own tail blocks
    /// frozen), so the decoder fits what each tier sends, not only the uncompressed activation.
    /// Being last, it can extend a finished run ([`TrainConfig::extends`]).
    #[serde(default, skip_serializing_if = "is_zero_steps")]
    pub mask_paths_steps: u64,
    /// Peak learning rate of the every-path mask phase.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub mask_paths_lr: f64,
    /// How many batches of each turn of the every-path mask phase each path takes, by name
    /// ([`UNCOMPRESSED_PATH`] or a tier's); a path not named takes 1, a path named with 0 none.
    /// Within a turn the paths interleave ([`path_schedule`]). Empty: one batch each in turn,
    /// the uncompressed split first, as runs saved before the field did.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub mask_paths_weights: Vec<(String, u64)>,
    /// Insight requests drawn from each scene in the every-path mask phase (0: `per_scene`).
    /// The phase's frame costs (synthesis, the frozen encoder head and path, the trained tail)
    /// are per scene and its decoder's per request, so more requests per scene buy more masks
    /// per second; above [`SCENE_PROMPTS`] the scenes draw more than their own.
    #[serde(default, skip_serializing_if = "is_zero_size")]
    pub mask_paths_requests: usize,
    /// Insight requests drawn from each scene in the answers phase (0: `per_scene`). The phase
    /// needs them only for the `<SEG>` hold and the intent rows, and each costs the reasoner
    /// twice (the starting weights' pass and the trained one), so fewer make its steps cheaper.
    #[serde(default, skip_serializing_if = "is_zero_size")]
    pub answer_requests: usize,
    /// Context questions drawn from each scene in the answers phase (0: `per_scene`). Its
    /// per-scene work (synthesis, both Context encoder passes, the requests) is shared by a
    /// scene's questions; above [`SCENE_PROMPTS`] the scenes ask more than their own.
    #[serde(default, skip_serializing_if = "is_zero_size")]
    pub answer_questions: usize,
    /// A finished model's weights (safetensors, any float type) this run starts from instead of
    /// seeded ones: then it runs the answers phase and the every-path mask phase only (those with
    /// steps, in that order), every other phase being the base model's. Read when the run starts;
    /// a resumed run reads its checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from: Option<PathBuf>,
}

impl TrainConfig {
    /// Scenes per batch of `phase`.
    fn batch_of(&self, phase: &Phase) -> usize {
        match phase {
            Phase::Stage0 => self.batch,
            _ if self.later_batch > 0 => self.later_batch,
            _ => self.batch,
        }
    }

    /// Insight requests drawn from each scene of `phase`'s batches.
    fn requests_of(&self, phase: &Phase) -> usize {
        match phase {
            Phase::MaskPaths if self.mask_paths_requests > 0 => self.mask_paths_requests,
            Phase::Answers if self.answer_requests > 0 => self.answer_requests,
            _ => self.per_scene,
        }
    }

    /// Context questions drawn from each scene of `phase`'s batches.
    fn questions_of(&self, phase: &Phase) -> usize {
        match phase {
            Phase::Answers if self.answer_questions > 0 => self.answer_questions,
            _ => self.per_scene,
        }
    }

    /// Distillation steps of the named tier.
    pub fn distill_steps_of(&self, tier: &str) -> u64 {
        self.tier_distill_steps
            .iter()
            .find(|(n, _)| n == tier)
            .map_or(self.distill_steps, |(_, s)| *s)
    }

    /// Fine-tuning steps of the named tier.
    pub fn finetune_steps_of(&self, tier: &str) -> u64 {
        self.tier_finetune_steps
            .iter()
            .find(|(n, _)| n == tier)
            .map_or(self.finetune_steps, |(_, s)| *s)
    }

    /// Whether this recipe is `saved`'s with only phases appended after its last: then every
    /// phase `saved` has runs the same steps on the same batches under both, and a run folder
    /// of `saved` (finished or not) resumes as a run of this one, exactly as if it had started
    /// so. Only the every-path mask phase ([`TrainConfig::mask_paths_steps`]) comes last.
    pub fn extends(&self, saved: &TrainConfig) -> bool {
        let appended = saved.mask_paths_steps == 0 && self.mask_paths_steps > 0;
        let without = TrainConfig {
            mask_paths_steps: 0,
            mask_paths_lr: saved.mask_paths_lr,
            mask_paths_weights: saved.mask_paths_weights.clone(),
            mask_paths_requests: saved.mask_paths_requests,
            ..self.clone()
        };
        appended && without == *saved
    }

    /// Checks what the types allow and the run cannot do: paths weighed that `model` does not
    /// have, a turn of the every-path mask phase with no batch in it, a run from a base model
    /// with nothing to train.
    pub fn check(&self, model: &ModelConfig) -> Result<()> {
        let known: Vec<&str> = std::iter::once(UNCOMPRESSED_PATH)
            .chain(model.tiers.iter().map(|t| t.name.as_str()))
            .collect();
        for (name, _) in &self.mask_paths_weights {
            if !known.contains(&name.as_str()) {
                return Err(Error::Recipe(format!(
                    "the every-path mask phase has no path {name:?} (paths: {})",
                    known.join(", ")
                )));
            }
        }
        if self.mask_paths_steps > 0 && path_schedule(model, self).is_empty() {
            return Err(Error::Recipe(
                "the every-path mask phase's weights give every path 0 batches".into(),
            ));
        }
        if self.from.is_some() && self.mask_paths_steps == 0 && self.answer_steps == 0 {
            return Err(Error::Recipe(
                "--from (a run from a finished model) trains the answers phase and the every-path mask phase only: give --answer-steps or --mask-paths-steps (e.g. 2000)".into(),
            ));
        }
        Ok(())
    }
}

fn one() -> usize {
    1
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn one_f64() -> f64 {
    1.0
}

fn is_one(x: &f64) -> bool {
    *x == 1.0
}

fn is_zero_size(x: &usize) -> bool {
    *x == 0
}

fn is_zero_steps(x: &u64) -> bool {
    *x == 0
}

fn is_composed(k: &MaskLossKernel) -> bool {
    *k == MaskLossKernel::Composed
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            batch: 8,
            later_batch: 0,
            stage0_steps: 3000,
            distill_steps: 300,
            finetune_steps: 200,
            lr: 1e-3,
            lr_bottleneck: 1e-3,
            weight_decay: 0.01,
            warmup: 100,
            train_scenes: 50_000,
            checkpoint_every: 250,
            eval_scenes: 200,
            per_scene: 1,
            shards: 2,
            tier_distill_steps: vec![],
            tier_finetune_steps: vec![],
            ema: 0.0,
            mask_loss: MaskLossKernel::Composed,
            answer_steps: 0,
            answer_lr: 0.0,
            answer_seg_weight: 0.0,
            answer_cell_weight: 1.0,
            mask_steps: 0,
            mask_lr: 0.0,
            mask_paths_steps: 0,
            mask_paths_lr: 0.0,
            mask_paths_weights: vec![],
            mask_paths_requests: 0,
            answer_requests: 0,
            answer_questions: 0,
            from: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Phase {
    Stage0,
    Mask,
    Distill(usize),
    Finetune(usize),
    Answers,
    MaskPaths,
}

impl Phase {
    fn name(&self, cfg: &ModelConfig) -> String {
        match self {
            Phase::Stage0 => "stage0".into(),
            Phase::Mask => "mask".into(),
            Phase::Distill(t) => format!("distill-{}", cfg.tiers[*t].name),
            Phase::Finetune(t) => format!("finetune-{}", cfg.tiers[*t].name),
            Phase::Answers => "answers".into(),
            Phase::MaskPaths => "mask-paths".into(),
        }
    }
}

fn phases(model: &ModelConfig, cfg: &TrainConfig) -> Vec<Phase> {
    let mut p = vec![];
    // From a finished model, every phase before the answers phase is the base model's.
    if cfg.from.is_none() {
        p.push(Phase::Stage0);
        if cfg.mask_steps > 0 {
            p.push(Phase::Mask);
        }
        for t in 0..model.tiers.len() {
            p.push(Phase::Distill(t));
            p.push(Phase::Finetune(t));
        }
    }
    if cfg.answer_steps > 0 {
        p.push(Phase::Answers);
    }
    if cfg.mask_paths_steps > 0 {
        p.push(Phase::MaskPaths);
    }
    p
}

/// What the mask phase trains besides the shared tail ([`mask_phase_trains`]): the mask decoder
/// and the two prompt-encoder tensors it reads.
pub const MASK_PATH: [&str; 2] = ["mask_decoder.", "prompt_encoder."];

/// Whether the mask phase trains variable `name`: the decoder and the image encoder's tail after
/// the split's first block (the block each tier copies when its distillation starts), with the
/// neck. The encoder's head, the split's first block and the Context path stay frozen.
pub fn mask_phase_trains(model: &ModelConfig, name: &str) -> bool {
    MASK_PATH.iter().any(|p| name.starts_with(p))
        || name.starts_with("image_encoder.neck.")
        || (model.split_block + 1..model.image.depth)
            .any(|b| name.starts_with(&format!("image_encoder.blocks.{b}.")))
}

/// The decoder's refining convolution, which joins the model in the mask phase.
const REFINE_PREFIX: &str = "mask_decoder.output_refine.";

/// The model a phase trains: stage 0 trains the decoder without its refining convolution (a
/// layer that starts at zero and joins in the mask phase), so stage 0 is the same whatever the
/// decoder gains after it.
fn phase_config(model: &ModelConfig, phase: &Phase) -> ModelConfig {
    let mut cfg = model.clone();
    if *phase == Phase::Stage0 {
        cfg.decoder.refine_kernel = 0;
    }
    cfg
}

/// What the answers phase trains: every weight a Context answer depends on (the Context
/// encoder, the text encoder, the reasoner) and the auxiliary per-cell head on the Context tokens.
pub const ANSWER_PATH: [&str; 5] = [
    "vision_model.",
    "visual_projection.",
    "text.",
    "reasoner.",
    "aux.context.",
];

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

fn vars_where(vars: &SeededVarMap, keep: impl Fn(&str) -> bool) -> Vec<(String, Var)> {
    let data = vars.varmap().data().lock().expect("var map lock");
    let mut v: Vec<(String, Var)> = data
        .iter()
        .filter(|(k, _)| keep(k))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn phase_vars(vars: &SeededVarMap, model: &ModelConfig, phase: &Phase) -> Vec<(String, Var)> {
    match phase {
        Phase::Stage0 => vars_where(vars, |k| {
            !k.starts_with("bottleneck.") && !k.starts_with(REFINE_PREFIX)
        }),
        Phase::Mask | Phase::MaskPaths => vars_where(vars, |k| mask_phase_trains(model, k)),
        Phase::Distill(t) => {
            let p = format!(
                "{}.",
                bottleneck_prefix(model.split_block, model.tiers[*t].ratio)
            );
            vars_where(vars, |k| k.starts_with(&p))
        }
        Phase::Finetune(t) => {
            let p = format!(
                "{}.decoder.",
                bottleneck_prefix(model.split_block, model.tiers[*t].ratio)
            );
            vars_where(vars, |k| k.starts_with(&p))
        }
        Phase::Answers => vars_where(vars, |k| ANSWER_PATH.iter().any(|p| k.starts_with(p))),
    }
}

/// The model and auxiliary heads of one phase: its trainable weights are the run's variables and
/// every other weight a detached view of them, so the backward pass skips the frozen weights'
/// gradients (most of stage 1's backward work otherwise). Built after the phase's initialisation.
fn phase_view(
    vars: &SeededVarMap,
    model_cfg: &ModelConfig,
    phase: &Phase,
    trainable: &[(String, Var)],
    device: &Device,
) -> Result<(AveryModel, AuxHeads)> {
    let names: std::collections::HashSet<&str> =
        trainable.iter().map(|(k, _)| k.as_str()).collect();
    let view = vars.partly_frozen(device, |k| names.contains(k))?;
    let cfg = phase_config(model_cfg, phase);
    Ok((
        AveryModel::new(&cfg, view.clone())?,
        AuxHeads::new(&cfg, view)?,
    ))
}

/// Starts a tier's own tail blocks (`<prefix>decoder.block.*`, `.block1.*`, ...) as copies of
/// the trained shared blocks `k, k + 1, ...`, so distillation begins from the unsplit model's
/// tail. Returns the tensors copied.
pub fn copy_tail_block(vars: &candle_nn::VarMap, prefix: &str, k: usize) -> Result<usize> {
    let data = vars.data().lock().expect("var map lock");
    let mut copied = 0;
    for j in 0.. {
        let shared = format!("image_encoder.blocks.{}.", k + j);
        let own = format!("{prefix}decoder.{}.", avery_model::tier_block_name(j));
        let before = copied;
        for (name, var) in data.iter().filter(|(n, _)| n.starts_with(&shared)) {
            if let Some(target) = data.get(&format!("{own}{}", &name[shared.len()..])) {
                target.set(var.as_tensor())?;
                copied += 1;
            }
        }
        if copied == before {
            break;
        }
    }
    Ok(copied)
}

fn mse(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    (a - b)?.sqr()?.mean_all()
}

/// The loss of one batch in one phase; `global` is the batch's number ([`sharded_step`]), by
/// which the every-path mask phase takes its paths in turn.
fn phase_loss(
    nets: Nets,
    phase: &Phase,
    batch: &Batch,
    train: &TrainConfig,
    global: u64,
) -> Result<Tensor> {
    let Nets {
        model,
        aux,
        teacher,
    } = nets;
    let kernel = train.mask_loss;
    let cfg = model.config();
    let k = cfg.split_block;
    let enc = model.image_encoder();
    let r = batch.requests;
    let act = || enc.head(&batch.pixels, k);
    match phase {
        Phase::Stage0 => {
            let act = act()?;
            let ctx = model.context_encoder().forward(&batch.context_pixels)?;
            let prompts: Vec<&str> = batch.prompts.iter().map(String::as_str).collect();
            let out = model.reason_grouped(&prompts, &ctx, &batch.prompt_scene)?;
            let full = enc.tail(&act, k)?;
            let frame = model.frame_features(&full)?;
            let dense = aux.insight_loss(&full, frame.as_ref(), &batch.dense, kernel)?;
            let cells = aux.context_loss(&ctx.tokens, &batch.cells, kernel)?;
            let seg = out.seg_embedding.narrow(0, 0, r)?;
            let (logits, iou_pred) =
                model.mask_logits_grouped(&full, frame.as_ref(), &seg, &batch.request_scene)?;
            let mask = kernel.loss(&logits, &batch.targets, &batch.valid)?;
            let iou = soft_iou(&logits, &batch.targets, &batch.valid)?.detach();
            let iou_loss = mse(&iou_pred, &iou)?;
            let answers = answer_loss(
                &model.reasoner().layout(),
                &out.answer_logits,
                &batch.answers,
            )?;
            Ok(((((mask + answers)? + iou_loss)? + dense)? + cells)?)
        }
        Phase::Mask => {
            let ctx = model.context_encoder().forward(&batch.context_pixels)?;
            let prompts: Vec<&str> = batch.prompts[..r].iter().map(String::as_str).collect();
            let seg = model
                .reason_grouped(&prompts, &ctx, &batch.request_scene)?
                .seg_embedding
                .detach();
            let full = enc.tail(&act()?.detach(), k)?;
            let frame = model.frame_features(&full)?;
            let (logits, iou_pred) =
                model.mask_logits_grouped(&full, frame.as_ref(), &seg, &batch.request_scene)?;
            let mask = kernel.loss(&logits, &batch.targets, &batch.valid)?;
            let iou = soft_iou(&logits, &batch.targets, &batch.valid)?.detach();
            Ok((mask + mse(&iou_pred, &iou)?)?)
        }
        Phase::MaskPaths => {
            let ctx = model.context_encoder().forward(&batch.context_pixels)?;
            let prompts: Vec<&str> = batch.prompts[..r].iter().map(String::as_str).collect();
            let seg = model
                .reason_grouped(&prompts, &ctx, &batch.request_scene)?
                .seg_embedding
                .detach();
            let act = act()?.detach();
            // Path 0 is the uncompressed split, path t + 1 tier t's latent as the server restores it.
            let full = match mask_path(&path_schedule(cfg, train), global) {
                None => enc.tail(&act, k)?,
                Some(t) => {
                    let name = &cfg.tiers[t].name;
                    let bn = model.bottleneck(name)?;
                    model.tier_tail(
                        &bn.decode(&bn.fake_quantize(&bn.encode(&act)?)?)?.detach(),
                        name,
                    )?
                }
            };
            let frame = model.frame_features(&full)?;
            let (logits, iou_pred) =
                model.mask_logits_grouped(&full, frame.as_ref(), &seg, &batch.request_scene)?;
            let mask = kernel.loss(&logits, &batch.targets, &batch.valid)?;
            let iou = soft_iou(&logits, &batch.targets, &batch.valid)?.detach();
            Ok((mask + mse(&iou_pred, &iou)?)?)
        }
        Phase::Distill(t) => {
            let bn = model.bottleneck(&cfg.tiers[*t].name)?;
            let act = act()?.detach();
            let teacher = enc.tail(&act, k)?.detach();
            let restored = bn.decode(&bn.fake_quantize(&bn.encode(&act)?)?)?;
            let student = model.tier_tail(&restored, &cfg.tiers[*t].name)?;
            Ok((mse(&restored, &act)? + mse(&student, &teacher)?)?)
        }
        Phase::Finetune(t) => {
            let bn = model.bottleneck(&cfg.tiers[*t].name)?;
            let ctx = model.context_encoder().forward(&batch.context_pixels)?;
            let prompts: Vec<&str> = batch.prompts[..r].iter().map(String::as_str).collect();
            let out = model.reason_grouped(&prompts, &ctx, &batch.request_scene)?;
            let latent = bn.fake_quantize(&bn.encode(&act()?.detach())?)?.detach();
            let full = model.tier_tail(&bn.decode(&latent)?, &cfg.tiers[*t].name)?;
            let frame = model.frame_features(&full)?;
            let dense = aux.insight_loss(&full, frame.as_ref(), &batch.dense, kernel)?;
            let (logits, _) = model.mask_logits_grouped(
                &full,
                frame.as_ref(),
                &out.seg_embedding.detach(),
                &batch.request_scene,
            )?;
            Ok((kernel.loss(&logits, &batch.targets, &batch.valid)? + dense)?)
        }
        Phase::Answers => {
            let teacher = teacher.ok_or_else(|| {
                candle_core::Error::Msg("the answers phase needs its starting weights".into())
            })?;
            let prompts: Vec<&str> = batch.prompts.iter().map(String::as_str).collect();
            let held = teacher
                .reason_grouped(
                    &prompts[..r],
                    &teacher.context_encoder().forward(&batch.context_pixels)?,
                    &batch.request_scene,
                )?
                .seg_embedding;
            let ctx = model.context_encoder().forward(&batch.context_pixels)?;
            let out = model.reason_grouped(&prompts, &ctx, &batch.prompt_scene)?;
            let answers = answer_loss(
                &model.reasoner().layout(),
                &out.answer_logits,
                &batch.answers,
            )?;
            let cells = aux.context_loss(&ctx.tokens, &batch.cells, kernel)?;
            let seg = mse(&out.seg_embedding.narrow(0, 0, r)?, &held.detach())?;
            // At weight 1 the graph is the one runs before the field had, bit for bit.
            let cells = if train.answer_cell_weight == 1.0 {
                cells
            } else {
                (cells * train.answer_cell_weight)?
            };
            Ok(((answers + cells)? + (seg * train.answer_seg_weight)?)?)
        }
    }
}

/// The name by which [`TrainConfig::mask_paths_weights`] weighs the uncompressed split.
pub const UNCOMPRESSED_PATH: &str = "uncompressed";

/// One turn of the every-path mask phase: the path of each of its batches, `None` for the
/// uncompressed split, else a tier's index. Each path takes as many batches as its weight
/// ([`TrainConfig::mask_paths_weights`]), interleaved by smooth weighted round robin (each
/// batch goes to the path furthest behind its share; ties to the earlier path), so a heavier
/// path never waits a whole turn. At equal weights a turn is the uncompressed split, then each
/// tier in order.
pub fn path_schedule(model: &ModelConfig, cfg: &TrainConfig) -> Vec<Option<usize>> {
    let paths: Vec<Option<usize>> = std::iter::once(None)
        .chain((0..model.tiers.len()).map(Some))
        .collect();
    let weight = |p: &Option<usize>| {
        let name = p.map_or(UNCOMPRESSED_PATH, |t| model.tiers[t].name.as_str());
        cfg.mask_paths_weights
            .iter()
            .find(|(n, _)| n == name)
            .map_or(1, |(_, w)| *w) as i64
    };
    let weights: Vec<i64> = paths.iter().map(weight).collect();
    let total: i64 = weights.iter().sum();
    let mut credit = vec![0i64; paths.len()];
    (0..total)
        .map(|_| {
            credit.iter_mut().zip(&weights).for_each(|(c, w)| *c += w);
            let (best, _) = credit
                .iter()
                .enumerate()
                .fold((0, i64::MIN), |(b, bc), (i, &c)| {
                    if c > bc && weights[i] > 0 {
                        (i, c)
                    } else {
                        (b, bc)
                    }
                });
            credit[best] -= total;
            paths[best]
        })
        .collect()
}

/// The path batch `global` of the every-path mask phase trains on: `None` for the uncompressed
/// split, else a tier's index; consecutive batches walk [`path_schedule`]'s turn.
fn mask_path(schedule: &[Option<usize>], global: u64) -> Option<usize> {
    schedule[(global % schedule.len() as u64) as usize]
}

fn shard_count(cfg: &TrainConfig, phase: &Phase) -> usize {
    cfg.shards.clamp(1, cfg.batch_of(phase).max(1))
}

/// Loss and gradients of shard `i` of batch `global` (see [`sharded_step`]).
fn shard_pass(
    nets: Nets,
    phase: &Phase,
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    global: u64,
    i: usize,
    device: &Device,
) -> Result<(f32, candle_core::backprop::GradStore)> {
    let shards = shard_count(cfg, phase);
    let size = (cfg.batch_of(phase) / shards).max(1);
    let step = if shards == 1 {
        global
    } else {
        global * shards as u64 + i as u64
    };
    let batch = train_batch_drawing(
        model_cfg,
        cfg.seed,
        cfg.train_scenes,
        step,
        size,
        cfg.requests_of(phase),
        cfg.questions_of(phase),
        device,
    )?;
    let loss = phase_loss(nets, phase, &batch, cfg, global)?;
    Ok((loss.to_scalar::<f32>()?, loss.backward()?))
}

/// Loss and gradients of batch `global`, as the mean over `cfg.shards` shards of `batch / shards`
/// scenes each, run in parallel. Shard `i` of batch `g` is batch `g * shards + i` of the smaller
/// size, so the shards cover the scenes one unsharded batch would (the train split is walked in
/// order). Each shard runs on its own thread (see [`parallel`]).
fn sharded_step(
    nets: Nets,
    phase: &Phase,
    trainable: &[(String, Var)],
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    global: u64,
    device: &Device,
) -> Result<(f32, candle_core::backprop::GradStore)> {
    let shards = shard_count(cfg, phase);
    let shard = |i: usize| shard_pass(nets, phase, model_cfg, cfg, global, i, device);
    let mut results = parallel::map(shards, shards, shard)?.into_iter();
    let (mut value, mut grads) = results.next().expect("at least one shard");
    if shards == 1 {
        return Ok((value, grads));
    }
    let others: Vec<_> = results.collect();
    let scale = 1.0 / shards as f64;
    // The mean of the shards' gradients, the variables split across the cores by size.
    let sizes: Vec<usize> = trainable.iter().map(|(_, v)| v.elem_count()).collect();
    let ranges = parallel::balanced_ranges(&sizes, parallel::cores());
    let first = &grads;
    let means: Vec<Vec<Option<Tensor>>> = parallel::map(ranges.len(), ranges.len(), |c| {
        trainable[ranges[c].clone()]
            .iter()
            .map(|(_, var)| {
                let var = var.as_tensor();
                let mut sum = first.get(var).cloned();
                for (_, g) in &others {
                    if let Some(g) = g.get(var) {
                        sum = Some(match sum {
                            Some(s) => (s + g)?,
                            None => g.clone(),
                        });
                    }
                }
                sum.map(|s| s * scale).transpose()
            })
            .collect::<candle_core::Result<Vec<_>>>()
    })?;
    for ((_, var), mean) in trainable.iter().zip(means.into_iter().flatten()) {
        if let Some(mean) = mean {
            grads.insert(var.as_tensor(), mean);
        }
    }
    for (v, _) in &others {
        value += v;
    }
    Ok((value / shards as f32, grads))
}

/// Seconds of one stage-0 forward + backward pass (no optimiser step) for each configuration in
/// `cfgs`, `repeats` times, interleaved so that a noisy machine slows every configuration alike.
/// One seeded model is shared by all; batch `r` of repeat `r` is the same for every configuration.
pub fn time_stage0_steps(
    model_cfg: &ModelConfig,
    cfgs: &[TrainConfig],
    repeats: usize,
) -> Result<Vec<Vec<f64>>> {
    let device = Device::Cpu;
    let vars = SeededVarMap::new(0);
    let model_cfg = &phase_config(model_cfg, &Phase::Stage0);
    let model = AveryModel::new(model_cfg, vars.builder(&device))?;
    let aux = AuxHeads::new(model_cfg, vars.builder(&device))?;
    let trainable = phase_vars(&vars, model_cfg, &Phase::Stage0);
    let nets = Nets {
        model: &model,
        aux: &aux,
        teacher: None,
    };
    let mut seconds = vec![Vec::with_capacity(repeats); cfgs.len()];
    // One untimed pass each: first-touch allocations and thread start-up.
    for cfg in cfgs {
        sharded_step(nets, &Phase::Stage0, &trainable, model_cfg, cfg, 0, &device)?;
    }
    for r in 0..repeats as u64 {
        for (cfg, out) in cfgs.iter().zip(seconds.iter_mut()) {
            let t = Instant::now();
            sharded_step(
                nets,
                &Phase::Stage0,
                &trainable,
                model_cfg,
                cfg,
                r + 1,
                &device,
            )?;
            out.push(t.elapsed().as_secs_f64());
        }
    }
    Ok(seconds)
}

/// Seconds of a sharded stage-0 step under `cfg` and of each of its shards' forward + backward
/// passes run alone on this thread, interleaved repeat by repeat so that the machine's drift
/// cancels in their ratio. The ratio says how much of the sharded step is its slowest shard's own
/// work and how much the shards lose to each other (shared caches and memory) and to averaging.
pub fn time_stage0_shards(
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    repeats: usize,
) -> Result<ShardTimes> {
    let device = Device::Cpu;
    let vars = SeededVarMap::new(0);
    let model_cfg = &phase_config(model_cfg, &Phase::Stage0);
    let model = AveryModel::new(model_cfg, vars.builder(&device))?;
    let aux = AuxHeads::new(model_cfg, vars.builder(&device))?;
    let trainable = phase_vars(&vars, model_cfg, &Phase::Stage0);
    let shards = shard_count(cfg, &Phase::Stage0);
    let nets = Nets {
        model: &model,
        aux: &aux,
        teacher: None,
    };
    let mut times = ShardTimes {
        sharded: Vec::with_capacity(repeats),
        alone: vec![Vec::with_capacity(repeats); shards],
    };
    sharded_step(nets, &Phase::Stage0, &trainable, model_cfg, cfg, 0, &device)?;
    for r in 0..repeats as u64 {
        let t = Instant::now();
        sharded_step(
            nets,
            &Phase::Stage0,
            &trainable,
            model_cfg,
            cfg,
            r + 1,
            &device,
        )?;
        times.sharded.push(t.elapsed().as_secs_f64());
        for (i, out) in times.alone.iter_mut().enumerate() {
            let t = Instant::now();
            shard_pass(nets, &Phase::Stage0, model_cfg, cfg, r + 1, i, &device)?;
            out.push(t.elapsed().as_secs_f64());
        }
    }
    Ok(times)
}

/// What [`time_stage0_shards`] measured, in seconds.
#[derive(Debug, Clone)]
pub struct ShardTimes {
    /// The sharded step, per repeat.
    pub sharded: Vec<f64>,
    /// Each shard alone, `[shard][repeat]`.
    pub alone: Vec<Vec<f64>>,
}

impl ShardTimes {
    /// Per repeat, the slowest shard alone over the sharded step.
    pub fn slowest_shares(&self) -> Vec<f64> {
        (0..self.sharded.len())
            .map(|r| self.alone.iter().map(|a| a[r]).fold(0.0, f64::max) / self.sharded[r])
            .collect()
    }
}

/// Seconds of one forward + backward pass (no optimiser step) of phase `phase` (an index into the
/// run's phases: 0 stage 0, then distillation and fine-tuning of each tier), built over the
/// run's variables (`[0]`) and over the phase's view with its frozen weights detached (`[1]`),
/// `repeats` times, interleaved. Also checks that both give the same loss and gradients.
pub fn time_phase_views(
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    phase: usize,
    repeats: usize,
) -> Result<[Vec<f64>; 2]> {
    let device = Device::Cpu;
    let vars = SeededVarMap::new(0);
    AveryModel::new(model_cfg, vars.builder(&device))?;
    let aux = AuxHeads::new(model_cfg, vars.builder(&device))?;
    let all = phases(model_cfg, cfg);
    let which = all.get(phase).ok_or(Error::NoPhase {
        phase,
        phases: all.len(),
    })?;
    let trainable = phase_vars(&vars, model_cfg, which);
    let model = AveryModel::new(&phase_config(model_cfg, which), vars.builder(&device))?;
    let (view, view_aux) = phase_view(&vars, model_cfg, which, &trainable, &device)?;
    // No step is taken, so a view of the same weights can stand in for the answers phase's copy.
    let teacher = if *which == Phase::Answers {
        Some(AveryModel::new(model_cfg, vars.frozen(&device)?)?)
    } else {
        None
    };
    let (full_nets, view_nets) = (
        Nets {
            model: &model,
            aux: &aux,
            teacher: teacher.as_ref(),
        },
        Nets {
            model: &view,
            aux: &view_aux,
            teacher: teacher.as_ref(),
        },
    );
    let mut seconds = [Vec::with_capacity(repeats), Vec::with_capacity(repeats)];
    for r in 0..=repeats as u64 {
        let t = Instant::now();
        let (a, ga) = sharded_step(full_nets, which, &trainable, model_cfg, cfg, r, &device)?;
        let ta = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (b, gb) = sharded_step(view_nets, which, &trainable, model_cfg, cfg, r, &device)?;
        let tb = t.elapsed().as_secs_f64();
        if a != b {
            return Err(Error::ViewMismatch {
                phase,
                what: format!("loss {b} against {a}"),
            });
        }
        for (name, var) in &trainable {
            let (x, y) = (ga.get(var.as_tensor()), gb.get(var.as_tensor()));
            let same = match (x, y) {
                (Some(x), Some(y)) => (x - y)?.abs()?.max_all()?.to_scalar::<f32>()? == 0.0,
                (None, None) => true,
                _ => false,
            };
            if !same {
                return Err(Error::ViewMismatch {
                    phase,
                    what: format!("the gradient of {name}"),
                });
            }
        }
        // The first pass of each is untimed: first-touch allocations and thread start-up.
        if r > 0 {
            seconds[0].push(ta);
            seconds[1].push(tb);
        }
    }
    Ok(seconds)
}

/// The vendored candle-core's changes to upstream (third_party/candle-core/AVERY-PATCH.md), each
/// of which a switch turns back to upstream's behaviour at run time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CandlePatch {
    /// A node's first gradient contribution is stored as it is, not added to zeros.
    GradientSeeding,
    /// A sum over non-trailing dimensions walks its source in runs, not dividing per element.
    ReduceSum,
    /// Not candle's: libm's `expf` eight lanes at a time in the model's fused ops (`avery-expf`,
    /// the same bits), against one call per element.
    ExpLanes,
}

impl CandlePatch {
    /// Every patch.
    pub const ALL: [CandlePatch; 3] = [
        CandlePatch::GradientSeeding,
        CandlePatch::ReduceSum,
        CandlePatch::ExpLanes,
    ];

    /// Switches upstream's behaviour on (`true`) or the patch's (`false`).
    fn set_upstream(self, on: bool) {
        match self {
            CandlePatch::GradientSeeding => candle_core::backprop::set_zero_seeded_gradients(on),
            CandlePatch::ReduceSum => candle_core::cpu_backend::set_indexed_reduce_sum(on),
            CandlePatch::ExpLanes => avery_expf::set_lanes_wanted(!on),
        }
    }

    fn upstream(self) -> bool {
        match self {
            CandlePatch::GradientSeeding => candle_core::backprop::zero_seeded_gradients(),
            CandlePatch::ReduceSum => candle_core::cpu_backend::indexed_reduce_sum(),
            CandlePatch::ExpLanes => !avery_expf::lanes_wanted(),
        }
    }
}

/// Restores the patches' switches when dropped, so an error cannot leave one switched.
struct PatchGuard(Vec<(CandlePatch, bool)>);

impl Drop for PatchGuard {
    fn drop(&mut self) {
        for &(patch, upstream) in &self.0 {
            patch.set_upstream(upstream);
        }
    }
}

/// Untimed steps per side before [`time_candle_patches`] times any (fewer when fewer are timed).
const WARMUP_STEPS: u64 = 3;

/// Seconds of one step of phase `phase` (the view `avery train` uses, sharded as `cfg` says) with
/// `patches` switched to upstream candle's behaviour (`[0]`) and patched (`[1]`), interleaved
/// repeat by repeat, the side that runs first alternating. Every repeat also checks that both give the same loss and, bit for bit, the
/// same gradient for every trained variable (a zero's sign aside), so the patches can only change
/// the time.
pub fn time_candle_patches(
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    phase: usize,
    repeats: usize,
    patches: &[CandlePatch],
) -> Result<[Vec<f64>; 2]> {
    let device = Device::Cpu;
    let vars = SeededVarMap::new(0);
    // Building the model creates its seeded variables, which the phase's view then reads.
    AveryModel::new(model_cfg, vars.builder(&device))?;
    AuxHeads::new(model_cfg, vars.builder(&device))?;
    let all = phases(model_cfg, cfg);
    let which = all.get(phase).ok_or(Error::NoPhase {
        phase,
        phases: all.len(),
    })?;
    let trainable = phase_vars(&vars, model_cfg, which);
    let (view, view_aux) = phase_view(&vars, model_cfg, which, &trainable, &device)?;
    let teacher = if *which == Phase::Answers {
        Some(AveryModel::new(model_cfg, vars.frozen(&device)?)?)
    } else {
        None
    };
    let nets = Nets {
        model: &view,
        aux: &view_aux,
        teacher: teacher.as_ref(),
    };
    let _restore = PatchGuard(patches.iter().map(|&p| (p, p.upstream())).collect());
    let mut seconds = [Vec::with_capacity(repeats), Vec::with_capacity(repeats)];
    // Untimed passes first: first-touch allocations, thread start-up and the allocator's
    // thresholds settling, as they have in a running `avery train`.
    let warmup = WARMUP_STEPS.min(repeats as u64);
    for r in 0..warmup + repeats as u64 {
        let mut runs = [None, None];
        // Sides alternate which runs first (ABBA), so a machine speeding up or slowing down
        // within a repeat, or the second step finding warmer caches, favours neither.
        let order = if r % 2 == 0 { [0, 1] } else { [1, 0] };
        for side in order {
            for patch in patches {
                patch.set_upstream(side == 0);
            }
            let t = Instant::now();
            let out = sharded_step(nets, which, &trainable, model_cfg, cfg, r, &device)?;
            if r >= warmup {
                seconds[side].push(t.elapsed().as_secs_f64());
            }
            runs[side] = Some(out);
        }
        let [Some((a, ga)), Some((b, gb))] = &runs else {
            return Err(Error::PatchMismatch {
                phase,
                what: "a side did not run".into(),
            });
        };
        if a != b {
            return Err(Error::PatchMismatch {
                phase,
                what: format!("loss {b} against {a}"),
            });
        }
        for (name, var) in &trainable {
            let bits = |g: Option<&Tensor>| -> Result<Option<Vec<u32>>> {
                // -0.0 and 0.0 compare equal: `0 + g` and `g` may differ only there.
                Ok(match g {
                    Some(g) => Some(
                        g.flatten_all()?
                            .to_vec1::<f32>()?
                            .iter()
                            .map(|x| if *x == 0.0 { 0 } else { x.to_bits() })
                            .collect(),
                    ),
                    None => None,
                })
            };
            if bits(ga.get(var.as_tensor()))? != bits(gb.get(var.as_tensor()))? {
                return Err(Error::PatchMismatch {
                    phase,
                    what: format!("the gradient of {name}"),
                });
            }
        }
    }
    Ok(seconds)
}

/// IoU of thresholded predictions per sample (the decoder's IoU head learns to predict it).
fn soft_iou(logits: &Tensor, targets: &Tensor, valid: &Tensor) -> candle_core::Result<Tensor> {
    let pred = (logits.gt(0.0)?.to_dtype(DType::F32)? * valid)?.flatten_from(1)?;
    let t = (targets * valid)?.flatten_from(1)?;
    let inter = (&pred * &t)?.sum(1)?;
    let union = ((&pred + &t)?.clamp(0.0, 1.0))?.sum(1)?;
    let empty = union.eq(0.0)?.to_dtype(DType::F32)?;
    (inter / (union + 1e-5)?)? + empty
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

/// Runs (or resumes) training in `dir`; writes `checkpoint.safetensors`, `optimizer.safetensors`,
/// `state.json` while it runs and `<model>.safetensors` (f16) plus `train-report.json` at the end.
pub fn train(
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    dir: &Path,
    progress: &dyn Progress,
) -> Result<TrainReport> {
    train_for(model_cfg, cfg, dir, progress, None)?.ok_or(Error::Stopped)
}

/// Like [`train`], but stops (checkpointed) after `max_steps` steps of this call; `None` when it
/// stopped before the end. Rerunning resumes exactly where it stopped.
pub fn train_for(
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    dir: &Path,
    progress: &dyn Progress,
    max_steps: Option<u64>,
) -> Result<Option<TrainReport>> {
    if model_cfg.decoder.refine_kernel > 0
        && cfg.from.is_none()
        && (cfg.mask_steps == 0 || cfg.mask_lr <= 0.0)
    {
        return Err(Error::NoMaskPhase(model_cfg.decoder.refine_kernel));
    }
    cfg.check(model_cfg)?;
    let mut budget = max_steps.unwrap_or(u64::MAX);
    let started = Instant::now();
    io(dir, std::fs::create_dir_all(dir))?;
    let device = Device::Cpu;
    let vars = SeededVarMap::new(cfg.seed);
    let model = AveryModel::new(model_cfg, vars.builder(&device))?;
    // Creates the auxiliary heads' variables, which the checkpoint holds; each phase trains
    // through its own view of them.
    AuxHeads::new(model_cfg, vars.builder(&device))?;
    let state_path = dir.join("state.json");
    let ckpt_path = dir.join("checkpoint.safetensors");
    let optim_path = dir.join("optimizer.safetensors");
    let mut state = if state_path.exists() {
        let text = io(&state_path, std::fs::read_to_string(&state_path))?;
        let mut state: RunState =
            serde_json::from_str(&text).map_err(|_| Error::Mismatch(state_path.clone()))?;
        if (&state.config != cfg && !cfg.extends(&state.config)) || &state.model != model_cfg {
            return Err(Error::Mismatch(state_path));
        }
        if &state.config != cfg {
            tracing::info!(
                phase = state.phase,
                "the recipe appends phases to the saved run's: resuming it as this recipe's run"
            );
            state.config = cfg.clone();
        }
        let mut varmap = vars.varmap().clone();
        varmap.load(&ckpt_path)?;
        tracing::info!(phase = state.phase, step = state.step, "resuming");
        state
    } else {
        if let Some(base) = &cfg.from {
            let set = load_base(&vars, base, &device)?;
            tracing::info!(base = %base.display(), tensors = set, "starting from a finished model's weights");
        }
        RunState {
            config: cfg.clone(),
            model: model_cfg.clone(),
            phase: 0,
            step: 0,
            optimizer_t: 0,
            losses: vec![],
        }
    };
    let all = phases(model_cfg, cfg);
    while state.phase < all.len() {
        let phase = &all[state.phase];
        let name = phase.name(model_cfg);
        let (total, peak) = match phase {
            Phase::Stage0 => (cfg.stage0_steps, cfg.lr),
            Phase::Mask => (cfg.mask_steps, cfg.mask_lr),
            Phase::Distill(t) => (
                cfg.distill_steps_of(&model_cfg.tiers[*t].name),
                cfg.lr_bottleneck,
            ),
            Phase::Finetune(t) => (
                cfg.finetune_steps_of(&model_cfg.tiers[*t].name),
                cfg.lr_bottleneck * 0.3,
            ),
            Phase::Answers => (cfg.answer_steps, cfg.answer_lr),
            Phase::MaskPaths => (cfg.mask_paths_steps, cfg.mask_paths_lr),
        };
        let trainable = phase_vars(&vars, model_cfg, phase);
        let mut opt = AdamW::new(trainable.clone(), cfg.weight_decay)?;
        let mut ema = match phase {
            Phase::Stage0 if cfg.ema > 0.0 => Some(Ema::new(trainable.clone(), cfg.ema)?),
            _ => None,
        };
        if state.step > 0 && optim_path.exists() {
            let saved = candle_core::safetensors::load(&optim_path, &device)?;
            opt.load_state(&saved, state.optimizer_t);
            if let Some(ema) = ema.as_mut() {
                ema.load_state(&saved);
            }
        }
        if let (Phase::Distill(t), 0) = (phase, state.step) {
            // A fresh bottleneck starts as the PCA projection (not on resume: the checkpoint has it).
            let tier = &model_cfg.tiers[*t];
            let prefix = format!("{}.", bottleneck_prefix(model_cfg.split_block, tier.ratio));
            let kept = avery_model::kept_channels(tier.ratio, model_cfg.image.embed_dim);
            let variance = pca_init(
                &model,
                vars.varmap(),
                &prefix,
                model_cfg.split_block,
                kept,
                cfg.seed,
            )?;
            let copied = copy_tail_block(vars.varmap(), &prefix, model_cfg.split_block)?;
            tracing::info!(tier = %tier.name, kept, variance, copied, "bottleneck initialised from PCA, its tail block from the shared one");
        }
        let (phase_model, phase_aux) = phase_view(&vars, model_cfg, phase, &trainable, &device)?;
        let teacher = match phase {
            Phase::Answers => Some(answers_start(
                &vars,
                model_cfg,
                dir,
                state.step == 0,
                &device,
            )?),
            _ => None,
        };
        let nets = Nets {
            model: &phase_model,
            aux: &phase_aux,
            teacher: teacher.as_ref(),
        };
        progress.phase(&name, state.step, total);
        let warmup = cfg.warmup.min(total / 10).max(1);
        while state.step < total {
            if budget == 0 {
                state.optimizer_t = opt.t;
                checkpoint(
                    &vars,
                    &opt,
                    ema.as_ref(),
                    &state,
                    &ckpt_path,
                    &optim_path,
                    &state_path,
                )?;
                progress.finish_phase();
                return Ok(None);
            }
            budget -= 1;
            let global = state.phase as u64 * 1_000_000 + state.step;
            let (value, grads) =
                sharded_step(nets, phase, &trainable, model_cfg, cfg, global, &device)?;
            if !value.is_finite() {
                return Err(Error::Diverged {
                    phase: name,
                    step: state.step,
                    loss: value,
                });
            }
            opt.step(&grads, learning_rate(state.step, total, warmup, peak), 1.0)?;
            state.step += 1;
            if let Some(ema) = ema.as_mut() {
                ema.update(state.step)?;
            }
            state.losses.push((name.clone(), state.step, value));
            progress.step(value);
            if state.step % cfg.checkpoint_every == 0 || state.step == total {
                state.optimizer_t = opt.t;
                checkpoint(
                    &vars,
                    &opt,
                    ema.as_ref(),
                    &state,
                    &ckpt_path,
                    &optim_path,
                    &state_path,
                )?;
            }
        }
        progress.finish_phase();
        if let Some(ema) = &ema {
            // Keep the last step's weights beside the average that replaces them, so the two
            // can be compared on the same run (the average is what later phases build on).
            let last = dir.join("stage0-last.safetensors");
            vars.varmap().save(last.with_extension("tmp"))?;
            io(&last, std::fs::rename(last.with_extension("tmp"), &last))?;
            ema.apply()?;
            tracing::info!(
                decay = cfg.ema,
                "stage 0 ends on its weights' moving average"
            );
        }
        state.phase += 1;
        state.step = 0;
        state.optimizer_t = 0;
        checkpoint(
            &vars,
            &opt,
            None,
            &state,
            &ckpt_path,
            &optim_path,
            &state_path,
        )?;
    }
    let weights_path = dir.join(format!("{}.safetensors", model_cfg.name));
    weights::save_where(vars.varmap(), &weights_path, DType::F16, |name| {
        !name.starts_with(AUX_PREFIX)
    })?;
    // Score the weights exactly as shipped (f16), not the f32 training copy.
    let shipped = AveryModel::load(model_cfg, std::slice::from_ref(&weights_path), &device)?;
    let eval = evaluate(&shipped, flood_synth::Split::Val, 0, cfg.eval_scenes, true)?;
    let final_losses = all
        .iter()
        .map(|p| {
            let n = p.name(model_cfg);
            let tail: Vec<f32> = state
                .losses
                .iter()
                .filter(|(k, _, _)| *k == n)
                .rev()
                .take(50)
                .map(|l| l.2)
                .collect();
            (n, tail.iter().sum::<f32>() / tail.len().max(1) as f32)
        })
        .collect();
    let report = TrainReport {
        config: cfg.clone(),
        weights: weights_path,
        eval,
        seconds: started.elapsed().as_secs_f64(),
        final_losses,
        cpu: cpu_description(),
    };
    let report_path = dir.join("train-report.json");
    io(
        &report_path,
        std::fs::write(
            &report_path,
            serde_json::to_string_pretty(&report).unwrap_or_default(),
        ),
    )?;
    Ok(Some(report))
}

/// Sets every model variable from `path`, a finished model's weights (the auxiliary heads keep
/// their seeded values: a shipped model has none; the every-path mask phase reads none, and the
/// answers phase trains the Context one it reads from its seeded start).
/// Each must be there with its shape; returns how many were set.
fn load_base(vars: &SeededVarMap, path: &Path, device: &Device) -> Result<usize> {
    let tensors = weights::read_checkpoints(&[path.to_path_buf()], device)?;
    let data = vars.varmap().data().lock().expect("var map lock");
    let mut wrong = vec![];
    let mut set = 0;
    for (name, var) in data.iter().filter(|(n, _)| !n.starts_with(AUX_PREFIX)) {
        match tensors.get(name) {
            Some(t) if t.dims() == var.dims() => {
                var.set(&t.to_dtype(DType::F32)?)?;
                set += 1;
            }
            Some(t) => wrong.push(format!(
                "{name} is {:?}, the model's {:?}",
                t.dims(),
                var.dims()
            )),
            None => wrong.push(format!("{name} is missing")),
        }
    }
    if !wrong.is_empty() {
        wrong.sort();
        let more = if wrong.len() > 5 {
            format!(" (and {} more)", wrong.len() - 5)
        } else {
            String::new()
        };
        return Err(Error::Base {
            path: path.to_path_buf(),
            what: format!("{}{more}", wrong[..wrong.len().min(5)].join("; ")),
        });
    }
    Ok(set)
}

/// The frozen weights the answers phase starts from (its `<SEG>` targets), kept in the run folder
/// as `answers-start.safetensors` so a resumed phase holds the same ones: written when the phase
/// starts, read when it resumes.
fn answers_start(
    vars: &SeededVarMap,
    model_cfg: &ModelConfig,
    dir: &Path,
    starting: bool,
    device: &Device,
) -> Result<AveryModel> {
    let path = dir.join("answers-start.safetensors");
    if starting {
        let tmp = path.with_extension("tmp");
        weights::save_where(vars.varmap(), &tmp, DType::F32, |name| {
            !name.starts_with(AUX_PREFIX)
        })?;
        io(&path, std::fs::rename(&tmp, &path))?;
    }
    Ok(AveryModel::load(
        model_cfg,
        std::slice::from_ref(&path),
        device,
    )?)
}

fn checkpoint(
    vars: &SeededVarMap,
    opt: &AdamW,
    ema: Option<&Ema>,
    state: &RunState,
    ckpt: &Path,
    optim: &Path,
    state_path: &Path,
) -> Result<()> {
    // Write to temporary names and rename, so an interrupted write never corrupts a checkpoint.
    let tmp = |p: &Path| p.with_extension("tmp");
    vars.varmap().save(tmp(ckpt))?;
    let mut optim_state = opt.state();
    optim_state.extend(ema.map(Ema::state).unwrap_or_default());
    candle_core::safetensors::save(&optim_state, tmp(optim))?;
    io(
        state_path,
        std::fs::write(
            tmp(state_path),
            serde_json::to_string(state).unwrap_or_default(),
        ),
    )?;
    for p in [ckpt, optim, state_path] {
        io(p, std::fs::rename(tmp(p), p))?;
    }
    Ok(())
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
        let schedule = path_schedule(&cfg, &TrainConfig::default());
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
            mask_paths_weights: w.iter().map(|(n, k)| (n.to_string(), *k)).collect(),
            mask_paths_steps: 10,
            ..TrainConfig::default()
        };
        let cfg = weigh(&[("high_throughput", 3)]);
        let turn = path_schedule(&model, &cfg);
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
        let skipped = path_schedule(&model, &weigh(&[("uncompressed", 0), ("balanced", 2)]));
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
            answer_steps: 1,
            answer_lr: 1e-3,
            answer_seg_weight: 10.0,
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
                answer_cell_weight: weight,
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
        let saved = serde_json::to_value(TrainConfig::default()).unwrap();
        assert!(saved.get("answer_cell_weight").is_none());
        let old: TrainConfig = serde_json::from_value(saved).unwrap();
        assert_eq!(old.answer_cell_weight, 1.0);
        let set = serde_json::to_value(TrainConfig {
            answer_cell_weight: 4.0,
            ..TrainConfig::default()
        })
        .unwrap();
        assert_eq!(set["answer_cell_weight"], 4.0);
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
                answer_seg_weight: weight,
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
