//! Full-size loaders read the official tensor names: SAM image encoder / prompt encoder / mask
//! decoder names and Hugging Face CLIP ViT-L/14 names, at the real shapes, from safetensors
//! files these tests write themselves with random values.

use std::collections::BTreeMap;

use avery_model::weights::{self, manifest};
use avery_model::{
    AveryModel, ContextBackend, ContextEncoder, ContextEncoderConfig, ImageEncoder,
    ImageEncoderConfig, ModelConfig,
};
use candle_core::{DType, Device, Tensor};

fn shape(m: &BTreeMap<String, Vec<usize>>, name: &str) -> Vec<usize> {
    m.get(name)
        .unwrap_or_else(|| panic!("{name} missing from manifest"))
        .clone()
}

#[test]
fn sam_manifests_use_official_names_and_shapes() {
    let b = AveryModel::manifest(&ModelConfig::sam_vit_b()).unwrap();
    let expect: &[(&str, &[usize])] = &[
        ("image_encoder.patch_embed.proj.weight", &[768, 3, 16, 16]),
        ("image_encoder.patch_embed.proj.bias", &[768]),
        ("image_encoder.pos_embed", &[1, 64, 64, 768]),
        ("image_encoder.blocks.0.norm1.weight", &[768]),
        ("image_encoder.blocks.0.attn.qkv.weight", &[2304, 768]),
        ("image_encoder.blocks.0.attn.proj.weight", &[768, 768]),
        ("image_encoder.blocks.0.attn.rel_pos_h", &[27, 64]),
        ("image_encoder.blocks.2.attn.rel_pos_w", &[127, 64]),
        ("image_encoder.blocks.11.mlp.lin1.weight", &[3072, 768]),
        ("image_encoder.blocks.11.mlp.lin2.weight", &[768, 3072]),
        ("image_encoder.neck.0.weight", &[256, 768, 1, 1]),
        ("image_encoder.neck.1.weight", &[256]),
        ("image_encoder.neck.2.weight", &[256, 256, 3, 3]),
        ("image_encoder.neck.3.bias", &[256]),
        (
            "prompt_encoder.pe_layer.positional_encoding_gaussian_matrix",
            &[2, 128],
        ),
        ("prompt_encoder.no_mask_embed.weight", &[1, 256]),
        ("mask_decoder.iou_token.weight", &[1, 256]),
        ("mask_decoder.mask_tokens.weight", &[4, 256]),
        (
            "mask_decoder.transformer.layers.0.self_attn.q_proj.weight",
            &[256, 256],
        ),
        (
            "mask_decoder.transformer.layers.0.cross_attn_token_to_image.q_proj.weight",
            &[128, 256],
        ),
        (
            "mask_decoder.transformer.layers.1.cross_attn_image_to_token.out_proj.weight",
            &[256, 128],
        ),
        (
            "mask_decoder.transformer.layers.1.mlp.lin1.weight",
            &[2048, 256],
        ),
        (
            "mask_decoder.transformer.final_attn_token_to_image.v_proj.weight",
            &[128, 256],
        ),
        ("mask_decoder.transformer.norm_final_attn.weight", &[256]),
        ("mask_decoder.output_upscaling.0.weight", &[256, 64, 2, 2]),
        ("mask_decoder.output_upscaling.1.weight", &[64]),
        ("mask_decoder.output_upscaling.3.weight", &[64, 32, 2, 2]),
        (
            "mask_decoder.output_hypernetworks_mlps.3.layers.2.weight",
            &[32, 256],
        ),
        (
            "mask_decoder.iou_prediction_head.layers.2.weight",
            &[4, 256],
        ),
    ];
    for (name, s) in expect {
        assert_eq!(shape(&b, name), s.to_vec(), "{name}");
    }
    assert!(!b.contains_key("image_encoder.blocks.12.norm1.weight"));

    let h = weights::manifest(|vb| {
        ImageEncoder::new(&ImageEncoderConfig::sam_vit_h(), vb.pp("image_encoder"))
    })
    .unwrap();
    assert_eq!(shape(&h, "image_encoder.pos_embed"), vec![1, 64, 64, 1280]);
    assert_eq!(
        shape(&h, "image_encoder.blocks.31.attn.qkv.weight"),
        vec![3840, 1280]
    );
    assert_eq!(
        shape(&h, "image_encoder.blocks.31.attn.rel_pos_h"),
        vec![127, 80]
    ); // global
    assert_eq!(
        shape(&h, "image_encoder.blocks.30.attn.rel_pos_h"),
        vec![27, 80]
    ); // windowed
    assert_eq!(
        shape(&h, "image_encoder.blocks.7.mlp.lin1.weight"),
        vec![5120, 1280]
    );
    assert_eq!(h.keys().filter(|k| k.ends_with("norm1.weight")).count(), 32);
    let params: usize = h.values().map(|s| s.iter().product::<usize>()).sum();
    // The SAM paper: the ViT-H image encoder has 632 M parameters.
    assert!((630_000_000..640_000_000).contains(&params), "{params}");
}

