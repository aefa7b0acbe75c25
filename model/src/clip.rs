//! CLIP-style ViT context encoder: a low-resolution view of the frame to a pooled embedding
//! and tokens (the whole Context-stream payload).
//!
//! Two implementations behind one type: this crate's trainable layers (the built-in model), and
//! candle-transformers' `ClipVisionTransformer` for full-size OpenAI checkpoints (inference only;
//! its fused layer norm has no backward pass). Both read the Hugging Face CLIP names
//! (`vision_model.embeddings.{patch_embedding,class_embedding,position_embedding}`,
//! `vision_model.pre_layrnorm`, `vision_model.encoder.layers.{i}...`, `vision_model.post_layernorm`,
//! `visual_projection`), so one checkpoint runs on either.

use candle_core::{IndexOp, Module, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::clip::vision_model::{ClipVisionConfig, ClipVisionTransformer};

use crate::attention::{Activation, EncoderLayer};
use crate::config::{ContextBackend, ContextEncoderConfig};
use crate::conv::{Conv2d, ConvGeometry};
use crate::nn::{self, LayerNorm};
use crate::{Error, Result};

/// What the context encoder produces for a batch of frames.
#[derive(Debug, Clone)]
pub struct ContextFeatures {
    /// `[B, projection_dim]`: the projected class token.
    pub pooled: Tensor,
    /// `[B, tokens, embed_dim]`: the last hidden states, class token first.
    pub tokens: Tensor,
}

#[derive(Debug, Clone)]
struct OwnClip {
    stem: Vec<Conv2d>,
    patch_embedding: nn::PatchEmbed,
    class_embedding: Tensor,
    position_embedding: Tensor,
    pre_layrnorm: LayerNorm,
    layers: Vec<EncoderLayer>,
    post_layernorm: LayerNorm,
}

impl OwnClip {
    fn new(cfg: &ContextEncoderConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.stem_patch() == 0 {
            return Err(Error::Config(format!(
                "context patch_size {} cannot be halved by {} stem convolutions",
                cfg.patch_size,
                cfg.stem_channels.len()
            )));
        }
        let emb = vb.pp("embeddings");
        let halving = ConvGeometry {
            kernel: 3,
            stride: 2,
            padding: 1,
        };
        let mut stem = Vec::with_capacity(cfg.stem_channels.len());
        let mut channels = 3;
        for (i, &out) in cfg.stem_channels.iter().enumerate() {
            stem.push(Conv2d::new(
                channels,
                out,
                halving,
                true,
                emb.pp("stem").pp(i),
            )?);
            channels = out;
        }
        let patch_embedding = nn::PatchEmbed::new(
            channels,
            cfg.embed_dim,
            cfg.stem_patch(),
            false,
            emb.pp("patch_embedding"),
        )?;
        let class_embedding =
            emb.get_with_hints(cfg.embed_dim, "class_embedding", nn::EMBED_INIT)?;
        let position_embedding = emb.pp("position_embedding").get_with_hints(
            (cfg.num_tokens(), cfg.embed_dim),
            "weight",
            nn::EMBED_INIT,
        )?;
        let layers = (0..cfg.num_layers)
            .map(|i| {
                EncoderLayer::new(
                    cfg.embed_dim,
                    cfg.num_heads,
                    cfg.intermediate_size,
                    Activation::QuickGelu,
                    1e-5,
                    vb.pp("encoder").pp("layers").pp(i),
                )
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            stem,
            patch_embedding,
            class_embedding,
            position_embedding,
            pre_layrnorm: LayerNorm::new(cfg.embed_dim, 1e-5, vb.pp("pre_layrnorm"))?,
            layers,
            post_layernorm: LayerNorm::new(cfg.embed_dim, 1e-5, vb.pp("post_layernorm"))?,
        })
    }

    fn forward(&self, pixels: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let b = pixels.dim(0)?;
        // The stem runs channels last, as its convolutions multiply, and hands the patch
        // embedding a channels-first view.
        let mut xs = pixels.permute((0, 2, 3, 1))?;
        for conv in &self.stem {
            xs = nn::gelu(&conv.forward_channels_last(&xs)?)?;
        }
        let patches = self
            .patch_embedding
            .forward(&xs.permute((0, 3, 1, 2))?)?
            .flatten(1, 2)?;
        let d = patches.dim(2)?;
        let cls = self
            .class_embedding
            .reshape((1, 1, d))?
            .broadcast_as((b, 1, d))?;
        let xs = nn::add_rows(
            &Tensor::cat(&[&cls, &patches], 1)?,
            &self.position_embedding,
        )?;
        let mut xs = self.pre_layrnorm.forward(&xs)?;
        for layer in &self.layers {
            xs = layer.forward(&xs, None)?;
        }
        let pooled = self.post_layernorm.forward(&xs.i((.., 0, ..))?)?;
        Ok((pooled, xs))
    }
}

#[derive(Debug, Clone)]
enum Backend {
    Own(OwnClip),
    CandleTransformers(ClipVisionTransformer),
}

/// The Context encoder. Runs on the drone for both streams.
#[derive(Debug, Clone)]
pub struct ContextEncoder {
    cfg: ContextEncoderConfig,
    backend: Backend,
    visual_projection: candle_nn::Linear,
}

impl ContextEncoder {
    /// Builds the encoder; `vb` is the checkpoint root (it holds `vision_model.*` and `visual_projection`).
    pub fn new(
        cfg: &ContextEncoderConfig,
        backend: ContextBackend,
        vb: VarBuilder,
    ) -> Result<Self> {
        let vision = vb.pp("vision_model");
        let backend = match backend {
            ContextBackend::Own => Backend::Own(OwnClip::new(cfg, vision)?),
            ContextBackend::CandleTransformers if !cfg.stem_channels.is_empty() => {
                return Err(Error::Config("candle-transformers' CLIP has no convolutional stem; use stem_channels = [] with it".into()))
            }
            ContextBackend::CandleTransformers => {
                let c = ClipVisionConfig {
                    embed_dim: cfg.embed_dim,
                    activation: candle_transformers::models::clip::text_model::Activation::QuickGelu,
                    intermediate_size: cfg.intermediate_size,
                    num_hidden_layers: cfg.num_layers,
                    num_attention_heads: cfg.num_heads,
                    projection_dim: cfg.projection_dim,
                    num_channels: 3,
                    image_size: cfg.image_size,
                    patch_size: cfg.patch_size,
                };
                Backend::CandleTransformers(ClipVisionTransformer::new(vision, &c)?)
            }
        };
        let visual_projection = nn::linear(
            cfg.embed_dim,
            cfg.projection_dim,
            false,
            vb.pp("visual_projection"),
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            backend,
            visual_projection,
        })
    }

    /// The configuration this encoder was built with.
    pub fn config(&self) -> &ContextEncoderConfig {
        &self.cfg
    }

    /// `pixels: [B, 3, S, S]` CLIP-normalised, `S = image_size`.
    pub fn forward(&self, pixels: &Tensor) -> Result<ContextFeatures> {
        let s = self.cfg.image_size;
        match pixels.dims() {
            [_, 3, h, w] if *h == s && *w == s => {}
            d => {
                return Err(Error::BadShape {
                    what: "context encoder input",
                    expected: format!("[B, 3, {s}, {s}]"),
                    got: format!("{d:?}"),
                })
            }
        }
        let (pooled, tokens) = match &self.backend {
            Backend::Own(m) => m.forward(pixels)?,
            Backend::CandleTransformers(m) => {
                let mut states = m.output_hidden_states(pixels)?;
                let pooled = states
                    .pop()
                    .ok_or_else(|| Error::Config("CLIP returned no states".into()))?;
                let tokens = states
                    .pop()
                    .ok_or_else(|| Error::Config("CLIP returned no states".into()))?;
                (pooled, tokens)
            }
        };
        let pooled = self.visual_projection.forward(&pooled)?;
        Ok(ContextFeatures { pooled, tokens })
    }
}
