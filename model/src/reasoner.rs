//! The reasoner: the multimodal LLM's role in LISA. A fusion transformer over prompt tokens and
//! CLIP tokens with two learned query tokens: `<ANS>` (its state feeds the answer heads that a
//! sentence is rendered from) and `<SEG>` (its state, projected, prompts the mask decoder).

use candle_core::{IndexOp, Module, Tensor, D};
use candle_nn::VarBuilder;
use flood_synth::{
    ContextAnswer, Quadrant, Query, QuestionKind, RoofColour, SubjectKind, MAX_COUNT,
};

use crate::attention::{Activation, EncoderLayer};
use crate::config::ReasonerConfig;
use crate::nn::{self, LayerNorm};

/// Widths of the answer heads, in the order they sit in the logit vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AnswerLayout {
    /// Context-level vs Insight-level prompt (2 logits: context, insight).
    pub intent: usize,
    /// Question kind.
    pub kind: usize,
    /// Subject of the question.
    pub subject: usize,
    /// Roof colour slot of the question (none + colours).
    pub colour: usize,
    /// Region slot of the question (none + quadrants).
    pub region: usize,
    /// Count classes `0..=MAX_COUNT`.
    pub count: usize,
    /// One sigmoid per quadrant.
    pub quadrants: usize,
    /// One sigmoid per roof colour.
    pub roof_colours: usize,
    /// Count classes for each summary subject.
    pub summary: usize,
}

impl AnswerLayout {
    /// The layout flood-synth's ontology implies.
    pub const fn new() -> Self {
        Self {
            intent: 2,
            kind: QuestionKind::COUNT,
            subject: SubjectKind::COUNT,
            colour: RoofColour::COUNT + 1,
            region: Quadrant::COUNT + 1,
            count: MAX_COUNT + 1,
            quadrants: Quadrant::COUNT,
            roof_colours: RoofColour::COUNT,
            summary: flood_synth::SUMMARY_SUBJECTS.len() * (MAX_COUNT + 1),
        }
    }

    /// Total logits.
    pub const fn total(&self) -> usize {
        self.intent
            + self.kind
            + self.subject
            + self.colour
            + self.region
            + self.count
            + self.quadrants
            + self.roof_colours
            + self.summary
    }

    /// `(offset, width)` of every head, in order.
    pub fn ranges(&self) -> AnswerRanges {
        let mut at = 0;
        let mut next = |w: usize| {
            let r = (at, w);
            at += w;
            r
        };
        AnswerRanges {
            intent: next(self.intent),
            kind: next(self.kind),
            subject: next(self.subject),
            colour: next(self.colour),
            region: next(self.region),
            count: next(self.count),
            quadrants: next(self.quadrants),
            roof_colours: next(self.roof_colours),
            summary: next(self.summary),
        }
    }
}

impl Default for AnswerLayout {
    fn default() -> Self {
        Self::new()
    }
}

/// `(offset, width)` of each head inside the logit vector.
#[derive(Debug, Clone, Copy)]
#[allow(missing_docs)]
pub struct AnswerRanges {
    pub intent: (usize, usize),
    pub kind: (usize, usize),
    pub subject: (usize, usize),
    pub colour: (usize, usize),
    pub region: (usize, usize),
    pub count: (usize, usize),
    pub quadrants: (usize, usize),
    pub roof_colours: (usize, usize),
    pub summary: (usize, usize),
}

/// What the reasoner returns for a batch.
#[derive(Debug, Clone)]
pub struct ReasonerOutput {
    /// `[B, AnswerLayout::total()]` answer logits.
    pub answer_logits: Tensor,
    /// `[B, decoder_dim]` the `<SEG>` embedding for the mask decoder.
    pub seg_embedding: Tensor,
}

/// Counting heads of the readout: each scores every image token for the question (sigmoid,
/// not softmax, so the scores add up to a count instead of averaging out).
const COUNT_HEADS: usize = 8;
const COUNT_HEAD_DIM: usize = 16;
/// Per head: the sum over the whole view and over each quadrant.
const COUNT_FEATURES: usize = COUNT_HEADS * 5;

/// A counting readout: attention softmax normalises, so a transformer state alone counts
/// poorly; summing per-token sigmoid relevance (as VQA counting modules do) gives the answer
/// heads counts over the view and each quadrant directly.
#[derive(Debug, Clone)]
struct Counter {
    query: candle_nn::Linear,
    key: candle_nn::Linear,
    fc1: candle_nn::Linear,
    fc2: candle_nn::Linear,
}

