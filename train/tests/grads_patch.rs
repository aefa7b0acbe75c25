//! The vendored candle-core (third_party/candle-core/AVERY-PATCH.md) stores each node's first
//! gradient contribution instead of adding it to zeros, and sums over leading dimensions in runs
//! instead of dividing per element. These check that it gives upstream's sums and gradients bit
//! for bit, on small expressions and on real training steps.

use avery_model::losses::MaskLossKernel;
use avery_model::ModelConfig;
use avery_train::{time_candle_patches, AnswersPhase, CandlePatch, TrainConfig};
use candle_core::backprop::set_zero_seeded_gradients;
use candle_core::cpu_backend::set_indexed_reduce_sum;
use candle_core::{Device, Tensor, Var};

/// The switches are process-wide and the tests run on threads side by side: each test holds
/// this, so no other test flips a switch under it.
static SWITCHES: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn switches() -> std::sync::MutexGuard<'static, ()> {
    SWITCHES.lock().unwrap_or_else(|e| e.into_inner())
}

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
    let flat = |v: &Var| {
        grads
            .get(v.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    (flat(&a), flat(&b))
}

#[test]
fn an_expression_has_upstreams_gradients_and_the_right_ones() {
    let _switches = switches();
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
    TrainConfig {
        batch: 2,
        shards: 2,
        per_scene: 2,
        answers: Some(AnswersPhase::new(1, 5e-4, 10.0)),
        ..TrainConfig::default()
    }
}

#[test]
fn a_stage0_step_has_upstreams_gradients() {
    let _switches = switches();
    // With the shipped recipe's fused mask loss (the other test keeps the composed one).
    let cfg = TrainConfig {
        mask_loss: MaskLossKernel::Fused,
        ..small_run()
    };
    let seconds =
        time_candle_patches(&ModelConfig::avery_tiny(), &cfg, 0, 1, &CandlePatch::ALL).unwrap();
    assert_eq!(seconds.map(|s| s.len()), [1, 1]);
}

#[test]
fn distillation_and_answers_steps_have_upstreams_gradients() {
    let _switches = switches();
    let cfg = ModelConfig::avery_tiny();
    let answers = 1 + 2 * cfg.tiers.len();
    for phase in [1, answers] {
        time_candle_patches(&cfg, &small_run(), phase, 1, &CandlePatch::ALL)
            .unwrap_or_else(|e| panic!("phase {phase}: {e}"));
    }
}

/// `sum_keepdim(dims)` of `x` with upstream's indexed sum or the patch's runs.
fn sum_bits(x: &Tensor, dims: &[usize], indexed: bool) -> Vec<u32> {
    set_indexed_reduce_sum(indexed);
    let out = x.sum_keepdim(dims.to_vec()).unwrap();
    set_indexed_reduce_sum(false);
    out.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

#[test]
fn sums_over_leading_and_inner_dimensions_are_upstreams_bit_for_bit() {
    let _switches = switches();
    let dev = Device::Cpu;
    // Values of mixed magnitude, so that another order of additions would round differently.
    let shape = [3usize, 5, 4, 7];
    let n: usize = shape.iter().product();
    let values: Vec<f32> = (0..n)
        .map(|i| ((i as f32 * 0.618_034).fract() - 0.5) * 10f32.powi((i % 7) as i32 - 3))
        .collect();
    let x = Tensor::from_vec(values.clone(), &shape, &dev).unwrap();
    for dims in [
        vec![0],
        vec![1],
        vec![2],
        vec![0, 1],
        vec![0, 2],
        vec![1, 2],
        vec![0, 3],
        vec![1, 3],
        vec![0, 1, 3],
        vec![0, 2, 3],
        vec![0, 1, 2],
    ] {
        let (runs, indexed) = (sum_bits(&x, &dims, false), sum_bits(&x, &dims, true));
        assert_eq!(runs, indexed, "sum over {dims:?}");
        // And both are the sums, in f64 within rounding.
        let out = x.sum_keepdim(dims.clone()).unwrap();
        let reference = Tensor::from_vec(
            values.iter().map(|&v| v as f64).collect::<Vec<_>>(),
            &shape,
            &dev,
        )
        .unwrap()
        .sum_keepdim(dims.clone())
        .unwrap();
        let (a, b) = (
            out.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            reference.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
        );
        assert_eq!(a.len(), b.len());
        for (a, b) in a.iter().zip(&b) {
            assert!(
                (*a as f64 - b).abs() <= 1e-5 * (1.0 + b.abs()),
                "sum over {dims:?}: {a} against {b}"
            );
        }
    }
    // The values tell orders of addition apart: over dimension 0 backwards, some sums differ
    // in their last bits, so the equalities above check the order as well as the values.
    let inner = n / shape[0];
    let backwards: Vec<u32> = (0..inner)
        .map(|j| {
            (0..shape[0])
                .rev()
                .fold(0f32, |acc, i| acc + values[i * inner + j])
                .to_bits()
        })
        .collect();
    assert_ne!(backwards, sum_bits(&x, &[0], false));
    // A size-1 dimension among the reduced ones, and a one-element run.
    let y = Tensor::from_vec(values[..60].to_vec(), (5, 1, 12), &dev).unwrap();
    for dims in [vec![0, 1], vec![1], vec![0]] {
        assert_eq!(
            sum_bits(&y, &dims, false),
            sum_bits(&y, &dims, true),
            "sum over {dims:?} of [5, 1, 12]"
        );
    }
    // Empty tensors sum to zeros of the kept shape either way.
    let empty = Tensor::zeros((0, 4), candle_core::DType::F32, &dev).unwrap();
    assert_eq!(sum_bits(&empty, &[0], false), vec![0u32; 4]);
}
