//! The split pipeline end to end on the built-in configuration (seeded random weights):
//! drone head -> bytes -> server tail -> reasoner -> mask / sentence; seeded initialisation is
//! reproducible; weights survive a save/load round trip.

use avery_model::weights::{self, SeededVarMap};
use avery_model::{AveryModel, ModelConfig, QuantizedLatent};
use candle_core::{DType, Device, Tensor};
use flood_synth::{Scene, SceneConfig};

fn frame() -> image::RgbImage {
    Scene::generate(
        42,
        &SceneConfig {
            width: 128,
            height: 128,
        },
    )
    .image
}

fn tiny(seed: u64) -> (AveryModel, SeededVarMap) {
    let vars = SeededVarMap::new(seed);
    AveryModel::new(&ModelConfig::avery_tiny(), vars.builder(&Device::Cpu)).unwrap();
    let model = AveryModel::new(
        &ModelConfig::avery_tiny(),
        vars.frozen(&Device::Cpu).unwrap(),
    )
    .unwrap();
    (model, vars)
}

#[test]
fn insight_packet_crosses_as_bytes_and_gives_a_full_size_mask() {
    let (model, _) = tiny(3);
    let img = frame();
    let ctx = model.context_features(&img).unwrap();
    assert_eq!(ctx.pooled.dims(), &[1, 64]);
    assert_eq!(ctx.tokens.dims(), &[1, 65, 64]);
    for tier in ["high_accuracy", "balanced", "high_throughput"] {
        let latent = model.insight_head(&img, tier).unwrap();
        let wire = latent.to_bytes();
        let received = QuantizedLatent::from_bytes(&wire).unwrap();
        let embedding = model.insight_tail(&received, tier).unwrap();
        assert_eq!(embedding.dims(), &[1, 64, 16, 16]);
        let (mask, reply) = model
            .segment("highlight the people on the grey roof", &ctx, &embedding)
            .unwrap();
        assert_eq!(
            (mask.width, mask.height, mask.mask.len()),
            (128, 128, 128 * 128)
        );
        assert!(mask.mask.iter().all(|&m| m <= 1));
        // The sentence says what the mask holds: nothing, or how many regions.
        let empty = mask.mask.iter().all(|&m| m == 0);
        assert!(
            if empty {
                reply.text.starts_with("Found no ")
            } else {
                reply.text.starts_with("Highlighted: ") && reply.text.contains("% of the frame")
            },
            "{}",
            reply.text
        );
    }
    let sizes: Vec<usize> = ["high_accuracy", "balanced", "high_throughput"]
        .iter()
        .map(|t| model.insight_head(&img, t).unwrap().wire_len())
        .collect();
    assert!(sizes[0] > sizes[1] && sizes[1] > sizes[2], "{sizes:?}");
    assert!(model.insight_head(&img, "ultra").is_err());
}

#[test]
fn answers_are_sentences_rendered_from_the_heads() {
    let (model, _) = tiny(4);
    let ctx = model.context_features(&frame()).unwrap();
    let a = model
        .answer("are there people on the roofs?", &ctx)
        .unwrap();
    assert_eq!(a.text, a.decoded.answer.render());
    assert!(a.text.ends_with('.'), "{}", a.text);
    assert!((0.0..=1.0).contains(&a.decoded.insight_probability));
}

#[test]
fn a_latent_of_the_wrong_tier_is_refused() {
    let (model, _) = tiny(5);
    let latent = model.insight_head(&frame(), "high_throughput").unwrap();
    assert!(model.insight_tail(&latent, "high_accuracy").is_err());
}

#[test]
fn seeded_initialisation_is_reproducible() {
    let (a, _) = tiny(9);
    let (b, _) = tiny(9);
    let (c, _) = tiny(10);
    let img = frame();
    let la = a.insight_head(&img, "balanced").unwrap();
    assert_eq!(la, b.insight_head(&img, "balanced").unwrap());
    assert_ne!(la, c.insight_head(&img, "balanced").unwrap());
}

#[test]
fn weights_round_trip_through_safetensors() {
    let (model, vars) = tiny(12);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("avery-tiny.safetensors");
    weights::save(vars.varmap(), &path, DType::F32).unwrap();
    let loaded = AveryModel::load(
        &ModelConfig::avery_tiny(),
        std::slice::from_ref(&path),
        &Device::Cpu,
    )
    .unwrap();
    let img = frame();
    let x = model.insight_pixels(&img).unwrap();
    let e1 = model.image_encoder().forward(&x).unwrap();
    let e2 = loaded.image_encoder().forward(&x).unwrap();
    let diff = (e1 - e2)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(diff, 0.0);
    let ctx = model.context_features(&img).unwrap();
    let ctx2 = loaded.context_features(&img).unwrap();
    assert_eq!(
        model.answer("where are the boats?", &ctx).unwrap(),
        loaded.answer("where are the boats?", &ctx2).unwrap()
    );

    // The manifest names exactly what was saved.
    let manifest = AveryModel::manifest(&ModelConfig::avery_tiny()).unwrap();
    assert_eq!(manifest.len(), vars.varmap().all_vars().len());
    // A checkpoint of another configuration is refused with a clear message.
    let other = ModelConfig {
        image: avery_model::ImageEncoderConfig {
            depth: 5,
            ..ModelConfig::avery_tiny().image
        },
        ..ModelConfig::avery_tiny()
    };
    let err = AveryModel::load(&other, &[path], &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("image_encoder.blocks.4"), "{err}");
    let _ = Tensor::zeros(1, DType::F32, &Device::Cpu);
}

#[test]
fn partial_checkpoints_load_with_the_rest_filled_and_named() {
    // As with official SAM + CLIP files: the encoders are present, the reasoner is not.
    let (model, vars) = tiny(13);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("encoders.safetensors");
    let data = vars.varmap().data().lock().unwrap();
    let encoders: std::collections::HashMap<String, Tensor> = data
        .iter()
        .filter(|(k, _)| {
            k.starts_with("image_encoder.")
                || k.starts_with("vision_model.")
                || k.starts_with("visual_projection.")
        })
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    drop(data);
    candle_core::safetensors::save(&encoders, &path).unwrap();
    assert!(AveryModel::load(
        &ModelConfig::avery_tiny(),
        std::slice::from_ref(&path),
        &Device::Cpu
    )
    .is_err());
    let (partial, filled) =
        AveryModel::load_partial(&ModelConfig::avery_tiny(), &[path], &Device::Cpu, 0).unwrap();
    assert!(!filled.is_empty());
    assert!(filled.iter().any(|n| n.starts_with("reasoner.")));
    assert!(
        filled.iter().all(|n| !encoders.contains_key(n)),
        "a present tensor was refilled"
    );
    let x = model.insight_pixels(&frame()).unwrap();
    let a = model.image_encoder().forward(&x).unwrap();
    let b = partial.image_encoder().forward(&x).unwrap();
    assert_eq!(
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap(),
        0.0
    );
}
