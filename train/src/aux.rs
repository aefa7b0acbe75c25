//! Training-only auxiliary heads: dense supervision of every subject at once.
//!
//! A scene's few requests supervise a few masks; these heads make the encoders predict the
//! labels of all [`DENSE_CHANNELS`] subjects at every location, so small objects are resolved
//! in far fewer steps. They read the image embedding (what the mask decoder sees) and the
//! Context tokens (what the reasoner sees), live under `aux.` in the checkpoint and are never
//! shipped: the model's outputs do not depend on them.

use avery_model::losses::MaskLossKernel;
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
    insight: InsightHead,
    context: candle_nn::Linear,
}

/// What predicts the dense labels from the Insight side.
enum InsightHead {
    /// An MLP from each token of the image embedding to its 4x4 sub-pixels.
    Embedding {
        fc1: candle_nn::Linear,
        fc2: candle_nn::Linear,
    },
    /// A linear layer on each pixel of the decoder's frame features
    /// (`MaskDecoderConfig::frame_channels`), so they hold every subject the prompts can ask for.
    FrameFeatures(candle_nn::Linear),
    /// The decoder's frame features are themselves the subject maps
    /// (`MaskDecoderConfig::frame_select`): the loss reads them directly.
    Subjects,
}

impl AuxHeads {
    /// `vb` is the checkpoint root; the heads go under `aux.`.
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let vb = vb.pp("aux");
        let d = cfg.image.out_chans;
        let insight = match cfg.decoder.frame_channels {
            _ if cfg.decoder.frame_select => {
                if cfg.decoder.frame_channels != DENSE_CHANNELS {
                    candle_core::bail!("frame_select draws one map per subject: frame_channels must be {DENSE_CHANNELS}, not {}", cfg.decoder.frame_channels);
                }
                InsightHead::Subjects
            }
            0 => InsightHead::Embedding {
                fc1: candle_nn::linear(d, 2 * d, vb.pp("insight_fc1"))?,
                fc2: candle_nn::linear(
                    2 * d,
                    DENSE_CHANNELS * DENSE_SUB * DENSE_SUB,
                    vb.pp("insight_fc2"),
                )?,
            },
            channels => InsightHead::FrameFeatures(candle_nn::linear(
                channels,
                DENSE_CHANNELS,
                vb.pp("frame_head"),
            )?),
        };
        Ok(Self {
            insight,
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

    /// `embedding: [B, D, g, g]` with its frame features (`Some` exactly when the decoder has
    /// frame channels), `labels: [B, C, g*sub, g*sub]` (soft 0..1).
    pub fn insight_loss(
        &self,
        embedding: &Tensor,
        frame_features: Option<&Tensor>,
        labels: &Tensor,
        kernel: MaskLossKernel,
    ) -> candle_core::Result<Tensor> {
        let logits = self.insight_logits(embedding, frame_features)?;
        let (b, c, side, _) = logits.dims4()?;
        let logits = logits.reshape((b * c, side, side))?;
        let labels = labels.reshape((b * c, side, side))?;
        kernel.loss(&logits, &labels, &labels.ones_like()?)
    }

    /// The dense logits `[B, C, g*sub, g*sub]` of frames `embedding: [B, D, g, g]`.
    pub fn insight_logits(
        &self,
        embedding: &Tensor,
        frame_features: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let (b, _, g, _) = embedding.dims4()?;
        let (c, s) = (DENSE_CHANNELS, DENSE_SUB);
        match (&self.insight, frame_features) {
            (InsightHead::Embedding { fc1, fc2 }, None) => {
                let tokens = embedding.permute((0, 2, 3, 1))?.reshape((b * g * g, ()))?;
                let hidden = avery_model::gelu(&fc1.forward(&tokens)?)?;
                let logits = fc2.forward(&hidden)?.reshape((b, g, g, c, s, s))?;
                logits
                    .permute((0, 3, 1, 4, 2, 5))?
                    .reshape((b, c, g * s, g * s))
            }
            (InsightHead::FrameFeatures(head), Some(features)) => {
                let logits = features
                    .broadcast_matmul(&head.weight().t()?)?
                    .broadcast_add(head.bias().expect("linear has a bias"))?;
                upscaling_to_raster(&logits, b, c, g)
            }
            (InsightHead::Subjects, Some(features)) => upscaling_to_raster(features, b, c, g),
            _ => candle_core::bail!(
                "the dense head reads frame features exactly when the decoder makes them"
            ),
        }
    }

    /// `tokens: [B, 1 + g*g, d]` (class token first), `labels: [B, C, g*g]`.
    pub fn context_loss(
        &self,
        tokens: &Tensor,
        labels: &Tensor,
        kernel: MaskLossKernel,
    ) -> candle_core::Result<Tensor> {
        let (b, n, _) = tokens.dims3()?;
        let cells = n - 1;
        let patch = tokens.narrow(1, 1, cells)?.contiguous()?;
        let logits = self
            .context
            .forward(&patch.reshape((b * cells, ()))?)?
            .reshape((b, cells, DENSE_CHANNELS))?;
        let logits = logits.transpose(1, 2)?.contiguous()?;
        kernel.loss(&logits, labels, &labels.ones_like()?)
    }
}

/// `[B, 16 g^2, C]` in the decoder's upscaling order (y, x, i1, j1, i2, j2; 4 = 2 x 2 per side)
/// to raster maps `[B, C, 4g, 4g]`.
fn upscaling_to_raster(
    logits: &Tensor,
    b: usize,
    c: usize,
    g: usize,
) -> candle_core::Result<Tensor> {
    let logits = logits
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b * c * g, g, 2, 2, 2, 2))?;
    logits
        .permute((0, 2, 4, 1, 3, 5))?
        .reshape((b, c, g * DENSE_SUB, g * DENSE_SUB))
}

