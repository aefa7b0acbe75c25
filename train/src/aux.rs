//! Training-only auxiliary heads: dense supervision of every subject at once.
//!
//! A scene's few requests supervise a few masks; these heads make the encoders predict the
//! labels of all [`DENSE_CHANNELS`] subjects at every location, so small objects are resolved
//! in far fewer steps. They read the image embedding (what the mask decoder sees) and the
//! Context tokens (what the reasoner sees), live under `aux.` in the checkpoint and are never
//! shipped: the model's outputs do not depend on them.

use avery_model::losses::mask_loss;
use avery_model::ModelConfig;
use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;
use flood_synth::DENSE_CHANNELS;

/// Prefix of every auxiliary variable.
pub const AUX_PREFIX: &str = "aux.";

/// Output pixels per embedding token side (16 tokens x 4 = a 64 x 64 label map for avery-tiny).
pub const DENSE_SUB: usize = 4;

/// The heads.
pub struct AuxHeads {
    insight_fc1: candle_nn::Linear,
    insight_fc2: candle_nn::Linear,
    context: candle_nn::Linear,
}

impl AuxHeads {
    /// `vb` is the checkpoint root; the heads go under `aux.`.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let vb = vb.pp("aux");
        let d = cfg.image.out_chans;
        Ok(Self {
            insight_fc1: candle_nn::linear(d, 2 * d, vb.pp("insight_fc1"))?,
            insight_fc2: candle_nn::linear(2 * d, DENSE_CHANNELS * DENSE_SUB * DENSE_SUB, vb.pp("insight_fc2"))?,
            context: candle_nn::linear(cfg.context.embed_dim, DENSE_CHANNELS, vb.pp("context"))?,
        })
    }

    /// The linear head on each Context patch token (for probes of what the tokens know).
    pub fn context_head(&self) -> &candle_nn::Linear {
        &self.context
    }

    /// Side of the dense label map for `cfg`.
    pub fn dense_side(cfg: &ModelConfig) -> usize {
        cfg.image.grid() * DENSE_SUB
    }

    /// `embedding: [B, D, g, g]`, `labels: [B, C, g*sub, g*sub]` (soft 0..1).
    pub fn insight_loss(&self, embedding: &Tensor, labels: &Tensor) -> candle_core::Result<Tensor> {
        let (b, _, g, _) = embedding.dims4()?;
        let (c, s) = (DENSE_CHANNELS, DENSE_SUB);
        let tokens = embedding.permute((0, 2, 3, 1))?.reshape((b * g * g, ()))?;
        let hidden = avery_model::gelu(&self.insight_fc1.forward(&tokens)?)?;
        let logits = self.insight_fc2.forward(&hidden)?.reshape((b, g, g, c, s, s))?;
        let logits = logits.permute((0, 3, 1, 4, 2, 5))?.reshape((b * c, g * s, g * s))?;
        let labels = labels.reshape((b * c, g * s, g * s))?;
        mask_loss(&logits, &labels, &labels.ones_like()?)
    }

    /// `tokens: [B, 1 + g*g, d]` (class token first), `labels: [B, C, g*g]`.
    pub fn context_loss(&self, tokens: &Tensor, labels: &Tensor) -> candle_core::Result<Tensor> {
        let (b, n, _) = tokens.dims3()?;
        let cells = n - 1;
        let patch = tokens.narrow(1, 1, cells)?.contiguous()?;
        let logits = self.context.forward(&patch.reshape((b * cells, ()))?)?.reshape((b, cells, DENSE_CHANNELS))?;
        let logits = logits.transpose(1, 2)?.contiguous()?;
        mask_loss(&logits, labels, &labels.ones_like()?)
    }
}
