//! Probes stage 1 (one tier's bottleneck) on top of the shipped weights: distill from a random
//! or a PCA initialisation for a given number of steps and learning rate, optionally fine-tune
//! the decoder on the mask loss, then score the tier on the first val scenes. For choosing the
//! stage-1 recipe without rerunning stage 0. The tier's own tail block starts as a copy of the
//! shared one and is trained only with `block` (frozen, it computes exactly the shared block).
//! The fine-tune has no dense auxiliary loss (the shipped weights carry no auxiliary heads), so
//! compare probes with probes, not with the card.
//!
//! `cargo run --release -p avery-probes --bin stage1_probe -- TIER STEPS LR [pca] [block]
//! [finetune=N] [embed=W] [tail=N] [kd=W] [kernel=K] [SCENES]` (`embed` weighs the distillation's image-embedding
//! term; `tail` sets how many tail blocks the tier owns; `kd` adds the mask loss against the
//! uncompressed model's mask probabilities to the distillation, with that weight; `kernel` widens
//! the bottleneck encoder's first convolution)
use avery_model::weights::{self, SeededVarMap};
use avery_model::{bottleneck_prefix, fake_quantize, AveryModel, ModelConfig};
use candle_core::{DType, Device, Tensor};

fn mse(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    (a - b)?.sqr()?.mean_all()
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let tier = args.get(1).cloned().unwrap_or_else(|| "balanced".into());
    let steps: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(100);
    let lr: f64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(1e-3);
    let pca = args.iter().any(|a| a == "pca");
    let train_block = args.iter().any(|a| a == "block");
    let embed_weight: f64 = args
        .iter()
        .find_map(|a| a.strip_prefix("embed="))
        .and_then(|s| s.parse().ok())
        .unwrap_or(1.0);
    let kd: f64 = args
        .iter()
        .find_map(|a| a.strip_prefix("kd="))
        .and_then(|s| s.parse().ok())
        .unwrap_or(0.0);
    let finetune: u64 = args
        .iter()
        .find_map(|a| a.strip_prefix("finetune="))
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let scenes: usize = args
        .iter()
        .skip(4)
        .find_map(|s| s.parse().ok())
        .unwrap_or(30);
    let dev = Device::Cpu;
    let shipped = candle_core::safetensors::load("model/weights/avery-tiny.safetensors", &dev)?;
    let mut cfg = ModelConfig::avery_tiny();
    if let Some(n) = args
        .iter()
        .find_map(|a| a.strip_prefix("kernel="))
        .and_then(|s| s.parse().ok())
    {
        cfg.bottleneck_encoder_kernel = n;
    }
    if let Some(n) = args
        .iter()
        .find_map(|a| a.strip_prefix("tail="))
        .and_then(|s| s.parse().ok())
    {
        cfg.tier_tail_blocks = n;
    }
    if !shipped.contains_key("vision_model.embeddings.stem.0.weight") {
        cfg.context.stem_channels.clear(); // weights from before the Context stem
    }
    let vars = SeededVarMap::new(0);
    let model = AveryModel::new(&cfg, vars.builder(&dev))?;
    let ratio = cfg
        .tiers
        .iter()
        .find(|t| t.name == tier)
        .ok_or_else(|| anyhow::anyhow!("no tier {tier}"))?
        .ratio;
    let prefix = format!("{}.", bottleneck_prefix(cfg.split_block, ratio));
    let set = |name: &str, t: &Tensor| -> anyhow::Result<()> {
        let data = vars.varmap().data().lock().expect("lock");
        let var = data
            .get(name)
            .ok_or_else(|| anyhow::anyhow!("no var {name}"))?;
        var.set(&t.to_dtype(DType::F32)?.reshape(var.shape())?)?;
        Ok(())
    };
    for (name, t) in &shipped {
        if !name.starts_with("bottleneck.") {
            set(name, t)?;
        }
    }
    let k = cfg.split_block;
    let enc = model.image_encoder();
    let bn = model.bottleneck(&tier)?;
    let c = cfg.image.embed_dim;
    let kept = bn.channels();
    if pca {
        let variance = avery_train::pca_init(&model, vars.varmap(), &prefix, k, kept, 0)?;
        println!(
            "PCA: top {kept} of {c} components keep {:.1}% of the variance",
            variance * 100.0
        );
    }
    let copied = avery_train::copy_tail_block(vars.varmap(), &prefix, k)?;
    println!(
        "tail block: {copied} tensors copied from the shared block, {}",
        if train_block { "trained" } else { "frozen" }
    );
    let block = format!("{prefix}decoder.block");
    let select = |keep: &dyn Fn(&str) -> bool| -> Vec<(String, candle_core::Var)> {
        let data = vars.varmap().data().lock().expect("lock");
        let mut v: Vec<_> = data
            .iter()
            .filter(|(n, _)| keep(n) && (train_block || !n.starts_with(&block)))
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let params = select(&|n| n.starts_with(&prefix));
    let mut opt = avery_train::AdamW::new(params, 0.01)?;
    let started = std::time::Instant::now();
    let mut last = vec![];
    for step in 0..steps {
        let b = avery_train::train_batch(
            &cfg,
            0,
            50_000,
            1_000_000 + step,
            8,
            if kd > 0.0 { 3 } else { 1 },
            &dev,
        )?;
        let act = enc.head(&b.pixels, k)?.detach();
        let teacher = enc.tail(&act, k)?.detach();
        let restored = bn.decode(&fake_quantize(&bn.encode(&act)?)?)?;
        let student = model.tier_tail(&restored, &tier)?;
        let mut loss = (mse(&restored, &act)? + (mse(&student, &teacher)? * embed_weight)?)?;
        if kd > 0.0 {
            // Match the teacher's masks too: its probabilities are the soft targets of the mask loss.
            let ctx = model.context_encoder().forward(&b.context_pixels)?;
            let ctx = avery_model::ContextFeatures {
                pooled: ctx.pooled.index_select(&b.request_scene, 0)?,
                tokens: ctx.tokens.index_select(&b.request_scene, 0)?,
            };
            let prompts: Vec<&str> = b.prompts[..b.requests].iter().map(String::as_str).collect();
            let seg = model.reason(&prompts, &ctx)?.seg_embedding.detach();
            let (t_logits, _) =
                model.mask_logits(&teacher.index_select(&b.request_scene, 0)?, &seg)?;
            let soft = candle_nn::ops::sigmoid(&t_logits.detach())?;
            let (s_logits, _) =
                model.mask_logits(&student.index_select(&b.request_scene, 0)?, &seg)?;
            let ones = soft.ones_like()?;
            loss = (loss + (avery_model::losses::mask_loss(&s_logits, &soft, &ones)? * kd)?)?;
        }
        let value = loss.to_scalar::<f32>()?;
        if step == 0 || step + 1 == steps {
            println!("step {step}: distill loss {value:.4}");
        }
        last.push(value);
        let grads = loss.backward()?;
        opt.step(
            &grads,
            avery_train::learning_rate(step, steps, (steps / 10).max(1), lr),
            1.0,
        )?;
    }
    let tail: Vec<f32> = last.iter().rev().take(10).copied().collect();
    println!(
        "{steps} steps in {:.0} s; last-10 mean loss {:.4}",
        started.elapsed().as_secs_f64(),
        tail.iter().sum::<f32>() / tail.len().max(1) as f32
    );
    let decoder = format!("{prefix}decoder.");
    let mut opt = avery_train::AdamW::new(select(&|n| n.starts_with(&decoder)), 0.01)?;
    let mut last = vec![];
    for step in 0..finetune {
        let b = avery_train::train_batch(&cfg, 0, 50_000, 2_000_000 + step, 8, 3, &dev)?;
        let act = enc.head(&b.pixels, k)?.detach();
        let ctx = model.context_encoder().forward(&b.context_pixels)?;
        let ctx = avery_model::ContextFeatures {
            pooled: ctx.pooled.index_select(&b.request_scene, 0)?,
            tokens: ctx.tokens.index_select(&b.request_scene, 0)?,
        };
        let prompts: Vec<&str> = b.prompts[..b.requests].iter().map(String::as_str).collect();
        let seg = model.reason(&prompts, &ctx)?.seg_embedding.detach();
        let latent = fake_quantize(&bn.encode(&act)?)?.detach();
        let full = model.tier_tail(&bn.decode(&latent)?, &tier)?;
        let (logits, _) = model.mask_logits(&full.index_select(&b.request_scene, 0)?, &seg)?;
        let loss = avery_model::losses::mask_loss(&logits, &b.targets, &b.valid)?;
        last.push(loss.to_scalar::<f32>()?);
        let grads = loss.backward()?;
        opt.step(
            &grads,
            avery_train::learning_rate(step, finetune, (finetune / 10).max(1), lr * 0.3),
            1.0,
        )?;
    }
    if finetune > 0 {
        let tail: Vec<f32> = last.iter().rev().take(10).copied().collect();
        println!(
            "fine-tune: {finetune} steps; last-10 mean mask loss {:.4}",
            tail.iter().sum::<f32>() / tail.len().max(1) as f32
        );
    }
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("probe.safetensors");
    weights::save_where(vars.varmap(), &path, DType::F32, |n| {
        !n.starts_with(avery_train::AUX_PREFIX)
    })?;
    let trained = AveryModel::load(&cfg, &[path], &dev)?;
    let report = avery_train::evaluate(&trained, flood_synth::Split::Val, 0, scenes, true)?;
    let t = report
        .tiers
        .iter()
        .find(|t| t.name == tier)
        .ok_or_else(|| anyhow::anyhow!("tier missing"))?;
    println!(
        "{tier}: {scenes} val scenes: tier Average IoU {:.4} (uncompressed {:.4}){}",
        t.scores.avg_iou,
        report.uncompressed.avg_iou,
        if pca { ", PCA init" } else { "" }
    );
    Ok(())
}
