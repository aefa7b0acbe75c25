//! How much of the CLIP tokens does an Insight packet need? On the shipped weights, reduces the
//! features an Insight packet carries (patch grid average-pooled k x k and repeated back; codes
//! at fewer levels) and scores every tier's masks with them, with the wire bytes of what is left.
//! Inference only.
//!
//! `cargo run --release -p avery-probes --bin feature_detail_probe -- [SCENES]`
use avery_model::metrics::SegmentationMeter;
use avery_model::{AveryModel, ContextFeatures, ModelConfig};
use avery_protocol::Q8Rows;
use avery_train::{frame_masks as masks, repeat_features as repeat, SegScores};
use candle_core::{Device, Tensor};
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

/// (name, pool side over the 8x8 patch grid, quantization levels)
const VARIANTS: &[(&str, usize, u32)] = &[
    ("full", 1, 256),
    ("q16", 1, 16),
    ("pool2", 2, 256),
    ("pool2q16", 2, 16),
    ("pool4", 4, 256),
    ("pool8", 8, 256),
    ("cls", 0, 256),
];

fn quantize(values: &[f32], cols: usize, levels: u32) -> Vec<f32> {
    let mut out = Vec::with_capacity(values.len());
    for row in values.chunks_exact(cols) {
        let lo = row.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let step = (hi - lo) / (levels - 1) as f32;
        for &v in row {
            out.push(if step > 0.0 {
                lo + ((v - lo) / step).round() * step
            } else {
                lo
            });
        }
    }
    out
}

/// The reduced features as the server would rebuild them, and the bytes of the reduced tokens.
fn reduce(
    f: &ContextFeatures,
    pool: usize,
    levels: u32,
) -> anyhow::Result<(ContextFeatures, usize)> {
    let t = f.tokens.squeeze(0)?; // [65, d]
    let (n, d) = t.dims2()?;
    let g = ((n - 1) as f64).sqrt() as usize;
    let cls = t.narrow(0, 0, 1)?;
    let grid = t.narrow(0, 1, n - 1)?.reshape((g, g, d))?;
    let (kept, rebuilt) = if let Some(c) = g.checked_div(pool) {
        // [c, pool, c, pool, d] -> mean over the pools
        let pooled = grid.reshape((c, pool, c, pool, d))?.mean(3)?.mean(1)?; // [c, c, d]
        let up = pooled
            .unsqueeze(1)?
            .unsqueeze(3)?
            .broadcast_as((c, pool, c, pool, d))?
            .reshape((g * g, d))?;
        let kept = Tensor::cat(&[cls.clone(), pooled.reshape((c * c, d))?], 0)?;
        (kept, Tensor::cat(&[cls.clone(), up], 0)?)
    } else {
        // Pool 0: the class token alone, repeated over the grid.
        let rebuilt = Tensor::cat(&[cls.clone(), cls.repeat((n - 1, 1))?], 0)?;
        (cls.clone(), rebuilt)
    };
    let kn = kept.dim(0)?;
    let q = quantize(&kept.flatten_all()?.to_vec1::<f32>()?, d, levels);
    let bytes = postcard::to_stdvec(&Q8Rows::encode(&[kn, d], &q)?)?.len();
    let rq = Tensor::from_vec(
        quantize(&rebuilt.flatten_all()?.to_vec1::<f32>()?, d, levels),
        (1, n, d),
        rebuilt.device(),
    )?;
    Ok((
        ContextFeatures {
            pooled: f.pooled.clone(),
            tokens: rq,
        },
        bytes,
    ))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let scenes: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let model = AveryModel::load(&cfg, &["model/weights/avery-tiny.safetensors".into()], &dev)?;
    let k = cfg.split_block;
    let s = cfg.image.img_size as u32;
    let tiers: Vec<String> = cfg.tiers.iter().map(|t| t.name.clone()).collect();
    // per variant: (unsplit meter, per-tier meters, bytes sum, frames)
    let mut rows: Vec<(SegmentationMeter, Vec<SegmentationMeter>, f64, f64)> = VARIANTS
        .iter()
        .map(|_| {
            (
                SegmentationMeter::new(),
                tiers.iter().map(|_| SegmentationMeter::new()).collect(),
                0.0,
                0.0,
            )
        })
        .collect();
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
        let prompts: Vec<&str> = requests.iter().map(|r| r.prompt.as_str()).collect();
        let raw = model.context_features(&scene.image)?;
        let act = model
            .image_encoder()
            .head(&model.insight_pixels(&scene.image)?, k)?;
        let emb = model.image_encoder().tail(&act, k)?;
        let tier_embs: Vec<Tensor> = tiers
            .iter()
            .map(|t| -> anyhow::Result<Tensor> {
                let b = model.bottleneck(t)?;
                Ok(model.insight_tail(&b.quantize(&b.encode(&act)?)?, t)?)
            })
            .collect::<anyhow::Result<_>>()?;
        for (v, row) in VARIANTS.iter().zip(rows.iter_mut()) {
            let (ctx, bytes) = reduce(&raw, v.1, v.2)?;
            row.2 += bytes as f64;
            row.3 += 1.0;
            let out = model.reason(&prompts, &repeat(&ctx, prompts.len())?)?;
            for (r, m) in requests
                .iter()
                .zip(masks(&model, &emb, &out.seg_embedding)?)
            {
                row.0.push(&m, &r.target, Some(&r.ignore))?;
            }
            for (e, meter) in tier_embs.iter().zip(row.1.iter_mut()) {
                for (r, m) in requests.iter().zip(masks(&model, e, &out.seg_embedding)?) {
                    meter.push(&m, &r.target, Some(&r.ignore))?;
                }
            }
        }
    }
    println!("variant token_bytes unsplit {}", tiers.join(" "));
    for (v, row) in VARIANTS.iter().zip(&rows) {
        let u: SegScores = (&row.0).into();
        let t: Vec<String> = row
            .1
            .iter()
            .map(|m| format!("{:.4}", SegScores::from(m).avg_iou))
            .collect();
        println!(
            "{} {:.0} {:.4} {}",
            v.0,
            row.2 / row.3,
            u.avg_iou,
            t.join(" ")
        );
    }
    Ok(())
}
