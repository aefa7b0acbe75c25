//! The reasoner's vision prefix: a frame's tokens are computed once for all of its prompts, and
//! that is the same computation as running each prompt alone.

use avery_model::weights::SeededVarMap;
use avery_model::{AveryModel, ContextFeatures, ModelConfig};
use candle_core::{Device, Tensor};

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar()
        .unwrap()
}

fn frames(model: &AveryModel, n: usize, dev: &Device) -> ContextFeatures {
    let cs = model.config().context.image_size;
    let pixels = Tensor::randn(0f32, 1f32, (n, 3, cs, cs), dev).unwrap();
    model.context_encoder().forward(&pixels).unwrap()
}

const PROMPTS: [&str; 4] = [
    "how many people are on the roofs?",
    "highlight the boats",
    "are there vehicles in the north-west?",
    "give me a summary",
];

/// Prompts 0 and 2 are about frame 1, prompts 1 and 3 about frame 0.
fn grouped_equals_one_prompt_at_a_time(vision_prefix: bool) {
    let dev = Device::Cpu;
    let mut cfg = ModelConfig::avery_tiny();
    cfg.reasoner.vision_prefix = vision_prefix;
    let model = AveryModel::new(&cfg, SeededVarMap::new(5).builder(&dev)).unwrap();
    let ctx = frames(&model, 2, &dev);
    let frame_of = Tensor::new(&[1u32, 0, 1, 0], &dev).unwrap();
    let grouped = model.reason_grouped(&PROMPTS, &ctx, &frame_of).unwrap();
    for (i, prompt) in PROMPTS.iter().enumerate() {
        let f = [1usize, 0, 1, 0][i];
        let one = ContextFeatures {
            pooled: ctx.pooled.narrow(0, f, 1).unwrap(),
            tokens: ctx.tokens.narrow(0, f, 1).unwrap(),
        };
        let alone = model.reason(&[prompt], &one).unwrap();
        let row = |t: &Tensor| t.narrow(0, i, 1).unwrap();
        assert!(
            max_diff(&row(&grouped.answer_logits), &alone.answer_logits) < 1e-4,
            "{prompt}: answers differ (prefix {vision_prefix})"
        );
        assert!(
            max_diff(&row(&grouped.seg_embedding), &alone.seg_embedding) < 1e-4,
            "{prompt}: <SEG> differs (prefix {vision_prefix})"
        );
    }
}

#[test]
fn a_shared_vision_prefix_answers_each_prompt_as_if_alone() {
    grouped_equals_one_prompt_at_a_time(true);
}

#[test]
fn without_a_prefix_grouped_prompts_still_see_only_their_frame() {
    grouped_equals_one_prompt_at_a_time(false);
}

#[test]
fn prompts_that_share_a_frame_keep_their_own_answers() {
    // With the prefix the frame's tokens cannot depend on the question, so the prompt side
    // alone must carry it: two prompts of one frame that differ in a word answer differently.
    let dev = Device::Cpu;
    for vision_prefix in [true, false] {
        let mut cfg = ModelConfig::avery_tiny();
        cfg.reasoner.vision_prefix = vision_prefix;
        let model = AveryModel::new(&cfg, SeededVarMap::new(6).builder(&dev)).unwrap();
        let ctx = frames(&model, 1, &dev);
        let frame_of = Tensor::new(&[0u32, 0], &dev).unwrap();
        let out = model
            .reason_grouped(
                &["how many boats are there?", "how many people are there?"],
                &ctx,
                &frame_of,
            )
            .unwrap();
        let (a, b) = (
            out.answer_logits.narrow(0, 0, 1).unwrap(),
            out.answer_logits.narrow(0, 1, 1).unwrap(),
        );
        assert!(
            max_diff(&a, &b) > 1e-4,
            "prefix {vision_prefix}: the prompt is ignored"
        );
    }
}
