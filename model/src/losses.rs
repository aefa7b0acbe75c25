//! Training losses as LISA defines them (mask: BCE weight 2.0 + Dice weight 0.5), in forms
//! that stay finite for large logits.

use candle_core::{Tensor, D};
use serde::{Deserialize, Serialize};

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
pub fn mask_losses(
    logits: &Tensor,
    targets: &Tensor,
    valid: &Tensor,
) -> candle_core::Result<(Tensor, Tensor)> {
    let b = logits.dim(0)?;
    let logits = logits.flatten_from(1)?;
    let targets = targets.flatten_from(1)?;
    let valid = valid.flatten_from(1)?;
    let n_valid = (valid.sum(D::Minus1)? + 1e-8)?;
    let bce = (bce_with_logits(&logits, &targets)? * &valid)?
        .sum(D::Minus1)?
        .div(&n_valid)?
        .mean_all()?;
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
    MaskLossKernel::Composed.loss(logits, targets, valid)
}

/// How the mask loss is computed. Both give the same function; they round differently, so a
/// training run follows another trajectory with each, and a recipe names the one it used.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaskLossKernel {
    /// candle's elementwise ops ([`mask_losses`]): some twenty per-pixel tensors forward, and
    /// as many gradients, each summed into a zeroed buffer, backward.
    #[default]
    Composed,
    /// One pass over the pixels each way ([`mask_losses_fused`]); CPU f32, else composed.
    Fused,
}

impl MaskLossKernel {
    /// `(bce, dice)` as [`mask_losses`].
    pub fn losses(
        self,
        logits: &Tensor,
        targets: &Tensor,
        valid: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        match self {
            Self::Composed => mask_losses(logits, targets, valid),
            Self::Fused => mask_losses_fused(logits, targets, valid),
        }
    }

    /// `2.0 * BCE + 0.5 * Dice`, LISA's weights.
    pub fn loss(
        self,
        logits: &Tensor,
        targets: &Tensor,
        valid: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let (bce, dice) = self.losses(logits, targets, valid)?;
        (bce * 2.0)? + (dice * 0.5)?
    }
}

/// [`mask_losses`] from per-row sums made in one pass ([`MaskRowSums`]), so the per-pixel work
/// is one op forward and one backward; the rest is arithmetic on `[B]` vectors.
pub fn mask_losses_fused(
    logits: &Tensor,
    targets: &Tensor,
    valid: &Tensor,
) -> candle_core::Result<(Tensor, Tensor)> {
    if !crate::nn::fused_ok(logits) || !crate::nn::fused_ok(targets) || !crate::nn::fused_ok(valid)
    {
        return mask_losses(logits, targets, valid);
    }
    let b = logits.dim(0)?;
    let flat = |t: &Tensor| t.flatten_from(1).and_then(|t| t.contiguous());
    let (x, t, v) = (flat(logits)?, flat(targets)?, flat(valid)?);
    if t.dims() != x.dims() || v.dims() != x.dims() {
        candle_core::bail!(
            "mask loss: logits {:?}, targets {:?}, valid {:?}",
            logits.dims(),
            targets.dims(),
            valid.dims()
        );
    }
    let sums = x.apply_op3(&t, &v, MaskRowSums)?; // [B, 5]
    let col = |i: usize| sums.narrow(1, i, 1).and_then(|c| c.squeeze(1));
    let (bce_sum, pt, p, tv, n) = (col(0)?, col(1)?, col(2)?, col(3)?, col(4)?);
    let bce = (bce_sum / (n + 1e-8)?)?.mean_all()?;
    // LISA's dice, scale 1000 and eps 1e-6, as in `mask_losses`.
    let num = ((pt / 1000.0)? * 2.0)?;
    let den = ((p / 1000.0)? + (tv / 1000.0)?)?;
    let dice = (((num + 1e-6)? / (den + 1e-6)?)?.neg()? + 1.0)?.mean_all()?;
    let _ = b;
    Ok((bce, dice))
}

