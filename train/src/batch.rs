//! Training batches drawn from flood-synth's train split: up to `per_scene` Insight requests and
//! Context questions per scene, as tensors. The image encoders run once per scene; every request
//! of a scene reuses its embedding, so mask supervision grows for the cost of the light decoder.

use avery_model::losses::AnswerTargets;
use avery_model::{clip_pixels, sam_pixels, ModelConfig};
use candle_core::{DType, Device, Tensor};
use flood_synth::{scene_seed, ContextAnswer, Query, Scene, SceneConfig, Split, DENSE_CHANNELS};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The most Insight requests or Context questions a scene lists of its own
/// ([`Scene::insight_requests`], [`Scene::context_questions`]: 3 to 6 of each).
pub const SCENE_PROMPTS: usize = 6;

/// One batch of `B` scenes with `R` Insight requests and `Q` Context questions drawn from them.
pub struct Batch {
    /// `[B, 3, S, S]` Insight encoder input.
    pub pixels: Tensor,
    /// `[B, 3, s, s]` Context encoder input.
    pub context_pixels: Tensor,
    /// `R + Q` prompts: Insight requests first, then Context questions.
    pub prompts: Vec<String>,
    /// `[R]` (u32) the scene of each Insight request.
    pub request_scene: Tensor,
    /// `[R + Q]` (u32) the scene of each prompt.
    pub prompt_scene: Tensor,
    /// `R`.
    pub requests: usize,
    /// `[R, S, S]` 0/1 targets of the Insight requests.
    pub targets: Tensor,
    /// `[R, S, S]` 1 where a pixel is scored.
    pub valid: Tensor,
    /// Answer-head targets for the `R + Q` prompts.
    pub answers: AnswerTargets,
    /// `[B, DENSE_CHANNELS, d, d]` soft labels of every subject (the auxiliary Insight head).
    pub dense: Tensor,
    /// `[B, DENSE_CHANNELS, g*g]` per Context cell (the auxiliary Context head).
    pub cells: Tensor,
}

/// `[C, S, S]` 0/1 labels average-pooled to `[C, d, d]` (`S` a multiple of `d`).
fn pool_labels(labels: &[u8], s: usize, d: usize) -> Vec<f32> {
    let f = (s / d).max(1);
    let c = labels.len() / (s * s);
    let mut out = vec![0f32; c * d * d];
    let scale = 1.0 / (f * f) as f32;
    for ch in 0..c {
        for y in 0..s.min(d * f) {
            for x in 0..s.min(d * f) {
                if labels[ch * s * s + y * s + x] != 0 {
                    out[ch * d * d + (y / f) * d + x / f] += scale;
                }
            }
        }
    }
    out
}

fn colour_class(q: &Query) -> u32 {
    q.roof_colour.map_or(0, |c| c.index() as u32 + 1)
}

fn region_class(q: &Query) -> u32 {
    q.region.map_or(0, |r| r.index() as u32 + 1)
}

struct Rows {
    intent: Vec<u32>,
    parse: Vec<u32>,
    count: Vec<u32>,
    bits: Vec<f32>,
    summary: Vec<u32>,
    has_answer: Vec<f32>,
}

impl Rows {
    fn new() -> Self {
        Self {
            intent: vec![],
            parse: vec![],
            count: vec![],
            bits: vec![],
            summary: vec![],
            has_answer: vec![],
        }
    }

    fn push(&mut self, insight: bool, query: &Query, answer: Option<&ContextAnswer>) {
        self.intent.push(insight as u32);
        let kind = answer.map_or(0, |a| a.kind.index() as u32);
        self.parse.extend([
            kind,
            query.subject.index() as u32,
            colour_class(query),
            region_class(query),
        ]);
        match answer {
            Some(a) => {
                self.count.push(a.count as u32);
                self.bits.extend(
                    a.quadrants
                        .iter()
                        .chain(&a.roof_colours)
                        .map(|&b| b as u8 as f32),
                );
                self.summary.extend(a.summary.iter().map(|&c| c as u32));
                self.has_answer.push(1.0);
            }
            None => {
                self.count.push(0);
                self.bits.extend([0.0; 9]);
                self.summary.extend([0; 4]);
                self.has_answer.push(0.0);
            }
        }
    }

    fn tensors(self, device: &Device) -> candle_core::Result<AnswerTargets> {
        let n = self.intent.len();
        Ok(AnswerTargets {
            intent: Tensor::from_vec(self.intent, n, device)?,
            parse: Tensor::from_vec(self.parse, (n, 4), device)?,
            count: Tensor::from_vec(self.count, n, device)?,
            bits: Tensor::from_vec(self.bits, (n, 9), device)?,
            summary: Tensor::from_vec(self.summary, (n, 4), device)?,
            has_answer: Tensor::from_vec(self.has_answer, n, device)?,
        })
    }
}

/// Draws batch number `step` deterministically from the train split of `base_seed`, with up to
/// `per_scene` requests and questions of each scene (drawn without replacement).
pub fn train_batch(
    model: &ModelConfig,
    base_seed: u64,
    train_scenes: u64,
    step: u64,
    batch: usize,
    per_scene: usize,
    device: &Device,
) -> candle_core::Result<Batch> {
    train_batch_drawing(
        model,
        base_seed,
        train_scenes,
        step,
        batch,
        per_scene,
        per_scene,
        device,
    )
}

