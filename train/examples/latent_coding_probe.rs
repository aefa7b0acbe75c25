//! How small can a tier's codes get before zstd? On the shipped weights, val scenes `0..N`: the
//! zstd size of each tier's codes as sent (channel-major), position-major, and with each code
//! replaced by its difference from the left neighbour (mod 256), channel-major (no header).
//!
//! `cargo run --release -p avery-train --example latent_coding_probe -- [SCENES]`
use avery_model::{AveryModel, ModelConfig};
use candle_core::Device;
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

fn main() -> anyhow::Result<()> {
    let scenes: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    let cfg = ModelConfig::avery_tiny();
    let model = AveryModel::load(&cfg, &["model/weights/avery-tiny.safetensors".into()], &Device::Cpu)?;
    let s = cfg.image.img_size as u32;
    let mut sums = vec![[0f64; 4]; cfg.tiers.len()];
    for index in 0..scenes {
        let scene = Scene::generate(scene_seed(Split::Val, 0, index), &SceneConfig { width: s, height: s });
        for (t, sum) in cfg.tiers.iter().zip(sums.iter_mut()) {
            let q = model.insight_head(&scene.image, &t.name)?;
            let (c, plane) = (q.channels, q.height * q.width);
            let z = |b: &[u8]| avery_protocol::InsightPacket::compress_latent(b).map(|v| v.len() as f64);
            let position_major: Vec<u8> = (0..plane).flat_map(|p| (0..c).map(move |ch| (ch, p))).map(|(ch, p)| q.codes[ch * plane + p]).collect();
            let mut delta = q.codes.clone();
            for row in delta.chunks_mut(q.width).collect::<Vec<_>>() {
                for i in (1..row.len()).rev() {
                    row[i] = row[i].wrapping_sub(row[i - 1]);
                }
            }
            *sum = [sum[0] + z(&q.codes)?, sum[1] + z(&position_major)?, sum[2] + z(&delta)?, 0.0];
        }
    }
    println!("tier levels codes channel-major position-major left-delta");
    for (t, sum) in cfg.tiers.iter().zip(&sums) {
        let k = avery_model::kept_channels(t.ratio, cfg.image.embed_dim) * 256;
        println!("{} {} {k} {:.0} {:.0} {:.0}", t.name, t.levels, sum[0] / scenes as f64, sum[1] / scenes as f64, sum[2] / scenes as f64);
    }
    Ok(())
}
