//! The run's configuration: every hyper-parameter, part of the checkpoint (a resumed run must
//! use the same), with the serde defaults that let run folders from before a field still load.

use super::*;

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
    pub(crate) fn batch_of(&self, phase: &Phase) -> usize {
        match phase {
            Phase::Stage0 => self.batch,
            _ if self.later_batch > 0 => self.later_batch,
            _ => self.batch,
        }
    }

    /// Insight requests drawn from each scene of `phase`'s batches.
    pub(crate) fn requests_of(&self, phase: &Phase) -> usize {
        match phase {
            Phase::MaskPaths if self.mask_paths_requests > 0 => self.mask_paths_requests,
            Phase::Answers if self.answer_requests > 0 => self.answer_requests,
            _ => self.per_scene,
        }
    }

    /// Context questions drawn from each scene of `phase`'s batches.
    pub(crate) fn questions_of(&self, phase: &Phase) -> usize {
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
