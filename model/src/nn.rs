//! Small differentiable layers shared by every part of the model.
//!
//! candle's fused `layer_norm`, `softmax_last_dim` and SAM's CPU rel-pos op have no backward
//! pass, and its composed ops are slow to differentiate on CPU (a broadcast's gradient is reduced
//! with a divmod per element). So the hot layers here are custom ops with hand-written backward
//! passes (layer norm, softmax, GELU, row-broadcast add), each tested against candle's composed
//! version, with the composed ops as the fallback off CPU f32.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{Init, VarBuilder};

/// Layer normalisation over the last dimension, built from differentiable ops.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Loads (or creates) `weight` and `bias` of size `dim`.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias, eps })
    }
}

impl Module for LayerNorm {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        if !fused_ok(xs) || !fused_ok(&self.weight) {
            return layer_norm_composed(xs, &self.weight, &self.bias, self.eps);
        }
        xs.contiguous()?.apply_op3(
            &self.weight.contiguous()?,
            &self.bias.contiguous()?,
            FusedLayerNorm {
                eps: self.eps as f32,
            },
        )
    }
}

/// Layer norm over the last dimension with the fused op (f32) and its backward.
pub fn layer_norm(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
) -> candle_core::Result<Tensor> {
    LayerNorm {
        weight: weight.clone(),
        bias: bias.clone(),
        eps,
    }
    .forward(xs)
}

fn layer_norm_composed(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
) -> candle_core::Result<Tensor> {
    let mean = xs.mean_keepdim(D::Minus1)?;
    let centred = xs.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    let normed = centred.broadcast_div(&(var + eps)?.sqrt()?)?;
    normed.broadcast_mul(weight)?.broadcast_add(bias)
}

/// The fused ops below have CPU f32 kernels only; anything else takes candle's composed ops.
pub(crate) fn fused_ok(t: &Tensor) -> bool {
    t.dtype() == DType::F32 && t.device().is_cpu()
}

pub(crate) fn contiguous_f32<'a>(
    storage: &'a candle_core::CpuStorage,
    layout: &candle_core::Layout,
) -> candle_core::Result<&'a [f32]> {
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("fused op input must be contiguous".into()))?;
    Ok(&storage.as_slice::<f32>()?[start..end])
}

/// Layer norm over the last dimension in one pass per row, with a hand-written backward.
///
/// The composed version's backward reduces the weight and bias gradients over leading
/// dimensions, which candle does with a divmod per element: a fifth of a training step.
struct FusedLayerNorm {
    eps: f32,
}

