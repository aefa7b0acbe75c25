//! Evaluation on flood-synth's validation split, scored as LISA does: the numbers that go in the
//! model card and, later, the LUT.

use avery_model::metrics::{AnswerMeter, Overlap, SegmentationMeter};
use avery_model::{decode_answers, AveryModel, ContextFeatures, QuantStep};
use candle_core::{DType, IndexOp, Tensor};
use flood_synth::{
    scene_seed, ContextAnswer, QuestionKind, Scene, SceneConfig, Split, SubjectKind,
};
use serde::{Deserialize, Serialize};

/// gIoU, cIoU and their mean over a set of Insight requests.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SegScores {
    /// Mean per-sample IoU.
    pub giou: f64,
    /// Cumulative IoU.
    pub ciou: f64,
    /// Mean of the two (the paper's accuracy figure).
    pub avg_iou: f64,
    /// Requests scored.
    pub samples: u64,
}

impl From<&SegmentationMeter> for SegScores {
    fn from(m: &SegmentationMeter) -> Self {
        Self {
            giou: m.giou(),
            ciou: m.ciou(),
            avg_iou: m.average_iou(),
            samples: m.samples(),
        }
    }
}

/// One tier's scores and the size of what it sends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TierScores {
    /// Tier name.
    pub name: String,
    /// Compression ratio.
    pub ratio: f64,
    /// Mask quality through this tier's bottleneck.
    pub scores: SegScores,
    /// Quantization levels per channel.
    #[serde(default)]
    pub levels: u16,
    /// How the channels' steps were chosen.
    #[serde(default)]
    pub step: QuantStep,
    /// Pool side of the CLIP patch grid its packets carry (`TierConfig::context_pool`).
    #[serde(default = "whole_grid")]
    pub context_pool: u16,
    /// Mean bytes of the quantized latent as the packet carries it (the `QP` layout range-coded).
    pub latent_bytes_mean: f64,
    /// Largest.
    pub latent_bytes_max: usize,
}

fn whole_grid() -> u16 {
    1
}

/// Everything measured on a validation slice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Split and slice.
    pub split: Split,
    /// Base seed of the split.
    pub base_seed: u64,
    /// Scenes evaluated (indices `0..scenes`).
    pub scenes: usize,
    /// Masks from the uncompressed split activation.
    pub uncompressed: SegScores,
    /// Masks through each tier.
    pub tiers: Vec<TierScores>,
    /// Context answers right on their key facts.
    pub answer_accuracy: f64,
    /// Context questions scored.
    pub answer_questions: u64,
    /// Prompts whose Context/Insight level the model read right.
    pub intent_accuracy: f64,
    /// Uncompressed masks per request subject (where the model is weak).
    #[serde(default)]
    pub by_subject: Vec<SubjectScores>,
    /// Answer accuracy per question kind.
    #[serde(default)]
    pub answers_by_kind: Vec<KindAccuracy>,
}

/// Mask scores of one subject's requests.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubjectScores {
    /// Subject name (`flood_synth::SubjectKind::name`).
    pub subject: String,
    /// Its scores (uncompressed split).
    pub scores: SegScores,
}

/// Answer accuracy of one question kind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KindAccuracy {
    /// Question kind name.
    pub kind: String,
    /// Fraction right on the key facts.
    pub accuracy: f64,
    /// Questions of this kind.
    pub questions: u64,
}

fn repeat_rows(t: &Tensor, n: usize) -> candle_core::Result<Tensor> {
    let mut dims = t.dims().to_vec();
    dims[0] = n;
    t.broadcast_as(dims)?.contiguous()
}

fn masks(
    model: &AveryModel,
    embedding: &Tensor,
    seg: &Tensor,
) -> avery_model::Result<Vec<Vec<u8>>> {
    let n = seg.dim(0)?;
    let (logits, _) = model.mask_logits(&repeat_rows(embedding, n)?, seg)?;
    let bin = logits.gt(0.0)?.to_dtype(DType::U8)?;
    (0..n)
        .map(|i| Ok(bin.i(i)?.flatten_all()?.to_vec1::<u8>()?))
        .collect()
}