/// [`train_batch`] with up to `requests` Insight requests and `questions` Context questions of
/// each scene. Up to [`SCENE_PROMPTS`] of either are drawn from the scene's own 3 to 6; more ask
/// the scene for that many ([`Scene::insight_requests_at_least`],
/// [`Scene::context_questions_at_least`]), which it gives while it has queries left.
#[allow(clippy::too_many_arguments)]
pub fn train_batch_drawing(
    model: &ModelConfig,
    base_seed: u64,
    train_scenes: u64,
    step: u64,
    batch: usize,
    requests: usize,
    questions: usize,
    device: &Device,
) -> candle_core::Result<Batch> {
    let s = model.image.img_size;
    let scene_cfg = SceneConfig {
        width: s as u32,
        height: s as u32,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(base_seed ^ step.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    let (mut pixels, mut context_pixels, mut targets, mut valid) = (vec![], vec![], vec![], vec![]);
    let (mut insight_prompts, mut context_prompts) = (vec![], vec![]);
    let (mut dense, mut cells) = (vec![], vec![]);
    let dense_side = crate::aux::AuxHeads::dense_side(model);
    let grid = model.context.image_size / model.context.patch_size;
    let (mut insight_rows, mut context_rows) = (Rows::new(), Rows::new());
    let (mut request_scene, mut question_scene) = (vec![], vec![]);
    let (requests, questions) = (requests.max(1), questions.max(1));
    let mut index = step.wrapping_mul(batch as u64);
    while pixels.len() < batch {
        let scene = Scene::generate(
            scene_seed(Split::Train, base_seed, index % train_scenes.max(1)),
            &scene_cfg,
        );
        index += 1;
        let scene_requests = if requests > SCENE_PROMPTS {
            scene.insight_requests_at_least(requests)
        } else {
            scene.insight_requests()
        };
        let scene_questions = if questions > SCENE_PROMPTS {
            scene.context_questions_at_least(questions)
        } else {
            scene.context_questions()
        };
        if scene_requests.is_empty() || scene_questions.is_empty() {
            continue;
        }
        let scene_row = pixels.len() as u32;
        pixels.push(sam_pixels(&scene.image, s, device)?);
        context_pixels.push(clip_pixels(&scene.image, model.context.image_size, device)?);
        dense.extend(pool_labels(&scene.dense_labels(), s, dense_side));
        cells.extend(scene.cell_labels(grid));
        for i in pick(&mut rng, scene_requests.len(), requests) {
            let r = &scene_requests[i];
            targets.push(Tensor::from_vec(
                r.target.iter().map(|&v| v as f32).collect::<Vec<_>>(),
                (1, s, s),
                device,
            )?);
            valid.push(Tensor::from_vec(
                r.ignore.iter().map(|&v| 1.0 - v as f32).collect::<Vec<_>>(),
                (1, s, s),
                device,
            )?);
            insight_prompts.push(r.prompt.clone());
            insight_rows.push(true, &r.query, None);
            request_scene.push(scene_row);
        }
        for i in pick(&mut rng, scene_questions.len(), questions) {
            let q = &scene_questions[i];
            context_prompts.push(q.prompt.clone());
            context_rows.push(false, &q.answer.query, Some(&q.answer));
            question_scene.push(scene_row);
        }
    }
    let requests = insight_prompts.len();
    let mut prompt_scene = request_scene.clone();
    prompt_scene.extend(question_scene);
    let mut rows = insight_rows;
    rows.intent.extend(context_rows.intent);
    rows.parse.extend(context_rows.parse);
    rows.count.extend(context_rows.count);
    rows.bits.extend(context_rows.bits);
    rows.summary.extend(context_rows.summary);
    rows.has_answer.extend(context_rows.has_answer);
    insight_prompts.extend(context_prompts);
    Ok(Batch {
        pixels: Tensor::cat(&pixels, 0)?,
        context_pixels: Tensor::cat(&context_pixels, 0)?,
        prompts: insight_prompts,
        request_scene: Tensor::from_vec(request_scene, requests, device)?,
        prompt_scene: Tensor::new(prompt_scene.as_slice(), device)?,
        requests,
        targets: Tensor::cat(&targets, 0)?.to_dtype(DType::F32)?,
        valid: Tensor::cat(&valid, 0)?,
        answers: rows.tensors(device)?,
        dense: Tensor::from_vec(
            dense,
            (batch, DENSE_CHANNELS, dense_side, dense_side),
            device,
        )?,
        cells: Tensor::from_vec(cells, (batch, DENSE_CHANNELS, grid * grid), device)?,
    })
}

/// `k` distinct indices of `0..n` in random order (all of them when `k >= n`).
fn pick(rng: &mut ChaCha8Rng, n: usize, k: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..n).collect();
    for i in 0..k.min(n) {
        let j = rng.random_range(i..n);
        idx.swap(i, j);
    }
    idx.truncate(k.min(n));
    idx
}
