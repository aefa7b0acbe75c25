//! `avery data ...`: writes flood-synth splits to disk.

use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;
use flood_synth::{SceneConfig, Split};

/// Subcommands of `avery data`.
#[derive(Subcommand)]
pub enum DataCommand {
    /// Write a split in the ReasonSeg layout (image + JSON per Insight request, context.jsonl).
    Generate {
        /// Output folder (created).
        #[arg(long)]
        out: PathBuf,
        /// Which split: train, val or test (fixed, disjoint scene seeds).
        #[arg(long)]
        split: Split,
        /// Number of scenes.
        #[arg(long)]
        count: usize,
        /// Base seed of the split.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Frame width in pixels.
        #[arg(long, default_value_t = 128)]
        width: u32,
        /// Frame height in pixels.
        #[arg(long, default_value_t = 128)]
        height: u32,
        /// Print the summary as one JSON object.
        #[arg(long)]
        json: bool,
    },
}

/// Runs a data subcommand.
pub fn run(command: DataCommand) -> anyhow::Result<()> {
    match command {
        DataCommand::Generate {
            out,
            split,
            count,
            seed,
            width,
            height,
            json,
        } => {
            if width < 32 || height < 32 {
                anyhow::bail!("--width and --height must be at least 32 (got {width}x{height})");
            }
            let config = SceneConfig { width, height };
            let summary = flood_synth::export_reasonseg(&out, split, count, seed, &config)
                .with_context(|| format!("writing {split} split to {}", out.display()))?;
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                println!(
                    "wrote {} scenes of {split} ({} insight samples, {} context questions) to {}",
                    summary.scenes,
                    summary.insight_samples,
                    summary.context_questions,
                    out.display()
                );
            }
            Ok(())
        }
    }
}
