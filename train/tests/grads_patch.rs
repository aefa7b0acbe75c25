//! The vendored candle-core's backward pass (third_party/candle-core/AVERY-PATCH.md) stores each
//! node's first gradient contribution instead of adding it to zeros. These check that it gives
//! upstream's gradients bit for bit, on small expressions and on real training steps.

use avery_model::losses::MaskLossKernel;
use avery_model::ModelConfig;
use avery_train::{time_gradient_seeding, TrainConfig};
use candle_core::backprop::set_zero_seeded_gradients;
use candle_core::{Device, Tensor, Var};

/// Gradients of `(a - b) * a + a - b * b` (every node has one or two contributions, some added,
/// some subtracted) with the switch as given.
fn expression_grads(zero_seeded: bool) -> (Vec<f32>, Vec<f32>) {
    set_zero_seeded_gradients(zero_seeded);
    let dev = Device::Cpu;
    let a = Var::from_vec(vec![1.5f32, -2.0, 0.25, 3.0], (2, 2), &dev).unwrap();
    let b = Var::from_vec(vec![0.5f32, 4.0, -1.0, 0.0], (2, 2), &dev).unwrap();
    let (at, bt) = (a.as_tensor(), b.as_tensor());
    let f = (((at - bt).unwrap() * at).unwrap() + at).unwrap();
    let f = (f - (bt * bt).unwrap()).unwrap();
    // A transposed view on the way, so a non-contiguous gradient reaches a matmul's backward.
    let w = Tensor::from_vec(vec![1f32, 2.0, -1.0, 0.5], (2, 2), &dev).unwrap();
    let loss = f.t().unwrap().matmul(&w).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    set_zero_seeded_gradients(false);
    let flat = |v: &Var| grads.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    (flat(&a), flat(&b))
}

#[test]
fn an_expression_has_upstreams_gradients_and_the_right_ones() {
    let (pa, pb) = expression_grads(false);
    let (ua, ub) = expression_grads(true);
    assert_eq!((&pa, &pb), (&ua, &ub));
    // d loss / d f[i][j] is the sum of row i of w = [[1, 2], [-1, 0.5]].
    let a = [1.5f32, -2.0, 0.25, 3.0];
    let b = [0.5f32, 4.0, -1.0, 0.0];
    let upstream = [3.0f32, 3.0, -0.5, -0.5];
    for i in 0..4 {
        assert_eq!(pa[i], upstream[i] * (2.0 * a[i] - b[i] + 1.0), "d/da[{i}]");
        assert_eq!(pb[i], upstream[i] * (-a[i] - 2.0 * b[i]), "d/db[{i}]");
    }
}

fn small_run() -> TrainConfig {
    TrainConfig { batch: 2, shards: 2, per_scene: 2, answer_steps: 1, answer_lr: 5e-4, answer_seg_weight: 10.0, ..TrainConfig::default() }
}

#[test]
fn a_stage0_step_has_upstreams_gradients() {
    // With the shipped recipe's fused mask loss (the other test keeps the composed one).
    let cfg = TrainConfig { mask_loss: MaskLossKernel::Fused, ..small_run() };
    let seconds = time_gradient_seeding(&ModelConfig::avery_tiny(), &cfg, 0, 1).unwrap();
    assert_eq!(seconds.map(|s| s.len()), [1, 1]);
}

#[test]
fn distillation_and_answers_steps_have_upstreams_gradients() {
    let cfg = ModelConfig::avery_tiny();
    let answers = 1 + 2 * cfg.tiers.len();
    for phase in [1, answers] {
        time_gradient_seeding(&cfg, &small_run(), phase, 1).unwrap_or_else(|e| panic!("phase {phase}: {e}"));
    }
}