impl Counter {
    fn new(d: usize, out: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let inner = COUNT_HEADS * COUNT_HEAD_DIM;
        Ok(Self {
            query: nn::linear(d, inner, true, vb.pp("query"))?,
            key: nn::linear(d, inner, true, vb.pp("key"))?,
            fc1: nn::linear(COUNT_FEATURES, 4 * COUNT_FEATURES, true, vb.pp("fc1"))?,
            fc2: nn::linear(4 * COUNT_FEATURES, out, true, vb.pp("fc2"))?,
        })
    }

    /// `question: [B, d]`, `patches: [B, P, d]` (a square grid, row-major) to `[B, out]` logits.
    fn forward(&self, question: &Tensor, patches: &Tensor) -> candle_core::Result<Tensor> {
        let (b, p, _) = patches.dims3()?;
        let (h, dh) = (COUNT_HEADS, COUNT_HEAD_DIM);
        let q = nn::apply_linear(&self.query, question)?.reshape((b, h, 1, dh))?;
        let k = nn::apply_linear(&self.key, patches)?
            .reshape((b, p, h, dh))?
            .transpose(1, 2)?
            .contiguous()?;
        // Offset so that at initialisation few cells count (sums start near zero, not at P/2).
        let scores = ((q.matmul(&k.transpose(2, 3)?.contiguous()?)? / (dh as f64).sqrt())? - 4.0)?;
        let relevance = candle_nn::ops::sigmoid(&scores)?.reshape((b * h, p))?;
        let total = relevance.sum_keepdim(1)?;
        let quadrants = relevance.matmul(&quadrant_matrix(p, question.device())?)?;
        let features =
            (Tensor::cat(&[&total, &quadrants], 1)?.reshape((b, COUNT_FEATURES))? * 0.25)?;
        nn::apply_linear(
            &self.fc2,
            &nn::gelu(&nn::apply_linear(&self.fc1, &features)?)?,
        )
    }
}

/// `[P, 4]` 0/1: which quadrant (in `Quadrant::index` order) each cell of a square grid lies in.
fn quadrant_matrix(p: usize, device: &candle_core::Device) -> candle_core::Result<Tensor> {
    let g = (p as f64).sqrt().round() as usize;
    let mut m = vec![0f32; p * 4];
    for i in 0..p {
        let (x, y) = ((i % g.max(1)) as f32 + 0.5, (i / g.max(1)) as f32 + 0.5);
        let q = Quadrant::of_point(x / g.max(1) as f32, y / g.max(1) as f32);
        m[i * 4 + q.index()] = 1.0;
    }
    Tensor::from_vec(m, (p, 4), device)
}

/// The fusion transformer.
#[derive(Debug, Clone)]
pub struct Reasoner {
    queries: Tensor,
    type_embedding: Tensor,
    text_proj: candle_nn::Linear,
    mm_proj1: candle_nn::Linear,
    mm_proj2: candle_nn::Linear,
    pooled_proj: candle_nn::Linear,
    layers: Vec<EncoderLayer>,
    norm: LayerNorm,
    answer_head: candle_nn::Linear,
    counter: Counter,
    seg_fc1: candle_nn::Linear,
    seg_fc2: candle_nn::Linear,
    layout: AnswerLayout,
    vision_prefix: bool,
}

impl Reasoner {
    /// Builds the reasoner between a text encoder of width `text_dim`, CLIP tokens of width
    /// `vision_dim`, a pooled CLIP embedding of width `pooled_dim` and a mask decoder of width `decoder_dim`.
    pub fn new(
        cfg: &ReasonerConfig,
        text_dim: usize,
        vision_dim: usize,
        pooled_dim: usize,
        decoder_dim: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let d = cfg.dim;
        let layout = AnswerLayout::new();
        let layers = (0..cfg.num_layers)
            .map(|i| {
                EncoderLayer::new(
                    d,
                    cfg.num_heads,
                    d * 4,
                    Activation::Gelu,
                    1e-5,
                    vb.pp("layers").pp(i),
                )
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            queries: vb.get_with_hints((2, d), "queries", nn::EMBED_INIT)?,
            type_embedding: vb.get_with_hints((4, d), "type_embedding", nn::EMBED_INIT)?,
            text_proj: nn::linear(text_dim, d, true, vb.pp("text_proj"))?,
            mm_proj1: nn::linear(vision_dim, d, true, vb.pp("mm_projector").pp("0"))?,
            mm_proj2: nn::linear(d, d, true, vb.pp("mm_projector").pp("2"))?,
            pooled_proj: nn::linear(pooled_dim, d, true, vb.pp("pooled_proj"))?,
            layers,
            norm: LayerNorm::new(d, 1e-5, vb.pp("norm"))?,
            answer_head: nn::linear(d, layout.total(), true, vb.pp("answer_head"))?,
            counter: Counter::new(d, layout.total(), vb.pp("counter"))?,
            seg_fc1: nn::linear(d, d, true, vb.pp("text_hidden_fcs").pp("0"))?,
            seg_fc2: nn::linear(d, decoder_dim, true, vb.pp("text_hidden_fcs").pp("2"))?,
            layout,
            vision_prefix: cfg.vision_prefix,
        })
    }

