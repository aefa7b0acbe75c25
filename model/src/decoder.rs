//! SAM-style mask decoder: the image embedding and the `<SEG>` embedding (a sparse prompt) to
//! mask logits at the input resolution.
//!
//! Names follow the official checkpoints (`prompt_encoder.pe_layer.positional_encoding_gaussian_matrix`,
//! `prompt_encoder.no_mask_embed`, `mask_decoder.{iou_token,mask_tokens,transformer.layers.{i}.*,
//! transformer.final_attn_token_to_image,transformer.norm_final_attn,output_upscaling.{0,1,3},
//! output_hypernetworks_mlps.{i},iou_prediction_head}`). Unlike candle-transformers' SAM decoder,
//! every op here has a backward pass, so it trains.

use candle_core::{IndexOp, Module, Tensor};
use candle_nn::VarBuilder;

use crate::attention::Attention;
use crate::config::MaskDecoderConfig;
use crate::conv::{Conv2d, ConvGeometry};
use crate::nn::{self, LayerNorm, LayerNorm2d, Mlp};

#[derive(Debug, Clone)]
struct TwoWayBlock {
    self_attn: Attention,
    norm1: LayerNorm,
    cross_attn_token_to_image: Attention,
    norm2: LayerNorm,
    lin1: candle_nn::Linear,
    lin2: candle_nn::Linear,
    norm3: LayerNorm,
    norm4: LayerNorm,
    cross_attn_image_to_token: Attention,
    skip_first_layer_pe: bool,
}

impl TwoWayBlock {
    fn new(
        dim: usize,
        cfg: &MaskDecoderConfig,
        skip_first_layer_pe: bool,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let h = cfg.num_heads;
        Ok(Self {
            self_attn: Attention::new(dim, dim, h, vb.pp("self_attn"))?,
            norm1: LayerNorm::new(dim, 1e-5, vb.pp("norm1"))?,
            cross_attn_token_to_image: Attention::new(
                dim,
                dim / 2,
                h,
                vb.pp("cross_attn_token_to_image"),
            )?,
            norm2: LayerNorm::new(dim, 1e-5, vb.pp("norm2"))?,
            lin1: nn::linear(dim, cfg.mlp_dim, true, vb.pp("mlp").pp("lin1"))?,
            lin2: nn::linear(cfg.mlp_dim, dim, true, vb.pp("mlp").pp("lin2"))?,
            norm3: LayerNorm::new(dim, 1e-5, vb.pp("norm3"))?,
            norm4: LayerNorm::new(dim, 1e-5, vb.pp("norm4"))?,
            cross_attn_image_to_token: Attention::new(
                dim,
                dim / 2,
                h,
                vb.pp("cross_attn_image_to_token"),
            )?,
            skip_first_layer_pe,
        })
    }

    fn forward(
        &self,
        queries: &Tensor,
        keys: &Tensor,
        query_pe: &Tensor,
        key_pe: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let queries = if self.skip_first_layer_pe {
            self.self_attn.forward(queries, queries, queries, None)?
        } else {
            let q = (queries + query_pe)?;
            (queries + self.self_attn.forward(&q, &q, queries, None)?)?
        };
        let queries = self.norm1.forward(&queries)?;
        let q = (&queries + query_pe)?;
        let k = (keys + key_pe)?;
        let queries = (&queries + self.cross_attn_token_to_image.forward(&q, &k, keys, None)?)?;
        let queries = self.norm2.forward(&queries)?;
        let mlp = nn::apply_linear(&self.lin2, &nn::apply_linear(&self.lin1, &queries)?.relu()?)?;
        let queries = self.norm3.forward(&(queries + mlp)?)?;
        let q = (&queries + query_pe)?;
        let keys = (keys
            + self
                .cross_attn_image_to_token
                .forward(&k, &q, &queries, None)?)?;
        let keys = self.norm4.forward(&keys)?;
        Ok((queries, keys))
    }
}

/// A transposed convolution whose kernel equals its stride (SAM's 2x2 at stride 2): each input
/// pixel alone makes a 2x2 block of output pixels, so it is one matmul over pixels, channels last.
/// The checkpoint's names, shapes (`weight [in, out, 2, 2]`, `bias [out]`) and initialisation
/// are candle's `conv_transpose2d`'s.
#[derive(Debug, Clone)]
pub struct PixelUpscale {
    weight: Tensor,
    bias: Tensor,
}

