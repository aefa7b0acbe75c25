//! `avery intent classify`: one prompt per line on stdin, its level per line out.
//! `avery intent score`: accuracy on labelled sets (`label<TAB>prompt`), the misses listed.

use std::io::{BufRead, Write};
use std::path::PathBuf;

use anyhow::Context as _;
use clap::Subcommand;
use serde_json::json;

/// Subcommands of `avery intent`.
#[derive(Subcommand)]
pub enum IntentCommand {
    /// Classify prompts read one per line from stdin; prints `context` or `insight` per line.
    Classify {
        /// Also print the confidence, `sure` or `unsure`, the features that pulled hardest
        /// (positive towards insight) and the cue rules that fired (tab-separated).
        #[arg(long)]
        explain: bool,
        /// One JSON object per line instead: level, confidence, unsure, reasons, cues.
        #[arg(long)]
        json: bool,
    },
    /// Score labelled sets (`insight|context<TAB>prompt` per line, `#` comments).
    Score {
        /// The sets.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Score the cue rules alone (the classifier before the learned model), for comparison.
        #[arg(long)]
        rules: bool,
        /// Print `{"sets":[{"file","prompts","correct","accuracy","unsure","wrong":[...]}]}`.
        #[arg(long)]
        json: bool,
    },
    /// Each author's set of the training corpus, scored by a model trained on the others.
    Crossval {
        /// Print `{"authors":[{"set","accuracy"}],"mean"}`.
        #[arg(long)]
        json: bool,
    },
}

/// Runs an intent subcommand.
pub fn run(command: IntentCommand) -> anyhow::Result<()> {
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    match command {
        IntentCommand::Classify { explain, json } => {
            for line in std::io::stdin().lock().lines() {
                let line = line?;
                let c = avery_intent::classify(&line);
                let level = avery_intent::level_name(c.level);
                if json {
                    writeln!(out, "{}", classification_json(&line, &c))?;
                } else if explain {
                    let pulls: Vec<String> = c
                        .reasons
                        .iter()
                        .map(|r| format!("{:+.2} {}", r.pull, r.describe()))
                        .collect();
                    let sure = if c.unsure { "unsure" } else { "sure" };
                    writeln!(
                        out,
                        "{level}\t{:.2}\t{sure}\t{}\tcues: {}",
                        c.confidence,
                        pulls.join("; "),
                        c.cues.join(",")
                    )?;
                } else {
                    writeln!(out, "{level}")?;
                }
            }
        }
        IntentCommand::Crossval { json } => {
            let scores = avery_intent::leave_one_author_out();
            let mean = scores.iter().map(|s| s.1).sum::<f64>() / scores.len().max(1) as f64;
            if json {
                let authors: Vec<_> = scores
                    .iter()
                    .map(|(n, a)| json!({"set": n, "accuracy": a}))
                    .collect();
                writeln!(out, "{}", json!({"authors": authors, "mean": mean}))?;
            } else {
                for (name, accuracy) in &scores {
                    writeln!(out, "{name}: {:.1}%", 100.0 * accuracy)?;
                }
                writeln!(out, "mean: {:.1}%", 100.0 * mean)?;
            }
        }
        IntentCommand::Score { files, rules, json } => {
            let mut sets = Vec::new();
            for file in &files {
                let text = std::fs::read_to_string(file)
                    .with_context(|| format!("reading {}", file.display()))?;
                let set = avery_intent::parse_labelled(&file.display().to_string(), &text)?;
                anyhow::ensure!(
                    !set.is_empty(),
                    "{} has no labelled prompts",
                    file.display()
                );
                let verdicts: Vec<_> = set
                    .iter()
                    .map(|(want, prompt)| {
                        let mut c = avery_intent::classify(prompt);
                        if rules {
                            // The rules have a verdict and no confidence.
                            (c.level, c.confidence, c.unsure) = (c.rules_level, 1.0, false);
                        }
                        (*want, prompt, c)
                    })
                    .collect();
                let wrong: Vec<_> = verdicts
                    .iter()
                    .filter(|(want, _, c)| c.level != *want)
                    .collect();
                let unsure = verdicts.iter().filter(|(_, _, c)| c.unsure).count();
                let correct = set.len() - wrong.len();
                let accuracy = correct as f64 / set.len() as f64;
                if !json {
                    writeln!(
                        out,
                        "{}: {correct}/{} ({:.1}%), {unsure} unsure",
                        file.display(),
                        set.len(),
                        100.0 * accuracy
                    )?;
                    for (want, prompt, c) in &wrong {
                        let (want, got) = (
                            avery_intent::level_name(*want),
                            avery_intent::level_name(c.level),
                        );
                        writeln!(
                            out,
                            "  want {want}, got {got} ({:.2}): {prompt}",
                            c.confidence
                        )?;
                    }
                }
                let wrong: Vec<_> =
                    wrong.iter().map(|(want, prompt, c)| json!({"want": avery_intent::level_name(*want), "got": classification_json(prompt, c)})).collect();
                sets.push(json!({"file": file, "prompts": set.len(), "correct": correct, "accuracy": accuracy, "unsure": unsure, "wrong": wrong}));
            }
            if json {
                writeln!(out, "{}", json!({"sets": sets}))?;
            }
        }
    }
    out.flush()?;
    Ok(())
}

fn classification_json(prompt: &str, c: &avery_intent::Classification) -> serde_json::Value {
    json!({
        "prompt": prompt,
        "level": avery_intent::level_name(c.level),
        "confidence": c.confidence,
        "unsure": c.unsure,
        "reasons": c.reasons.iter().map(|r| json!({"feature": r.feature, "why": r.describe(), "pull": r.pull})).collect::<Vec<_>>(),
        "cues": c.cues,
        "insight_score": c.insight_score,
        "context_score": c.context_score,
    })
}
