//! Training is seeded and resumable: a run stopped and resumed ends with the same weights as
//! one that ran straight through.

use avery_model::ModelConfig;
use avery_train::{train, train_for, NoProgress, TrainConfig};
use candle_core::Device;

fn tiny_run() -> TrainConfig {
    TrainConfig { batch: 2, stage0_steps: 3, distill_steps: 1, finetune_steps: 1, warmup: 1, train_scenes: 16, checkpoint_every: 1, eval_scenes: 1, ..TrainConfig::default() }
}

#[test]
fn stopped_and_resumed_equals_uninterrupted() {
    let model = ModelConfig::avery_tiny();
    let cfg = tiny_run();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let straight = train(&model, &cfg, a.path(), &NoProgress).unwrap();
    // Stop twice: once inside stage 0, once inside stage 1.
    assert!(train_for(&model, &cfg, b.path(), &NoProgress, Some(2)).unwrap().is_none());
    assert!(train_for(&model, &cfg, b.path(), &NoProgress, Some(2)).unwrap().is_none());
    let resumed = train_for(&model, &cfg, b.path(), &NoProgress, None).unwrap().expect("finishes");
    let wa = candle_core::safetensors::load(&straight.weights, &Device::Cpu).unwrap();
    let wb = candle_core::safetensors::load(&resumed.weights, &Device::Cpu).unwrap();
    assert_eq!(wa.len(), wb.len());
    for (name, ta) in &wa {
        let tb = &wb[name];
        let d = (ta.to_dtype(candle_core::DType::F32).unwrap() - tb.to_dtype(candle_core::DType::F32).unwrap())
            .unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(d <= 1e-6, "{name} differs by {d}");
    }
    assert_eq!(straight.eval, resumed.eval);
    // Another configuration cannot resume this run.
    let other = TrainConfig { seed: 1, ..cfg };
    assert!(matches!(train(&model, &other, b.path(), &NoProgress), Err(avery_train::Error::Mismatch(_))));
}
