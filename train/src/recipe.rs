//! `avery train`'s recipe as given on the command line, and the rules that make it one
//! [`TrainConfig`]: every flag checked together, once, here (the binary only copies flags in).

use std::path::PathBuf;

use avery_model::ModelConfig;

use crate::{AnswersPhase, Error, MaskPathsPhase, MaskPhase, Result, TrainConfig};

/// The flags of `avery train` that shape a run (all but where it goes and how it reports).
#[derive(Debug, Clone, PartialEq)]
pub struct Recipe {
    /// `--seed`.
    pub seed: u64,
    /// `--batch`: scenes per batch.
    pub batch: usize,
    /// `--later-batch`: scenes per batch after stage 0 (`None`: `batch`).
    pub later_batch: Option<usize>,
    /// `--stage0-steps`.
    pub stage0_steps: u64,
    /// `--distill-steps`.
    pub distill_steps: u64,
    /// `--finetune-steps`.
    pub finetune_steps: u64,
    /// `--lr`.
    pub lr: f64,
    /// `--lr-bottleneck`.
    pub lr_bottleneck: f64,
    /// `--eval-scenes`.
    pub eval_scenes: usize,
    /// `--per-scene`.
    pub per_scene: usize,
    /// `--shards`.
    pub shards: usize,
    /// `--tier-distill-steps TIER=N`.
    pub tier_distill_steps: Vec<(String, u64)>,
    /// `--tier-finetune-steps TIER=N`.
    pub tier_finetune_steps: Vec<(String, u64)>,
    /// `--ema`.
    pub ema: f64,
    /// `--fused-mask-loss`.
    pub fused_mask_loss: bool,
    /// `--answer-steps`.
    pub answer_steps: u64,
    /// `--answer-lr`.
    pub answer_lr: f64,
    /// `--answer-seg-weight`.
    pub answer_seg_weight: f64,
    /// `--answer-cell-weight`.
    pub answer_cell_weight: f64,
    /// `--mask-steps`.
    pub mask_steps: u64,
    /// `--mask-lr`.
    pub mask_lr: f64,
    /// `--mask-paths-steps`.
    pub mask_paths_steps: u64,
    /// `--mask-paths-lr`.
    pub mask_paths_lr: f64,
    /// `--mask-paths-weight PATH=N`.
    pub mask_paths_weights: Vec<(String, u64)>,
    /// `--mask-paths-requests`.
    pub mask_paths_requests: Option<usize>,
    /// `--answer-requests`.
    pub answer_requests: Option<usize>,
    /// `--answer-questions`.
    pub answer_questions: Option<usize>,
    /// `--from WEIGHTS`.
    pub from: Option<PathBuf>,
}

macro_rules! bail {
    ($($t:tt)*) => {
        return Err(Error::Recipe(format!($($t)*)))
    };
}

