//! Small differentiable layers shared by every part of the model.
//!
//! candle's fused `layer_norm`, `softmax_last_dim` and SAM's CPU rel-pos op have no backward
//! pass, so every layer the project trains is built from these composed ops instead.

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
        let mean = xs.mean_keepdim(D::Minus1)?;
        let centred = xs.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centred.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        normed.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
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

impl Module for LayerNorm2d {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let c = self.weight.dim(0)?;
        let mean = xs.mean_keepdim(1)?;
        let centred = xs.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(1)?;
        let normed = centred.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        normed
            .broadcast_mul(&self.weight.reshape((1, c, 1, 1))?)?
            .broadcast_add(&self.bias.reshape((1, c, 1, 1))?)
    }
}

/// Numerically stable softmax over the last dimension, with a backward pass.
pub fn softmax_last(xs: &Tensor) -> candle_core::Result<Tensor> {
    candle_nn::ops::softmax(xs, D::Minus1)
}

/// CLIP's `quick_gelu`: `x * sigmoid(1.702 x)`.
pub fn quick_gelu(xs: &Tensor) -> candle_core::Result<Tensor> {
    xs * candle_nn::ops::sigmoid(&(xs * 1.702)?)?
}

/// A linear layer with weight `[out, in]` and optional bias, initialised like PyTorch's.
pub fn linear(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> candle_core::Result<candle_nn::Linear> {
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
    let out = layer.forward(&flat)?;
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
        let h = apply_linear(&self.lin1, xs)?.gelu_erf()?;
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
        Ok(Self { layers, sigmoid_output })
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
pub fn interpolation_matrix(input: usize, output: usize, device: &Device) -> candle_core::Result<Tensor> {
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
pub const EMBED_INIT: Init = Init::Randn { mean: 0.0, stdev: 0.02 };

/// Additive attention bias (`0` keep, large negative drop) from a `[B, L]` 0/1 key mask.
pub fn key_padding_bias(mask: &Tensor) -> candle_core::Result<Tensor> {
    let (b, l) = mask.dims2()?;
    let m = mask.to_dtype(DType::F32)?;
    ((m - 1.0)? * 1e9)?.reshape((b, 1, 1, l))
}
