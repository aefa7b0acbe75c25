//! Every trainable variable of the built-in model receives a non-zero gradient from the
//! training losses (candle's fused ops would silently cut some of them).

use avery_model::losses::{answer_loss, mask_loss, AnswerTargets};
use avery_model::weights::SeededVarMap;
use avery_model::{fake_quantize, AveryModel, ModelConfig};
use candle_core::{DType, Device, Tensor};

#[test]
fn every_variable_of_avery_tiny_gets_a_gradient() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let vars = SeededVarMap::new(21);
    let model = AveryModel::new(&cfg, vars.builder(&dev)).unwrap();
    let b = 2;
    let s = cfg.image.img_size;
    let pixels = Tensor::randn(0f32, 1f32, (b, 3, s, s), &dev).unwrap();
    let cs = cfg.context.image_size;
    let context_pixels = Tensor::randn(0f32, 1f32, (b, 3, cs, cs), &dev).unwrap();
    let prompts = [
        "highlight the people on the grey roof",
        "how many boats are there?",
    ];

    let ctx = model.context_encoder().forward(&context_pixels).unwrap();
    let out = model.reason(&prompts, &ctx).unwrap();
    let enc = model.image_encoder();
    let act = enc.head(&pixels, cfg.split_block).unwrap();
    // Uncompressed path plus every tier's bottleneck path and its own tail blocks.
    let mut embeddings = vec![enc.tail(&act, cfg.split_block).unwrap()];
    for tier in &cfg.tiers {
        let bn = model.bottleneck(&tier.name).unwrap();
        let latent = fake_quantize(&bn.encode(&act).unwrap()).unwrap();
        embeddings.push(
            model
                .tier_tail(&bn.decode(&latent).unwrap(), &tier.name)
                .unwrap(),
        );
    }
    let target = Tensor::rand(0f32, 1f32, (b, s, s), &dev)
        .unwrap()
        .ge(0.7)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let valid = Tensor::ones((b, s, s), DType::F32, &dev).unwrap();
    let mut loss = Tensor::zeros((), DType::F32, &dev).unwrap();
    for e in &embeddings {
        let (logits, iou) = model.mask_logits(e, &out.seg_embedding).unwrap();
        let iou_loss = (iou - 0.5).unwrap().sqr().unwrap().mean_all().unwrap();
        loss = (loss + mask_loss(&logits, &target, &valid).unwrap() + iou_loss).unwrap();
    }
    let u = |v: Vec<u32>, shape: &[usize]| Tensor::from_vec(v, shape, &dev).unwrap();
    let targets = AnswerTargets {
        intent: u(vec![1, 0], &[2]),
        parse: u(vec![0, 1, 1, 0, 1, 8, 0, 2], &[2, 4]),
        count: u(vec![0, 3], &[2]),
        bits: Tensor::from_vec(
            vec![
                0f32, 1., 0., 0., 1., 0., 0., 0., 0., 0., 1., 0., 0., 1., 0., 0., 0., 1.,
            ],
            (2, 9),
            &dev,
        )
        .unwrap(),
        summary: u(vec![0, 1, 2, 3, 1, 0, 0, 2], &[2, 4]),
        has_answer: Tensor::from_vec(vec![0f32, 1.], 2, &dev).unwrap(),
    };
    loss = (loss + answer_loss(&model.reasoner().layout(), &out.answer_logits, &targets).unwrap())
        .unwrap();
    assert!(loss.to_scalar::<f32>().unwrap().is_finite());

    let grads = loss.backward().unwrap();
    let data = vars.varmap().data().lock().unwrap();
    let mut dead = Vec::new();
    for (name, var) in data.iter() {
        let g = grads.get(var.as_tensor());
        let norm = g
            .map(|g| {
                g.abs()
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .max(0)
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            })
            .unwrap_or(0.0);
        if !(norm > 0.0 && norm.is_finite()) {
            dead.push(name.clone());
        }
    }
    dead.sort();
    assert!(
        dead.is_empty(),
        "{} of {} variables get no gradient: {dead:?}",
        dead.len(),
        data.len()
    );
}

#[test]
fn stable_bce_is_finite_for_huge_logits() {
    let dev = Device::Cpu;
    let logits = Tensor::from_vec(vec![1e4f32, -1e4, 0.0, 30.0], 4, &dev).unwrap();
    let targets = Tensor::from_vec(vec![0f32, 1.0, 1.0, 1.0], 4, &dev).unwrap();
    let l: Vec<f32> = avery_model::losses::bce_with_logits(&logits, &targets)
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(l[0], 1e4);
    assert_eq!(l[1], 1e4);
    assert!((l[2] - std::f32::consts::LN_2).abs() < 1e-6);
    assert!(l[3] >= 0.0 && l[3] < 1e-12);
}
