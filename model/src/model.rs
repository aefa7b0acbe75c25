//! The whole model and its split: what runs on the drone and what runs on the server.

use std::path::PathBuf;

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::VarBuilder;
use image::RgbImage;

use crate::bottleneck::{bottleneck_prefix, Bottleneck, QuantizedLatent};
use crate::clip::{ContextEncoder, ContextFeatures};
use crate::config::{ModelConfig, TierConfig};
use crate::decoder::MaskDecoder;
use crate::preprocess;
use crate::reasoner::{decode_answers, Decoded, Reasoner, ReasonerOutput};
use crate::sam::{ImageEncoder, TierTail};
use crate::text::{TextEncoder, Tokenizer};
use crate::weights;
use crate::{Error, Result};
use flood_synth::{Quadrant, QuestionKind, SUMMARY_SUBJECTS};

/// The count questions a sector summary is answered by, one per [`SUMMARY_SUBJECTS`] in order,
/// about `region` (the whole view for `None`).
pub fn summary_count_prompts(region: Option<Quadrant>) -> Vec<String> {
    let place = region
        .map(|q| format!(" in the {} quadrant", q.name()))
        .unwrap_or_default();
    SUMMARY_SUBJECTS
        .iter()
        .map(|s| format!("how many {} are there{place}?", s.phrase(true, None)))
        .collect()
}

/// A predicted mask at the input resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct MaskPrediction {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Row-major 0/1 mask (`logit > 0`).
    pub mask: Vec<u8>,
    /// The decoder's own estimate of the mask's IoU.
    pub predicted_iou: f32,
}

/// One Insight packet's server-side inputs, for [`AveryModel::finish_insight_batch`].
#[derive(Debug, Clone, Copy)]
pub struct InsightItem<'a> {
    /// The packet's latent.
    pub latent: &'a QuantizedLatent,
    /// Its tier.
    pub tier: &'a str,
    /// The operator's request.
    pub prompt: &'a str,
    /// The frame's CLIP features (`[1, ...]`).
    pub context: &'a ContextFeatures,
}

/// A text answer with the structure it was rendered from.
#[derive(Debug, Clone, PartialEq)]
pub struct TextAnswer {
    /// The sentence for the operator.
    pub text: String,
    /// The heads' decoded output.
    pub decoded: Decoded,
}

/// The LISA-style model: Insight encoder, Context encoder, prompt side, reasoner, mask decoder,
/// and one bottleneck per tier at `config.split_block`.
#[derive(Debug, Clone)]
pub struct AveryModel {
    config: ModelConfig,
    device: Device,
    image_encoder: ImageEncoder,
    context_encoder: ContextEncoder,
    tokenizer: Tokenizer,
    text_encoder: TextEncoder,
    reasoner: Reasoner,
    decoder: MaskDecoder,
    tiers: Vec<Tier>,
}

/// A tier's server- and drone-side parts.
#[derive(Debug, Clone)]
struct Tier {
    config: TierConfig,
    bottleneck: Bottleneck,
    /// The tier's copies of the first tail blocks (`<prefix>.decoder.block.*`, `.block1.*`, ...).
    tail: TierTail,
}

