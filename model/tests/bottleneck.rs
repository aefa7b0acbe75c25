//! Bottlenecks: shapes, payload size = round(r C) H W plus a small header, bounded
//! quantization error, and strict parsing of payload bytes.

use avery_model::weights::SeededVarMap;
use avery_model::{kept_channels, Bottleneck, QuantizedLatent, HEADER_BYTES, PER_CHANNEL_BYTES};
use candle_core::{Device, Tensor};

#[test]
fn round_trip_shapes_and_payload_bytes_for_any_ratio() {
    let dev = Device::Cpu;
    let vars = SeededVarMap::new(11);
    let (h, w, c) = (16, 16, 96);
    let act = Tensor::randn(0f32, 1f32, (1, h, w, c), &dev).unwrap();
    for ratio in [0.25, 0.10, 0.05, 0.5, 0.01, 1.0] {
        let b = Bottleneck::new(ratio, c, vars.builder(&dev).pp(format!("b{ratio}"))).unwrap();
        let kept = ((ratio * c as f64).round() as usize).max(1);
        assert_eq!(b.channels(), kept);
        assert_eq!(kept_channels(ratio, c), kept);
        let latent = b.encode(&act).unwrap();
        assert_eq!(latent.dims(), &[1, kept, h, w]);
        let q = QuantizedLatent::quantize(&latent).unwrap();
        let bytes = q.to_bytes();
        assert_eq!(
            bytes.len(),
            kept * h * w + HEADER_BYTES + PER_CHANNEL_BYTES * kept,
            "ratio {ratio}"
        );
        assert_eq!(bytes.len(), q.wire_len());
        let back = QuantizedLatent::from_bytes(&bytes).unwrap();
        assert_eq!(back, q);
        let restored = b.decode(&back.dequantize(&dev).unwrap()).unwrap();
        assert_eq!(restored.dims(), &[1, h, w, c]);
    }
}

#[test]
fn paper_tiers_on_avery_tiny_keep_24_10_5_channels() {
    assert_eq!(kept_channels(0.25, 96), 24);
    assert_eq!(kept_channels(0.10, 96), 10);
    assert_eq!(kept_channels(0.05, 96), 5);
}

#[test]
fn quantization_error_is_bounded_by_the_step() {
    let dev = Device::Cpu;
    let latent = (Tensor::randn(0f32, 3f32, (1, 7, 9, 11), &dev).unwrap() + 0.5).unwrap();
    let q = QuantizedLatent::quantize(&latent).unwrap();
    let back = q.dequantize(&dev).unwrap();
    let orig: Vec<f32> = latent.flatten_all().unwrap().to_vec1().unwrap();
    let rec: Vec<f32> = back.flatten_all().unwrap().to_vec1().unwrap();
    let plane = 9 * 11;
    let mut sum = 0f64;
    for (i, (a, b)) in orig.iter().zip(&rec).enumerate() {
        let step = q.scales[i / plane];
        let err = (a - b).abs();
        // Rounding costs at most half a step; the clamp at the top code at most one step.
        assert!(
            err <= step * 1.0001,
            "element {i}: error {err} > step {step}"
        );
        sum += (err / step) as f64;
    }
    let mean_in_steps = sum / orig.len() as f64;
    assert!(
        mean_in_steps < 0.3,
        "mean error {mean_in_steps} steps: rounding should average ~0.25"
    );
    // Zero is exact.
    let zeros = Tensor::zeros((1, 2, 3, 3), candle_core::DType::F32, &dev).unwrap();
    let qz = QuantizedLatent::quantize(&zeros).unwrap();
    assert!(qz
        .dequantize(&dev)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .all(|v| *v == 0.0));
}

#[test]
fn constant_channels_round_trip() {
    let dev = Device::Cpu;
    let t = (Tensor::ones((1, 3, 4, 4), candle_core::DType::F32, &dev).unwrap() * -2.5).unwrap();
    let q = QuantizedLatent::quantize(&t).unwrap();
    let back: Vec<f32> = q
        .dequantize(&dev)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    for v in back {
        assert!((v + 2.5).abs() <= q.scales[0] * 0.5001);
    }
}

#[test]
fn malformed_payloads_are_rejected_without_panicking() {
    let dev = Device::Cpu;
    let t = Tensor::randn(0f32, 1f32, (1, 4, 5, 6), &dev).unwrap();
    let good = QuantizedLatent::quantize(&t).unwrap().to_bytes();
    assert!(QuantizedLatent::from_bytes(&[]).is_err());
    assert!(QuantizedLatent::from_bytes(b"XX\0\0\0\0\0\0").is_err());
    assert!(QuantizedLatent::from_bytes(&good[..good.len() - 1]).is_err());
    let mut longer = good.clone();
    longer.push(0);
    assert!(QuantizedLatent::from_bytes(&longer).is_err());
    let mut zero_dim = good.clone();
    zero_dim[2] = 0;
    zero_dim[3] = 0;
    assert!(QuantizedLatent::from_bytes(&zero_dim).is_err());
    let mut nan_scale = good.clone();
    nan_scale[8..12].copy_from_slice(&f32::NAN.to_le_bytes());
    assert!(QuantizedLatent::from_bytes(&nan_scale).is_err());
    // Every truncation of a valid payload is an error, never a panic.
    for n in 0..good.len() {
        assert!(QuantizedLatent::from_bytes(&good[..n]).is_err());
    }
    let batch = Tensor::zeros((2, 1, 2, 2), candle_core::DType::F32, &dev).unwrap();
    assert!(QuantizedLatent::quantize(&batch).is_err());
}

