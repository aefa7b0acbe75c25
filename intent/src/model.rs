//! A logistic regression over `features.rs`, trained on the corpus in `data/corpus/` when first
//! used (2,400 prompts: well under a second), so the shipped model is always the corpus's and
//! there is no weight file to keep in step. Training is deterministic: a fixed order and no
//! threads.

use std::collections::HashMap;

use avery_protocol::Level;

/// The labelled prompts the shipped model learns from: written by authors who never saw the
/// classifier (flood, fire, earthquake voices), plus the generator's own templates and the
/// hand-written hard cases of issue 41. None of the blind test sets is among them.
const CORPUS: &[(&str, &str)] = &[
    ("flood", include_str!("../data/corpus/flood.tsv")),
    ("fire", include_str!("../data/corpus/fire.tsv")),
    ("quake", include_str!("../data/corpus/quake.tsv")),
    ("radio", include_str!("../data/corpus/radio.tsv")),
    ("command", include_str!("../data/corpus/command.tsv")),
    ("verbose", include_str!("../data/corpus/verbose.tsv")),
    ("generated", include_str!("../data/corpus/generated.tsv")),
    ("hard", include_str!("../data/corpus/hard.tsv")),
];

/// A malformed line in a labelled set.
#[derive(Debug, thiserror::Error)]
#[error("{set}, line {line}: {why}")]
pub struct CorpusError {
    /// The set's name.
    pub set: String,
    /// 1-based line number.
    pub line: usize,
    /// What is wrong with it.
    pub why: String,
}

/// Reads `label<TAB>prompt` lines (`insight` or `context`; `#` starts a comment line).
pub fn parse_labelled(set: &str, text: &str) -> Result<Vec<(Level, String)>, CorpusError> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() || line.starts_with('#') {
            continue;
        }
        let err = |why: String| CorpusError {
            set: set.to_string(),
            line: n + 1,
            why,
        };
        let (label, prompt) = line
            .split_once('\t')
            .ok_or_else(|| err("expected label<TAB>prompt".into()))?;
        let level = match label.trim() {
            "insight" => Level::Insight,
            "context" => Level::Context,
            other => {
                return Err(err(format!(
                    "label {other:?} is neither insight nor context"
                )))
            }
        };
        out.push((level, prompt.trim().to_string()));
    }
    Ok(out)
}

/// The shipped corpus, by set.
pub fn corpus() -> Vec<(&'static str, Vec<(Level, String)>)> {
    CORPUS
        .iter()
        .map(|(name, text)| {
            (
                *name,
                parse_labelled(name, text).expect("the shipped corpus parses (a unit test checks)"),
            )
        })
        .collect()
}

/// How the model is trained.
#[derive(Debug, Clone, Copy)]
pub struct TrainOptions {
    /// Passes over the corpus.
    pub epochs: usize,
    /// AdaGrad's base step.
    pub step: f32,
    /// L2 penalty per example on the weights it touches.
    pub l2: f32,
    /// Features seen in fewer prompts than this are dropped (they only memorise).
    pub min_count: usize,
    /// How far each word feature is scaled by how lopsided its use is between the levels (its
    /// naive-Bayes log-count ratio; NBSVM, Wang and Manning 2012): 0 is plain logistic regression.
    pub nb_interpolation: f32,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            epochs: 40,
            step: 0.3,
            l2: 1e-3,
            min_count: 2,
            nb_interpolation: 0.5,
        }
    }
}

/// Weights by feature name, and a bias.
#[derive(Debug, Clone)]
pub struct Model {
    index: HashMap<String, usize>,
    weights: Vec<f32>,
    bias: f32,
}

/// One feature's pull on a verdict: positive towards Insight.
#[derive(Debug, Clone, PartialEq)]
pub struct Reason {
    /// The feature (see `features.rs` for the prefixes).
    pub feature: String,
    /// Its value in this prompt (1 for most; the rules' totals and verdict vary).
    pub value: f32,
    /// Its weight times its value.
    pub pull: f32,
}

impl Reason {
    /// The feature in words, for `--explain` and the dashboard.
    pub fn describe(&self) -> String {
        let (kind, what) = self.feature.split_once(':').unwrap_or(("", &self.feature));
        match kind {
            "w" => format!("word \"{what}\""),
            "n" => format!("negated \"{what}\""),
            "b" => format!("words \"{}\"", what.replace('_', " ")),
            "open" => format!("a clause opens with \"{what}\""),
            "later" => format!("a later sentence opens with \"{what}\""),
            "c" => format!("letters \"{what}\""),
            "rule" => match what {
                "insight" => "mask cues".to_string(),
                "context" => "question cues".to_string(),
                "explicit" => "an explicit mask verb".to_string(),
                _ if self.value > 0.0 => "the cue rules say insight".to_string(),
                _ => "the cue rules say context".to_string(),
            },
            "shape" => what.replace('-', " "),
            _ => self.feature.clone(),
        }
    }
}

