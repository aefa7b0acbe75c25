//! `avery bench ...`: benchmarks that print ratios measured in one run (medians of interleaved
//! repeats, so machine noise hits both sides alike). Weights are seeded random: compute time
//! does not depend on their values.

use std::time::Instant;

use anyhow::Context;
use avery_model::weights::seeded_inference;
use avery_model::{ContextEncoder, ImageEncoder, ModelConfig};
use candle_core::{Device, Tensor};
use clap::Subcommand;
use serde::Serialize;

/// Subcommands of `avery bench`.
#[derive(Subcommand)]
pub enum BenchCommand {
    /// Edge time of the Insight head at the split against the whole encoder on the drone.
    Split {
        /// Configurations to measure (default: avery-tiny and sam-vit-b at 1024x1024).
        #[arg(long, value_delimiter = ',', default_values_t = vec!["avery-tiny".to_string(), "sam-vit-b".to_string()])]
        configs: Vec<String>,
        /// Timed repeats per side for avery-tiny (full-size configurations use a third, at least 3).
        #[arg(long, default_value_t = 15)]
        repeats: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Serialize)]
struct SplitRow {
    config: String,
    img_size: usize,
    split_block: usize,
    depth: usize,
    repeats: usize,
    head_seconds: f64,
    full_encoder_seconds: f64,
    head_over_full: f64,
    edge_compute_saving_percent: f64,
    context_seconds: f64,
    insight_head_over_context: f64,
    activation_bytes_f32: usize,
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(|a, b| a.total_cmp(b));
    let n = xs.len();
    if n % 2 == 1 {
        xs[n / 2]
    } else {
        (xs[n / 2 - 1] + xs[n / 2]) / 2.0
    }
}

fn time<T>(f: impl FnOnce() -> anyhow::Result<T>) -> anyhow::Result<f64> {
    let t = Instant::now();
    f()?;
    Ok(t.elapsed().as_secs_f64())
}

fn bench_config(name: &str, repeats: usize, device: &Device) -> anyhow::Result<SplitRow> {
    let cfg = ModelConfig::by_name(name).with_context(|| format!("unknown config {name:?}"))?;
    let (encoder, context) = seeded_inference(7, device, |vb| {
        Ok((ImageEncoder::new(&cfg.image, vb.pp("image_encoder"))?, ContextEncoder::new(&cfg.context, cfg.context_backend, vb)?))
    })?;
    let s = cfg.image.img_size;
    let pixels = Tensor::randn(0f32, 1f32, (1, 3, s, s), device)?;
    let cs = cfg.context.image_size;
    let context_pixels = Tensor::randn(0f32, 1f32, (1, 3, cs, cs), device)?;
    let k = cfg.split_block;
    let repeats = if name == "avery-tiny" { repeats } else { (repeats / 3).max(3) };

    // Warm up allocators and caches once on each path.
    encoder.head(&pixels, k)?;
    encoder.forward(&pixels)?;
    context.forward(&context_pixels)?;
    let (mut head, mut full, mut ctx) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..repeats {
        head.push(time(|| Ok(encoder.head(&pixels, k)?))?);
        full.push(time(|| Ok(encoder.forward(&pixels)?))?);
        ctx.push(time(|| Ok(context.forward(&context_pixels)?))?);
    }
    let (head, full, ctx) = (median(head), median(full), median(ctx));
    Ok(SplitRow {
        config: cfg.name.clone(),
        img_size: s,
        split_block: k,
        depth: cfg.image.depth,
        repeats,
        head_seconds: head,
        full_encoder_seconds: full,
        head_over_full: head / full,
        edge_compute_saving_percent: 100.0 * (1.0 - head / full),
        context_seconds: ctx,
        insight_head_over_context: head / ctx,
        activation_bytes_f32: encoder.raw_activation_bytes(),
    })
}

/// Runs a bench subcommand.
pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Split { configs, repeats, json } => {
            if repeats == 0 {
                anyhow::bail!("--repeats must be at least 1");
            }
            let device = Device::Cpu;
            let mut rows = Vec::new();
            for name in &configs {
                tracing::info!(config = %name, "timing head@split and the full encoder");
                rows.push(bench_config(name, repeats, &device)?);
            }
            if json {
                println!("{}", serde_json::json!({
                    "benchmark": "split",
                    "note": "medians of interleaved repeats on this machine's CPU; seeded random weights",
                    "paper_edge_energy_saving_percent": 93.98,
                    "configs": rows,
                }));
            } else {
                for r in &rows {
                    println!(
                        "{:<26} {}px split@{}/{}: head {:.4}s, full encoder {:.4}s, head/full = {:.4} ({:.2}% less edge compute; paper: 93.98% less energy); context encoder {:.4}s; {} repeats",
                        r.config, r.img_size, r.split_block, r.depth, r.head_seconds, r.full_encoder_seconds, r.head_over_full,
                        r.edge_compute_saving_percent, r.context_seconds, r.repeats
                    );
                }
            }
            Ok(())
        }
    }
}
