//! Is the mask decoder done learning? From the shipped weights, trains the mask decoder alone
//! (`mask_decoder.*`, `prompt_encoder.*`) on the mask loss and the IoU-head MSE, on uncompressed
//! image embeddings and the shipped reasoner's `<SEG>` embeddings (both frozen: no backward pass
//! through the encoders, so a step costs a fraction of stage 0's). With `tail`, the shared tail
//! blocks after the split's own (`image_encoder.blocks.{k+1..}`, the neck) train too. Scores the
//! uncompressed masks on val scenes 0..SCENES before and after. With `refine=K`, the decoder gains
//! a K x K refining convolution over its upscaled channels (`MaskDecoderConfig::refine_kernel`),
//! which starts at zero, so both runs start from the shipped masks. With `weights=PATH` it starts
//! from those weights instead (a decoder with `refine=K` already in them). With `mixed` the steps
//! take their image embeddings in turn from the uncompressed split and each tier's bottleneck
//! (through its own first tail block, frozen), so the decoder and the shared tail learn for every
//! path; the tiers are then scored too.
//!
//! `cargo run --release -p avery-probes --bin decoder_finetune -- [STEPS] [LR] [SCENES] [tail] [mixed] [refine=K] [weights=PATH] [OUT.safetensors]`
use std::time::Instant;