/// Per-row mean and `1 / sqrt(var + eps)`.
fn row_stats(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

impl candle_core::CustomOp3 for FusedLayerNorm {
    fn name(&self) -> &'static str {
        "avery-layer-norm"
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
        let (x, w, b) = (
            contiguous_f32(s1, l1)?,
            contiguous_f32(s2, l2)?,
            contiguous_f32(s3, l3)?,
        );
        let dim = w.len();
        if dim == 0 || x.len() % dim != 0 || b.len() != dim || l1.dims().last() != Some(&dim) {
            candle_core::bail!("layer norm: input {:?} against weight {dim}", l1.dims());
        }
        let mut out = vec![0f32; x.len()];
        for (row, o) in x.chunks_exact(dim).zip(out.chunks_exact_mut(dim)) {
            let (mean, inv) = row_stats(row, self.eps);
            for i in 0..dim {
                o[i] = (row[i] - mean) * inv * w[i] + b[i];
            }
        }
        Ok((candle_core::CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dim = w.elem_count();
        let packed = x.contiguous()?.apply_op3_no_bwd(
            &w.contiguous()?,
            &grad.contiguous()?,
            &LayerNormGrad { eps: self.eps },
        )?;
        let n = x.elem_count();
        let dx = packed.narrow(0, 0, n)?.reshape(x.shape())?;
        let dw = packed.narrow(0, n, dim)?.reshape(w.shape())?;
        let db = packed.narrow(0, n + dim, dim)?.reshape(w.shape())?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// The gradients of [`FusedLayerNorm`] packed as `[dx (all of x), dw, db]`.
struct LayerNormGrad {
    eps: f32,
}

impl candle_core::CustomOp3 for LayerNormGrad {
    fn name(&self) -> &'static str {
        "avery-layer-norm-grad"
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
        let (x, w, g) = (
            contiguous_f32(s1, l1)?,
            contiguous_f32(s2, l2)?,
            contiguous_f32(s3, l3)?,
        );
        let dim = w.len();
        if dim == 0 || x.len() % dim != 0 || g.len() != x.len() {
            candle_core::bail!(
                "layer norm grad: input {:?}, grad {:?}, weight {dim}",
                l1.dims(),
                l3.dims()
            );
        }
        let n = x.len();
        let mut out = vec![0f32; n + 2 * dim];
        let (dx, rest) = out.split_at_mut(n);
        let (dw, db) = rest.split_at_mut(dim);
        let mut xhat = vec![0f32; dim];
        let mut gw = vec![0f32; dim];
        for ((row, grow), dxrow) in x
            .chunks_exact(dim)
            .zip(g.chunks_exact(dim))
            .zip(dx.chunks_exact_mut(dim))
        {
            let (mean, inv) = row_stats(row, self.eps);
            let (mut mean_gw, mut mean_gwx) = (0f32, 0f32);
            for i in 0..dim {
                xhat[i] = (row[i] - mean) * inv;
                gw[i] = grow[i] * w[i];
                mean_gw += gw[i];
                mean_gwx += gw[i] * xhat[i];
                dw[i] += grow[i] * xhat[i];
                db[i] += grow[i];
            }
            mean_gw /= dim as f32;
            mean_gwx /= dim as f32;
            for i in 0..dim {
                dxrow[i] = inv * (gw[i] - mean_gw - xhat[i] * mean_gwx);
            }
        }
        Ok((
            candle_core::CpuStorage::F32(out),
            candle_core::Shape::from(n + 2 * dim),
        ))
    }
}

/// `xs + row`, with `row` repeated over the leading dimensions of `xs` (its shape, less leading
/// ones, is a suffix of `xs`'s): biases and position embeddings. Its backward sums the gradient
/// with one matmul instead of candle's divmod-per-element broadcast reduction.
pub fn add_rows(xs: &Tensor, row: &Tensor) -> candle_core::Result<Tensor> {
    let row_dims: Vec<usize> = row.dims().iter().copied().skip_while(|&d| d == 1).collect();
    let fits = xs.dims().ends_with(&row_dims) && row.elem_count() > 0;
    if !fits || !fused_ok(xs) || !fused_ok(row) {
        return xs.broadcast_add(row);
    }
    xs.contiguous()?.apply_op2(&row.contiguous()?, AddRows)
}

struct AddRows;

impl candle_core::CustomOp2 for AddRows {
    fn name(&self) -> &'static str {
        "avery-add-rows"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (x, r) = (contiguous_f32(s1, l1)?, contiguous_f32(s2, l2)?);
        if r.is_empty() || x.len() % r.len() != 0 {
            candle_core::bail!("add_rows: {:?} + {:?}", l1.dims(), l2.dims());
        }
        let mut out = x.to_vec();
        for o in out.chunks_exact_mut(r.len()) {
            o.iter_mut().zip(r).for_each(|(o, &v)| *o += v);
        }
        Ok((candle_core::CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        xs: &Tensor,
        row: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let k = row.elem_count();
        let m = xs.elem_count() / k;
        let ones = Tensor::ones((1, m), DType::F32, grad.device())?;
        let drow = ones
            .matmul(&grad.contiguous()?.reshape((m, k))?)?
            .reshape(row.shape())?;
        Ok((Some(grad.clone()), Some(drow)))
    }
}

/// Layer normalisation over the channel dimension of a `[B, C, H, W]` tensor (SAM's `LayerNorm2d`).
#[derive(Debug, Clone)]
pub struct LayerNorm2d {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm2d {
    /// Loads (or creates) `weight` and `bias` of size `channels`.
    pub fn new(channels: usize, eps: f64, vb: VarBuilder) -> candle_core::Result<Self> {
        let weight = vb.get_with_hints(channels, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(channels, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias, eps })
    }
}

impl LayerNorm2d {
    /// The same normalisation on a `[B, H, W, C]` tensor: the fused row-wise norm, no transposes.
    pub fn forward_channels_last(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        LayerNorm {
            weight: self.weight.clone(),
            bias: self.bias.clone(),
            eps: self.eps,
        }
        .forward(xs)
    }
}

impl Module for LayerNorm2d {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        // Channels last, then the fused row-wise norm.
        let last = xs.permute((0, 2, 3, 1))?;
        let ln = LayerNorm {
            weight: self.weight.clone(),
            bias: self.bias.clone(),
            eps: self.eps,
        };
        ln.forward(&last)?.permute((0, 3, 1, 2))?.contiguous()
    }
}

/// Numerically stable softmax over the last dimension, with a backward pass.
///
/// One fused pass forward and `y * (g - sum(g * y))` backward: the composed softmax's backward
/// is ten times slower and dominated training time.
pub fn softmax_last(xs: &Tensor) -> candle_core::Result<Tensor> {
    if !fused_ok(xs) {
        return candle_nn::ops::softmax(xs, D::Minus1);
    }
    xs.contiguous()?.apply_op1(SoftmaxLast)
}

struct SoftmaxLast;

impl candle_core::CustomOp1 for SoftmaxLast {
    fn name(&self) -> &'static str {
        "avery-softmax-last"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let src = storage.as_slice::<f32>()?;
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("softmax input must be contiguous".into()))?;
        let src = &src[start..end];
        let dim = *layout.dims().last().unwrap_or(&1);
        // In passes (each row's shift by its max, every exponential at once, then each row's sum
        // in order and its scaling): the arithmetic of one pass per row, bit for bit.
        let mut dst = Vec::with_capacity(src.len());
        for row in src.chunks_exact(dim) {
            let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            dst.extend(row.iter().map(|&v| v - max));
        }
        exp_in_place(&mut dst);
        for out in dst.chunks_exact_mut(dim) {
            let mut sum = 0f32;
            for &o in out.iter() {
                sum += o;
            }
            let inv = 1.0 / sum;
            out.iter_mut().for_each(|o| *o *= inv);
        }
        Ok((candle_core::CpuStorage::F32(dst), layout.shape().clone()))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let dot = (grad_res * res)?.sum_keepdim(D::Minus1)?;
        Ok(Some((res * grad_res.broadcast_sub(&dot)?)?))
    }
}

/// Exact (erf) GELU, as SAM uses, with a fused backward.
///
/// candle's `gelu_erf` calls libm's `erf` forward and again backward; this uses an erf within
/// 1.5e-7 (Abramowitz & Stegun 7.1.26) and one pass each way. When `xs` takes part in a
/// backward pass, the forward keeps each element's erf for it, so the backward computes only the
/// density: the same numbers as [`gelu_recomputing`] bit for bit, one `exp` fewer per element.
pub fn gelu(xs: &Tensor) -> candle_core::Result<Tensor> {
    if !fused_ok(xs) {
        return xs.gelu_erf();
    }
    let kept = if xs.track_op() {
        Some(std::sync::Arc::new(std::sync::OnceLock::new()))
    } else {
        None
    };
    xs.contiguous()?.apply_op1(Gelu { kept })
}

/// [`gelu`] whose backward computes every element's erf again instead of keeping the
/// forward's (the reference the kept one is checked and timed against).
pub fn gelu_recomputing(xs: &Tensor) -> candle_core::Result<Tensor> {
    if !fused_ok(xs) {
        return xs.gelu_erf();
    }
    xs.contiguous()?.apply_op1(Gelu { kept: None })
}

/// The erf, as [`erf_over_sqrt2`] computes it for one value (the tests' reference).
#[cfg(test)]
fn erf(x: f32) -> f32 {
    let z = x.abs();
    let t = 1.0 / (1.0 + ERF_P * z);
    let poly = t * (ERF_A[0] + t * (ERF_A[1] + t * (ERF_A[2] + t * (ERF_A[3] + t * ERF_A[4]))));
    let y = 1.0 - poly * (-z * z).exp();
    y.copysign(x)
}

const ERF_P: f32 = 0.327_591_1;
const ERF_A: [f32; 5] = [
    0.254_829_6,
    -0.284_496_74,
    1.421_413_7,
    -1.453_152_1,
    1.061_405_4,
];
const INV_SQRT_2PI: f32 = 0.398_942_3;

/// libm's `exp` of every element, in place, eight lanes at a time where the lanes give libm's
/// bits ([`avery_expf`]): the step of the GELU's and the softmax's arithmetic the compiler cannot
/// vectorise itself, so it runs alone between vectorisable passes.
fn exp_in_place(xs: &mut [f32]) {
    avery_expf::exp_in_place(xs);
}

/// `erf(v / sqrt 2)` of every element (A&S 7.1.26, within 1.5e-7) in passes the compiler can
/// vectorise around libm's `exp`: the exponent, its exponential, then the polynomial combined
/// with it. The same operations on each element in the same order as one pass would do them,
/// so the same bits; the buffers are written as they are made (no zero fill).
fn erf_over_sqrt2(x: &[f32]) -> Vec<f32> {
    let z = |v: f32| (v * std::f32::consts::FRAC_1_SQRT_2).abs();
    let mut exponential: Vec<f32> = x.iter().map(|&v| -z(v) * z(v)).collect();
    exp_in_place(&mut exponential);
    x.iter()
        .zip(&exponential)
        .map(|(&v, &e)| {
            let t = 1.0 / (1.0 + ERF_P * z(v));
            let poly =
                t * (ERF_A[0] + t * (ERF_A[1] + t * (ERF_A[2] + t * (ERF_A[3] + t * ERF_A[4]))));
            (1.0 - poly * e).copysign(v * std::f32::consts::FRAC_1_SQRT_2)
        })
        .collect()
}

/// The erf of each element over sqrt(2), as the forward computed them.
type KeptErf = std::sync::Arc<std::sync::OnceLock<Vec<f32>>>;

struct Gelu {
    /// Where the forward leaves each element's erf for the backward (`None`: not kept).
    kept: Option<KeptErf>,
}

impl candle_core::CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "avery-gelu"
    }

    fn cpu_fwd(
        &self,
        storage: &candle_core::CpuStorage,
        layout: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let x = contiguous_f32(storage, layout)?;
        let e = erf_over_sqrt2(x);
        let out = x
            .iter()
            .zip(&e)
            .map(|(&v, &e)| 0.5 * v * (1.0 + e))
            .collect();
        if let Some(kept) = &self.kept {
            // A second forward of the same op (never made by `gelu`) would find it set: its
            // input, and so its erf, is the same.
            let _ = kept.set(e);
        }
        Ok((candle_core::CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let op = GeluGrad {
            erf: self.kept.clone(),
        };
        Ok(Some(
            arg.contiguous()?
                .apply_op2_no_bwd(&grad.contiguous()?, &op)?,
        ))
    }
}

/// `grad * d gelu(x) / dx = grad * (Φ(x) + x φ(x))`, with `Φ` from the forward's erf when kept.
struct GeluGrad {
    erf: Option<KeptErf>,
}

impl candle_core::CustomOp2 for GeluGrad {
    fn name(&self) -> &'static str {
        "avery-gelu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (x, g) = (contiguous_f32(s1, l1)?, contiguous_f32(s2, l2)?);
        if x.len() != g.len() {
            candle_core::bail!("gelu grad: {:?} against {:?}", l1.dims(), l2.dims());
        }
        let recomputed;
        let e = match self.erf.as_ref().and_then(|k| k.get()) {
            Some(e) if e.len() == x.len() => e,
            _ => {
                recomputed = erf_over_sqrt2(x);
                &recomputed
            }
        };
        // The density's exponential, in passes as in `erf_over_sqrt2`.
        let mut out: Vec<f32> = x.iter().map(|&v| -0.5 * v * v).collect();
        exp_in_place(&mut out);
        for (((o, &v), &e), &g) in out.iter_mut().zip(x).zip(e).zip(g) {
            let cdf = 0.5 * (1.0 + e);
            let pdf = INV_SQRT_2PI * *o;
            *o = g * (cdf + v * pdf);
        }
        Ok((candle_core::CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// CLIP's `quick_gelu`: `x * sigmoid(1.702 x)`.
pub fn quick_gelu(xs: &Tensor) -> candle_core::Result<Tensor> {
    xs * candle_nn::ops::sigmoid(&(xs * 1.702)?)?
}

/// A linear layer with weight `[out, in]` and optional bias, initialised like PyTorch's.
pub fn linear(
    in_dim: usize,
    out_dim: usize,
    bias: bool,
    vb: VarBuilder,
) -> candle_core::Result<candle_nn::Linear> {
    if bias {
        candle_nn::linear(in_dim, out_dim, vb)
    } else {
        candle_nn::linear_no_bias(in_dim, out_dim, vb)
    }
}

/// Applies a linear layer to a tensor of any rank (the last dimension is the feature axis).
pub fn apply_linear(layer: &candle_nn::Linear, xs: &Tensor) -> candle_core::Result<Tensor> {
    let dims = xs.dims().to_vec();
    let last = *dims.last().unwrap_or(&1);
    let flat = xs.reshape(((), last))?;
    let mut out = flat.matmul(&layer.weight().t()?)?;
    if let Some(bias) = layer.bias() {
        out = add_rows(&out, bias)?;
    }
    let mut out_dims = dims;
    if let Some(l) = out_dims.last_mut() {
        *l = out.dim(1)?;
    }
    out.reshape(out_dims)
}

/// Two-layer MLP with GELU (SAM's `MLPBlock`: `lin1`, `lin2`).
#[derive(Debug, Clone)]
pub struct MlpBlock {
    lin1: candle_nn::Linear,
    lin2: candle_nn::Linear,
}

impl MlpBlock {
    /// `dim -> hidden -> dim`.
    pub fn new(dim: usize, hidden: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            lin1: linear(dim, hidden, true, vb.pp("lin1"))?,
            lin2: linear(hidden, dim, true, vb.pp("lin2"))?,
        })
    }
}

impl Module for MlpBlock {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let h = gelu(&apply_linear(&self.lin1, xs)?)?;
        apply_linear(&self.lin2, &h)
    }
}

/// SAM's `MLP` with `num_layers` linear layers named `layers.{i}` and ReLU between them.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<candle_nn::Linear>,
    sigmoid_output: bool,
}

impl Mlp {
    /// `input -> hidden x (num_layers - 1) -> output`.
    pub fn new(
        input: usize,
        hidden: usize,
        output: usize,
        num_layers: usize,
        sigmoid_output: bool,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let mut layers = Vec::with_capacity(num_layers);
        for i in 0..num_layers {
            let inp = if i == 0 { input } else { hidden };
            let out = if i + 1 == num_layers { output } else { hidden };
            layers.push(linear(inp, out, true, vb.pp("layers").pp(i))?);
        }
        Ok(Self {
            layers,
            sigmoid_output,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = xs.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = apply_linear(layer, &h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        if self.sigmoid_output {
            candle_nn::ops::sigmoid(&h)
        } else {
            Ok(h)
        }
    }
}

/// Matrix `[out, in]` of 1-D linear interpolation weights (PyTorch `align_corners=False`).
pub fn interpolation_matrix(
    input: usize,
    output: usize,
    device: &Device,
) -> candle_core::Result<Tensor> {
    let mut m = vec![0f32; output * input];
    let scale = input as f32 / output as f32;
    for o in 0..output {
        let src = ((o as f32 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(input - 1);
        let i1 = (i0 + 1).min(input - 1);
        let frac = src - i0 as f32;
        m[o * input + i0] += 1.0 - frac;
        m[o * input + i1] += frac;
    }
    Tensor::from_vec(m, (output, input), device)
}

/// Bilinear resize of `[B, C, H, W]` to `(out_h, out_w)` as two matmuls, so it is differentiable
/// (candle's `upsample_bilinear2d` has no backward pass).
pub fn resize_bilinear(xs: &Tensor, out_h: usize, out_w: usize) -> candle_core::Result<Tensor> {
    let (b, c, h, w) = xs.dims4()?;
    if (h, w) == (out_h, out_w) {
        return Ok(xs.clone());
    }
    let dev = xs.device();
    let ah = interpolation_matrix(h, out_h, dev)?.to_dtype(xs.dtype())?;
    let aw = interpolation_matrix(w, out_w, dev)?.to_dtype(xs.dtype())?;
    // rows: [B*C, H, W] -> [B*C, out_h, W]
    let flat = xs.reshape((b * c, h, w))?;
    let rows = ah.broadcast_left(b * c)?.matmul(&flat)?;
    let cols = rows.matmul(&aw.t()?.broadcast_left(b * c)?)?;
    cols.reshape((b, c, out_h, out_w))
}

/// A `Randn` initialiser with the standard deviation ViTs use for embeddings.
pub const EMBED_INIT: Init = Init::Randn {
    mean: 0.0,
    stdev: 0.02,
};

/// Additive attention bias (`0` keep, large negative drop) from a `[B, L]` 0/1 key mask.
pub fn key_padding_bias(mask: &Tensor) -> candle_core::Result<Tensor> {
    let (b, l) = mask.dims2()?;
    let m = mask.to_dtype(DType::F32)?;
    ((m - 1.0)? * 1e9)?.reshape((b, 1, 1, l))
}

/// A patch embedding: a conv whose kernel equals its stride, computed as unfold + matmul.
/// Same weights (`weight [C, 3, p, p]`, optional `bias [C]`) and same result as the conv, but its
/// backward pass is a matmul (candle's strided-conv backward is very slow on CPU).
#[derive(Debug, Clone)]
pub struct PatchEmbed {
    weight: Tensor,
    bias: Option<Tensor>,
    patch: usize,
}

impl PatchEmbed {
    /// `in_ch -> out_ch` over `patch x patch` patches; `bias` as in the checkpoint.
    pub fn new(
        in_ch: usize,
        out_ch: usize,
        patch: usize,
        bias: bool,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let fan_in = (in_ch * patch * patch) as f64;
        let bound = 1.0 / fan_in.sqrt();
        let weight = vb.get_with_hints(
            (out_ch, in_ch, patch, patch),
            "weight",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let bias = if bias {
            Some(vb.get_with_hints(
                out_ch,
                "bias",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?)
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            patch,
        })
    }

    /// `[B, C_in, H, W]` -> `[B, H/p, W/p, C_out]` (channels last).
    pub fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let (b, c, h, w) = xs.dims4()?;
        let p = self.patch;
        let (gh, gw) = (h / p, w / p);
        let out = self.weight.dim(0)?;
        let patches = xs
            .reshape((b, c, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b * gh * gw, c * p * p))?;
        let w = self.weight.reshape((out, c * p * p))?;
        let mut y = patches.matmul(&w.t()?)?;
        if let Some(bias) = &self.bias {
            y = add_rows(&y, bias)?;
        }
        y.reshape((b, gh, gw, out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    #[test]
    fn fused_softmax_matches_the_composed_one_forward_and_backward() {
        let dev = Device::Cpu;
        let x = candle_core::Var::randn(0f32, 3f32, (3, 5, 7), &dev).unwrap();
        let w = Tensor::randn(0f32, 1f32, (3, 5, 7), &dev).unwrap();
        let ours = softmax_last(x.as_tensor()).unwrap();
        let reference = candle_nn::ops::softmax(x.as_tensor(), D::Minus1).unwrap();
        assert!(max_diff(&ours, &reference) < 1e-6);
        let g1 = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (reference * &w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(
            max_diff(
                g1.get(x.as_tensor()).unwrap(),
                g2.get(x.as_tensor()).unwrap()
            ) < 1e-5
        );
    }

    #[test]
    fn fused_layer_norm_matches_the_composed_one_forward_and_backward() {
        let dev = Device::Cpu;
        let x = candle_core::Var::randn(0.5f32, 2f32, (3, 4, 7), &dev).unwrap();
        let w = candle_core::Var::randn(1f32, 0.5f32, 7, &dev).unwrap();
        let b = candle_core::Var::randn(0f32, 0.5f32, 7, &dev).unwrap();
        let probe = Tensor::randn(0f32, 1f32, (3, 4, 7), &dev).unwrap();
        let ln = LayerNorm {
            weight: w.as_tensor().clone(),
            bias: b.as_tensor().clone(),
            eps: 1e-5,
        };
        let ours = ln.forward(x.as_tensor()).unwrap();
        let reference =
            layer_norm_composed(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-5).unwrap();
        assert!(max_diff(&ours, &reference) < 1e-5);
        let g1 = (ours * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g2 = (reference * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for v in [x.as_tensor(), w.as_tensor(), b.as_tensor()] {
            assert!(max_diff(g1.get(v).unwrap(), g2.get(v).unwrap()) < 1e-4);
        }
    }

    #[test]
    fn add_rows_matches_broadcast_add_forward_and_backward() {
        let dev = Device::Cpu;
        let x = candle_core::Var::randn(0f32, 1f32, (2, 3, 4, 5), &dev).unwrap();
        let probe = Tensor::randn(0f32, 1f32, (2, 3, 4, 5), &dev).unwrap();
        for shape in [vec![5], vec![4, 5], vec![1, 4, 5], vec![3, 4, 5]] {
            let r = candle_core::Var::randn(0f32, 1f32, shape.as_slice(), &dev).unwrap();
            let ours = add_rows(x.as_tensor(), r.as_tensor()).unwrap();
            let reference = x.as_tensor().broadcast_add(r.as_tensor()).unwrap();
            assert!(max_diff(&ours, &reference) < 1e-6);
            let g1 = (ours * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let g2 = (reference * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for v in [x.as_tensor(), r.as_tensor()] {
                assert!(max_diff(g1.get(v).unwrap(), g2.get(v).unwrap()) < 1e-5);
            }
        }
        // Not a suffix: falls back to candle's broadcast.
        let col = Tensor::ones((2, 3, 4, 1), DType::F32, &dev).unwrap();
        assert_eq!(add_rows(x.as_tensor(), &col).unwrap().dims(), &[2, 3, 4, 5]);
    }

    #[test]
    fn fused_gelu_matches_candles_forward_and_backward() {
        let dev = Device::Cpu;
        let x = candle_core::Var::randn(0f32, 3f32, (4, 50), &dev).unwrap();
        let probe = Tensor::randn(0f32, 1f32, (4, 50), &dev).unwrap();
        let ours = gelu(x.as_tensor()).unwrap();
        let reference = x.as_tensor().gelu_erf().unwrap();
        assert!(max_diff(&ours, &reference) < 1e-5);
        let g1 = (ours * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g2 = (reference * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(
            max_diff(
                g1.get(x.as_tensor()).unwrap(),
                g2.get(x.as_tensor()).unwrap()
            ) < 1e-5
        );
    }

    /// The GELU and its gradient one element at a time, as the op computed them before it ran in
    /// passes: the passes must give these bits.
    fn gelu_reference(v: f32) -> f32 {
        0.5 * v * (1.0 + erf(v * std::f32::consts::FRAC_1_SQRT_2))
    }

    fn gelu_grad_reference(v: f32, g: f32) -> f32 {
        let cdf = 0.5 * (1.0 + erf(v * std::f32::consts::FRAC_1_SQRT_2));
        let pdf = INV_SQRT_2PI * (-0.5 * v * v).exp();
        g * (cdf + v * pdf)
    }

    #[test]
    fn gelu_in_passes_is_the_one_element_arithmetic_bit_for_bit() {
        let dev = Device::Cpu;
        let mut values: Vec<f32> = Tensor::randn(0f32, 3f32, 997, &dev)
            .unwrap()
            .to_vec1()
            .unwrap();
        values.extend([
            0.0, -0.0, 1e-30, -1e-30, 5.0, -5.0, 12.0, -12.0, 40.0, -40.0,
        ]);
        let n = values.len();
        let grads: Vec<f32> = Tensor::randn(0f32, 1f32, n, &dev)
            .unwrap()
            .to_vec1()
            .unwrap();
        let x = candle_core::Var::from_vec(values.clone(), n, &dev).unwrap();
        for kept in [true, false] {
            let y = if kept {
                gelu(x.as_tensor())
            } else {
                gelu_recomputing(x.as_tensor())
            }
            .unwrap();
            let got: Vec<f32> = y.to_vec1().unwrap();
            for (i, (&v, &y)) in values.iter().zip(&got).enumerate() {
                assert_eq!(y.to_bits(), gelu_reference(v).to_bits(), "gelu({v}) at {i}");
            }
            let probe = Tensor::from_vec(grads.clone(), n, &dev).unwrap();
            let dx: Vec<f32> = (y * probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap()
                .get(x.as_tensor())
                .unwrap()
                .to_vec1()
                .unwrap();
            for (i, ((&v, &g), &d)) in values.iter().zip(&grads).zip(&dx).enumerate() {
                assert_eq!(
                    d.to_bits(),
                    gelu_grad_reference(v, g).to_bits(),
                    "gelu'({v}) x {g} at {i}, erf kept: {kept}"
                );
            }
        }
    }

    #[test]
    fn gelu_with_the_erf_kept_is_the_recomputing_one_bit_for_bit() {
        let dev = Device::Cpu;
        let x = candle_core::Var::randn(0f32, 3f32, (6, 70), &dev).unwrap();
        let probe = Tensor::randn(0f32, 1f32, (6, 70), &dev).unwrap();
        let bits = |t: &Tensor| {
            t.flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        };
        let (kept, recomputed) = (
            gelu(x.as_tensor()).unwrap(),
            gelu_recomputing(x.as_tensor()).unwrap(),
        );
        assert_eq!(bits(&kept), bits(&recomputed));
        // Through a transposed view, and twice over the same graph (the kept erf is read, not taken).
        let loss = |y: &Tensor| {
            (y.t().unwrap() * probe.t().unwrap())
                .unwrap()
                .sum_all()
                .unwrap()
        };
        let (lk, lr) = (loss(&kept), loss(&recomputed));
        for _ in 0..2 {
            let (gk, gr) = (lk.backward().unwrap(), lr.backward().unwrap());
            assert_eq!(
                bits(gk.get(x.as_tensor()).unwrap()),
                bits(gr.get(x.as_tensor()).unwrap())
            );
        }
        // Without gradients the erf is not kept; the value is the same.
        let plain = Tensor::randn(0f32, 3f32, (3, 9), &dev).unwrap();
        assert_eq!(
            bits(&gelu(&plain).unwrap()),
            bits(&gelu_recomputing(&plain).unwrap())
        );
    }

    #[test]
    fn patch_embed_equals_the_strided_conv() {
        let dev = Device::Cpu;
        let vb = VarBuilder::from_varmap(&candle_nn::VarMap::new(), DType::F32, &dev);
        let pe = PatchEmbed::new(3, 6, 4, true, vb.pp("p")).unwrap();
        let x = Tensor::randn(0f32, 1f32, (2, 3, 8, 12), &dev).unwrap();
        let conv = candle_nn::Conv2d::new(
            pe.weight.clone(),
            pe.bias.clone(),
            candle_nn::Conv2dConfig {
                stride: 4,
                ..Default::default()
            },
        );
        let want = conv.forward(&x).unwrap().permute((0, 2, 3, 1)).unwrap();
        assert!(max_diff(&pe.forward(&x).unwrap(), &want) < 1e-5);
    }

    #[test]
    fn bilinear_resize_keeps_constants_and_matches_align_corners_false() {
        let dev = Device::Cpu;
        let c = Tensor::ones((1, 2, 4, 4), DType::F32, &dev).unwrap();
        let r = resize_bilinear(&c, 8, 6).unwrap();
        assert_eq!(r.dims(), &[1, 2, 8, 6]);
        assert!(max_diff(&r, &Tensor::ones((1, 2, 8, 6), DType::F32, &dev).unwrap()) < 1e-6);
        // 2 -> 4 with align_corners=False: [a, b] -> [a, 0.75a + 0.25b, 0.25a + 0.75b, b].
        let m = interpolation_matrix(2, 4, &dev)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(
            m,
            vec![
                vec![1.0, 0.0],
                vec![0.75, 0.25],
                vec![0.25, 0.75],
                vec![0.0, 1.0]
            ]
        );
    }
}
