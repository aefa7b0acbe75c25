//! `avery lut ...`: profile the LUT on the shipped model, show it, verify it.

use std::path::PathBuf;

use avery_lut::Lut;
use avery_model::AveryModel;
use candle_core::Device;
use clap::Subcommand;

/// Subcommands of `avery lut`.
#[derive(Subcommand)]
pub enum LutCommand {
    /// Measure every tier (accuracy on flood-synth val, encoded packet bytes, head/tail ms) and write the LUT.
    Profile {
        /// Weights (default: the shipped built-in weights).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Model configuration.
        #[arg(long, default_value = "avery-tiny")]
        config: String,
        /// Validation scenes `0..N` (100 left the order of tiers within a point of each other to
        /// noise; 300 resolves it).
        #[arg(long, default_value_t = 300)]
        scenes: usize,
        /// Output (default: `lut/<model>.json`, the one the agent loads).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the LUT as JSON too.
        #[arg(long)]
        json: bool,
    },
    /// Print the LUT the agent loads by default (or `--lut FILE`).
    Show {
        /// A LUT file.
        #[arg(long)]
        lut: Option<PathBuf>,
        /// Model whose default LUT to show.
        #[arg(long, default_value = "avery-tiny")]
        config: String,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Recompute the LUT's accuracies with the weights and check them (within a tolerance).
    Verify {
        /// A LUT file (default: the model's default LUT).
        #[arg(long)]
        lut: Option<PathBuf>,
        /// Weights (default: the shipped built-in weights).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Model configuration.
        #[arg(long, default_value = "avery-tiny")]
        config: String,
        /// Scenes to recompute on (default: what the LUT was measured on).
        #[arg(long)]
        scenes: Option<usize>,
        /// Largest accepted difference in Average IoU.
        #[arg(long, default_value_t = 0.01)]
        tolerance: f64,
    },
}

fn load_model(config: &str, weights: Option<PathBuf>) -> anyhow::Result<AveryModel> {
    let weights: Vec<_> = weights.into_iter().collect();
    Ok(AveryModel::load_named(config, &weights, false, &Device::Cpu)?.0)
}

fn commit() -> Option<String> {
    let out = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// Runs a LUT subcommand.
pub fn run(command: LutCommand) -> anyhow::Result<()> {
    match command {
        LutCommand::Profile {
            weights,
            config,
            scenes,
            out,
            json,
        } => {
            anyhow::ensure!(scenes > 0, "--scenes must be at least 1");
            let model = load_model(&config, weights)?;
            let cmd = format!(
                "avery {}",
                std::env::args().skip(1).collect::<Vec<_>>().join(" ")
            );
            let lut = avery_train::profile_lut(&model, scenes, Some(cmd), commit())?;
            let path = out.unwrap_or_else(|| Lut::default_path(&model.config().name));
            lut.save(&path)?;
            if json {
                println!("{}", serde_json::to_string(&lut)?);
            } else {
                print_lut(&lut);
                println!("wrote {}", path.display());
            }
        }
        LutCommand::Show { lut, config, json } => {
            let path = lut.unwrap_or_else(|| Lut::default_path(&config));
            let lut = Lut::load(&path)?;
            if json {
                println!("{}", serde_json::to_string(&lut)?);
            } else {
                println!("{}", path.display());
                print_lut(&lut);
            }
        }
        LutCommand::Verify {
            lut,
            weights,
            config,
            scenes,
            tolerance,
        } => {
            let model = load_model(&config, weights)?;
            let path = lut.unwrap_or_else(|| Lut::default_path(&model.config().name));
            let lut = Lut::load(&path)?;
            let check = avery_train::verify_lut(&model, &lut, scenes, tolerance)?;
            for t in &check.tiers {
                println!(
                    "{:<16} LUT {:.4}  recomputed {:.4}  |diff| {:.4}",
                    t.name,
                    t.lut,
                    t.recomputed,
                    t.diff()
                );
            }
            anyhow::ensure!(
                check.agrees(),
                "LUT and weights disagree by {:.4} Average IoU (> {tolerance})",
                check.worst()
            );
            println!(
                "ok: {} agrees with the weights within {tolerance} on {} val scenes",
                path.display(),
                check.scenes
            );
        }
    }
    Ok(())
}

fn print_lut(lut: &Lut) {
    println!("model {}: {}", lut.model, lut.source);
    for t in &lut.tiers {
        println!(
            "  {:<16} r={:.2}  Average IoU {:.4}  {:>9.0} B/packet (max {:.0})  head {} ms  tail {} ms",
            t.name,
            t.ratio,
            t.avg_iou,
            t.payload_bytes_mean,
            t.payload_bytes_max,
            t.head_ms.map_or("-".into(), |v| format!("{v:.1}")),
            t.tail_ms.map_or("-".into(), |v| format!("{v:.1}"))
        );
    }
}
