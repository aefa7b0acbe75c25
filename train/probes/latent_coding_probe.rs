//! How small can a tier's codes get before zstd? On the shipped weights, val scenes `0..N`: the
//! zstd size of each tier's codes as sent (channel-major), position-major, and with each code
//! replaced by its difference from the left neighbour (mod 256), channel-major (no header).
//!
//! `cargo run --release -p avery-probes --bin latent_coding_probe -- [SCENES]`
use avery_model::{AveryModel, ModelConfig};
use candle_core::Device;
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

fn main() -> anyhow::Result<()> {
    let scenes: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(100);
    let cfg = ModelConfig::avery_tiny();
    let model = AveryModel::load(
        &cfg,
        &["model/weights/avery-tiny.safetensors".into()],
        &Device::Cpu,
    )?;
    let s = cfg.image.img_size as u32;
    let mut sums = vec![[0f64; 4]; cfg.tiers.len()];
    // Per tier: code histograms per channel.
    let mut histograms: Vec<Vec<[f64; 256]>> = cfg
        .tiers
        .iter()
        .map(|t| vec![[0f64; 256]; avery_model::kept_channels(t.ratio, cfg.image.embed_dim)])
        .collect();
    for index in 0..scenes {
        let scene = Scene::generate(
            scene_seed(Split::Val, 0, index),
            &SceneConfig {
                width: s,
                height: s,
            },
        );
        for ((t, sum), hist) in cfg
            .tiers
            .iter()
            .zip(sums.iter_mut())
            .zip(histograms.iter_mut())
        {
            let q = model.insight_head(&scene.image, &t.name)?;
            let (c, plane) = (q.channels, q.height * q.width);
            for (h, codes) in hist.iter_mut().zip(q.codes.chunks_exact(plane)) {
                for &v in codes {
                    h[v as usize] += 1.0;
                }
            }
            let z = |b: &[u8]| {
                avery_protocol::InsightPacket::compress_latent(b).map(|v| v.len() as f64)
            };
            let position_major: Vec<u8> = (0..plane)
                .flat_map(|p| (0..c).map(move |ch| (ch, p)))
                .map(|(ch, p)| q.codes[ch * plane + p])
                .collect();
            let mut delta = q.codes.clone();
            for row in delta.chunks_mut(q.width).collect::<Vec<_>>() {
                for i in (1..row.len()).rev() {
                    row[i] = row[i].wrapping_sub(row[i - 1]);
                }
            }
            *sum = [
                sum[0] + z(&q.codes)?,
                sum[1] + z(&position_major)?,
                sum[2] + z(&delta)?,
                0.0,
            ];
        }
    }
    println!("tier levels step codes channel-major position-major left-delta entropy-pooled entropy-per-channel");
    for ((t, sum), hist) in cfg.tiers.iter().zip(&sums).zip(&histograms) {
        let k = avery_model::kept_channels(t.ratio, cfg.image.embed_dim) * 256;
        let mut pooled = [0f64; 256];
        for h in hist {
            for (p, v) in pooled.iter_mut().zip(h) {
                *p += v;
            }
        }
        // Bytes per frame at the entropy: bits per code times codes, over 8.
        let per_channel: f64 = hist
            .iter()
            .map(|h| entropy(h) * h.iter().sum::<f64>())
            .sum::<f64>()
            / 8.0
            / scenes as f64;
        let pooled = entropy(&pooled) * k as f64 / 8.0;
        let avg = |i: usize| sum[i] / scenes as f64;
        println!(
            "{} {} {:?} {k} {:.0} {:.0} {:.0} {pooled:.0} {per_channel:.0}",
            t.name,
            t.levels,
            t.step,
            avg(0),
            avg(1),
            avg(2)
        );
    }
    Ok(())
}

/// Zero-order entropy in bits per symbol of a histogram.
fn entropy(h: &[f64]) -> f64 {
    let n: f64 = h.iter().sum();
    h.iter()
        .filter(|&&c| c > 0.0)
        .map(|&c| -(c / n) * (c / n).log2())
        .sum()
}
