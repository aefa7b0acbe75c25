//! The run's configuration: every hyper-parameter, part of the checkpoint (a resumed run must
//! use the same), with the serde defaults that let run folders from before a field still load.

use super::*;

/// Hyper-parameters of a run. Part of the checkpoint: a resumed run must use the same.
///
/// A phase after stage 0 that may not run is an `Option` of its own settings. On disk the
/// configuration keeps the flat form runs have always saved (`SavedConfig`), so run folders
/// from before any field still load.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(from = "SavedConfig", into = "SavedConfig")]
pub struct TrainConfig {
    /// Seed of initialisation and data order; also the train split's base seed.
    pub seed: u64,
    /// Scenes per batch (of stage 0, and of every later phase unless `later_batch` says otherwise).
    pub batch: usize,
    /// Scenes per batch of every phase after stage 0 (`None`: `batch`). Stage 0 learns from
    /// scratch and needs its larger batches; the later phases start from a trained model and
    /// learn about as much per scene at half the batch, in half the time (EXPERIMENTS.md,
    /// x-mp-b4 and x-b4-chain).
    pub later_batch: Option<usize>,
    /// Stage-0 steps (0 in a run from a finished model: stage 0 is the base model's).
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
    pub per_scene: usize,
    /// Each batch is split into this many equal shards whose forward and backward passes run in
    /// parallel (candle runs most CPU ops on one thread); their gradients are averaged.
    pub shards: usize,
    /// Tiers that distill for another number of steps than `distill_steps`, by name.
    pub tier_distill_steps: Vec<(String, u64)>,
    /// Tiers that fine-tune for another number of steps than `finetune_steps`, by name.
    pub tier_finetune_steps: Vec<(String, u64)>,
    /// Decay of an exponential moving average of stage 0's weights, which replace the last
    /// step's when stage 0 ends (`None`: no average). The last step's are kept as
    /// `stage0-last.safetensors` in the run folder.
    pub ema: Option<f64>,
    /// How the per-pixel mask losses (requests and dense labels) are computed. The kernels give
    /// the same loss and round differently, so this is part of the recipe; runs before the
    /// field used [`MaskLossKernel::Composed`].
    pub mask_loss: MaskLossKernel,
    /// A mask phase right after stage 0.
    pub mask: Option<MaskPhase>,
    /// An answers phase after stage 1.
    pub answers: Option<AnswersPhase>,
    /// An every-path mask phase, after every other.
    pub mask_paths: Option<MaskPathsPhase>,
    /// A finished model's weights (safetensors, any float type) this run starts from instead of
    /// seeded ones: then it runs the answers phase and the every-path mask phase only (those
    /// present, in that order), every other phase being the base model's. Read when the run
    /// starts; a resumed run reads its checkpoint.
    pub from: Option<PathBuf>,
}

/// The mask phase, right after stage 0: the mask decoder and the shared encoder tail
/// ([`mask_phase_trains`]) train on the mask loss and the IoU-head MSE, on the frozen encoder
/// head's split activations and the frozen reasoner's `<SEG>` embeddings. A decoder with a
/// refining convolution (`MaskDecoderConfig::refine_kernel`) gains it here: stage 0 trains the
/// decoder without it.
#[derive(Debug, Clone, PartialEq)]
pub struct MaskPhase {
    /// Steps.
    pub steps: u64,
    /// Peak learning rate.
    pub lr: f64,
}

/// The answers phase, after stage 1: the Context path (Context encoder, text encoder,
/// reasoner) trains on the answer and per-cell losses while an MSE holds each Insight
/// request's `<SEG>` embedding to the one the phase started with, so the masks stay where
/// stage 0 and stage 1 left them.
#[derive(Debug, Clone, PartialEq)]
pub struct AnswersPhase {
    /// Steps.
    pub steps: u64,
    /// Peak learning rate.
    pub lr: f64,
    /// Weight of the `<SEG>` MSE.
    pub seg_weight: f64,
    /// Weight of the per-cell Context loss (1 in stage 0).
    pub cell_weight: f64,
    /// Insight requests drawn from each scene (`None`: `per_scene`). The phase needs them only
    /// for the `<SEG>` hold and the intent rows, and each costs the reasoner twice (the starting
    /// weights' pass and the trained one), so fewer make its steps cheaper.
    pub requests: Option<usize>,
    /// Context questions drawn from each scene (`None`: `per_scene`). Its per-scene work
    /// (synthesis, both Context encoder passes, the requests) is shared by a scene's questions;
    /// above [`SCENE_PROMPTS`] the scenes ask more than their own.
    pub questions: Option<usize>,
}

