//! Times drawing one training shard (4 scenes, 6 requests and questions each) from flood-synth,
//! the part of every step that is not the model.
use std::time::Instant;

use avery_model::ModelConfig;
use candle_core::Device;

fn main() -> anyhow::Result<()> {
    let cfg = ModelConfig::avery_tiny();
    let mut times = vec![];
    for step in 0..20 {
        let t = Instant::now();
        avery_train::train_batch(&cfg, 0, 50_000, step, 4, 6, &Device::Cpu)?;
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    println!(
        "train_batch(4 scenes, 6 per scene): median {:.4}s, min {:.4}s",
        times[times.len() / 2],
        times[0]
    );
    Ok(())
}
