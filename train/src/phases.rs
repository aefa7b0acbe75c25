//! The run's phases and what each trains: stage 0, the mask phase, each tier's distillation and
//! fine-tuning, the answers phase, the every-path mask phase; the variables and views of each,
//! and the every-path phase's turn of paths.

use super::*;

#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Phase {
    Stage0,
    Mask,
    Distill(usize),
    Finetune(usize),
    Answers,
    MaskPaths,
}

impl Phase {
    pub(crate) fn name(&self, cfg: &ModelConfig) -> String {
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

pub(crate) fn phases(model: &ModelConfig, cfg: &TrainConfig) -> Vec<Phase> {
    let mut p = vec![];
    // From a finished model, every phase before the answers phase is the base model's.
    if cfg.from.is_none() {
        p.push(Phase::Stage0);
        if cfg.mask.is_some() {
            p.push(Phase::Mask);
        }
        for t in 0..model.tiers.len() {
            p.push(Phase::Distill(t));
            p.push(Phase::Finetune(t));
        }
    }
    if cfg.answers.is_some() {
        p.push(Phase::Answers);
    }
    if cfg.mask_paths.is_some() {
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
pub(crate) const REFINE_PREFIX: &str = "mask_decoder.output_refine.";

/// The model a phase trains: stage 0 trains the decoder without its refining convolution (a
/// layer that starts at zero and joins in the mask phase), so stage 0 is the same whatever the
/// decoder gains after it.
pub(crate) fn phase_config(model: &ModelConfig, phase: &Phase) -> ModelConfig {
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

pub(crate) fn vars_where(vars: &SeededVarMap, keep: impl Fn(&str) -> bool) -> Vec<(String, Var)> {
    let data = vars.varmap().data().lock().expect("var map lock");
    let mut v: Vec<(String, Var)> = data
        .iter()
        .filter(|(k, _)| keep(k))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

pub(crate) fn phase_vars(
    vars: &SeededVarMap,
    model: &ModelConfig,
    phase: &Phase,
) -> Vec<(String, Var)> {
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
pub(crate) fn phase_view(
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

/// The name by which [`MaskPathsPhase::weights`] weighs the uncompressed split.
pub const UNCOMPRESSED_PATH: &str = "uncompressed";

/// One turn of the every-path mask phase: the path of each of its batches, `None` for the
/// uncompressed split, else a tier's index. Each path takes as many batches as its weight
/// (`weights`, as [`MaskPathsPhase::weights`]), interleaved by smooth weighted round robin (each
/// batch goes to the path furthest behind its share; ties to the earlier path), so a heavier
/// path never waits a whole turn. At equal weights a turn is the uncompressed split, then each
/// tier in order.
pub fn path_schedule(model: &ModelConfig, weights: &[(String, u64)]) -> Vec<Option<usize>> {
    let paths: Vec<Option<usize>> = std::iter::once(None)
        .chain((0..model.tiers.len()).map(Some))
        .collect();
    let weight = |p: &Option<usize>| {
        let name = p.map_or(UNCOMPRESSED_PATH, |t| model.tiers[t].name.as_str());
        weights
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
pub(crate) fn mask_path(schedule: &[Option<usize>], global: u64) -> Option<usize> {
    schedule[(global % schedule.len() as u64) as usize]
}
