//! `avery intent classify`: one prompt per line on stdin, `context` or `insight` per line out.

use std::io::{BufRead, Write};

use clap::Subcommand;

/// Subcommands of `avery intent`.
#[derive(Subcommand)]
pub enum IntentCommand {
    /// Classify prompts read one per line from stdin; prints `context` or `insight` per line.
    Classify {
        /// Also print the scores and the cues that fired (tab-separated).
        #[arg(long)]
        explain: bool,
    },
}

/// Runs an intent subcommand.
pub fn run(command: IntentCommand) -> anyhow::Result<()> {
    match command {
        IntentCommand::Classify { explain } => {
            let stdin = std::io::stdin();
            let mut out = std::io::BufWriter::new(std::io::stdout().lock());
            for line in stdin.lock().lines() {
                let line = line?;
                let c = avery_intent::classify(&line);
                if explain {
                    writeln!(out, "{}\t{:.1}\t{:.1}\t{}", avery_intent::level_name(c.level), c.insight_score, c.context_score, c.cues.join(","))?;
                } else {
                    writeln!(out, "{}", avery_intent::level_name(c.level))?;
                }
            }
            out.flush()?;
            Ok(())
        }
    }
}