impl PixelUpscale {
    /// `in_ch -> out_ch`, each input pixel to a 2x2 block.
    pub fn new(in_ch: usize, out_ch: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let bound = 1.0 / (out_ch as f64).sqrt() / 2.0;
        let init = candle_nn::Init::Uniform {
            lo: -bound,
            up: bound,
        };
        Ok(Self {
            weight: vb.get_with_hints((in_ch, out_ch, 2, 2), "weight", init)?,
            bias: vb.get_with_hints(out_ch, "bias", init)?,
        })
    }

    /// candle's layer with the same tensors (the reference in tests and benchmarks).
    pub fn to_candle(&self) -> candle_nn::ConvTranspose2d {
        candle_nn::ConvTranspose2d::new(
            self.weight.clone(),
            Some(self.bias.clone()),
            candle_nn::ConvTranspose2dConfig {
                stride: 2,
                ..Default::default()
            },
        )
    }

    /// `pixels: [N, in]` to `[N * 4, out]`: each pixel's 2x2 block, row-major.
    pub fn forward(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let (in_ch, out_ch, _, _) = self.weight.dims4()?;
        let kernel = self
            .weight
            .permute((0, 2, 3, 1))?
            .reshape((in_ch, 4 * out_ch))?;
        let n = pixels.dim(0)?;
        pixels
            .matmul(&kernel)?
            .reshape((n * 4, out_ch))?
            .broadcast_add(&self.bias)
    }
}

/// Prompt-independent mask features of a frame (`MaskDecoderConfig::frame_channels`): an MLP from
/// each token of the image embedding to its 4x4 block of output pixels.
#[derive(Debug, Clone)]
struct FrameFeatures {
    fc1: candle_nn::Linear,
    fc2: candle_nn::Linear,
    channels: usize,
}

impl FrameFeatures {
    fn new(dim: usize, channels: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            fc1: nn::linear(dim, 2 * dim, true, vb.pp("fc1"))?,
            fc2: nn::linear(2 * dim, 16 * channels, true, vb.pp("fc2"))?,
            channels,
        })
    }

    /// `[S, dim, h, w]` to `[S, 16hw, channels]`, pixels in the upscaling's order (y, x, then the
    /// 2x2 blocks of the two upscalings).
    fn forward(&self, embedding: &Tensor) -> candle_core::Result<Tensor> {
        let (s, c, h, w) = embedding.dims4()?;
        let tokens = embedding.permute((0, 2, 3, 1))?.reshape((s * h * w, c))?;
        let hidden = nn::gelu(&nn::apply_linear(&self.fc1, &tokens)?)?;
        nn::apply_linear(&self.fc2, &hidden)?.reshape((s, h * w * 16, self.channels))
    }
}

/// Each prompt's combination of its frame's features: `features: [S, N, D]`, `weights: [R, D]`,
/// `frame_of: [R]` to `[R, N]`. Every frame against every prompt is one matmul (frames and prompts
/// per batch are few), then each prompt's own frame is picked out.
fn pick_frame_masks(
    features: &Tensor,
    weights: &Tensor,
    frame_of: &Tensor,
) -> candle_core::Result<Tensor> {
    let (s, n, d) = features.dims3()?;
    let r = weights.dim(0)?;
    let all = features.reshape((s * n, d))?.matmul(&weights.t()?)?; // [S*N, R]
    let all = all
        .reshape((s, n, r))?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((s * r, n))?;
    let rows: Vec<u32> = frame_of
        .to_vec1::<u32>()?
        .iter()
        .enumerate()
        .map(|(i, &f)| f * r as u32 + i as u32)
        .collect();
    all.index_select(&Tensor::new(rows.as_slice(), features.device())?, 0)
}

/// `[B, 16hw, C]` rows in the upscaling's order (y, x, i1, j1, i2, j2) to the `[B, 4h, 4w, C]`
/// image they draw (row `4y + 2i1 + i2`, column `4x + 2j1 + j2`).
fn to_image_order(rows: &Tensor, h: usize, w: usize) -> candle_core::Result<Tensor> {
    let (b, _, c) = rows.dims3()?;
    rows.reshape((b * h, w, 2, 2, 2, 2 * c))?
        .permute((0, 2, 4, 1, 3, 5))?
        .contiguous()?
        .reshape((b, 4 * h, 4 * w, c))
}

/// The inverse of [`to_image_order`].
#[cfg(test)]
fn from_image_order(image: &Tensor, h: usize, w: usize) -> candle_core::Result<Tensor> {
    let (b, _, _, c) = image.dims4()?;
    image
        .reshape((b * h, 2, 2, w, 2, 2 * c))?
        .permute((0, 3, 1, 4, 2, 5))?
        .contiguous()?
        .reshape((b, h * w * 16, c))
}

