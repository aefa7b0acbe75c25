//! Encoder backward cost under configuration variants.
use avery_model::weights::SeededVarMap;
use avery_model::{ImageEncoder, ImageEncoderConfig};
use candle_core::{Device, Tensor};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let base = ImageEncoderConfig::avery_tiny();
    let variants = [
        ("base", base.clone()),
        (
            "no_rel_pos",
            ImageEncoderConfig {
                use_rel_pos: false,
                ..base.clone()
            },
        ),
        (
            "all_global",
            ImageEncoderConfig {
                global_attn_indexes: vec![0, 1, 2, 3],
                ..base.clone()
            },
        ),
        (
            "depth1",
            ImageEncoderConfig {
                depth: 1,
                global_attn_indexes: vec![],
                ..base.clone()
            },
        ),
        (
            "depth0",
            ImageEncoderConfig {
                depth: 0,
                global_attn_indexes: vec![],
                ..base.clone()
            },
        ),
    ];
    let x = Tensor::randn(0f32, 1f32, (8, 3, 128, 128), &dev)?;
    for (name, cfg) in variants {
        let vars = SeededVarMap::new(0);
        let enc = ImageEncoder::new(&cfg, vars.builder(&dev))?;
        let mut times = vec![];
        for _ in 0..3 {
            let t = Instant::now();
            let y = enc.forward(&x)?;
            let f = t.elapsed();
            let t = Instant::now();
            y.sqr()?.mean_all()?.backward()?;
            times.push((f, t.elapsed()));
        }
        println!("{name}: {:?}", times.last().unwrap());
    }
    Ok(())
}