#[cfg(test)]
mod tests {
    use super::*;
    use avery_model::weights::SeededVarMap;
    use avery_model::AveryModel;
    use candle_core::Device;

    /// The dense logits of a token's 4x4 block come from that token alone, for both heads: the
    /// frame-feature head must undo the decoder's pixel order.
    #[test]
    fn a_token_draws_only_its_own_block_of_dense_labels() {
        let dev = Device::Cpu;
        for (frame_channels, frame_select) in [(0, false), (4, false), (DENSE_CHANNELS, true)] {
            let mut cfg = ModelConfig::avery_tiny();
            cfg.decoder.frame_channels = frame_channels;
            cfg.decoder.frame_select = frame_select;
            let vars = SeededVarMap::new(3);
            let model = AveryModel::new(&cfg, vars.builder(&dev)).unwrap();
            let aux = AuxHeads::new(&cfg, vars.builder(&dev)).unwrap();
            let (d, g) = (cfg.image.out_chans, cfg.image.grid());
            let embedding = Tensor::randn(0f32, 1f32, (1, d, g, g), &dev).unwrap();
            let logits = |e: &Tensor| {
                aux.insight_logits(e, model.frame_features(e).unwrap().as_ref())
                    .unwrap()
            };
            let (y, x) = (3, 5);
            let mut bump = vec![0f32; d * g * g];
            for c in 0..d {
                bump[(c * g + y) * g + x] = 1.0;
            }
            let moved = (&embedding + Tensor::from_vec(bump, (1, d, g, g), &dev).unwrap()).unwrap();
            let diff = (logits(&moved) - logits(&embedding))
                .unwrap()
                .abs()
                .unwrap()
                .max(1)
                .unwrap()
                .squeeze(0)
                .unwrap();
            let diff: Vec<Vec<f32>> = diff.to_vec2().unwrap();
            let side = g * DENSE_SUB;
            assert_eq!(diff.len(), side);
            for (r, row) in diff.iter().enumerate() {
                for (c, &d) in row.iter().enumerate() {
                    let inside = r / DENSE_SUB == y && c / DENSE_SUB == x;
                    assert_eq!(
                        d > 1e-6,
                        inside,
                        "pixel ({r}, {c}), frame channels {frame_channels}"
                    );
                }
            }
        }
    }
}