/// What the refining convolution adds to each mask: `up: [B, 16hw, C]` upscaled channels in the
/// upscaling's order, `mask_weights: [B, C]` each request's hypernetwork weights, to `[B, 4h, 4w]`
/// in image order.
///
/// The mask is a dot product of the refined channels with the request's weights, and the
/// convolution is linear, so the weights are folded into the kernel first: one `C -> k k`
/// product per pixel and a shifted sum of `k k` maps, instead of a `C -> C` convolution over
/// `k k C` gathered columns (16 times the work at avery-tiny's sizes). Equal to convolving the
/// channels and then taking the dot product, up to rounding (tested against that).
pub fn refine_masks(
    conv: &Conv2d,
    up: &Tensor,
    mask_weights: &Tensor,
    h: usize,
    w: usize,
) -> candle_core::Result<Tensor> {
    let (b, _, c) = up.dims3()?;
    let (out, in_ch, k, _) = conv.weight().dims4()?;
    if out != c || in_ch != c {
        candle_core::bail!("refining convolution {out}x{in_ch} over {c} upscaled channels");
    }
    let taps = k * k;
    let (uh, uw) = (4 * h, 4 * w);
    let geometry = ConvGeometry {
        kernel: k,
        stride: 1,
        padding: k / 2,
    };
    let kernel = conv.weight().reshape((out * in_ch, taps))?;
    let on_cpu = crate::nn::fused_ok(up);
    // Scattering a pixel's taps onto the pixels they read walks the kernel backwards, so the CPU
    // path reverses the taps first (an odd kernel: the reversed tap reads the mirrored offset).
    let kernel = match on_cpu {
        true => kernel.index_select(
            &Tensor::new(
                (0..taps as u32).rev().collect::<Vec<_>>().as_slice(),
                up.device(),
            )?,
            1,
        )?,
        false => kernel,
    };
    // [B, C_out] x [C_out, C_in k k]: each request's one-output kernel over the channels.
    let kernel = mask_weights
        .matmul(&kernel.reshape((out, in_ch * taps))?)?
        .reshape((b, in_ch, taps))?;
    let per_tap = to_image_order(&up.matmul(&kernel)?, h, w)?; // [B, 4h, 4w, k k]
    let sum = match on_cpu {
        true => crate::conv::scatter_taps(&per_tap, geometry, uh, uw)?.reshape((b, uh, uw))?,
        false => {
            let pad = k / 2;
            let padded = per_tap
                .pad_with_zeros(1, pad, pad)?
                .pad_with_zeros(2, pad, pad)?;
            let mut sum = Tensor::zeros((b, uh, uw, 1), up.dtype(), up.device())?;
            for dy in 0..k {
                for dx in 0..k {
                    // Output pixel (y, x) reads input pixel (y + dy - pad, x + dx - pad) at this tap.
                    sum = (sum
                        + padded.narrow(1, dy, uh)?.narrow(2, dx, uw)?.narrow(
                            3,
                            dy * k + dx,
                            1,
                        )?)?;
                }
            }
            sum.reshape((b, uh, uw))?
        }
    };
    match conv.bias() {
        // The bias adds (bias . weights) to every pixel, borders included.
        Some(bias) => sum.broadcast_add(
            &mask_weights
                .matmul(&bias.unsqueeze(1)?)?
                .reshape((b, 1, 1))?,
        ),
        None => Ok(sum),
    }
}

/// [`refine_masks`] the direct way: the `C -> C` convolution over the upscaled channels in image
/// order, then each request's dot product. The reference the fast path is tested and
/// benchmarked against (`avery bench train-ops`, `mask_refine`).
pub fn refine_masks_by_convolution(
    conv: &Conv2d,
    up: &Tensor,
    mask_weights: &Tensor,
    h: usize,
    w: usize,
) -> candle_core::Result<Tensor> {
    let (b, _, c) = up.dims3()?;
    let convolved = conv
        .forward_channels_last(&to_image_order(up, h, w)?)?
        .reshape((b, 16 * h * w, c))?;
    convolved
        .matmul(&mask_weights.unsqueeze(2)?)?
        .reshape((b, 4 * h, 4 * w))
}