#[test]
fn fake_quantize_matches_the_real_round_trip() {
    let dev = Device::Cpu;
    let t = Tensor::randn(0f32, 2f32, (1, 3, 4, 5), &dev).unwrap();
    let fake: Vec<f32> = avery_model::fake_quantize(&t)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let q = QuantizedLatent::quantize(&t).unwrap();
    let real: Vec<f32> = q
        .dequantize(&dev)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    for (i, (a, b)) in fake.iter().zip(&real).enumerate() {
        assert!(
            (a - b).abs() <= q.scales[i / 20] * 1.0001 + 1e-6,
            "element {i}: {a} vs {b}"
        );
    }
}

/// A shared step gives every channel the widest one's step: the widest spans all the codes, a
/// channel a tenth as wide about a tenth of them, each value within half a step, and the
/// training round trip agrees with the drone's.
#[test]
fn a_shared_step_spends_few_codes_on_narrow_channels() {
    use avery_model::{fake_quantize_with, QuantStep};
    let dev = Device::Cpu;
    let (h, w, levels) = (8, 8, 32u16);
    let wide = Tensor::randn(0f32, 4f32, (1, 1, h, w), &dev).unwrap();
    let narrow = Tensor::randn(0f32, 0.4f32, (1, 1, h, w), &dev).unwrap();
    let t = Tensor::cat(&[&wide, &narrow], 1).unwrap();
    let per_channel = QuantizedLatent::quantize_with(&t, levels, QuantStep::PerChannel).unwrap();
    assert_eq!(
        per_channel,
        QuantizedLatent::quantize_levels(&t, levels).unwrap()
    );
    let q = QuantizedLatent::quantize_with(&t, levels, QuantStep::Shared).unwrap();
    assert_eq!(q.scales[0], q.scales[1]);
    assert_eq!(q.scales[0], per_channel.scales[0]);
    let plane = h * w;
    let distinct = |ch: usize| {
        q.codes[ch * plane..(ch + 1) * plane]
            .iter()
            .collect::<std::collections::BTreeSet<_>>()
            .len()
    };
    let (lo, hi) = (
        q.codes[..plane].iter().min().unwrap(),
        q.codes[..plane].iter().max().unwrap(),
    );
    assert_eq!(
        (*lo, *hi),
        (0, (levels - 1) as u8),
        "the widest channel spans every code"
    );
    assert!(
        distinct(1) <= levels as usize / 4,
        "a narrow channel uses few codes: {}",
        distinct(1)
    );
    let values: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
    let real: Vec<f32> = q
        .dequantize(&dev)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let fake: Vec<f32> = fake_quantize_with(&t, levels, QuantStep::Shared)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    for (i, ((v, r), f)) in values.iter().zip(&real).zip(&fake).enumerate() {
        assert!(
            (v - r).abs() <= q.scales[0] * 0.5001 + 1e-6,
            "element {i}: {v} decoded as {r}"
        );
        assert!(
            (r - f).abs() <= 1e-4 * q.scales[0],
            "element {i}: drone {r}, training {f}"
        );
    }
    let back = QuantizedLatent::from_bytes(&q.to_bytes()).unwrap();
    assert_eq!(back, q, "the wire layout carries a shared step unchanged");
}

/// On the wire the codes are position-major (each position's channels together, which zstd
/// compresses better); in memory they stay channel-major. The version-2 channel-major bytes
/// (magic "Q8") are refused by name, never read as the other order.
#[test]
fn codes_travel_position_major_and_the_channel_major_layout_is_refused() {
    let (c, h, w) = (3, 2, 2);
    let q = QuantizedLatent {
        channels: c,
        height: h,
        width: w,
        scales: vec![1.0; c],
        zero_points: vec![0; c],
        // Channel-major: channel k's four codes are 10k, 10k + 1, 10k + 2, 10k + 3.
        codes: (0..c)
            .flat_map(|k| (0..h * w).map(move |p| (10 * k + p) as u8))
            .collect(),
    };
    let bytes = q.to_bytes();
    assert_eq!(&bytes[..2], b"QP");
    let codes = &bytes[HEADER_BYTES + PER_CHANNEL_BYTES * c..];
    assert_eq!(codes, [0, 10, 20, 1, 11, 21, 2, 12, 22, 3, 13, 23]);
    assert_eq!(QuantizedLatent::from_bytes(&bytes).unwrap(), q);
    let mut old = bytes.clone();
    old[..2].copy_from_slice(b"Q8");
    let refused = QuantizedLatent::from_bytes(&old).unwrap_err().to_string();
    assert!(refused.contains("channel-major"), "{refused}");
}