/// The every-path mask phase, after every other: the mask decoder and the shared encoder tail
/// ([`mask_phase_trains`]) train on the masks of every path in turn, the uncompressed split and
/// each tier's restored latent (its bottleneck and own tail blocks frozen), so the decoder fits
/// what each tier sends, not only the uncompressed activation. Being last, it can extend a
/// finished run ([`TrainConfig::extends`]).
#[derive(Debug, Clone, PartialEq)]
pub struct MaskPathsPhase {
    /// Steps.
    pub steps: u64,
    /// Peak learning rate.
    pub lr: f64,
    /// How many batches of each turn each path takes, by name ([`UNCOMPRESSED_PATH`] or a
    /// tier's); a path not named takes 1, a path named with 0 none. Within a turn the paths
    /// interleave ([`path_schedule`]). Empty: one batch each in turn, the uncompressed split
    /// first.
    pub weights: Vec<(String, u64)>,
    /// Insight requests drawn from each scene (`None`: `per_scene`). The phase's frame costs
    /// (synthesis, the frozen encoder head and path, the trained tail) are per scene and its
    /// decoder's per request, so more requests per scene buy more masks per second; above
    /// [`SCENE_PROMPTS`] the scenes draw more than their own.
    pub requests: Option<usize>,
}

impl AnswersPhase {
    /// `steps` at peak learning rate `lr` with the `<SEG>` hold at `seg_weight`; the cell loss
    /// at its stage-0 weight and the scenes' draws at `per_scene`.
    pub fn new(steps: u64, lr: f64, seg_weight: f64) -> Self {
        Self {
            steps,
            lr,
            seg_weight,
            cell_weight: 1.0,
            requests: None,
            questions: None,
        }
    }
}

impl MaskPathsPhase {
    /// `steps` at peak learning rate `lr`, every path weighed 1, `per_scene` requests.
    pub fn new(steps: u64, lr: f64) -> Self {
        Self {
            steps,
            lr,
            weights: vec![],
            requests: None,
        }
    }
}

impl From<SavedConfig> for TrainConfig {
    fn from(s: SavedConfig) -> Self {
        let positive = |n: usize| (n > 0).then_some(n);
        Self {
            seed: s.seed,
            batch: s.batch,
            later_batch: positive(s.later_batch),
            stage0_steps: s.stage0_steps,
            distill_steps: s.distill_steps,
            finetune_steps: s.finetune_steps,
            lr: s.lr,
            lr_bottleneck: s.lr_bottleneck,
            weight_decay: s.weight_decay,
            warmup: s.warmup,
            train_scenes: s.train_scenes,
            checkpoint_every: s.checkpoint_every,
            eval_scenes: s.eval_scenes,
            per_scene: s.per_scene,
            shards: s.shards,
            tier_distill_steps: s.tier_distill_steps,
            tier_finetune_steps: s.tier_finetune_steps,
            ema: (s.ema > 0.0).then_some(s.ema),
            mask_loss: s.mask_loss,
            mask: (s.mask_steps > 0).then_some(MaskPhase {
                steps: s.mask_steps,
                lr: s.mask_lr,
            }),
            answers: (s.answer_steps > 0).then_some(AnswersPhase {
                steps: s.answer_steps,
                lr: s.answer_lr,
                seg_weight: s.answer_seg_weight,
                cell_weight: s.answer_cell_weight,
                requests: positive(s.answer_requests),
                questions: positive(s.answer_questions),
            }),
            mask_paths: (s.mask_paths_steps > 0).then_some(MaskPathsPhase {
                steps: s.mask_paths_steps,
                lr: s.mask_paths_lr,
                weights: s.mask_paths_weights,
                requests: positive(s.mask_paths_requests),
            }),
            from: s.from,
        }
    }
}