#[test]
fn clip_vit_l14_manifest_uses_hugging_face_names() {
    let cfg = ContextEncoderConfig::clip_vit_l14();
    for backend in [ContextBackend::Own, ContextBackend::CandleTransformers] {
        let m = manifest(|vb| ContextEncoder::new(&cfg, backend, vb)).unwrap();
        assert_eq!(
            shape(&m, "vision_model.embeddings.patch_embedding.weight"),
            vec![1024, 3, 14, 14]
        );
        assert_eq!(
            shape(&m, "vision_model.embeddings.class_embedding"),
            vec![1024]
        );
        assert_eq!(
            shape(&m, "vision_model.embeddings.position_embedding.weight"),
            vec![257, 1024]
        );
        assert_eq!(shape(&m, "vision_model.pre_layrnorm.weight"), vec![1024]);
        assert_eq!(
            shape(&m, "vision_model.encoder.layers.23.self_attn.q_proj.weight"),
            vec![1024, 1024]
        );
        assert_eq!(
            shape(&m, "vision_model.encoder.layers.23.mlp.fc1.weight"),
            vec![4096, 1024]
        );
        assert_eq!(
            shape(&m, "vision_model.encoder.layers.0.layer_norm2.bias"),
            vec![1024]
        );
        assert_eq!(shape(&m, "vision_model.post_layernorm.weight"), vec![1024]);
        assert_eq!(shape(&m, "visual_projection.weight"), vec![768, 1024]);
        let params: usize = m.values().map(|s| s.iter().product::<usize>()).sum();
        // CLIP ViT-L/14's vision tower plus projection: about 304 M parameters.
        assert!(
            (300_000_000..306_000_000).contains(&params),
            "{backend:?}: {params}"
        );
    }
}

#[test]
fn sam_vit_b_loads_from_a_file_with_official_names_at_real_shapes() {
    let dev = Device::Cpu;
    let cfg = ImageEncoderConfig::sam_vit_b();
    let expected = manifest(|vb| ImageEncoder::new(&cfg, vb.pp("image_encoder"))).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sam_vit_b_image_encoder.safetensors");
    weights::write_random_checkpoint(&expected, &path, 5, DType::F16).unwrap();

    let tensors = weights::read_checkpoints(std::slice::from_ref(&path), &dev).unwrap();
    weights::check_against(&expected, &tensors).unwrap();
    let pos = tensors["image_encoder.pos_embed"]
        .to_dtype(DType::F32)
        .unwrap();
    let enc = ImageEncoder::new(
        &cfg,
        weights::builder_from(tensors.clone(), &dev).pp("image_encoder"),
    )
    .unwrap();
    // The drone's split@1 at the real 1024x1024 resolution.
    let x = Tensor::randn(0f32, 1f32, (1, 3, 1024, 1024), &dev).unwrap();
    let act = enc.head(&x, 1).unwrap();
    assert_eq!(act.dims(), &[1, 64, 64, 768]);
    assert!(act
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .all(|v| v.is_finite()));
    // With no blocks, the head is patch embedding plus the loaded position embedding.
    let zero = Tensor::zeros((1, 3, 1024, 1024), DType::F32, &dev).unwrap();
    let embedded = enc.head(&zero, 0).unwrap();
    let bias = tensors["image_encoder.patch_embed.proj.bias"]
        .to_dtype(DType::F32)
        .unwrap();
    let want = pos.broadcast_add(&bias).unwrap();
    let diff = (embedded - want)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(diff < 1e-6, "{diff}");

    // A checkpoint with a tensor missing or of the wrong shape is refused with its name.
    let mut broken = tensors.clone();
    broken.remove("image_encoder.blocks.7.attn.rel_pos_h");
    broken.insert(
        "image_encoder.neck.2.weight".into(),
        Tensor::zeros((256, 256, 1, 1), DType::F32, &dev).unwrap(),
    );
    let err = weights::check_against(&expected, &broken)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("missing image_encoder.blocks.7.attn.rel_pos_h"),
        "{err}"
    );
    assert!(
        err.contains("image_encoder.neck.2.weight: shape [256, 256, 1, 1]"),
        "{err}"
    );
}