impl Model {
    /// Trains on labelled prompts.
    pub fn train(examples: &[(Level, String)], options: TrainOptions) -> Model {
        let featurised: Vec<(f32, Vec<(String, f32)>)> = examples
            .iter()
            .map(|(level, p)| {
                (
                    if *level == Level::Insight { 1.0 } else { 0.0 },
                    crate::features_of(p),
                )
            })
            .collect();
        let mut counts: HashMap<&str, usize> = HashMap::new();
        for (_, f) in &featurised {
            for (name, _) in f {
                *counts.entry(name.as_str()).or_default() += 1;
            }
        }
        let mut names: Vec<&str> = counts
            .iter()
            .filter(|(n, c)| **c >= options.min_count || n.starts_with("rule:"))
            .map(|(n, _)| *n)
            .collect();
        names.sort_unstable();
        let index: HashMap<String, usize> = names
            .iter()
            .enumerate()
            .map(|(i, n)| (n.to_string(), i))
            .collect();
        let ratio = log_count_ratios(&featurised, &index, options.nb_interpolation);
        let rows: Vec<(f32, Vec<(usize, f32)>)> = featurised
            .iter()
            .map(|(y, f)| {
                (
                    *y,
                    f.iter()
                        .filter_map(|(n, v)| index.get(n).map(|i| (*i, *v * ratio[*i])))
                        .collect(),
                )
            })
            .collect();
        let (mut weights, mut bias) = (vec![0f32; index.len()], 0f32);
        let (mut g2, mut gb2) = (vec![1e-6f32; index.len()], 1e-6f32);
        let mut order: Vec<usize> = (0..rows.len()).collect();
        let mut seed = 0x2545_f491_u64;
        for _ in 0..options.epochs {
            // Fisher-Yates with a fixed LCG: the same model on every machine.
            for i in (1..order.len()).rev() {
                seed = seed
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                order.swap(i, (seed >> 33) as usize % (i + 1));
            }
            for &r in &order {
                let (y, x) = &rows[r];
                let z = bias + x.iter().map(|(i, v)| weights[*i] * v).sum::<f32>();
                let err = sigmoid(z) - y;
                gb2 += err * err;
                bias -= options.step * err / gb2.sqrt();
                for (i, v) in x {
                    let g = err * v + options.l2 * weights[*i];
                    g2[*i] += g * g;
                    weights[*i] -= options.step * g / g2[*i].sqrt();
                }
            }
        }
        // Scoring multiplies by the raw values: fold the ratios into the weights.
        let weights = weights.iter().zip(&ratio).map(|(w, r)| w * r).collect();
        Model {
            index,
            weights,
            bias,
        }
    }

    /// The probability that a prompt with these features wants a mask, and every feature's pull,
    /// strongest first.
    pub fn score(&self, features: &[(String, f32)]) -> (f32, Vec<Reason>) {
        let mut reasons: Vec<Reason> = features
            .iter()
            .filter_map(|(n, v)| {
                self.index.get(n).map(|i| Reason {
                    feature: n.clone(),
                    value: *v,
                    pull: self.weights[*i] * v,
                })
            })
            .filter(|r| r.pull != 0.0)
            .collect();
        let z = self.bias + reasons.iter().map(|r| r.pull).sum::<f32>();
        reasons.sort_by(|a, b| {
            b.pull
                .abs()
                .total_cmp(&a.pull.abs())
                .then_with(|| a.feature.cmp(&b.feature))
        });
        (sigmoid(z), reasons)
    }

    /// How many features the model weighs.
    pub fn len(&self) -> usize {
        self.weights.len()
    }

    /// Whether it weighs none.
    pub fn is_empty(&self) -> bool {
        self.weights.is_empty()
    }
}

/// Per feature: `1 - beta + beta·|ln((p_i/|p|) / (q_i/|q|))|`, where p and q count it in Insight
/// and Context prompts (plus one). The rules' and shape features stay as they are.
fn log_count_ratios(
    featurised: &[(f32, Vec<(String, f32)>)],
    index: &HashMap<String, usize>,
    beta: f32,
) -> Vec<f32> {
    let (mut p, mut q) = (vec![1f32; index.len()], vec![1f32; index.len()]);
    for (y, features) in featurised {
        for (name, v) in features {
            if let Some(i) = index.get(name) {
                if *y > 0.5 {
                    p[*i] += v.abs()
                } else {
                    q[*i] += v.abs()
                }
            }
        }
    }
    let (p_total, q_total): (f32, f32) = (p.iter().sum(), q.iter().sum());
    let mut ratio = vec![1f32; index.len()];
    for (name, i) in index {
        if !(name.starts_with("rule:") || name.starts_with("shape:")) {
            ratio[*i] = 1.0 - beta + beta * ((p[*i] / p_total) / (q[*i] / q_total)).ln().abs();
        }
    }
    ratio
}

fn sigmoid(z: f32) -> f32 {
    1.0 / (1.0 + (-z).exp())
}
