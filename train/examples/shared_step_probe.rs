//! What does one quantization step for all channels give? On the shipped weights (whatever
//! quantizer their bottlenecks were trained with), val scenes `0..N`: each tier's latent
//! quantized per channel at the tier's levels, then with a shared step at each of `L,L,...`
//! levels for the widest channel, sent as the protocol would (Q8 layout, zstd) and scored.
//! Inference only; `WEIGHTS` (default: the shipped ones) may be a training checkpoint.
//!
//! `cargo run --release -p avery-train --example shared_step_probe -- [SCENES] [L,L,...] [WEIGHTS]`
use avery_model::metrics::SegmentationMeter;
use avery_model::{AveryModel, ModelConfig, QuantStep, QuantizedLatent};
use avery_train::{frame_masks as masks, repeat_features as repeat, SegScores};
use candle_core::Device;
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let scenes: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    let levels: Vec<u16> = args.get(2).map(|s| s.split(',').filter_map(|x| x.parse().ok()).collect()).unwrap_or_else(|| vec![16, 24, 32, 48, 64]);
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let weights = args.get(3).map(std::path::PathBuf::from).unwrap_or_else(|| avery_model::default_weights_path("avery-tiny"));
    let (model, _) = AveryModel::load_partial(&cfg, &[weights], &dev, 0)?;
    let k = cfg.split_block;
    let s = cfg.image.img_size as u32;
    // (tier, step, levels, meter, latent bytes summed)
    let mut rows: Vec<(String, QuantStep, u16, SegmentationMeter, f64)> = vec![];
    for t in &cfg.tiers {
        rows.push((t.name.clone(), QuantStep::PerChannel, t.levels, SegmentationMeter::new(), 0.0));
        for &l in &levels {
            rows.push((t.name.clone(), QuantStep::Shared, l, SegmentationMeter::new(), 0.0));
        }
    }
    let mut frames = 0f64;
    for index in 0..scenes as u64 {
        let scene = Scene::generate(scene_seed(Split::Val, 0, index), &SceneConfig { width: s, height: s });
        let requests = scene.insight_requests();
        if requests.is_empty() {
            continue;
        }
        frames += 1.0;
        let prompts: Vec<&str> = requests.iter().map(|r| r.prompt.as_str()).collect();
        let ctx = avery_packets::features_as_sent(&model, &model.context_features(&scene.image)?)?;
        let out = model.reason(&prompts, &repeat(&ctx, prompts.len())?)?;
        let act = model.image_encoder().head(&model.insight_pixels(&scene.image)?, k)?;
        for (tier, step, l, meter, bytes) in rows.iter_mut() {
            let latent = model.bottleneck(tier)?.encode(&act)?;
            let q = QuantizedLatent::quantize_with(&latent, *l, *step)?;
            *bytes += avery_protocol::InsightPacket::compress_latent(&q.to_bytes())?.len() as f64;
            let embedding = model.insight_tail(&q, tier)?;
            for (r, m) in requests.iter().zip(masks(&model, &embedding, &out.seg_embedding)?) {
                meter.push(&m, &r.target, Some(&r.ignore))?;
            }
        }
    }
    println!("tier step levels latent_bytes avg_iou (val 0..{scenes})");
    for (tier, step, l, meter, bytes) in &rows {
        let m: SegScores = meter.into();
        println!("{tier} {step:?} {l} {:.0} {:.4}", bytes / frames.max(1.0), m.avg_iou);
    }
    Ok(())
}