#[test]
fn clip_vit_l14_runs_on_candle_transformers_and_on_our_layers_alike() {
    let dev = Device::Cpu;
    let cfg = ContextEncoderConfig::clip_vit_l14();
    let expected =
        manifest(|vb| ContextEncoder::new(&cfg, ContextBackend::CandleTransformers, vb)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("clip_vit_l14.safetensors");
    weights::write_random_checkpoint(&expected, &path, 9, DType::F16).unwrap();
    let tensors = weights::read_checkpoints(&[path], &dev).unwrap();
    weights::check_against(&expected, &tensors).unwrap();
    let theirs = ContextEncoder::new(
        &cfg,
        ContextBackend::CandleTransformers,
        weights::builder_from(tensors.clone(), &dev),
    )
    .unwrap();
    let ours = ContextEncoder::new(
        &cfg,
        ContextBackend::Own,
        weights::builder_from(tensors, &dev),
    )
    .unwrap();
    let x = Tensor::randn(0f32, 1f32, (1, 3, 224, 224), &dev).unwrap();
    let a = theirs.forward(&x).unwrap();
    let b = ours.forward(&x).unwrap();
    assert_eq!(a.pooled.dims(), &[1, 768]);
    assert_eq!(a.tokens.dims(), &[1, 257, 1024]);
    for (name, p, q) in [
        ("pooled", &a.pooled, &b.pooled),
        ("tokens", &a.tokens, &b.tokens),
    ] {
        let scale = p
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let diff = (p - q)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            diff <= 1e-3 * scale.max(1.0),
            "{name}: {diff} vs scale {scale}"
        );
    }
}

#[test]
fn the_context_stem_halves_the_view_once_per_convolution_and_keeps_the_token_grid() {
    let dev = Device::Cpu;
    let cfg = ContextEncoderConfig::avery_tiny();
    assert_eq!(
        cfg.stem_channels.len(),
        3,
        "the built-in encoder has a stem"
    );
    let names = manifest(|vb| ContextEncoder::new(&cfg, ContextBackend::Own, vb)).unwrap();
    assert_eq!(
        shape(&names, "vision_model.embeddings.stem.0.weight"),
        vec![16, 3, 3, 3]
    );
    assert_eq!(
        shape(&names, "vision_model.embeddings.patch_embedding.weight"),
        vec![cfg.embed_dim, 64, 2, 2]
    );
    let enc = weights::seeded_inference(1, &dev, |vb| {
        ContextEncoder::new(&cfg, ContextBackend::Own, vb)
    })
    .unwrap();
    let x = Tensor::randn(0f32, 1f32, (2, 3, cfg.image_size, cfg.image_size), &dev).unwrap();
    assert_eq!(
        enc.forward(&x).unwrap().tokens.dims(),
        &[2, cfg.num_tokens(), cfg.embed_dim]
    );
    // A stem needs one halving of the patch per convolution, and candle-transformers has none.
    let mut bad = ModelConfig::avery_tiny();
    bad.context.stem_channels = vec![8; 5];
    assert!(bad.validate().is_err());
    let err = manifest(|vb| ContextEncoder::new(&cfg, ContextBackend::CandleTransformers, vb))
        .unwrap_err();
    assert!(err.to_string().contains("stem"), "{err}");
}