/// What one scene contributes to an [`EvalReport`], kept per sample so that scenes can be
/// scored in parallel and still be summed in scene order (the report is bit-identical to a
/// sequential run).
struct SceneScores {
    /// (question kind, predicted, truth) per Context question.
    answers: Vec<(usize, ContextAnswer, ContextAnswer)>,
    intent_ok: u64,
    intent_total: u64,
    /// (subject, overlap) per Insight request, uncompressed.
    full: Vec<(usize, Overlap)>,
    /// Per tier: overlaps of the requests and the latent's wire bytes.
    tiers: Vec<(Vec<Overlap>, usize)>,
}

fn overlap(m: &[u8], r: &flood_synth::InsightRequest) -> avery_model::Result<Overlap> {
    Overlap::of(m, &r.target, Some(&r.ignore))
        .map_err(|e| avery_model::Error::Config(e.to_string()))
}

fn score_scene(
    model: &AveryModel,
    scene: &Scene,
    tiers: &[avery_model::TierConfig],
) -> avery_model::Result<SceneScores> {
    let k = model.config().split_block;
    let packet_err = |e: avery_packets::Error| avery_model::Error::Config(e.to_string());
    // Scored as a worker gets them: through the wire's 8-bit feature codes.
    let features = model.context_features(&scene.image)?;
    let ctx = avery_packets::features_as_sent(model, &features).map_err(packet_err)?;
    let requests = scene.insight_requests();
    let questions = scene.context_questions();
    let repeat_of = |ctx: &ContextFeatures, n: usize| -> avery_model::Result<ContextFeatures> {
        Ok(ContextFeatures {
            pooled: repeat_rows(&ctx.pooled, n)?,
            tokens: repeat_rows(&ctx.tokens, n)?,
        })
    };
    let repeat = |n: usize| repeat_of(&ctx, n);
    let mut out = SceneScores {
        answers: vec![],
        intent_ok: 0,
        intent_total: 0,
        full: vec![],
        tiers: vec![],
    };
    if !questions.is_empty() {
        let prompts: Vec<&str> = questions.iter().map(|q| q.prompt.as_str()).collect();
        for (q, d) in questions
            .iter()
            .zip(model.context_answers(&prompts, &repeat(prompts.len())?)?)
        {
            out.intent_ok += (!d.wants_mask) as u64;
            out.intent_total += 1;
            out.answers
                .push((q.answer.kind.index(), d.answer, q.answer.clone()));
        }
    }
    if requests.is_empty() {
        return Ok(out);
    }
    let prompts: Vec<&str> = requests.iter().map(|r| r.prompt.as_str()).collect();
    let reasoned = model.reason(&prompts, &repeat(prompts.len())?)?;
    for d in decode_answers(&model.reasoner().layout(), &reasoned.answer_logits)? {
        out.intent_ok += d.wants_mask as u64;
        out.intent_total += 1;
    }
    let act = model
        .image_encoder()
        .head(&model.insight_pixels(&scene.image)?, k)?;
    let embedding = model.image_encoder().tail(&act, k)?;
    for (r, m) in requests
        .iter()
        .zip(masks(model, &embedding, &reasoned.seg_embedding)?)
    {
        out.full.push((r.query.subject.index(), overlap(&m, r)?));
    }
    for t in tiers {
        // An Insight packet carries the tier's features (`TierConfig::context_pool`).
        let seg = if t.context_pool == 1 {
            reasoned.seg_embedding.clone()
        } else {
            let sent = avery_packets::tier_features_as_sent(model, &features, &t.name)
                .map_err(packet_err)?;
            model
                .reason(&prompts, &repeat_of(&sent, prompts.len())?)?
                .seg_embedding
        };
        let bottleneck = model.bottleneck(&t.name)?;
        let latent = bottleneck.quantize(&bottleneck.encode(&act)?)?;
        let sent = avery_protocol::InsightPacket::compress_latent(&latent.to_bytes())
            .map_err(|e| avery_model::Error::Config(e.to_string()))?
            .len();
        let embedding = model.insight_tail(&latent, &t.name)?;
        let overlaps = requests
            .iter()
            .zip(masks(model, &embedding, &seg)?)
            .map(|(r, m)| overlap(&m, r))
            .collect::<avery_model::Result<_>>()?;
        out.tiers.push((overlaps, sent));
    }
    Ok(out)
}