/// The decoder, with the two prompt-encoder tensors it needs.
#[derive(Debug, Clone)]
pub struct MaskDecoder {
    gaussian: Tensor,
    no_mask_embed: Tensor,
    iou_token: Tensor,
    mask_tokens: Tensor,
    layers: Vec<TwoWayBlock>,
    final_attn_token_to_image: Attention,
    norm_final_attn: LayerNorm,
    upscale_conv1: PixelUpscale,
    upscale_norm: LayerNorm2d,
    upscale_conv2: PixelUpscale,
    hypernetworks: Vec<Mlp>,
    iou_prediction_head: Mlp,
    frame: Option<FrameFeatures>,
    /// `frame_select`: the `[1]` gate on the softmax-picked subject map.
    frame_gate: Option<Tensor>,
    /// `refine_kernel`: the residual convolution over the upscaled channels.
    refine: Option<Conv2d>,
    dim: usize,
}

impl MaskDecoder {
    /// `vb` is the checkpoint root (it holds `prompt_encoder.*` and `mask_decoder.*`);
    /// `dim` is the image embedding's channel count.
    pub fn new(cfg: &MaskDecoderConfig, dim: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let pe = vb.pp("prompt_encoder");
        let md = vb.pp("mask_decoder");
        let gaussian = pe.pp("pe_layer").get_with_hints(
            (2, dim / 2),
            "positional_encoding_gaussian_matrix",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 1.0,
            },
        )?;
        let no_mask_embed =
            pe.pp("no_mask_embed")
                .get_with_hints((1, dim), "weight", nn::EMBED_INIT)?;
        let iou_token = md
            .pp("iou_token")
            .get_with_hints((1, dim), "weight", nn::EMBED_INIT)?;
        let mask_tokens = md.pp("mask_tokens").get_with_hints(
            (cfg.num_mask_tokens, dim),
            "weight",
            nn::EMBED_INIT,
        )?;
        let tr = md.pp("transformer");
        let layers = (0..cfg.depth)
            .map(|i| TwoWayBlock::new(dim, cfg, i == 0, tr.pp("layers").pp(i)))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let (up1, up2) = cfg.upscale(dim);
        let hypernetworks = (0..cfg.num_mask_tokens)
            .map(|i| {
                Mlp::new(
                    dim,
                    dim,
                    up2 + cfg.frame_channels,
                    3,
                    false,
                    md.pp("output_hypernetworks_mlps").pp(i),
                )
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            gaussian,
            no_mask_embed,
            iou_token,
            mask_tokens,
            layers,
            final_attn_token_to_image: Attention::new(
                dim,
                dim / 2,
                cfg.num_heads,
                tr.pp("final_attn_token_to_image"),
            )?,
            norm_final_attn: LayerNorm::new(dim, 1e-5, tr.pp("norm_final_attn"))?,
            upscale_conv1: PixelUpscale::new(dim, up1, md.pp("output_upscaling").pp("0"))?,
            upscale_norm: LayerNorm2d::new(up1, 1e-6, md.pp("output_upscaling").pp("1"))?,
            upscale_conv2: PixelUpscale::new(up1, up2, md.pp("output_upscaling").pp("3"))?,
            hypernetworks,
            iou_prediction_head: Mlp::new(
                dim,
                dim,
                cfg.num_mask_tokens,
                3,
                false,
                md.pp("iou_prediction_head"),
            )?,
            frame_gate: match (cfg.frame_select, cfg.frame_channels) {
                (false, _) => None,
                (true, 0) => {
                    candle_core::bail!("frame_select needs frame_channels (one per subject)")
                }
                (true, _) => Some(md.pp("frame_select").get_with_hints(
                    1,
                    "gate",
                    candle_nn::Init::Const(0.0),
                )?),
            },
            frame: match cfg.frame_channels {
                0 => None,
                channels => Some(FrameFeatures::new(dim, channels, md.pp("frame_features"))?),
            },
            refine: match cfg.refine_kernel {
                0 => None,
                k => {
                    let (_, up2) = cfg.upscale(dim);
                    let geometry = ConvGeometry {
                        kernel: k,
                        stride: 1,
                        padding: k / 2,
                    };
                    // A zero kernel and bias: the decoder draws what it drew without the layer.
                    let zero = candle_nn::Init::Const(0.0);
                    Some(Conv2d::with_init(
                        up2,
                        up2,
                        geometry,
                        Some(zero),
                        zero,
                        md.pp("output_refine"),
                    )?)
                }
            },
            dim,
        })
    }

    /// Random-Fourier positional encoding of an `h x w` grid: `[1, dim, h, w]`.
    fn dense_pe(&self, h: usize, w: usize) -> candle_core::Result<Tensor> {
        let dev = self.gaussian.device();
        let mut coords = Vec::with_capacity(h * w * 2);
        for y in 0..h {
            for x in 0..w {
                coords.push(2.0 * (x as f32 + 0.5) / w as f32 - 1.0);
                coords.push(2.0 * (y as f32 + 0.5) / h as f32 - 1.0);
            }
        }
        let coords = Tensor::from_vec(coords, (h * w, 2), dev)?.to_dtype(self.gaussian.dtype())?;
        let proj = (coords.matmul(&self.gaussian)? * (2.0 * std::f64::consts::PI))?;
        let pe = Tensor::cat(&[&proj.sin()?, &proj.cos()?], 1)?; // [hw, dim]
        pe.t()?.reshape((1, self.dim, h, w))
    }

    /// `image_embedding: [B, dim, h, w]`, `seg: [B, dim]`. Returns mask logits `[B, out_h, out_w]`
    /// (the first mask token, as LISA uses) and the predicted IoU `[B]`.
    pub fn forward(
        &self,
        image_embedding: &Tensor,
        seg: &Tensor,
        out_h: usize,
        out_w: usize,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let rows = Tensor::arange(0u32, seg.dim(0)? as u32, seg.device())?;
        let frame = self.frame_features(image_embedding)?;
        self.forward_grouped(image_embedding, frame.as_ref(), seg, &rows, out_h, out_w)
    }

    /// The prompt-independent mask features of frames `[S, dim, h, w]`: `[S, 16hw, frame_channels]`
    /// (None without `frame_channels`).
    pub fn frame_features(&self, image_embedding: &Tensor) -> candle_core::Result<Option<Tensor>> {
        self.frame
            .as_ref()
            .map(|f| f.forward(image_embedding))
            .transpose()
    }

    /// [`MaskDecoder::forward`] for prompts about fewer frames: `image_embedding: [S, dim, h, w]`
    /// and its `frame_features` hold each frame once, and prompt `r` is about frame `frame_of[r]`
    /// (`seg: [R, dim]`, `frame_of: [R]` u32).
    pub fn forward_grouped(
        &self,
        image_embedding: &Tensor,
        frame_features: Option<&Tensor>,
        seg: &Tensor,
        frame_of: &Tensor,
        out_h: usize,
        out_w: usize,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        if frame_features.is_some() != self.frame.is_some() {
            candle_core::bail!(
                "frame features must be given exactly when the decoder has frame channels"
            );
        }
        let image_embedding = &image_embedding.index_select(frame_of, 0)?;
        let (b, c, h, w) = image_embedding.dims4()?;
        let n_mask = self.mask_tokens.dim(0)?;
        let output_tokens = Tensor::cat(&[&self.iou_token, &self.mask_tokens], 0)?;
        let output_tokens = output_tokens
            .unsqueeze(0)?
            .broadcast_as((b, 1 + n_mask, c))?
            .contiguous()?;
        let tokens = Tensor::cat(&[&output_tokens, &seg.unsqueeze(1)?], 1)?;
        let src = image_embedding.broadcast_add(&self.no_mask_embed.reshape((1, c, 1, 1))?)?;
        let pe = self.dense_pe(h, w)?;
        let keys0 = src.flatten_from(2)?.transpose(1, 2)?.contiguous()?; // [B, hw, c]
        let key_pe = pe
            .flatten_from(2)?
            .transpose(1, 2)?
            .broadcast_as((b, h * w, c))?
            .contiguous()?;
        let mut queries = tokens.clone();
        let mut keys = keys0;
        for layer in &self.layers {
            (queries, keys) = layer.forward(&queries, &keys, &tokens, &key_pe)?;
        }
        let q = (&queries + &tokens)?;
        let k = (&keys + &key_pe)?;
        let queries = (&queries
            + self
                .final_attn_token_to_image
                .forward(&q, &k, &keys, None)?)?;
        let queries = self.norm_final_attn.forward(&queries)?;
        let iou_out = queries.i((.., 0, ..))?;
        let mask_out = queries.i((.., 1, ..))?; // first mask token
                                                // Every upscaled pixel comes from one token alone (2x2 kernels at stride 2), so the
                                                // upscaling runs per token, channels last, and only the one-channel mask is rearranged.
        let up = self.upscale_conv1.forward(&keys.reshape((b * h * w, c))?)?;
        let up = nn::gelu(&self.upscale_norm.forward_channels_last(&up)?)?;
        let up = nn::gelu(&self.upscale_conv2.forward(&up)?)?; // [B*h*w*16, up2], (y, x, i1, j1, i2, j2)
        let c8 = up.dim(1)?;
        let hyper = self.hypernetworks[0].forward(&mask_out)?; // [B, up2 + frame_channels]
        let up = up.reshape((b, h * w * 16, c8))?;
        let mask_weights = hyper.narrow(1, 0, c8)?.contiguous()?;
        let refined = match &self.refine {
            Some(conv) => Some(refine_masks(conv, &up, &mask_weights, h, w)?),
            None => None,
        };
        let masks = up
            .matmul(&mask_weights.unsqueeze(2)?)?
            .reshape((b, h * w * 16))?;
        let masks = match frame_features {
            Some(features) => {
                let weights = hyper.narrow(1, c8, hyper.dim(1)? - c8)?.contiguous()?;
                let weights = match &self.frame_gate {
                    Some(gate) => {
                        candle_nn::ops::softmax_last_dim(&weights)?.broadcast_mul(gate)?
                    }
                    None => weights,
                };
                (masks + pick_frame_masks(features, &weights, frame_of)?)?
            }
            None => masks,
        };
        let masks = masks
            .reshape((b * h, w, 2, 2, 2, 2))?
            .permute((0, 2, 4, 1, 3, 5))?;
        let (uh, uw) = (4 * h, 4 * w);
        let masks = masks.reshape((b, 1, uh, uw))?;
        let masks = match refined {
            Some(refined) => (masks + refined.reshape((b, 1, uh, uw))?)?,
            None => masks,
        };
        let masks = nn::resize_bilinear(&masks, out_h, out_w)?.reshape((b, out_h, out_w))?;
        let iou = self.iou_prediction_head.forward(&iou_out)?.i((.., 0))?;
        Ok((masks, iou))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    #[test]
    fn pixel_upscale_is_candles_transposed_convolution() {
        let dev = Device::Cpu;
        let varmap = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let ours = PixelUpscale::new(6, 5, vb.pp("up")).unwrap();
        let reference = ours.to_candle();
        let (b, h, w) = (2, 3, 4);
        let x = Var::randn(0f32, 1f32, (b, 6, h, w), &dev).unwrap();
        let expected = reference.forward(x.as_tensor()).unwrap(); // [B, 5, 2h, 2w]
        let pixels = x
            .as_tensor()
            .permute((0, 2, 3, 1))
            .unwrap()
            .reshape((b * h * w, 6))
            .unwrap();
        let got = ours.forward(&pixels).unwrap(); // rows (b, y, x, i, j)
        let got = got
            .reshape((b, h, w, 2, 2, 5))
            .unwrap()
            .permute((0, 5, 1, 3, 2, 4))
            .unwrap()
            .reshape((b, 5, 2 * h, 2 * w))
            .unwrap();
        let diff: f32 = (got - expected)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(diff < 1e-5, "max diff {diff}");
    }

    /// A decoder small enough for unit tests: one block, width 16, upscaled to 8 then 4 channels.
    fn small_config(frame_channels: usize, frame_select: bool) -> MaskDecoderConfig {
        MaskDecoderConfig {
            depth: 1,
            num_heads: 2,
            mlp_dim: 16,
            num_mask_tokens: 1,
            upscale_channels: Some((8, 4)),
            frame_channels,
            frame_select,
            refine_kernel: 0,
        }
    }

    #[test]
    fn image_order_is_the_order_the_masks_are_drawn_in() {
        let dev = Device::Cpu;
        let (b, h, w, c) = (2, 3, 4, 5);
        let rows = Tensor::randn(0f32, 1f32, (b, h * w * 16, c), &dev).unwrap();
        let image = to_image_order(&rows, h, w).unwrap();
        assert_eq!(image.dims(), &[b, 4 * h, 4 * w, c]);
        let (y, x, i1, j1, i2, j2) = (2, 1, 1, 0, 0, 1);
        let row = ((y * w + x) * 4 + i1 * 2 + j1) * 4 + i2 * 2 + j2;
        let want: Vec<f32> = rows.i((1, row)).unwrap().to_vec1().unwrap();
        let got: Vec<f32> = image
            .i((1, 4 * y + 2 * i1 + i2, 4 * x + 2 * j1 + j2))
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(got, want);
        let back = from_image_order(&image, h, w).unwrap();
        let diff: f32 = (back - &rows)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert_eq!(diff, 0.0);
    }

    #[test]
    fn refined_masks_are_the_convolved_channels_dotted_with_the_weights() {
        let dev = Device::Cpu;
        let (b, h, w, c) = (3, 2, 3, 5);
        // f32 takes the one-pass scatter, f64 the composed shifts every device has.
        for (k, dtype) in [
            (1, DType::F32),
            (3, DType::F32),
            (5, DType::F32),
            (3, DType::F64),
        ] {
            let varmap = candle_nn::VarMap::new();
            let vb = VarBuilder::from_varmap(&varmap, dtype, &dev);
            let conv = Conv2d::new(
                c,
                c,
                ConvGeometry {
                    kernel: k,
                    stride: 1,
                    padding: k / 2,
                },
                true,
                vb.pp("refine"),
            )
            .unwrap();
            let up = Var::from_tensor(
                &Tensor::randn(0f32, 1f32, (b, h * w * 16, c), &dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap(),
            )
            .unwrap();
            let weights = Tensor::randn(0f32, 1f32, (b, c), &dev)
                .unwrap()
                .to_dtype(dtype)
                .unwrap();
            let ours = refine_masks(&conv, up.as_tensor(), &weights, h, w).unwrap();
            let reference =
                refine_masks_by_convolution(&conv, up.as_tensor(), &weights, h, w).unwrap();
            let gap = |x: &Tensor, y: &Tensor| -> f32 {
                (x - y)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .max(0)
                    .unwrap()
                    .to_dtype(DType::F32)
                    .unwrap()
                    .to_scalar()
                    .unwrap()
            };
            assert!(
                gap(&ours, &reference) < 1e-4,
                "k = {k}, {dtype:?}: {}",
                gap(&ours, &reference)
            );
            // The same gradients, for the kernel, the bias and the channels.
            let probe = Tensor::randn(0f32, 1f32, (b, 4 * h, 4 * w), &dev)
                .unwrap()
                .to_dtype(dtype)
                .unwrap();
            let g_ours = (&ours * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let g_ref = (&reference * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let mut wrt: Vec<Tensor> = varmap
                .all_vars()
                .iter()
                .map(|v| v.as_tensor().clone())
                .collect();
            wrt.push(up.as_tensor().clone());
            for t in &wrt {
                let (x, y) = (
                    g_ours.get(t).expect("a gradient"),
                    g_ref.get(t).expect("a gradient"),
                );
                assert!(
                    gap(x, y) < 1e-3,
                    "k = {k}, {dtype:?}: gradient gap {}",
                    gap(x, y)
                );
            }
        }
    }

    #[test]
    fn a_fresh_refining_convolution_changes_nothing_and_trains() {
        let dev = Device::Cpu;
        let varmap = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let plain = MaskDecoder::new(&small_config(0, false), 16, vb.clone()).unwrap();
        let refined = MaskDecoder::new(
            &MaskDecoderConfig {
                refine_kernel: 3,
                ..small_config(0, false)
            },
            16,
            vb,
        )
        .unwrap();
        let embedding = Tensor::randn(0f32, 1f32, (2, 16, 4, 5), &dev).unwrap();
        let seg = Tensor::randn(0f32, 1f32, (2, 16), &dev).unwrap();
        let (a, _) = plain.forward(&embedding, &seg, 16, 20).unwrap();
        let (b, _) = refined.forward(&embedding, &seg, 16, 20).unwrap();
        let diff: f32 = (&a - &b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(diff < 1e-6, "max diff {diff}");
        let grads = b.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let kernel = varmap
            .data()
            .lock()
            .unwrap()
            .get("mask_decoder.output_refine.weight")
            .cloned()
            .expect("the kernel is a variable");
        let g = grads
            .get(kernel.as_tensor())
            .expect("the kernel has a gradient");
        let norm: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(norm > 0.0, "a zero kernel still learns");
    }

    #[test]
    fn decoder_masks_have_the_input_side_and_train() {
        for (frame_channels, frame_select) in [(0, false), (3, false), (3, true)] {
            let dev = Device::Cpu;
            let varmap = candle_nn::VarMap::new();
            let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
            let cfg = small_config(frame_channels, frame_select);
            let decoder = MaskDecoder::new(&cfg, 16, vb).unwrap();
            let embedding = Tensor::randn(0f32, 1f32, (3, 16, 4, 5), &dev).unwrap();
            let seg = Tensor::randn(0f32, 1f32, (3, 16), &dev).unwrap();
            let (masks, iou) = decoder.forward(&embedding, &seg, 32, 40).unwrap();
            assert_eq!(masks.dims(), &[3, 32, 40]);
            assert_eq!(iou.dims(), &[3]);
            let loss = (masks.sqr().unwrap().sum_all().unwrap() + iou.sum_all().unwrap()).unwrap();
            let grads = loss.backward().unwrap();
            for var in varmap.all_vars() {
                assert!(
                    grads.get(var.as_tensor()).is_some(),
                    "no gradient for a {:?} variable (frame channels {frame_channels}, select {frame_select})",
                    var.dims()
                );
            }
        }
    }

    #[test]
    fn prompts_grouped_by_frame_get_the_masks_they_get_alone() {
        let dev = Device::Cpu;
        let vb = VarBuilder::from_varmap(&candle_nn::VarMap::new(), DType::F32, &dev);
        let cfg = small_config(3, false);
        let decoder = MaskDecoder::new(&cfg, 16, vb).unwrap();
        let frames = Tensor::randn(0f32, 1f32, (2, 16, 4, 4), &dev).unwrap();
        let seg = Tensor::randn(0f32, 1f32, (3, 16), &dev).unwrap();
        let frame_of = Tensor::new(&[1u32, 0, 1], &dev).unwrap();
        let features = decoder.frame_features(&frames).unwrap();
        let (grouped, _) = decoder
            .forward_grouped(&frames, features.as_ref(), &seg, &frame_of, 16, 16)
            .unwrap();
        for (r, f) in [1usize, 0, 1].into_iter().enumerate() {
            let (alone, _) = decoder
                .forward(
                    &frames.narrow(0, f, 1).unwrap(),
                    &seg.narrow(0, r, 1).unwrap(),
                    16,
                    16,
                )
                .unwrap();
            let diff: f32 = (grouped.narrow(0, r, 1).unwrap() - alone)
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar()
                .unwrap();
            assert!(diff < 1e-4, "prompt {r}: max diff {diff}");
        }
        assert!(
            decoder
                .forward_grouped(&frames, None, &seg, &frame_of, 16, 16)
                .is_err(),
            "frame features are required"
        );
    }

    #[test]
    fn each_frame_feature_row_draws_one_output_pixel() {
        // Row ((y*w + x)*4 + i1*2 + j1)*4 + i2*2 + j2 is pixel (4y + 2i1 + i2, 4x + 2j1 + j2).
        let dev = Device::Cpu;
        let vb = VarBuilder::from_varmap(&candle_nn::VarMap::new(), DType::F32, &dev);
        let cfg = small_config(2, false);
        let decoder = MaskDecoder::new(&cfg, 16, vb).unwrap();
        let (h, w) = (3, 4);
        let frames = Tensor::randn(0f32, 1f32, (1, 16, h, w), &dev).unwrap();
        let seg = Tensor::randn(0f32, 1f32, (1, 16), &dev).unwrap();
        let frame_of = Tensor::new(&[0u32], &dev).unwrap();
        let features = decoder.frame_features(&frames).unwrap().unwrap();
        let (base, _) = decoder
            .forward_grouped(&frames, Some(&features), &seg, &frame_of, 4 * h, 4 * w)
            .unwrap();
        let (y, x, i1, j1, i2, j2) = (2, 1, 1, 0, 0, 1);
        let row = ((y * w + x) * 4 + i1 * 2 + j1) * 4 + i2 * 2 + j2;
        let mut bump = vec![0f32; 16 * h * w * 2];
        bump[row * 2] = 10.0;
        bump[row * 2 + 1] = 10.0;
        let bumped =
            (&features + Tensor::from_vec(bump, (1, 16 * h * w, 2), &dev).unwrap()).unwrap();
        let (moved, _) = decoder
            .forward_grouped(&frames, Some(&bumped), &seg, &frame_of, 4 * h, 4 * w)
            .unwrap();
        let diff: Vec<Vec<f32>> = (moved - base)
            .unwrap()
            .squeeze(0)
            .unwrap()
            .abs()
            .unwrap()
            .to_vec2()
            .unwrap();
        let changed: Vec<(usize, usize)> = (0..4 * h)
            .flat_map(|r| (0..4 * w).map(move |c| (r, c)))
            .filter(|&(r, c)| diff[r][c] > 1e-6)
            .collect();
        assert_eq!(changed, vec![(4 * y + 2 * i1 + i2, 4 * x + 2 * j1 + j2)]);
    }
}
