//! The split is exact: for every block k, tail(head(x, k), k) equals the unsplit encoder.

use avery_model::weights::{seeded_inference, SeededVarMap};
use avery_model::{ImageEncoder, ImageEncoderConfig};
use candle_core::{Device, Tensor};

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn max_abs(a: &Tensor) -> f32 {
    a.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn check_every_split(cfg: &ImageEncoderConfig, seed: u64, batch: usize) {
    let dev = Device::Cpu;
    let enc = seeded_inference(seed, &dev, |vb| {
        ImageEncoder::new(cfg, vb.pp("image_encoder"))
    })
    .unwrap();
    let s = cfg.img_size;
    let x = Tensor::randn(0f32, 1f32, (batch, 3, s, s), &dev).unwrap();
    let full = enc.forward(&x).unwrap();
    assert_eq!(full.dims(), &[batch, cfg.out_chans, cfg.grid(), cfg.grid()]);
    let scale = max_abs(&full).max(1e-3);
    for k in 0..=cfg.depth {
        let act = enc.head(&x, k).unwrap();
        assert_eq!(
            act.dims(),
            &[batch, cfg.grid(), cfg.grid(), cfg.embed_dim],
            "activation shape at k={k}"
        );
        let split = enc.tail(&act, k).unwrap();
        let err = max_abs_diff(&full, &split);
        assert!(
            err <= 1e-5 * scale + 1e-6,
            "split at k={k}: max |diff| {err} (scale {scale})"
        );
    }
}

#[test]
fn avery_tiny_split_is_exact_at_every_block() {
    check_every_split(&ImageEncoderConfig::avery_tiny(), 1, 2);
}

#[test]
fn windows_that_need_padding_split_exactly() {
    // 16x16 tokens in 6x6 windows: every windowed block pads to 18x18.
    let cfg = ImageEncoderConfig {
        window_size: 6,
        ..ImageEncoderConfig::avery_tiny()
    };
    check_every_split(&cfg, 2, 1);
}

#[test]
fn sam_vit_b_split_is_exact_at_every_block() {
    // ViT-B's real widths, depth, heads, window and global blocks; a 224 px input (one window)
    // keeps the 13 split points affordable on two cores.
    let cfg = ImageEncoderConfig {
        img_size: 224,
        ..ImageEncoderConfig::sam_vit_b()
    };
    check_every_split(&cfg, 3, 1);
}

#[test]
fn bad_split_and_bad_shapes_are_errors() {
    let dev = Device::Cpu;
    let cfg = ImageEncoderConfig::avery_tiny();
    let enc = ImageEncoder::new(&cfg, SeededVarMap::new(4).builder(&dev)).unwrap();
    let x = Tensor::zeros((1, 3, 128, 128), candle_core::DType::F32, &dev).unwrap();
    assert!(matches!(
        enc.head(&x, 5),
        Err(avery_model::Error::SplitOutOfRange { k: 5, depth: 4 })
    ));
    let wrong = Tensor::zeros((1, 3, 64, 64), candle_core::DType::F32, &dev).unwrap();
    assert!(matches!(
        enc.head(&wrong, 1),
        Err(avery_model::Error::BadShape { .. })
    ));
    let act = Tensor::zeros((1, 16, 16, 95), candle_core::DType::F32, &dev).unwrap();
    assert!(matches!(
        enc.tail(&act, 1),
        Err(avery_model::Error::BadShape { .. })
    ));
}