impl From<TrainConfig> for SavedConfig {
    fn from(c: TrainConfig) -> Self {
        let answers = c.answers.as_ref();
        let paths = c.mask_paths.as_ref();
        Self {
            seed: c.seed,
            batch: c.batch,
            later_batch: c.later_batch.unwrap_or(0),
            stage0_steps: c.stage0_steps,
            distill_steps: c.distill_steps,
            finetune_steps: c.finetune_steps,
            lr: c.lr,
            lr_bottleneck: c.lr_bottleneck,
            weight_decay: c.weight_decay,
            warmup: c.warmup,
            train_scenes: c.train_scenes,
            checkpoint_every: c.checkpoint_every,
            eval_scenes: c.eval_scenes,
            per_scene: c.per_scene,
            shards: c.shards,
            tier_distill_steps: c.tier_distill_steps,
            tier_finetune_steps: c.tier_finetune_steps,
            ema: c.ema.unwrap_or(0.0),
            mask_loss: c.mask_loss,
            answer_steps: answers.map_or(0, |a| a.steps),
            answer_lr: answers.map_or(0.0, |a| a.lr),
            answer_seg_weight: answers.map_or(0.0, |a| a.seg_weight),
            answer_cell_weight: answers.map_or(1.0, |a| a.cell_weight),
            mask_steps: c.mask.as_ref().map_or(0, |m| m.steps),
            mask_lr: c.mask.as_ref().map_or(0.0, |m| m.lr),
            mask_paths_steps: paths.map_or(0, |p| p.steps),
            mask_paths_lr: paths.map_or(0.0, |p| p.lr),
            mask_paths_requests: paths.and_then(|p| p.requests).unwrap_or(0),
            answer_requests: answers.and_then(|a| a.requests).unwrap_or(0),
            answer_questions: answers.and_then(|a| a.questions).unwrap_or(0),
            mask_paths_weights: c.mask_paths.map(|p| p.weights).unwrap_or_default(),
            from: c.from,
        }
    }
}

impl TrainConfig {
    /// Scenes per batch of `phase`.
    pub(crate) fn batch_of(&self, phase: &Phase) -> usize {
        match phase {
            Phase::Stage0 => self.batch,
            _ => self.later_batch.unwrap_or(self.batch),
        }
    }

    /// Insight requests drawn from each scene of `phase`'s batches.
    pub(crate) fn requests_of(&self, phase: &Phase) -> usize {
        let own = match phase {
            Phase::MaskPaths => self.mask_paths.as_ref().and_then(|p| p.requests),
            Phase::Answers => self.answers.as_ref().and_then(|a| a.requests),
            _ => None,
        };
        own.unwrap_or(self.per_scene)
    }

    /// Context questions drawn from each scene of `phase`'s batches.
    pub(crate) fn questions_of(&self, phase: &Phase) -> usize {
        let own = match phase {
            Phase::Answers => self.answers.as_ref().and_then(|a| a.questions),
            _ => None,
        };
        own.unwrap_or(self.per_scene)
    }

