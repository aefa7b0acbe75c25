//! Bytes and compression time of each tier's latent at several zstd levels, on the shipped
//! weights (val scenes 0..N): what a level costs the drone against what it saves on the link.
//!
//! `cargo run --release -p avery-probes --bin latent_zstd_levels -- 50`

use std::time::Instant;

use avery_model::{AveryModel, ModelConfig};
use candle_core::Device;
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

fn main() -> anyhow::Result<()> {
    let scenes: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(50);
    let levels = [3, 9, 12, 15, 19];
    let cfg = ModelConfig::avery_tiny();
    let model = AveryModel::load(
        &cfg,
        &["model/weights/avery-tiny.safetensors".into()],
        &Device::Cpu,
    )?;
    let s = cfg.image.img_size as u32;
    println!("tier level mean_bytes median_compress_us");
    for t in &cfg.tiers {
        let mut q8s = vec![];
        for index in 0..scenes {
            let scene = Scene::generate(
                scene_seed(Split::Val, 0, index),
                &SceneConfig {
                    width: s,
                    height: s,
                },
            );
            q8s.push(model.insight_head(&scene.image, &t.name)?.to_bytes());
        }
        for level in levels {
            let (mut bytes, mut times) = (0usize, vec![]);
            for q8 in &q8s {
                let started = Instant::now();
                let z = zstd::bulk::compress(q8, level)?;
                times.push(started.elapsed().as_secs_f64() * 1e6);
                bytes += z.len();
            }
            times.sort_by(f64::total_cmp);
            println!(
                "{} {level} {:.0} {:.0}",
                t.name,
                bytes as f64 / q8s.len() as f64,
                times[times.len() / 2]
            );
        }
    }
    Ok(())
}