/// Scores `model` on scenes `0..scenes` of `split` (all their requests and questions), scenes in
/// parallel.
pub fn evaluate(
    model: &AveryModel,
    split: Split,
    base_seed: u64,
    scenes: usize,
    with_tiers: bool,
) -> avery_model::Result<EvalReport> {
    let cfg = model.config();
    let s = cfg.image.img_size as u32;
    let tiers: Vec<_> = if with_tiers {
        cfg.tiers.clone()
    } else {
        vec![]
    };
    let scored = crate::parallel::map(scenes, crate::parallel::cores(), |index| {
        score_scene(
            model,
            &Scene::generate(
                scene_seed(split, base_seed, index as u64),
                &SceneConfig {
                    width: s,
                    height: s,
                },
            ),
            &tiers,
        )
    })?;
    let mut full = SegmentationMeter::new();
    let mut per_tier: Vec<(SegmentationMeter, u64, usize, u64)> = tiers
        .iter()
        .map(|_| (SegmentationMeter::new(), 0, 0, 0))
        .collect();
    let mut answers = AnswerMeter::new();
    let mut by_kind: Vec<AnswerMeter> = QuestionKind::ALL
        .iter()
        .map(|_| AnswerMeter::new())
        .collect();
    let mut by_subject: Vec<SegmentationMeter> = SubjectKind::ALL
        .iter()
        .map(|_| SegmentationMeter::new())
        .collect();
    let (mut intent_ok, mut intent_total) = (0u64, 0u64);
    for scene in scored {
        for (kind, predicted, truth) in &scene.answers {
            answers.push(predicted, truth);
            by_kind[*kind].push(predicted, truth);
        }
        intent_ok += scene.intent_ok;
        intent_total += scene.intent_total;
        for (subject, o) in scene.full {
            full.push_overlap(o);
            by_subject[subject].push_overlap(o);
        }
        for ((overlaps, wire), (meter, bytes, max, latents)) in
            scene.tiers.into_iter().zip(per_tier.iter_mut())
        {
            *bytes += wire as u64;
            *latents += 1;
            *max = (*max).max(wire);
            for o in overlaps {
                meter.push_overlap(o);
            }
        }
    }
    Ok(EvalReport {
        split,
        base_seed,
        scenes,
        uncompressed: (&full).into(),
        tiers: tiers
            .iter()
            .zip(per_tier)
            .map(|(t, (m, bytes, max, latents))| TierScores {
                name: t.name.clone(),
                ratio: t.ratio,
                levels: t.levels,
                step: t.step,
                context_pool: t.context_pool,
                scores: (&m).into(),
                latent_bytes_mean: bytes as f64 / latents.max(1) as f64,
                latent_bytes_max: max,
            })
            .collect(),
        answer_accuracy: answers.accuracy(),
        answer_questions: answers.total(),
        intent_accuracy: if intent_total == 0 {
            0.0
        } else {
            intent_ok as f64 / intent_total as f64
        },
        by_subject: SubjectKind::ALL
            .iter()
            .zip(&by_subject)
            .filter(|(_, m)| m.samples() > 0)
            .map(|(s, m)| SubjectScores {
                subject: s.name().to_string(),
                scores: m.into(),
            })
            .collect(),
        answers_by_kind: QuestionKind::ALL
            .iter()
            .zip(&by_kind)
            .filter(|(_, m)| m.total() > 0)
            .map(|(k, m)| KindAccuracy {
                kind: k.name().to_string(),
                accuracy: m.accuracy(),
                questions: m.total(),
            })
            .collect(),
    })
}