impl Recipe {
    /// Checks the flags together and gives the run's configuration for `model`.
    pub fn into_config(self, model: &ModelConfig) -> Result<TrainConfig> {
        let r = self;
        if r.batch == 0 || r.per_scene == 0 || r.shards == 0 {
            bail!("--batch, --per-scene and --shards must be at least 1");
        }
        if !(0.0..1.0).contains(&r.ema) {
            bail!("--ema must be in [0, 1), not {}", r.ema);
        }
        if r.answer_steps > 0
            && !(r.answer_lr > 0.0 && r.answer_seg_weight >= 0.0 && r.answer_seg_weight.is_finite())
        {
            bail!(
                "--answer-lr must be above 0 and --answer-seg-weight at least 0 (got {} and {})",
                r.answer_lr,
                r.answer_seg_weight
            );
        }
        if r.mask_steps > 0 && !(r.mask_lr > 0.0 && r.mask_lr.is_finite()) {
            bail!(
                "--mask-lr must be a finite number above 0 (got {})",
                r.mask_lr
            );
        }
        if r.mask_paths_steps > 0 && !(r.mask_paths_lr > 0.0 && r.mask_paths_lr.is_finite()) {
            bail!(
                "--mask-paths-lr must be a finite number above 0 (got {})",
                r.mask_paths_lr
            );
        }
        // `--from` without a phase to train, and unknown paths: `TrainConfig::check`.
        if model.decoder.refine_kernel > 0 && r.mask_steps == 0 && r.from.is_none() {
            bail!("--config {}: its decoder's refining convolution trains in the mask phase, so give --mask-steps (e.g. 1000)", model.name);
        }
        if !(r.answer_cell_weight >= 0.0 && r.answer_cell_weight.is_finite()) {
            bail!(
                "--answer-cell-weight must be a finite number at least 0 (got {})",
                r.answer_cell_weight
            );
        }
        if !r.batch.is_multiple_of(r.shards) {
            bail!(
                "--batch ({}) must be a multiple of --shards ({})",
                r.batch,
                r.shards
            );
        }
        if let Some(later) = r.later_batch {
            if later == 0 || !later.is_multiple_of(r.shards) {
                bail!(
                    "--later-batch ({later}) must be at least 1 and a multiple of --shards ({})",
                    r.shards
                );
            }
        }
        if r.mask_paths_requests == Some(0) {
            bail!("--mask-paths-requests must be at least 1");
        }
        if r.answer_requests == Some(0) || r.answer_questions == Some(0) {
            bail!("--answer-requests and --answer-questions must be at least 1");
        }
        if (r.answer_requests.is_some() || r.answer_questions.is_some()) && r.answer_steps == 0 {
            bail!("--answer-requests and --answer-questions apply to the answers phase: give --answer-steps too");
        }
        if r.mask_paths_requests.is_some() && r.mask_paths_steps == 0 {
            bail!("--mask-paths-requests applies to the every-path mask phase: give --mask-paths-steps too");
        }
        // A count equal to --per-scene (or --batch) is the recipe without the flag, saved as
        // runs before the flag were.
        let own = |n: Option<usize>| n.filter(|&n| n != r.per_scene);
        let mut cfg = TrainConfig {
            seed: r.seed,
            batch: r.batch,
            later_batch: r.later_batch.filter(|&b| b != r.batch),
            stage0_steps: r.stage0_steps,
            distill_steps: r.distill_steps,
            finetune_steps: r.finetune_steps,
            lr: r.lr,
            lr_bottleneck: r.lr_bottleneck,
            eval_scenes: r.eval_scenes,
            per_scene: r.per_scene,
            shards: r.shards,
            tier_distill_steps: r.tier_distill_steps,
            tier_finetune_steps: r.tier_finetune_steps,
            ema: (r.ema > 0.0).then_some(r.ema),
            mask_loss: if r.fused_mask_loss {
                avery_model::losses::MaskLossKernel::Fused
            } else {
                avery_model::losses::MaskLossKernel::Composed
            },
            mask: (r.mask_steps > 0).then_some(MaskPhase {
                steps: r.mask_steps,
                lr: r.mask_lr,
            }),
            answers: (r.answer_steps > 0).then_some(AnswersPhase {
                steps: r.answer_steps,
                lr: r.answer_lr,
                seg_weight: r.answer_seg_weight,
                cell_weight: r.answer_cell_weight,
                requests: own(r.answer_requests),
                questions: own(r.answer_questions),
            }),
            mask_paths: (r.mask_paths_steps > 0).then_some(MaskPathsPhase {
                steps: r.mask_paths_steps,
                lr: r.mask_paths_lr,
                weights: r.mask_paths_weights,
                requests: own(r.mask_paths_requests),
            }),
            ..TrainConfig::default()
        };
        if let Some(base) = r.from {
            if !base.is_file() {
                bail!("--from {}: no such file", base.display());
            }
            // The earlier phases are the base model's: none of their settings is this run's.
            cfg = TrainConfig {
                stage0_steps: 0,
                distill_steps: 0,
                finetune_steps: 0,
                lr: 0.0,
                lr_bottleneck: 0.0,
                from: Some(base),
                ..cfg
            };
        }
        cfg.check(model)?;
        for (name, _) in cfg
            .tier_distill_steps
            .iter()
            .chain(&cfg.tier_finetune_steps)
        {
            if !model.tiers.iter().any(|t| &t.name == name) {
                let known: Vec<&str> = model.tiers.iter().map(|t| t.name.as_str()).collect();
                bail!(
                    "no tier {name:?} in {} (tiers: {})",
                    model.name,
                    known.join(", ")
                );
            }
        }
        Ok(cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flags() -> Recipe {
        let d = TrainConfig::default();
        Recipe {
            seed: d.seed,
            batch: d.batch,
            later_batch: None,
            stage0_steps: d.stage0_steps,
            distill_steps: d.distill_steps,
            finetune_steps: d.finetune_steps,
            lr: d.lr,
            lr_bottleneck: d.lr_bottleneck,
            eval_scenes: d.eval_scenes,
            per_scene: d.per_scene,
            shards: d.shards,
            tier_distill_steps: vec![],
            tier_finetune_steps: vec![],
            ema: d.ema.unwrap_or(0.0),
            fused_mask_loss: false,
            answer_steps: 0,
            answer_lr: 5e-4,
            answer_seg_weight: 10.0,
            answer_cell_weight: 1.0,
            mask_steps: 1000,
            mask_lr: 5e-4,
            mask_paths_steps: 0,
            mask_paths_lr: 5e-4,
            mask_paths_weights: vec![],
            mask_paths_requests: None,
            answer_requests: None,
            answer_questions: None,
            from: None,
        }
    }

    fn refused(r: Recipe) -> String {
        match r.into_config(&ModelConfig::avery_tiny()) {
            Err(Error::Recipe(m)) => m,
            other => panic!("not refused as a recipe: {other:?}"),
        }
    }

    #[test]
    fn the_default_flags_give_the_default_run_and_a_phase_off_keeps_its_settings_out() {
        let cfg = flags().into_config(&ModelConfig::avery_tiny()).unwrap();
        assert_eq!(cfg.answers, None, "no answers phase");
        let saved = serde_json::to_value(&cfg).unwrap();
        assert!(saved.get("answer_lr").is_none() && saved.get("answer_seg_weight").is_none());
        assert_eq!(
            (saved.get("later_batch"), saved.get("mask_paths_requests")),
            (None, None),
            "as runs saved before the flags"
        );
        assert_eq!(cfg.mask.unwrap().lr, 5e-4);
        assert_eq!(saved["mask_lr"], 5e-4);
    }

    #[test]
    fn flags_that_do_not_fit_together_are_refused_with_the_flag_named() {
        assert!(refused(Recipe {
            batch: 3,
            ..flags()
        })
        .contains("--shards"));
        assert!(refused(Recipe {
            later_batch: Some(0),
            ..flags()
        })
        .contains("--later-batch"));
        assert!(refused(Recipe {
            ema: 1.0,
            ..flags()
        })
        .contains("--ema"));
        assert!(refused(Recipe {
            mask_steps: 0,
            ..flags()
        })
        .contains("--mask-steps"));
        assert!(refused(Recipe {
            answer_requests: Some(3),
            ..flags()
        })
        .contains("--answer-steps"));
        let unknown = Recipe {
            tier_distill_steps: vec![("nope".into(), 5)],
            ..flags()
        };
        assert!(refused(unknown).contains("no tier \"nope\""));
        let from = Recipe {
            from: Some(PathBuf::from("/nonexistent.safetensors")),
            ..flags()
        };
        assert!(refused(from).contains("no such file"));
    }
}
