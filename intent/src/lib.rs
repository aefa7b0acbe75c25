//! Intent gating: does a prompt need precise spatial grounding (Insight level, a mask) or is a
//! text answer enough (Context level)? The paper's first decision, made from the operator's words
//! alone.
//!
//! Two layers. The cue rules (`cues.rs`) weigh phrases for each level, with negation scoped to
//! a clause; they are transparent but brittle where a mask word is a noun ("is the line we drew
//! still holding?") or a request is split over sentences ("Which boats are adrift? Point them
//! out."). A logistic regression (`model.rs`) reads the rules' totals together with the words,
//! their neighbours, negation scope, how clauses open and character trigrams (`features.rs`),
//! and gives a probability: the level and how sure it is. Below [`UNSURE_BELOW`] the dashboard
//! says so before sending. The operator can always override the level.

mod cues;
mod features;
mod model;

use std::sync::OnceLock;

use avery_protocol::Level;

pub use model::{corpus, parse_labelled, CorpusError, Model, Reason, TrainOptions};

/// A verdict with less confidence than this is shown as unsure.
pub const UNSURE_BELOW: f32 = 0.75;

/// The verdict and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Classification {
    /// The level.
    pub level: Level,
    /// The model's probability for that level, in [0.5, 1].
    pub confidence: f32,
    /// `confidence < UNSURE_BELOW`: check the level before sending.
    pub unsure: bool,
    /// The features that pulled hardest, strongest first (positive towards Insight); at most 8.
    pub reasons: Vec<Reason>,
    /// Total weight of the rules' Insight cues.
    pub insight_score: f32,
    /// Total weight of the rules' Context cues (negated Insight cues included).
    pub context_score: f32,
    /// The rules' cues that fired, in order of appearance (`!` marks a negated one).
    pub cues: Vec<String>,
    /// The cue rules' own verdict (the classifier before the learned model), for comparison.
    pub rules_level: Level,
}

/// The shipped model, trained on the shipped corpus at first use.
pub fn shipped_model() -> &'static Model {
    static MODEL: OnceLock<Model> = OnceLock::new();
    MODEL.get_or_init(|| {
        let examples: Vec<(Level, String)> =
            corpus().into_iter().flat_map(|(_, set)| set).collect();
        Model::train(&examples, TrainOptions::default())
    })
}

/// What the model reads of a prompt.
pub fn features_of(prompt: &str) -> Vec<(String, f32)> {
    features::extract(prompt, &cues::weigh(prompt))
}

/// Classifies one prompt with the shipped model.
pub fn classify(prompt: &str) -> Classification {
    classify_with(shipped_model(), prompt)
}

/// Classifies one prompt with a given model (cross-validation trains its own).
pub fn classify_with(model: &Model, prompt: &str) -> Classification {
    let rules = cues::weigh(prompt);
    if !features::has_words(prompt) {
        // Nothing to go on: the cheap stream, and no doubt about it.
        return Classification {
            level: Level::Context,
            confidence: 1.0,
            unsure: false,
            reasons: vec![],
            insight_score: 0.0,
            context_score: 0.0,
            cues: vec![],
            rules_level: Level::Context,
        };
    }
    let (p, mut reasons) = model.score(&features::extract(prompt, &rules));
    reasons.truncate(8);
    let (level, confidence) = if p > 0.5 {
        (Level::Insight, p)
    } else {
        (Level::Context, 1.0 - p)
    };
    let rules_level = if rules.says_insight() {
        Level::Insight
    } else {
        Level::Context
    };
    Classification {
        level,
        confidence,
        unsure: confidence < UNSURE_BELOW,
        reasons,
        insight_score: rules.insight,
        context_score: rules.context,
        cues: rules.cues,
        rules_level,
    }
}

/// Each author's set of the corpus scored by a model trained on the others (the generator's
/// prompts and the hand-written hard cases always train): how a new operator's words should fare.
pub fn leave_one_author_out() -> Vec<(&'static str, f64)> {
    let sets = corpus();
    sets.iter()
        .filter(|(n, _)| !matches!(*n, "generated" | "hard"))
        .map(|(name, held)| {
            let train: Vec<_> = sets
                .iter()
                .filter(|(n, _)| n != name)
                .flat_map(|(_, s)| s.clone())
                .collect();
            let model = Model::train(&train, TrainOptions::default());
            let correct = held
                .iter()
                .filter(|(l, p)| classify_with(&model, p).level == *l)
                .count();
            (*name, correct as f64 / held.len() as f64)
        })
        .collect()
}

/// `"context"` or `"insight"`.
pub fn level_name(level: Level) -> &'static str {
    match level {
        Level::Context => "context",
        Level::Insight => "insight",
    }
}