/// `exp(-|x|)` of every logit: the one exponential a logit's BCE and sigmoid share, taken for a
/// whole row at once ([`avery_expf`], libm's bits).
fn exp_neg_abs(xs: &[f32]) -> Vec<f32> {
    let mut e: Vec<f32> = xs.iter().map(|x| -x.abs()).collect();
    avery_expf::exp_in_place(&mut e);
    e
}

/// `BCE(sigmoid(x), t)` for one logit, stable for any `x`, given `e = exp(-|x|)`.
fn bce_given(x: f32, t: f32, e: f32) -> f32 {
    x.max(0.0) - x * t + e.ln_1p()
}

/// `sigmoid(x)` for one logit, given `e = exp(-|x|)`.
fn sigmoid_given(x: f32, e: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + e)
    } else {
        e / (1.0 + e)
    }
}

/// Per row of `[B, N]` logits `x`, targets `t` and weights `v`: `[Σ v bce(x, t), Σ v σ(x) t,
/// Σ v σ(x), Σ v t, Σ v]` (`[B, 5]`, summed in f64). Differentiable in `x` only.
struct MaskRowSums;

impl candle_core::CustomOp3 for MaskRowSums {
    fn name(&self) -> &'static str {
        "avery-mask-row-sums"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
        s3: &candle_core::CpuStorage,
        l3: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (x, t, v) = (
            crate::nn::contiguous_f32(s1, l1)?,
            crate::nn::contiguous_f32(s2, l2)?,
            crate::nn::contiguous_f32(s3, l3)?,
        );
        let (rows, cols) = l1.shape().dims2()?;
        if t.len() != x.len() || v.len() != x.len() || rows * cols != x.len() {
            candle_core::bail!(
                "mask row sums: {:?}, {:?}, {:?}",
                l1.dims(),
                l2.dims(),
                l3.dims()
            );
        }
        let mut out = Vec::with_capacity(rows * 5);
        for r in 0..rows {
            let span = r * cols..(r + 1) * cols;
            let mut acc = [0f64; 5];
            let e = exp_neg_abs(&x[span.clone()]);
            for (((&x, &t), &v), &e) in x[span.clone()]
                .iter()
                .zip(&t[span.clone()])
                .zip(&v[span])
                .zip(&e)
            {
                let (bce, p) = (bce_given(x, t, e), sigmoid_given(x, e));
                acc[0] += (v * bce) as f64;
                acc[1] += (v * p * t) as f64;
                acc[2] += (v * p) as f64;
                acc[3] += (v * t) as f64;
                acc[4] += v as f64;
            }
            out.extend(acc.iter().map(|&a| a as f32));
        }
        Ok((
            candle_core::CpuStorage::F32(out),
            candle_core::Shape::from((rows, 5)),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        t: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // d/dx: g0 v (σ - t) + (g1 t + g2) v σ (1 - σ); the last two sums do not depend on x.
        let g = grad.contiguous()?.to_vec2::<f32>()?;
        let (xs, ts, vs) = (
            x.flatten_all()?.to_vec1::<f32>()?,
            t.flatten_all()?.to_vec1::<f32>()?,
            v.flatten_all()?.to_vec1::<f32>()?,
        );
        let cols = x.dim(1)?;
        let mut dx = Vec::with_capacity(xs.len());
        for (r, g) in g.iter().enumerate() {
            let span = r * cols..(r + 1) * cols;
            let e = exp_neg_abs(&xs[span.clone()]);
            for (((&x, &t), &v), &e) in xs[span.clone()]
                .iter()
                .zip(&ts[span.clone()])
                .zip(&vs[span])
                .zip(&e)
            {
                let p = sigmoid_given(x, e);
                dx.push(v * (g[0] * (p - t) + (g[1] * t + g[2]) * p * (1.0 - p)));
            }
        }
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), x.device())?),
            None,
            None,
        ))
    }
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
    log_probs
        .contiguous()?
        .gather(&target.contiguous()?.unsqueeze(1)?, 1)?
        .squeeze(1)?
        .neg()
}

