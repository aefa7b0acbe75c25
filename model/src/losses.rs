//! Training losses as LISA defines them (mask: BCE weight 2.0 + Dice weight 0.5), in forms
//! that stay finite for large logits.

use candle_core::{Tensor, D};

use crate::reasoner::AnswerLayout;

/// Elementwise `BCE(sigmoid(x), z)` as `max(x, 0) - x z + log(1 + exp(-|x|))`, which never
/// overflows (candle's `binary_cross_entropy_with_logit` does for large `|x|`).
pub fn bce_with_logits(logits: &Tensor, targets: &Tensor) -> candle_core::Result<Tensor> {
    let pos = logits.relu()?;
    let soft = ((logits.abs()?.neg()?.exp()? + 1.0)?).log()?;
    (pos - (logits * targets)?)? + soft
}

/// LISA's mask loss for `[B, H, W]` logits and 0/1 targets; `valid` is 1 where the pixel is
/// scored (0 on ignore pixels). Returns `(bce, dice)`, each averaged over the batch.
pub fn mask_losses(logits: &Tensor, targets: &Tensor, valid: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
    let b = logits.dim(0)?;
    let logits = logits.flatten_from(1)?;
    let targets = targets.flatten_from(1)?;
    let valid = valid.flatten_from(1)?;
    let n_valid = (valid.sum(D::Minus1)? + 1e-8)?;
    let bce = (bce_with_logits(&logits, &targets)? * &valid)?.sum(D::Minus1)?.div(&n_valid)?.mean_all()?;
    // LISA's dice: scale 1000, eps 1e-6.
    let probs = (candle_nn::ops::sigmoid(&logits)? * &valid)?;
    let t = (&targets * &valid)?;
    let num = ((&probs / 1000.0)? * &t)?.sum(D::Minus1)? * 2.0;
    let den = ((&probs / 1000.0)?.sum(D::Minus1)? + (&t / 1000.0)?.sum(D::Minus1)?)?;
    let dice = (((num? + 1e-6)? / (den + 1e-6)?)?.neg()? + 1.0)?.mean_all()?;
    let _ = b;
    Ok((bce, dice))
}

/// `2.0 * BCE + 0.5 * Dice`, LISA's weights.
pub fn mask_loss(logits: &Tensor, targets: &Tensor, valid: &Tensor) -> candle_core::Result<Tensor> {
    let (bce, dice) = mask_losses(logits, targets, valid)?;
    (bce * 2.0)? + (dice * 0.5)?
}

/// Targets for the answer heads of a batch, one row per prompt.
#[derive(Debug, Clone)]
pub struct AnswerTargets {
    /// `[B]` 0 = Context, 1 = Insight.
    pub intent: Tensor,
    /// `[B, 4]` classes of the question-parse heads: kind, subject, colour, region.
    pub parse: Tensor,
    /// `[B]` count class.
    pub count: Tensor,
    /// `[B, quadrants + roof colours]` 0/1.
    pub bits: Tensor,
    /// `[B, summary subjects]` count classes.
    pub summary: Tensor,
    /// `[B]` 1 where the prompt is a Context question whose value heads are scored.
    pub has_answer: Tensor,
}

fn nll(log_probs: &Tensor, target: &Tensor) -> candle_core::Result<Tensor> {
    // Per-row negative log-likelihood of `target` (u32 `[B]`).
    log_probs.contiguous()?.gather(&target.contiguous()?.unsqueeze(1)?, 1)?.squeeze(1)?.neg()
}

/// Cross-entropy over every categorical head plus BCE over the bit heads. The intent head and
/// the subject/colour/region parse heads are trained on every prompt; the question kind and the
/// value heads only on Context questions (`has_answer`).
pub fn answer_loss(layout: &AnswerLayout, logits: &Tensor, t: &AnswerTargets) -> candle_core::Result<Tensor> {
    let r = layout.ranges();
    let ls = |range: (usize, usize)| crate::reasoner::head_log_softmax(logits, range);
    let mut total = nll(&ls(r.intent)?, &t.intent)?.mean_all()?;
    for (i, range) in [(1, r.subject), (2, r.colour), (3, r.region)] {
        total = (total + nll(&ls(range)?, &t.parse.narrow(1, i, 1)?.squeeze(1)?)?.mean_all()?)?;
    }
    let mask = &t.has_answer;
    let denom = (mask.sum_all()? + 1e-8)?;
    let mut value = (nll(&ls(r.kind)?, &t.parse.narrow(1, 0, 1)?.squeeze(1)?)? + nll(&ls(r.count)?, &t.count)?)?;
    let per = layout.count;
    for i in 0..t.summary.dim(1)? {
        let range = (r.summary.0 + i * per, per);
        value = (value + nll(&ls(range)?, &t.summary.narrow(1, i, 1)?.squeeze(1)?)?)?;
    }
    let bits_logits = logits.narrow(1, r.quadrants.0, r.quadrants.1 + r.roof_colours.1)?;
    let bits = bce_with_logits(&bits_logits, &t.bits)?.sum(D::Minus1)?;
    let value = ((value + bits)? * mask)?.sum_all()?.div(&denom)?;
    total + value
}
