//! What does one quantization step for all channels give? On the shipped weights (whatever
//! quantizer their bottlenecks were trained with), val scenes `0..N`: each tier's latent
//! quantized at each of `L,L,...` levels per channel and with a shared step (the widest channel
//! at `L` levels), sent as the protocol would (the `QP` layout, coded by the protocol; zstd before version 4) and scored; with each channel's
//! mean step when quantized per channel, widest first.
//! Inference only; `WEIGHTS` (default: the shipped ones) may be a training checkpoint.
//!
//! `cargo run --release -p avery-probes --bin shared_step_probe -- [SCENES] [L,L,...] [WEIGHTS]`
use avery_model::metrics::SegmentationMeter;
use avery_model::{AveryModel, ModelConfig, QuantStep, QuantizedLatent};
use avery_train::{frame_masks as masks, repeat_features as repeat, SegScores};
use candle_core::Device;
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let scenes: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    let levels: Vec<u16> = args
        .get(2)
        .map(|s| s.split(',').filter_map(|x| x.parse().ok()).collect())
        .unwrap_or_else(|| vec![16, 24, 32, 48, 64]);
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let weights = args
        .get(3)
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| avery_model::default_weights_path("avery-tiny"));
    let (model, _) = AveryModel::load_partial(&cfg, &[weights], &dev, 0)?;
    let k = cfg.split_block;
    let s = cfg.image.img_size as u32;
    // (tier, step, levels, meter, latent bytes summed, per-channel steps summed)
    let mut rows: Vec<(String, QuantStep, u16, SegmentationMeter, f64, Vec<f64>)> = vec![];
    for t in &cfg.tiers {
        for &l in &levels {
            for step in [QuantStep::PerChannel, QuantStep::Shared] {
                rows.push((
                    t.name.clone(),
                    step,
                    l,
                    SegmentationMeter::new(),
                    0.0,
                    vec![],
                ));
            }
        }
    }
    let mut frames = 0f64;
    for index in 0..scenes as u64 {
        let scene = Scene::generate(
            scene_seed(Split::Val, 0, index),
            &SceneConfig {
                width: s,
                height: s,
            },
        );
        let requests = scene.insight_requests();
        if requests.is_empty() {
            continue;
        }
        frames += 1.0;
        let prompts: Vec<&str> = requests.iter().map(|r| r.prompt.as_str()).collect();
        let ctx = avery_packets::features_as_sent(&model, &model.context_features(&scene.image)?)?;
        let out = model.reason(&prompts, &repeat(&ctx, prompts.len())?)?;
        let act = model
            .image_encoder()
            .head(&model.insight_pixels(&scene.image)?, k)?;
        for (tier, step, l, meter, bytes, scales) in rows.iter_mut() {
            let latent = model.bottleneck(tier)?.encode(&act)?;
            let q = QuantizedLatent::quantize_with(&latent, *l, *step)?;
            scales.resize(q.scales.len(), 0.0);
            for (sum, &s) in scales.iter_mut().zip(&q.scales) {
                *sum += s as f64;
            }
            *bytes += avery_protocol::InsightPacket::compress_latent(&q.to_bytes())?.len() as f64;
            let embedding = model.insight_tail(&q, tier)?;
            for (r, m) in requests
                .iter()
                .zip(masks(&model, &embedding, &out.seg_embedding)?)
            {
                meter.push(&m, &r.target, Some(&r.ignore))?;
            }
        }
    }
    println!("tier step levels latent_bytes avg_iou (val 0..{scenes}) [mean step per channel]");
    for (tier, step, l, meter, bytes, scales) in &rows {
        let m: SegScores = meter.into();
        let mut means: Vec<f64> = scales.iter().map(|s| s / frames.max(1.0)).collect();
        means.sort_by(|a, b| b.total_cmp(a));
        let steps = if *step == QuantStep::PerChannel {
            format!(" {:.2?}", means)
        } else {
            String::new()
        };
        println!(
            "{tier} {step:?} {l} {:.0} {:.4}{steps}",
            bytes / frames.max(1.0),
            m.avg_iou
        );
    }
    Ok(())
}
