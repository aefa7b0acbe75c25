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
    fn new(dim: usize, cfg: &MaskDecoderConfig, skip_first_layer_pe: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        let h = cfg.num_heads;
        Ok(Self {
            self_attn: Attention::new(dim, dim, h, vb.pp("self_attn"))?,
            norm1: LayerNorm::new(dim, 1e-5, vb.pp("norm1"))?,
            cross_attn_token_to_image: Attention::new(dim, dim / 2, h, vb.pp("cross_attn_token_to_image"))?,
            norm2: LayerNorm::new(dim, 1e-5, vb.pp("norm2"))?,
            lin1: nn::linear(dim, cfg.mlp_dim, true, vb.pp("mlp").pp("lin1"))?,
            lin2: nn::linear(cfg.mlp_dim, dim, true, vb.pp("mlp").pp("lin2"))?,
            norm3: LayerNorm::new(dim, 1e-5, vb.pp("norm3"))?,
            norm4: LayerNorm::new(dim, 1e-5, vb.pp("norm4"))?,
            cross_attn_image_to_token: Attention::new(dim, dim / 2, h, vb.pp("cross_attn_image_to_token"))?,
            skip_first_layer_pe,
        })
    }

    fn forward(&self, queries: &Tensor, keys: &Tensor, query_pe: &Tensor, key_pe: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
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
        let keys = (keys + self.cross_attn_image_to_token.forward(&k, &q, &queries, None)?)?;
        let keys = self.norm4.forward(&keys)?;
        Ok((queries, keys))
    }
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
    upscale_conv1: candle_nn::ConvTranspose2d,
    upscale_norm: LayerNorm2d,
    upscale_conv2: candle_nn::ConvTranspose2d,
    hypernetworks: Vec<Mlp>,
    iou_prediction_head: Mlp,
    dim: usize,
}

impl MaskDecoder {
    /// `vb` is the checkpoint root (it holds `prompt_encoder.*` and `mask_decoder.*`);
    /// `dim` is the image embedding's channel count.
    pub fn new(cfg: &MaskDecoderConfig, dim: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let pe = vb.pp("prompt_encoder");
        let md = vb.pp("mask_decoder");
        let gaussian = pe.pp("pe_layer").get_with_hints((2, dim / 2), "positional_encoding_gaussian_matrix", candle_nn::Init::Randn { mean: 0.0, stdev: 1.0 })?;
        let no_mask_embed = pe.pp("no_mask_embed").get_with_hints((1, dim), "weight", nn::EMBED_INIT)?;
        let iou_token = md.pp("iou_token").get_with_hints((1, dim), "weight", nn::EMBED_INIT)?;
        let mask_tokens = md.pp("mask_tokens").get_with_hints((cfg.num_mask_tokens, dim), "weight", nn::EMBED_INIT)?;
        let tr = md.pp("transformer");
        let layers = (0..cfg.depth)
            .map(|i| TwoWayBlock::new(dim, cfg, i == 0, tr.pp("layers").pp(i)))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let up = candle_nn::ConvTranspose2dConfig { stride: 2, ..Default::default() };
        let (up1, up2) = cfg.upscale(dim);
        let hypernetworks = (0..cfg.num_mask_tokens)
            .map(|i| Mlp::new(dim, dim, up2, 3, false, md.pp("output_hypernetworks_mlps").pp(i)))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            gaussian,
            no_mask_embed,
            iou_token,
            mask_tokens,
            layers,
            final_attn_token_to_image: Attention::new(dim, dim / 2, cfg.num_heads, tr.pp("final_attn_token_to_image"))?,
            norm_final_attn: LayerNorm::new(dim, 1e-5, tr.pp("norm_final_attn"))?,
            upscale_conv1: candle_nn::conv_transpose2d(dim, up1, 2, up, md.pp("output_upscaling").pp("0"))?,
            upscale_norm: LayerNorm2d::new(up1, 1e-6, md.pp("output_upscaling").pp("1"))?,
            upscale_conv2: candle_nn::conv_transpose2d(up1, up2, 2, up, md.pp("output_upscaling").pp("3"))?,
            hypernetworks,
            iou_prediction_head: Mlp::new(dim, dim, cfg.num_mask_tokens, 3, false, md.pp("iou_prediction_head"))?,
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
    pub fn forward(&self, image_embedding: &Tensor, seg: &Tensor, out_h: usize, out_w: usize) -> candle_core::Result<(Tensor, Tensor)> {
        let (b, c, h, w) = image_embedding.dims4()?;
        let n_mask = self.mask_tokens.dim(0)?;
        let output_tokens = Tensor::cat(&[&self.iou_token, &self.mask_tokens], 0)?;
        let output_tokens = output_tokens.unsqueeze(0)?.broadcast_as((b, 1 + n_mask, c))?.contiguous()?;
        let tokens = Tensor::cat(&[&output_tokens, &seg.unsqueeze(1)?], 1)?;
        let src = image_embedding.broadcast_add(&self.no_mask_embed.reshape((1, c, 1, 1))?)?;
        let pe = self.dense_pe(h, w)?;
        let keys0 = src.flatten_from(2)?.transpose(1, 2)?.contiguous()?; // [B, hw, c]
        let key_pe = pe.flatten_from(2)?.transpose(1, 2)?.broadcast_as((b, h * w, c))?.contiguous()?;
        let mut queries = tokens.clone();
        let mut keys = keys0;
        for layer in &self.layers {
            (queries, keys) = layer.forward(&queries, &keys, &tokens, &key_pe)?;
        }
        let q = (&queries + &tokens)?;
        let k = (&keys + &key_pe)?;
        let queries = (&queries + self.final_attn_token_to_image.forward(&q, &k, &keys, None)?)?;
        let queries = self.norm_final_attn.forward(&queries)?;
        let iou_out = queries.i((.., 0, ..))?;
        let mask_out = queries.i((.., 1, ..))?; // first mask token
        let src = keys.transpose(1, 2)?.reshape((b, c, h, w))?;
        let up = self.upscale_conv1.forward(&src)?;
        let up = nn::gelu(&self.upscale_norm.forward(&up)?)?;
        let up = nn::gelu(&self.upscale_conv2.forward(&up)?)?; // [B, up2, 4h, 4w]
        let (_, c8, uh, uw) = up.dims4()?;
        let hyper = self.hypernetworks[0].forward(&mask_out)?; // [B, c/8]
        let masks = hyper.unsqueeze(1)?.matmul(&up.reshape((b, c8, uh * uw))?)?.reshape((b, 1, uh, uw))?;
        let masks = nn::resize_bilinear(&masks, out_h, out_w)?.reshape((b, out_h, out_w))?;
        let iou = self.iou_prediction_head.forward(&iou_out)?.i((.., 0))?;
        Ok((masks, iou))
    }
}
