//! Where the drone's Context time goes: the Context encoder at batch 1, forward only, with and
//! without its convolutional stem, and the stem's convolutions alone (ours against candle's).
//! Medians of interleaved repeats. Run with `RAYON_NUM_THREADS=1` to match one drone core.
use std::time::Instant;

use avery_model::weights::SeededVarMap;
use avery_model::{ContextBackend, ContextEncoder, ContextEncoderConfig, Conv2d, ConvGeometry};
use candle_core::{Device, Module, Tensor};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let repeats = 101;
    let shipped = ContextEncoderConfig::avery_tiny();
    let plain = ContextEncoderConfig {
        stem_channels: vec![],
        ..shipped.clone()
    };
    let vars = SeededVarMap::new(0);
    let with_stem = ContextEncoder::new(&shipped, ContextBackend::Own, vars.builder(&dev).pp("a"))?;
    let without = ContextEncoder::new(&plain, ContextBackend::Own, vars.builder(&dev).pp("b"))?;
    let halving = ConvGeometry {
        kernel: 3,
        stride: 2,
        padding: 1,
    };
    let mut stem = vec![];
    let mut channels = 3;
    for (i, &out) in shipped.stem_channels.iter().enumerate() {
        stem.push(Conv2d::new(
            channels,
            out,
            halving,
            true,
            vars.builder(&dev).pp("stem").pp(i),
        )?);
        channels = out;
    }
    let candle_stem: Vec<_> = stem.iter().map(Conv2d::to_candle).collect();
    let x = Tensor::randn(
        0f32,
        1f32,
        (1, 3, shipped.image_size, shipped.image_size),
        &dev,
    )?;

    let time = |f: &dyn Fn() -> anyhow::Result<()>| -> anyhow::Result<f64> {
        let t = Instant::now();
        f()?;
        Ok(t.elapsed().as_secs_f64() * 1e3)
    };
    type Side<'a> = (&'a str, Box<dyn Fn() -> anyhow::Result<()> + 'a>);
    let sides: Vec<Side> = vec![
        (
            "context encoder, stem",
            Box::new(|| {
                with_stem.forward(&x)?;
                Ok(())
            }),
        ),
        (
            "context encoder, no stem",
            Box::new(|| {
                without.forward(&x)?;
                Ok(())
            }),
        ),
        (
            "stem alone (im2col)",
            Box::new(|| {
                let mut xs = x.permute((0, 2, 3, 1))?;
                for c in &stem {
                    xs = avery_model::gelu(&c.forward_channels_last(&xs)?)?;
                }
                Ok(())
            }),
        ),
        (
            "stem alone (candle conv2d)",
            Box::new(|| {
                let mut xs = x.clone();
                for c in &candle_stem {
                    xs = avery_model::gelu(&c.forward(&xs)?)?;
                }
                Ok(())
            }),
        ),
    ];
    let mut samples = vec![vec![]; sides.len()];
    for (_, f) in &sides {
        f()?;
    }
    for _ in 0..repeats {
        for ((_, f), s) in sides.iter().zip(samples.iter_mut()) {
            s.push(time(f.as_ref())?);
        }
    }
    for ((name, _), s) in sides.iter().zip(samples) {
        println!("{name:<28} {:.3} ms (median of {repeats})", median(s));
    }
    Ok(())
}