/// Cross-entropy over every categorical head plus BCE over the bit heads. The intent head and
/// the subject/colour/region parse heads are trained on every prompt; the question kind and the
/// value heads only on Context questions (`has_answer`).
pub fn answer_loss(
    layout: &AnswerLayout,
    logits: &Tensor,
    t: &AnswerTargets,
) -> candle_core::Result<Tensor> {
    let r = layout.ranges();
    let ls = |range: (usize, usize)| crate::reasoner::head_log_softmax(logits, range);
    let mut total = nll(&ls(r.intent)?, &t.intent)?.mean_all()?;
    for (i, range) in [(1, r.subject), (2, r.colour), (3, r.region)] {
        total = (total + nll(&ls(range)?, &t.parse.narrow(1, i, 1)?.squeeze(1)?)?.mean_all()?)?;
    }
    let mask = &t.has_answer;
    let denom = (mask.sum_all()? + 1e-8)?;
    let mut value = (nll(&ls(r.kind)?, &t.parse.narrow(1, 0, 1)?.squeeze(1)?)?
        + nll(&ls(r.count)?, &t.count)?)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    /// The fused kernel is the composed loss: same value and same gradient, with ignored
    /// pixels, logits far past where a naive BCE overflows, and a non-contiguous input.
    #[test]
    fn the_fused_mask_loss_equals_the_composed_one_forward_and_backward() {
        let dev = Device::Cpu;
        let (b, h, w) = (3, 12, 10);
        // Stored as [B, W, H], used transposed: a non-contiguous input.
        let mut logits = Tensor::randn(0f32, 4.0, (b, w, h), &dev).unwrap();
        // A few huge logits of both signs.
        let huge = Tensor::from_vec(vec![300f32, -300.0, 90.0, -90.0], (1, 1, 4), &dev).unwrap();
        logits = logits.slice_assign(&[0..1, 0..1, 0..4], &huge).unwrap();
        let x = Var::from_tensor(&logits).unwrap();
        let targets = Tensor::rand(0f32, 1.0, (b, h, w), &dev)
            .unwrap()
            .ge(0.7)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let valid = Tensor::rand(0f32, 1.0, (b, h, w), &dev)
            .unwrap()
            .ge(0.2)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let x_view = x.as_tensor().transpose(1, 2).unwrap();
        assert!(!x_view.is_contiguous());
        let mut results = vec![];
        for kernel in [MaskLossKernel::Composed, MaskLossKernel::Fused] {
            let (bce, dice) = kernel.losses(&x_view, &targets, &valid).unwrap();
            let loss = kernel.loss(&x_view, &targets, &valid).unwrap();
            let grad = loss
                .backward()
                .unwrap()
                .get(x.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            results.push((
                bce.to_scalar::<f32>().unwrap(),
                dice.to_scalar::<f32>().unwrap(),
                grad,
            ));
        }
        let ((bce_c, dice_c, grad_c), (bce_f, dice_f, grad_f)) = (&results[0], &results[1]);
        assert!(
            bce_c.is_finite() && (bce_c - bce_f).abs() < 1e-4 * bce_c.abs().max(1.0),
            "bce {bce_c} against {bce_f}"
        );
        assert!(
            (dice_c - dice_f).abs() < 1e-5,
            "dice {dice_c} against {dice_f}"
        );
        let scale = grad_c.iter().fold(0f32, |m, g| m.max(g.abs()));
        for (i, (c, f)) in grad_c.iter().zip(grad_f).enumerate() {
            assert!(
                (c - f).abs() <= 1e-4 * scale,
                "gradient {i}: {c} against {f}"
            );
        }
    }

    /// Off CPU f32 the fused kernel falls back to the composed ops rather than failing.
    #[test]
    fn the_fused_mask_loss_takes_other_dtypes_through_the_composed_ops() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 8), &dev)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap();
        let t = x.ge(0.0).unwrap().to_dtype(DType::F64).unwrap();
        let v = t.ones_like().unwrap();
        let fused = MaskLossKernel::Fused
            .loss(&x, &t, &v)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        let composed = MaskLossKernel::Composed
            .loss(&x, &t, &v)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert_eq!(fused, composed);
    }
}