    /// Steps and peak learning rate of `phase` of `model`.
    pub(crate) fn steps_and_lr(&self, model: &ModelConfig, phase: &Phase) -> (u64, f64) {
        match phase {
            Phase::Stage0 => (self.stage0_steps, self.lr),
            Phase::Mask => self.mask.as_ref().map_or((0, 0.0), |m| (m.steps, m.lr)),
            Phase::Distill(t) => (
                self.distill_steps_of(&model.tiers[*t].name),
                self.lr_bottleneck,
            ),
            Phase::Finetune(t) => (
                self.finetune_steps_of(&model.tiers[*t].name),
                self.lr_bottleneck * 0.3,
            ),
            Phase::Answers => self.answers.as_ref().map_or((0, 0.0), |a| (a.steps, a.lr)),
            Phase::MaskPaths => self
                .mask_paths
                .as_ref()
                .map_or((0, 0.0), |p| (p.steps, p.lr)),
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
    /// so. Only the every-path mask phase ([`TrainConfig::mask_paths`]) comes last.
    pub fn extends(&self, saved: &TrainConfig) -> bool {
        let appended = saved.mask_paths.is_none() && self.mask_paths.is_some();
        let without = TrainConfig {
            mask_paths: None,
            ..self.clone()
        };
        appended && without == *saved
    }

    /// Checks what the types allow and the run cannot do: paths weighed that `model` does not
    /// have, a turn of the every-path mask phase with no batch in it, a run from a base model
    /// with nothing to train, a phase of no steps.
    pub fn check(&self, model: &ModelConfig) -> Result<()> {
        let known: Vec<&str> = std::iter::once(UNCOMPRESSED_PATH)
            .chain(model.tiers.iter().map(|t| t.name.as_str()))
            .collect();
        if let Some(paths) = &self.mask_paths {
            for (name, _) in &paths.weights {
                if !known.contains(&name.as_str()) {
                    return Err(Error::Recipe(format!(
                        "the every-path mask phase has no path {name:?} (paths: {})",
                        known.join(", ")
                    )));
                }
            }
            if path_schedule(model, &paths.weights).is_empty() {
                return Err(Error::Recipe(
                    "the every-path mask phase's weights give every path 0 batches".into(),
                ));
            }
        }
        let no_steps = self.mask.as_ref().is_some_and(|m| m.steps == 0)
            || self.answers.as_ref().is_some_and(|a| a.steps == 0)
            || self.mask_paths.as_ref().is_some_and(|p| p.steps == 0);
        if no_steps {
            return Err(Error::Recipe(
                "a phase of 0 steps: leave the phase out instead".into(),
            ));
        }
        if self.from.is_some() && self.mask_paths.is_none() && self.answers.is_none() {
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
            later_batch: None,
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
            ema: None,
            mask_loss: MaskLossKernel::Composed,
            mask: None,
            answers: None,
            mask_paths: None,
            from: None,
        }
    }
}

/// [`TrainConfig`] as run folders, reports and the model card hold it: flat, a phase that does not
/// run saved as zeros, and every field added after the first runs left out at its old value, so
/// that every run folder ever written loads and a new one reads as an old one did. The card
/// scripts (`scripts/*.py`) read and edit this form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct SavedConfig {
    /// Seed of initialisation and data order; also the train split's base seed.
    seed: u64,
    /// Scenes per batch (of stage 0, and of every later phase unless `later_batch` says otherwise).
    batch: usize,
    /// Scenes per batch of every phase after stage 0 (0: `batch`). Stage 0 learns from scratch and
    /// needs its larger batches; the later phases start from a trained model and learn about as
    /// much per scene at half the batch, in half the time (EXPERIMENTS.md, x-mp-b4 and x-b4-chain).
    #[serde(default, skip_serializing_if = "is_zero_size")]
    later_batch: usize,
    /// Stage-0 steps.
    stage0_steps: u64,
    /// Bottleneck distillation steps per tier.
    distill_steps: u64,
    /// Bottleneck-decoder fine-tuning steps per tier.
    finetune_steps: u64,
    /// Peak learning rate of stage 0.
    lr: f64,
    /// Peak learning rate of stage 1.
    lr_bottleneck: f64,
    /// AdamW weight decay.
    weight_decay: f64,
    /// Warm-up steps of each phase (at most a tenth of it).
    warmup: u64,
    /// Size of the train split (scenes `0..train_scenes`).
    train_scenes: u64,
    /// Checkpoint every this many steps.
    checkpoint_every: u64,
    /// Validation scenes scored at the end.
    eval_scenes: usize,
    /// Insight requests and Context questions drawn from each scene of a batch.
    #[serde(default = "one")]
    per_scene: usize,
    /// Each batch is split into this many equal shards whose forward and backward passes run in
    /// parallel (candle runs most CPU ops on one thread); their gradients are averaged.
    #[serde(default = "one")]
    shards: usize,
    /// Tiers that distill for another number of steps than `distill_steps`, by name.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    tier_distill_steps: Vec<(String, u64)>,
    /// Tiers that fine-tune for another number of steps than `finetune_steps`, by name.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    tier_finetune_steps: Vec<(String, u64)>,
    /// Decay of an exponential moving average of stage 0's weights, which replace the last
    /// step's when stage 0 ends (0: no average). The last step's are kept as
    /// `stage0-last.safetensors` in the run folder.
    #[serde(default, skip_serializing_if = "is_zero")]
    ema: f64,
    /// How the per-pixel mask losses (requests and dense labels) are computed. The kernels give
    /// the same loss and round differently, so this is part of the recipe; runs before the
    /// field used [`MaskLossKernel::Composed`].
    #[serde(default, skip_serializing_if = "is_composed")]
    mask_loss: MaskLossKernel,
    /// Steps of the answers phase, after stage 1 (0: none): the Context path (Context encoder,
    /// text encoder, reasoner) trains on the answer and per-cell losses while an MSE holds each
    /// Insight request's `<SEG>` embedding to the one the phase started with, so the masks stay
    /// where stage 0 and stage 1 left them.
    #[serde(default, skip_serializing_if = "is_zero_steps")]
    answer_steps: u64,
    /// Peak learning rate of the answers phase.
    #[serde(default, skip_serializing_if = "is_zero")]
    answer_lr: f64,
    /// Weight of the `<SEG>` MSE in the answers phase.
    #[serde(default, skip_serializing_if = "is_zero")]
    answer_seg_weight: f64,
    /// Weight of the per-cell Context loss in the answers phase (1 in stage 0). Left out of a
    /// saved configuration at 1, so runs from before the field resume unchanged.
    #[serde(default = "one_f64", skip_serializing_if = "is_one")]
    answer_cell_weight: f64,
    /// Steps of a mask phase right after stage 0 (0: none): the mask decoder and the shared
    /// encoder tail ([`mask_phase_trains`]) train on the mask loss and the IoU-head MSE, on the
    /// frozen encoder head's split activations and the frozen reasoner's `<SEG>` embeddings. A decoder with a
    /// refining convolution (`MaskDecoderConfig::refine_kernel`) gains it here: stage 0 trains
    /// the decoder without it.
    #[serde(default, skip_serializing_if = "is_zero_steps")]
    mask_steps: u64,
    /// Peak learning rate of the mask phase.
    #[serde(default, skip_serializing_if = "is_zero")]
    mask_lr: f64,
    /// Steps of a last phase, after every other (0: none), in which the mask decoder and the
    /// shared encoder tail ([`mask_phase_trains`]) train on the masks of every path in turn: the
    /// uncompressed split and each tier's restored latent (its bottleneck and own tail blocks
    /// frozen), so the decoder fits what each tier sends, not only the uncompressed activation.
    /// Being last, it can extend a finished run ([`TrainConfig::extends`]).
    #[serde(default, skip_serializing_if = "is_zero_steps")]
    mask_paths_steps: u64,
    /// Peak learning rate of the every-path mask phase.
    #[serde(default, skip_serializing_if = "is_zero")]
    mask_paths_lr: f64,
    /// How many batches of each turn of the every-path mask phase each path takes, by name
    /// ([`UNCOMPRESSED_PATH`] or a tier's); a path not named takes 1, a path named with 0 none.
    /// Within a turn the paths interleave ([`path_schedule`]). Empty: one batch each in turn,
    /// the uncompressed split first, as runs saved before the field did.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    mask_paths_weights: Vec<(String, u64)>,
    /// Insight requests drawn from each scene in the every-path mask phase (0: `per_scene`).
    /// The phase's frame costs (synthesis, the frozen encoder head and path, the trained tail)
    /// are per scene and its decoder's per request, so more requests per scene buy more masks
    /// per second; above [`SCENE_PROMPTS`] the scenes draw more than their own.
    #[serde(default, skip_serializing_if = "is_zero_size")]
    mask_paths_requests: usize,
    /// Insight requests drawn from each scene in the answers phase (0: `per_scene`). The phase
    /// needs them only for the `<SEG>` hold and the intent rows, and each costs the reasoner
    /// twice (the starting weights' pass and the trained one), so fewer make its steps cheaper.
    #[serde(default, skip_serializing_if = "is_zero_size")]
    answer_requests: usize,
    /// Context questions drawn from each scene in the answers phase (0: `per_scene`). Its
    /// per-scene work (synthesis, both Context encoder passes, the requests) is shared by a
    /// scene's questions; above [`SCENE_PROMPTS`] the scenes ask more than their own.
    #[serde(default, skip_serializing_if = "is_zero_size")]
    answer_questions: usize,
    /// A finished model's weights (safetensors, any float type) this run starts from instead of
    /// seeded ones: then it runs the answers phase and the every-path mask phase only (those with
    /// steps, in that order), every other phase being the base model's. Read when the run starts;
    /// a resumed run reads its checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    from: Option<PathBuf>,
}