    /// The layout of [`ReasonerOutput::answer_logits`].
    pub fn layout(&self) -> AnswerLayout {
        self.layout
    }

    /// `text: [B, L, text_dim]` with `text_mask: [B, L]`, CLIP tokens `vision: [B, N, vision_dim]`
    /// and the pooled CLIP embedding `pooled: [B, pooled_dim]` (one more token).
    pub fn forward(
        &self,
        text: &Tensor,
        text_mask: &Tensor,
        vision: &Tensor,
        pooled: &Tensor,
    ) -> candle_core::Result<ReasonerOutput> {
        let rows = Tensor::arange(0u32, text.dim(0)? as u32, text.device())?;
        self.forward_grouped(text, text_mask, vision, pooled, &rows)
    }

    /// [`Reasoner::forward`] for prompts about fewer frames: `vision: [S, N, vision_dim]` and
    /// `pooled: [S, pooled_dim]` hold each frame once and prompt `i` is about frame
    /// `frame_of[i]` (`[B]` u32). With `vision_prefix` the frames' tokens are computed once per
    /// frame, which is what makes a batch of many questions per frame cheap.
    pub fn forward_grouped(
        &self,
        text: &Tensor,
        text_mask: &Tensor,
        vision: &Tensor,
        pooled: &Tensor,
        frame_of: &Tensor,
    ) -> candle_core::Result<ReasonerOutput> {
        let (b, _, _) = text.dims3()?;
        let (vision, pooled) = if self.vision_prefix {
            (vision.clone(), pooled.clone())
        } else {
            (
                vision.index_select(frame_of, 0)?,
                pooled.index_select(frame_of, 0)?,
            )
        };
        let (_, n, _) = vision.dims3()?;
        let d = self.queries.dim(1)?;
        let typed = |xs: Tensor, t: usize| {
            nn::add_rows(&xs, &self.type_embedding.i(t)?.reshape((1, 1, d))?)
        };
        let queries = typed(
            self.queries
                .unsqueeze(0)?
                .broadcast_as((b, 2, d))?
                .contiguous()?,
            0,
        )?;
        let text = typed(nn::apply_linear(&self.text_proj, text)?, 1)?;
        let vision = nn::gelu(&nn::apply_linear(&self.mm_proj1, &vision)?)?;
        let vision = typed(nn::apply_linear(&self.mm_proj2, &vision)?, 2)?;
        let global = typed(
            nn::apply_linear(&self.pooled_proj, &pooled)?.unsqueeze(1)?,
            3,
        )?;
        let ones = |len: usize| Tensor::ones((b, len), candle_core::DType::F32, text_mask.device());
        let mask = Tensor::cat(
            &[
                &ones(2)?,
                &text_mask.to_dtype(candle_core::DType::F32)?,
                &ones(n + 1)?,
            ],
            1,
        )?;
        let bias = nn::key_padding_bias(&mask)?;
        let (prompt, frame) = if self.vision_prefix {
            let (mut prompt, mut frame) = (
                Tensor::cat(&[&queries, &text], 1)?,
                Tensor::cat(&[&global, &vision], 1)?,
            );
            for layer in &self.layers {
                (prompt, frame) = layer.forward_prefixed(&prompt, Some(&bias), &frame, frame_of)?;
            }
            (
                self.norm.forward(&prompt)?,
                self.norm.forward(&frame)?.index_select(frame_of, 0)?,
            )
        } else {
            let mut xs = Tensor::cat(&[&queries, &text, &global, &vision], 1)?;
            for layer in &self.layers {
                xs = layer.forward(&xs, Some(&bias))?;
            }
            let xs = self.norm.forward(&xs)?;
            let own = xs.dim(1)? - (n + 1);
            (xs.narrow(1, 0, own)?, xs.narrow(1, own, n + 1)?)
        };
        let ans = prompt.i((.., 0, ..))?;
        let seg = prompt.i((.., 1, ..))?;
        // The image's patch tokens are the last n - 1 (after the global and class tokens).
        let patches = frame.narrow(1, 2, n - 1)?;
        let answer_logits =
            (nn::apply_linear(&self.answer_head, &ans)? + self.counter.forward(&ans, &patches)?)?;
        let seg_embedding = nn::apply_linear(
            &self.seg_fc2,
            &nn::apply_linear(&self.seg_fc1, &seg)?.relu()?,
        )?;
        Ok(ReasonerOutput {
            answer_logits,
            seg_embedding,
        })
    }
}