use avery_model::losses::MaskLossKernel;
use avery_model::weights::SeededVarMap;
use avery_model::{AveryModel, ModelConfig};
use avery_train::{evaluate, learning_rate, train_batch, AdamW, AuxHeads};
use candle_core::{DType, Device, Var};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let steps: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1000);
    let lr: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5e-4);
    let scenes: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(300);
    let with_tail = args.iter().any(|a| a == "tail");
    let mixed = args.iter().any(|a| a == "mixed");
    let out = args
        .iter()
        .skip(4)
        .find(|a| a.ends_with(".safetensors") && !a.starts_with("weights="))
        .map(std::path::PathBuf::from);
    let dev = Device::Cpu;
    let shipped_cfg = ModelConfig::avery_tiny();
    let mut cfg = shipped_cfg.clone();
    cfg.decoder.refine_kernel = args
        .iter()
        .find_map(|a| a.strip_prefix("refine=").and_then(|v| v.parse().ok()))
        .unwrap_or(0);
    cfg.validate()?;
    let k = cfg.split_block;
    let (shipped, teacher_cfg) = match args.iter().find_map(|a| a.strip_prefix("weights=")) {
        Some(path) => (std::path::PathBuf::from(path), cfg.clone()),
        None => (
            avery_model::default_weights_path("avery-tiny"),
            shipped_cfg.clone(),
        ),
    };
    let (teacher, _) =
        AveryModel::load_partial(&teacher_cfg, std::slice::from_ref(&shipped), &dev, 0)?;
    let vars = SeededVarMap::new(0);
    AveryModel::new(&cfg, vars.builder(&dev))?;
    AuxHeads::new(&cfg, vars.builder(&dev))?;
    let tensors = avery_model::weights::read_checkpoints(std::slice::from_ref(&shipped), &dev)?;
    let tail_blocks: Vec<String> = (k + 1..cfg.image.depth)
        .map(|b| format!("image_encoder.blocks.{b}."))
        .chain(["image_encoder.neck.".to_string()])
        .collect();
    let trainable: Vec<(String, Var)> = {
        let data = vars.varmap().data().lock().expect("var map lock");
        for (name, var) in data.iter() {
            if let Some(t) = tensors.get(name) {
                var.set(&t.to_dtype(DType::F32)?)?;
            }
        }
        let keep = |n: &str| {
            ["mask_decoder.", "prompt_encoder."]
                .iter()
                .any(|p| n.starts_with(p))
                || (with_tail && tail_blocks.iter().any(|p| n.starts_with(p.as_str())))
        };
        let mut v: Vec<_> = data
            .iter()
            .filter(|(n, _)| keep(n))
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    println!(
        "{} trainable tensors{}, refine kernel {}",
        trainable.len(),
        if with_tail {
            " (decoder and shared tail)"
        } else {
            " (decoder)"
        },
        cfg.decoder.refine_kernel
    );
    let before = evaluate(&teacher, flood_synth::Split::Val, 0, scenes, mixed)?;
    println!(
        "shipped: uncompressed Average IoU {:.4} (gIoU {:.4}, cIoU {:.4})",
        before.uncompressed.avg_iou, before.uncompressed.giou, before.uncompressed.ciou
    );
    let names: std::collections::HashSet<String> =
        trainable.iter().map(|(n, _)| n.clone()).collect();
    let view = vars.partly_frozen(&dev, |n| names.contains(n))?;
    let model = AveryModel::new(&cfg, view)?;
    let mut opt = AdamW::new(trainable, 0.01)?;
    let started = Instant::now();
    let mut recent: Vec<f32> = vec![];
    for step in 0..steps {
        // Past stage 0's batches (4500 steps of 2 shards of 4 scenes).
        let batch = train_batch(&cfg, 0, 50_000, 30_000 + step, 8, 6, &dev)?;
        let prompts: Vec<&str> = batch.prompts.iter().map(String::as_str).collect();
        let r = batch.requests;
        let seg = teacher
            .reason_grouped(
                &prompts[..r],
                &teacher.context_encoder().forward(&batch.context_pixels)?,
                &batch.request_scene,
            )?
            .seg_embedding
            .detach();
        let act = teacher.image_encoder().head(&batch.pixels, k)?.detach();
        // Path 0 is the uncompressed split, path t + 1 tier t (its quantized latent restored).
        let path = if mixed {
            step as usize % (cfg.tiers.len() + 1)
        } else {
            0
        };
        let full = match path {
            0 if with_tail => model.image_encoder().tail(&act, k)?,
            0 => teacher.image_encoder().tail(&act, k)?.detach(),
            p => {
                let tier = &cfg.tiers[p - 1].name;
                let bn = teacher.bottleneck(tier)?;
                let restored = bn.decode(&bn.fake_quantize(&bn.encode(&act)?)?)?.detach();
                if with_tail {
                    model.tier_tail(&restored, tier)?
                } else {
                    teacher.tier_tail(&restored, tier)?.detach()
                }
            }
        };
        let (logits, iou_pred) =
            model.mask_logits_grouped(&full, None, &seg, &batch.request_scene)?;
        let mask = MaskLossKernel::Fused.loss(&logits, &batch.targets, &batch.valid)?;
        // The IoU head's target, as stage 0 computes it: the thresholded mask's IoU.
        let pred = (logits.gt(0.0)?.to_dtype(DType::F32)? * &batch.valid)?.flatten_from(1)?;
        let t = (&batch.targets * &batch.valid)?.flatten_from(1)?;
        let union = ((&pred + &t)?.clamp(0.0, 1.0))?.sum(1)?;
        let empty = union.eq(0.0)?.to_dtype(DType::F32)?;
        let iou = (((&pred * &t)?.sum(1)? / (union + 1e-5)?)? + empty)?.detach();
        let loss = (&mask + (iou_pred - iou)?.sqr()?.mean_all()?)?;
        recent.push(mask.to_scalar()?);
        opt.step(
            &loss.backward()?,
            learning_rate(step, steps, steps / 10, lr),
            1.0,
        )?;
        if (step + 1) % 100 == 0 {
            let tail = &recent[recent.len().saturating_sub(100)..];
            println!(
                "step {}: mask loss {:.4} (last 100), {:.0} s",
                step + 1,
                tail.iter().sum::<f32>() / tail.len() as f32,
                started.elapsed().as_secs_f64()
            );
        }
    }
    let tuned = AveryModel::new(&cfg, vars.frozen(&dev)?)?;
    let after = evaluate(&tuned, flood_synth::Split::Val, 0, scenes, mixed)?;
    for (a, b) in before.tiers.iter().zip(&after.tiers) {
        println!(
            "  tier {:<16} {:.4} -> {:.4}",
            a.name, a.scores.avg_iou, b.scores.avg_iou
        );
    }
    println!(
        "after {steps} decoder steps at lr {lr}: uncompressed Average IoU {:.4} (gIoU {:.4}, cIoU {:.4})",
        after.uncompressed.avg_iou, after.uncompressed.giou, after.uncompressed.ciou
    );
    for (a, b) in before.by_subject.iter().zip(&after.by_subject) {
        println!(
            "  {:<36} {:.4} -> {:.4}",
            a.subject, a.scores.avg_iou, b.scores.avg_iou
        );
    }
    if let Some(out) = out {
        avery_model::weights::save_where(vars.varmap(), &out, DType::F32, |n| {
            !n.starts_with("aux.")
        })?;
        println!("weights: {}", out.display());
    }
    Ok(())
}