impl AveryModel {
    /// Builds every part from one `VarBuilder` rooted at the checkpoint: `image_encoder.*`,
    /// `prompt_encoder.*`, `mask_decoder.*` (SAM names), `vision_model.*` and `visual_projection.*`
    /// (CLIP names), `text.*`, `reasoner.*`, `bottleneck.k{K}.r{R}.*` (each tier's bottleneck
    /// and, under `.decoder.block.*`, `.decoder.block1.*`, ..., its own copies of the first
    /// `tier_tail_blocks` tail blocks).
    pub fn new(config: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        config.validate()?;
        let device = vb.device().clone();
        let image_encoder = ImageEncoder::new(&config.image, vb.pp("image_encoder"))?;
        let context_encoder =
            ContextEncoder::new(&config.context, config.context_backend, vb.clone())?;
        let tokenizer = Tokenizer::new(&config.text);
        let text_encoder = TextEncoder::new(&config.text, tokenizer.vocab_size(), vb.pp("text"))?;
        let dim = config.image.out_chans;
        let reasoner = Reasoner::new(
            &config.reasoner,
            config.text.dim,
            config.context.embed_dim,
            config.context.projection_dim,
            dim,
            vb.pp("reasoner"),
        )?;
        let decoder = MaskDecoder::new(&config.decoder, dim, vb.clone())?;
        let tiers = config
            .tiers
            .iter()
            .map(|t| {
                let vb = vb.pp(bottleneck_prefix(config.split_block, t.ratio));
                let bottleneck = Bottleneck::with_encoder_kernel(
                    t.ratio,
                    config.image.embed_dim,
                    config.bottleneck_encoder_kernel,
                    vb.clone(),
                )?
                .with_levels(t.levels)?
                .with_step(t.step);
                let tail = image_encoder.tier_tail(
                    config.split_block,
                    config.tier_tail_blocks,
                    vb.pp("decoder"),
                )?;
                Ok(Tier {
                    config: t.clone(),
                    bottleneck,
                    tail,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            config: config.clone(),
            device,
            image_encoder,
            context_encoder,
            tokenizer,
            text_encoder,
            reasoner,
            decoder,
            tiers,
        })
    }

    /// Loads a model from safetensors files (several files are merged, e.g. official SAM + CLIP
    /// + ours). Every tensor the configuration needs must be present with its shape.
    pub fn load(config: &ModelConfig, paths: &[PathBuf], device: &Device) -> Result<Self> {
        let tensors = weights::read_checkpoints(paths, device)?;
        weights::check_against(&Self::manifest(config)?, &tensors)?;
        Self::new(config, weights::builder_from(tensors, device))
    }

    /// The one loader of the binary's commands: configuration `name` (`avery-tiny`, `sam-vit-b`,
    /// `sam-vit-h`) with `weights`, or the shipped file of that configuration when `weights` is
    /// empty. With `fill_missing`, tensors the files lack are seeded random values, named in the
    /// second half of the result.
    pub fn load_named(
        name: &str,
        weights: &[PathBuf],
        fill_missing: bool,
        device: &Device,
    ) -> Result<(Self, Vec<String>)> {
        let config = ModelConfig::by_name(name).ok_or_else(|| Error::UnknownConfig(name.into()))?;
        let paths = if weights.is_empty() {
            vec![crate::default_weights_path(&config.name)]
        } else {
            weights.to_vec()
        };
        if let Some(p) = paths.iter().find(|p| !p.exists()) {
            return Err(Error::NoWeights(p.clone()));
        }
        if fill_missing {
            Self::load_partial(&config, &paths, device, 0)
        } else {
            Ok((Self::load(&config, &paths, device)?, Vec::new()))
        }
    }

    /// Loads what the files have (e.g. official SAM and CLIP checkpoints) and fills the parts
    /// they lack with seeded random values, returning the filled names so callers can say so.
    pub fn load_partial(
        config: &ModelConfig,
        paths: &[PathBuf],
        device: &Device,
        seed: u64,
    ) -> Result<(Self, Vec<String>)> {
        let tensors = weights::read_checkpoints(paths, device)?;
        weights::build_with_fallback(tensors, seed, device, |vb| Self::new(config, vb))
    }

    /// Every tensor name and shape the configuration needs.
    pub fn manifest(
        config: &ModelConfig,
    ) -> Result<std::collections::BTreeMap<String, Vec<usize>>> {
        weights::manifest(|vb| Self::new(config, vb))
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The device tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The Insight encoder.
    pub fn image_encoder(&self) -> &ImageEncoder {
        &self.image_encoder
    }

    /// The Context encoder.
    pub fn context_encoder(&self) -> &ContextEncoder {
        &self.context_encoder
    }

    /// The prompt tokenizer.
    pub fn tokenizer(&self) -> &Tokenizer {
        &self.tokenizer
    }

    /// The reasoner.
    pub fn reasoner(&self) -> &Reasoner {
        &self.reasoner
    }

    /// The bottleneck of a tier, by name.
    pub fn bottleneck(&self, tier: &str) -> Result<&Bottleneck> {
        Ok(&self.tier(tier)?.bottleneck)
    }

    fn tier(&self, tier: &str) -> Result<&Tier> {
        self.tiers
            .iter()
            .find(|t| t.config.name == tier)
            .ok_or_else(|| {
                let known: Vec<&str> = self.tiers.iter().map(|t| t.config.name.as_str()).collect();
                Error::UnknownTier(tier.to_string(), known.join(", "))
            })
    }

    /// Server side of a tier after its bottleneck decoder: the tier's own first tail block, the
    /// shared blocks after it and the neck. `restored: [B, H, W, C]` to the image embedding.
    pub fn tier_tail(&self, restored: &Tensor, tier: &str) -> Result<Tensor> {
        self.image_encoder
            .tail_through(&self.tier(tier)?.tail, restored, self.config.split_block)
    }

    /// Insight encoder input for a frame.
    pub fn insight_pixels(&self, frame: &RgbImage) -> Result<Tensor> {
        Ok(preprocess::sam_pixels(
            frame,
            self.config.image.img_size,
            &self.device,
        )?)
    }

    /// Context encoder input for a frame (its low-resolution view).
    pub fn context_pixels(&self, frame: &RgbImage) -> Result<Tensor> {
        Ok(preprocess::clip_pixels(
            frame,
            self.config.context.image_size,
            &self.device,
        )?)
    }

    // ---- drone side ----

    /// Context stream: CLIP features of a frame.
    pub fn context_features(&self, frame: &RgbImage) -> Result<ContextFeatures> {
        self.context_encoder.forward(&self.context_pixels(frame)?)
    }

    /// Insight stream, drone side: head to `split_block`, the tier's bottleneck encoder, one-byte codes at the tier's levels.
    pub fn insight_head(&self, frame: &RgbImage, tier: &str) -> Result<QuantizedLatent> {
        let bottleneck = self.bottleneck(tier)?;
        let act = self
            .image_encoder
            .head(&self.insight_pixels(frame)?, self.config.split_block)?;
        bottleneck.quantize(&bottleneck.encode(&act)?)
    }

    // ---- server side ----

    /// Insight stream, server side: dequantize, bottleneck decoder, rest of the encoder.
    /// Returns the `[1, out_chans, g, g]` image embedding.
    pub fn insight_tail(&self, latent: &QuantizedLatent, tier: &str) -> Result<Tensor> {
        self.insight_tail_batch(&[latent], tier)
    }

    /// [`AveryModel::insight_tail`] on several frames' latents of one tier at once (a batching
    /// worker's): `[B, out_chans, g, g]`, row `i` from `latents[i]`.
    pub fn insight_tail_batch(&self, latents: &[&QuantizedLatent], tier: &str) -> Result<Tensor> {
        let bottleneck = self.bottleneck(tier)?;
        let (g, _, _) = self.image_encoder.activation_shape();
        let mut planes = Vec::with_capacity(latents.len());
        for latent in latents {
            if latent.channels != bottleneck.channels() || latent.height != g || latent.width != g {
                return Err(Error::BadShape {
                    what: "insight latent",
                    expected: format!("{}x{g}x{g}", bottleneck.channels()),
                    got: format!("{}x{}x{}", latent.channels, latent.height, latent.width),
                });
            }
            planes.push(latent.dequantize(&self.device)?);
        }
        if planes.is_empty() {
            return Err(Error::Config("no latent to finish".into()));
        }
        let act = bottleneck.decode(&Tensor::cat(&planes, 0)?)?;
        self.tier_tail(&act, tier)
    }

    /// Runs the prompt side and the reasoner over a batch's CLIP features.
    pub fn reason(&self, prompts: &[&str], context: &ContextFeatures) -> Result<ReasonerOutput> {
        let batch = self.tokenizer.batch(prompts, &self.device)?;
        let text = self.text_encoder.forward(&batch)?;
        Ok(self
            .reasoner
            .forward(&text, &batch.mask, &context.tokens, &context.pooled)?)
    }

    /// [`AveryModel::reason`] for prompts about fewer frames: `context` holds each frame once and
    /// prompt `i` is about frame `frame_of[i]` (`[B]` u32). A frame's vision states are computed
    /// once for all of its prompts when the reasoner has `vision_prefix`.
    pub fn reason_grouped(
        &self,
        prompts: &[&str],
        context: &ContextFeatures,
        frame_of: &Tensor,
    ) -> Result<ReasonerOutput> {
        let batch = self.tokenizer.batch(prompts, &self.device)?;
        let text = self.text_encoder.forward(&batch)?;
        Ok(self.reasoner.forward_grouped(
            &text,
            &batch.mask,
            &context.tokens,
            &context.pooled,
            frame_of,
        )?)
    }

    /// A Context-level answer: the sentence rendered from the heads' predictions.
    pub fn answer(&self, prompt: &str, context: &ContextFeatures) -> Result<TextAnswer> {
        let decoded = self
            .context_answers(&[prompt], context)?
            .pop()
            .ok_or_else(|| Error::Config("reasoner returned no rows".into()))?;
        Ok(TextAnswer {
            text: decoded.answer.render(),
            decoded,
        })
    }

    /// The decoded answers to `prompts`, row `i` about `context` row `i`, as a worker gives them.
    /// A sector summary is answered by asking the reasoner to count each of its subjects in the
    /// sector ([`summary_count_prompts`]): one subject at a time the counting readout is right
    /// more often than the summary head's four joint counts (`train/EXPERIMENTS.md`, "Summaries
    /// as four counts"). The summary head still parses the question (kind and sector).
    pub fn context_answers(
        &self,
        prompts: &[&str],
        context: &ContextFeatures,
    ) -> Result<Vec<Decoded>> {
        let out = self.reason(prompts, context)?;
        let mut decoded = decode_answers(&self.reasoner.layout(), &out.answer_logits)?;
        let summaries: Vec<usize> = (0..decoded.len())
            .filter(|&i| decoded[i].answer.kind == QuestionKind::Summary)
            .collect();
        if summaries.is_empty() {
            return Ok(decoded);
        }
        let per = SUMMARY_SUBJECTS.len();
        let count_prompts: Vec<String> = summaries
            .iter()
            .flat_map(|&i| summary_count_prompts(decoded[i].answer.query.region))
            .collect();
        let rows: Vec<u32> = summaries
            .iter()
            .flat_map(|&i| std::iter::repeat_n(i as u32, per))
            .collect();
        let rows = Tensor::new(rows.as_slice(), &self.device)?;
        let counted = ContextFeatures {
            pooled: context.pooled.index_select(&rows, 0)?,
            tokens: context.tokens.index_select(&rows, 0)?,
        };
        let refs: Vec<&str> = count_prompts.iter().map(String::as_str).collect();
        let counts = decode_answers(
            &self.reasoner.layout(),
            &self.reason(&refs, &counted)?.answer_logits,
        )?;
        for (&i, counts) in summaries.iter().zip(counts.chunks(per)) {
            for (slot, c) in decoded[i].answer.summary.iter_mut().zip(counts) {
                *slot = c.answer.count;
            }
        }
        Ok(decoded)
    }

    /// The decoder's prompt-independent mask features of frames' image embeddings
    /// (`MaskDecoderConfig::frame_channels`; None without them), to share across their prompts.
    pub fn frame_features(&self, image_embedding: &Tensor) -> Result<Option<Tensor>> {
        Ok(self.decoder.frame_features(image_embedding)?)
    }

    /// [`AveryModel::mask_logits`] for prompts about fewer frames: `image_embedding` and its
    /// [`AveryModel::frame_features`] hold each frame once and prompt `r` is about frame
    /// `frame_of[r]` (`[R]` u32).
    pub fn mask_logits_grouped(
        &self,
        image_embedding: &Tensor,
        frame_features: Option<&Tensor>,
        seg_embedding: &Tensor,
        frame_of: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let s = self.config.image.img_size;
        Ok(self.decoder.forward_grouped(
            image_embedding,
            frame_features,
            seg_embedding,
            frame_of,
            s,
            s,
        )?)
    }

    /// Mask logits `[B, S, S]` (S = input side) from image embeddings and `<SEG>` embeddings.
    pub fn mask_logits(
        &self,
        image_embedding: &Tensor,
        seg_embedding: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let s = self.config.image.img_size;
        Ok(self.decoder.forward(image_embedding, seg_embedding, s, s)?)
    }

    /// An Insight-level answer: the mask for `prompt` over an image embedding, and the text reply.
    pub fn segment(
        &self,
        prompt: &str,
        context: &ContextFeatures,
        image_embedding: &Tensor,
    ) -> Result<(MaskPrediction, TextAnswer)> {
        self.segment_batch(&[prompt], context, image_embedding)?
            .pop()
            .ok_or_else(|| Error::Config("reasoner returned no rows".into()))
    }

    /// The server half of the split on several Insight packets at once (a batching worker's):
    /// each item's latent finished with its tier's tail (one batch per tier), then one reasoner
    /// and decoder batch over all. Answer `i` is item `i`'s; an item the tail refuses fails
    /// alone, one the batch as a whole fails on fails with it.
    pub fn finish_insight_batch(
        &self,
        items: &[InsightItem<'_>],
    ) -> Vec<Result<(MaskPrediction, TextAnswer)>> {
        let mut embedding: Vec<Option<Result<Tensor>>> = (0..items.len()).map(|_| None).collect();
        let mut tiers: Vec<&str> = items.iter().map(|it| it.tier).collect();
        tiers.sort_unstable();
        tiers.dedup();
        for tier in tiers {
            let rows: Vec<usize> = (0..items.len())
                .filter(|&i| items[i].tier == tier)
                .collect();
            // On a CPU the encoder's tail runs slower batched (15.8 ms a frame alone, 24.2 in
            // eights, one thread: train/EXPERIMENTS.md, "Batching workers"); only the reasoner
            // and the decoder gain there.
            if self.device.is_cpu() {
                for &i in &rows {
                    embedding[i] = Some(self.insight_tail(items[i].latent, tier));
                }
                continue;
            }
            let latents: Vec<&QuantizedLatent> = rows.iter().map(|&i| items[i].latent).collect();
            match self.insight_tail_batch(&latents, tier) {
                Ok(e) => {
                    for (j, &i) in rows.iter().enumerate() {
                        embedding[i] = Some(e.narrow(0, j, 1).map_err(Error::from));
                    }
                }
                // One bad latent must not cost the others their answers: each alone.
                Err(_) => {
                    for &i in &rows {
                        embedding[i] = Some(self.insight_tail(items[i].latent, tier));
                    }
                }
            }
        }
        let mut out: Vec<Option<Result<(MaskPrediction, TextAnswer)>>> =
            (0..items.len()).map(|_| None).collect();
        let mut ready = Vec::new();
        for (i, e) in embedding.into_iter().enumerate() {
            match e.expect("every item has a tier") {
                Ok(e) => ready.push((i, e)),
                Err(err) => out[i] = Some(Err(err)),
            }
        }
        if !ready.is_empty() {
            let batch = || -> Result<Vec<(MaskPrediction, TextAnswer)>> {
                let cat = |f: &dyn Fn(usize) -> Tensor| -> Result<Tensor> {
                    let parts: Vec<Tensor> = ready.iter().map(|(i, _)| f(*i)).collect();
                    Ok(Tensor::cat(&parts, 0)?)
                };
                let context = ContextFeatures {
                    pooled: cat(&|i| items[i].context.pooled.clone())?,
                    tokens: cat(&|i| items[i].context.tokens.clone())?,
                };
                let parts: Vec<&Tensor> = ready.iter().map(|(_, e)| e).collect();
                let embedding = Tensor::cat(&parts, 0)?;
                let prompts: Vec<&str> = ready.iter().map(|(i, _)| items[*i].prompt).collect();
                self.segment_batch(&prompts, &context, &embedding)
            };
            match batch() {
                Ok(rows) => {
                    for ((i, _), row) in ready.iter().zip(rows) {
                        out[*i] = Some(Ok(row));
                    }
                }
                Err(e) => {
                    for (i, _) in &ready {
                        out[*i] = Some(Err(Error::Config(format!("the batch failed: {e}"))));
                    }
                }
            }
        }
        out.into_iter()
            .map(|r| r.unwrap_or_else(|| Err(Error::Config("no answer for the item".into()))))
            .collect()
    }

    /// [`AveryModel::segment`] on a batch: row `i` of `context` and `image_embedding` is
    /// `prompts[i]`'s frame.
    pub fn segment_batch(
        &self,
        prompts: &[&str],
        context: &ContextFeatures,
        image_embedding: &Tensor,
    ) -> Result<Vec<(MaskPrediction, TextAnswer)>> {
        let out = self.reason(prompts, context)?;
        let decoded = decode_answers(&self.reasoner.layout(), &out.answer_logits)?;
        let (logits, iou) = self.mask_logits(image_embedding, &out.seg_embedding)?;
        let s = self.config.image.img_size;
        let masks = logits.gt(0.0)?.to_dtype(DType::U8)?;
        let ious = iou.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let mut answers = Vec::with_capacity(decoded.len());
        for (i, decoded) in decoded.into_iter().enumerate() {
            let mask = masks.i(i)?.flatten_all()?.to_vec1::<u8>()?;
            let text = describe_mask(
                &decoded
                    .answer
                    .query
                    .subject
                    .phrase(true, decoded.answer.query.roof_colour),
                &mask,
                s,
                s,
            );
            answers.push((
                MaskPrediction {
                    width: s,
                    height: s,
                    mask,
                    predicted_iou: ious.get(i).copied().unwrap_or(0.0),
                },
                TextAnswer { text, decoded },
            ));
        }
        Ok(answers)
    }
}

/// The sentence that goes with a mask of `phrase`: what it holds, so an empty mask never reads
/// as found. "Found no people on the red roof." or "Highlighted: boats (3 regions, 1.2% of the
/// frame)."
pub fn describe_mask(phrase: &str, mask: &[u8], width: usize, height: usize) -> String {
    let regions = count_regions(mask, width, height);
    if regions == 0 {
        return format!("Found no {phrase}.");
    }
    let share =
        100.0 * mask.iter().filter(|&&m| m != 0).count() as f64 / (width * height).max(1) as f64;
    let plural = if regions == 1 { "" } else { "s" };
    format!("Highlighted: {phrase} ({regions} region{plural}, {share:.1}% of the frame).")
}

/// Connected regions of a 0/1 mask (8-connected).
fn count_regions(mask: &[u8], width: usize, height: usize) -> usize {
    let mut seen = vec![false; mask.len()];
    let mut stack = Vec::new();
    let mut regions = 0;
    for start in 0..mask.len().min(width * height) {
        if mask[start] == 0 || seen[start] {
            continue;
        }
        regions += 1;
        seen[start] = true;
        stack.push(start);
        while let Some(i) = stack.pop() {
            let (x, y) = ((i % width) as isize, (i / width) as isize);
            for (dx, dy) in [
                (-1, -1),
                (0, -1),
                (1, -1),
                (-1, 0),
                (1, 0),
                (-1, 1),
                (0, 1),
                (1, 1),
            ] {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= width as isize || ny >= height as isize {
                    continue;
                }
                let j = ny as usize * width + nx as usize;
                if mask[j] != 0 && !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
    }
    regions
}

#[cfg(test)]
mod describe_tests {
    use super::describe_mask;

    #[test]
    fn an_empty_mask_says_nothing_was_found_and_others_count_regions() {
        assert_eq!(
            describe_mask("people on the red roof", &[0; 16], 4, 4),
            "Found no people on the red roof."
        );
        #[rustfmt::skip]
        let two = [1, 1, 0, 0,
                   1, 0, 0, 1,
                   0, 0, 0, 1,
                   0, 0, 0, 1];
        assert_eq!(
            describe_mask("boats", &two, 4, 4),
            "Highlighted: boats (2 regions, 37.5% of the frame)."
        );
        // Diagonal neighbours are one region.
        let diagonal = [1, 0, 0, 1];
        assert_eq!(
            describe_mask("a car", &diagonal, 2, 2),
            "Highlighted: a car (1 region, 50.0% of the frame)."
        );
    }
}