/// What the answer heads say about one prompt.
#[derive(Debug, Clone, PartialEq)]
pub struct Decoded {
    /// Whether the prompt asks for a mask (Insight level), by the model's own intent head.
    pub wants_mask: bool,
    /// Probability of the Insight level.
    pub insight_probability: f32,
    /// The structured answer the sentence is rendered from.
    pub answer: ContextAnswer,
}

fn argmax(xs: &[f32]) -> usize {
    xs.iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |best, (i, &v)| {
            if v > best.1 {
                (i, v)
            } else {
                best
            }
        })
        .0
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Turns one row of answer logits into a structured answer (no annotation involved).
pub fn decode_answer(layout: &AnswerLayout, logits: &[f32]) -> crate::Result<Decoded> {
    if logits.len() != layout.total() {
        return Err(crate::Error::BadShape {
            what: "answer logits",
            expected: layout.total().to_string(),
            got: logits.len().to_string(),
        });
    }
    let r = layout.ranges();
    let head = |(o, w): (usize, usize)| &logits[o..o + w];
    let intent = head(r.intent);
    let insight_probability = {
        let m = intent[0].max(intent[1]);
        let (a, b) = ((intent[0] - m).exp(), (intent[1] - m).exp());
        b / (a + b)
    };
    let kind = QuestionKind::from_index(argmax(head(r.kind))).unwrap_or(QuestionKind::Presence);
    let subject = SubjectKind::from_index(argmax(head(r.subject))).unwrap_or(SubjectKind::People);
    let colour = argmax(head(r.colour));
    let region = argmax(head(r.region));
    let mut quadrants = [false; 4];
    for (q, &l) in quadrants.iter_mut().zip(head(r.quadrants)) {
        *q = sigmoid(l) > 0.5;
    }
    let mut roof_colours = [false; 5];
    for (c, &l) in roof_colours.iter_mut().zip(head(r.roof_colours)) {
        *c = sigmoid(l) > 0.5;
    }
    let mut summary = [0u8; 4];
    let per = MAX_COUNT + 1;
    for (i, s) in summary.iter_mut().enumerate() {
        *s = argmax(&head(r.summary)[i * per..(i + 1) * per]) as u8;
    }
    let answer = ContextAnswer {
        kind,
        query: Query {
            subject,
            roof_colour: if colour == 0 {
                None
            } else {
                RoofColour::from_index(colour - 1)
            },
            region: if region == 0 {
                None
            } else {
                Quadrant::from_index(region - 1)
            },
        },
        count: argmax(head(r.count)) as u8,
        quadrants,
        roof_colours,
        summary,
    };
    Ok(Decoded {
        wants_mask: insight_probability > 0.5,
        insight_probability,
        answer,
    })
}

/// Row-wise [`decode_answer`] over a `[B, total]` logit tensor.
pub fn decode_answers(layout: &AnswerLayout, logits: &Tensor) -> crate::Result<Vec<Decoded>> {
    let rows: Vec<Vec<f32>> = logits.to_dtype(candle_core::DType::F32)?.to_vec2()?;
    rows.iter().map(|r| decode_answer(layout, r)).collect()
}

/// Log-softmax over the last axis of one head (training helper).
pub fn head_log_softmax(
    logits: &Tensor,
    (offset, width): (usize, usize),
) -> candle_core::Result<Tensor> {
    candle_nn::ops::log_softmax(&logits.narrow(D::Minus1, offset, width)?, D::Minus1)
}
