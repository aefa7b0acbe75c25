//! The classifier on prompts it was never tuned on, and on everything flood-synth asks.

use avery_intent::{
    classify, classify_with, corpus, level_name, parse_labelled, Model, TrainOptions,
};
use avery_protocol::Level;

fn labelled(text: &str) -> Vec<(Level, String)> {
    parse_labelled("test set", text).expect("label<TAB>prompt")
}

fn accuracy(set: &[(Level, String)]) -> (f64, Vec<String>) {
    let mut wrong = vec![];
    for (want, prompt) in set {
        let got = classify(prompt);
        if got.level != *want {
            wrong.push(format!(
                "{} <- {prompt:?} {:?}",
                level_name(*want),
                got.cues
            ));
        }
    }
    (1.0 - wrong.len() as f64 / set.len() as f64, wrong)
}

/// Labelled disaster-response prompt sets (floods, earthquakes, wildfires, ...). `held_out`
/// was written before the cue lists; `blind` and `blind2` were written by authors who never saw
/// the classifier, scored once (first pass: 90% each), and then used to extend the cues, so
/// they are no longer unseen. `blind3` (first pass 94%) and `blind4` (first pass 91.5%, 200
/// prompts) likewise. `blind5` was written the same way and never used for tuning.
const SETS: &[(&str, &str)] = &[
    ("held_out", include_str!("data/held_out.tsv")),
    ("blind", include_str!("data/blind.tsv")),
    ("blind2", include_str!("data/blind2.tsv")),
    ("blind3", include_str!("data/blind3.tsv")),
    ("blind4", include_str!("data/blind4.tsv")),
];

#[test]
fn labelled_disaster_prompts() {
    for (name, text) in SETS {
        let set = labelled(text);
        assert!(set.len() >= 40, "{name}");
        let (acc, wrong) = accuracy(&set);
        assert!(
            acc >= 0.95,
            "{name}: accuracy {acc:.3} on {} prompts; wrong: {wrong:#?}",
            set.len()
        );
    }
}

/// The never-tuned sets (200 prompts each, 100 per level, each by an author who never saw the
/// classifier or the other sets). Scored once as they arrived:
/// - `blind5`: 195 of 200 (97.5%) with the cue rules alone;
/// - `blind6` and `blind7` (issue 41, flood, fire and earthquake voices, written before the
///   learned model existed and sealed until it was committed): 200 and 199 of 200 (100% and
///   99.5%) with it at first pass; the cue rules alone score 186 and 184 (93.0%, 92.0%) on them;
/// - `blind8`, a hard one (two thirds traps: mask words as nouns, split requests, shorthand,
///   refusals, counts with "precise"), written and sealed the same way, scored once after the
///   model was committed: 195 of 200 (97.5%); the cue rules alone 153 (76.5%).
///
/// Tuning on one would make it seen: write a new blind set first.
#[test]
fn never_tuned_prompts() {
    for (name, text) in [
        ("blind5", include_str!("data/blind5.tsv")),
        ("blind6", include_str!("data/blind6.tsv")),
        ("blind7", include_str!("data/blind7.tsv")),
        ("blind8", include_str!("data/blind8.tsv")),
    ] {
        let set = labelled(text);
        assert_eq!(set.len(), 200, "{name}");
        let (acc, wrong) = accuracy(&set);
        assert!(
            acc >= 0.95,
            "{name}: accuracy {acc:.3} on a never-tuned set; wrong: {wrong:#?}"
        );
    }
}

#[test]
fn every_generated_request_and_question() {
    let mut set = vec![];
    for seed in 0..300 {
        let scene = flood_synth::Scene::generate(
            seed,
            &flood_synth::SceneConfig {
                width: 32,
                height: 32,
            },
        );
        set.extend(
            scene
                .insight_requests()
                .into_iter()
                .map(|r| (Level::Insight, r.prompt)),
        );
        set.extend(
            scene
                .context_questions()
                .into_iter()
                .map(|q| (Level::Context, q.prompt)),
        );
    }
    let (acc, wrong) = accuracy(&set);
    assert!(
        acc >= 0.95,
        "accuracy {acc:.3} on {} generated prompts; first wrong: {:#?}",
        set.len(),
        &wrong[..wrong.len().min(15)]
    );
}

#[test]
fn negations_and_indirect_requests() {
    for (p, want) in [
        (
            "no mask needed, just tell me how many people",
            Level::Context,
        ),
        ("don't highlight them, are they safe?", Level::Context),
        ("show me where the boats are", Level::Insight),
        ("highlight the people on that roof", Level::Insight),
        ("", Level::Context),
        ("???", Level::Context),
    ] {
        assert_eq!(classify(p).level, want, "{p:?}: {:?}", classify(p));
    }
}

/// Every labelled test set, for the checks that no test prompt is in the training corpus.
const ALL_TEST_SETS: &[&str] = &[
    include_str!("data/held_out.tsv"),
    include_str!("data/blind.tsv"),
    include_str!("data/blind2.tsv"),
    include_str!("data/blind3.tsv"),
    include_str!("data/blind4.tsv"),
    include_str!("data/blind5.tsv"),
    include_str!("data/blind6.tsv"),
    include_str!("data/blind7.tsv"),
    include_str!("data/blind8.tsv"),
];

fn normalised(p: &str) -> String {
    p.to_lowercase()
        .split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .collect::<Vec<_>>()
        .join(" ")
}

/// A test prompt in the training corpus would make its set seen.
#[test]
fn no_test_prompt_is_in_the_training_corpus() {
    let trained: std::collections::HashSet<String> = corpus()
        .into_iter()
        .flat_map(|(_, s)| s)
        .map(|(_, p)| normalised(&p))
        .collect();
    let leaked: Vec<String> = ALL_TEST_SETS
        .iter()
        .flat_map(|t| labelled(t))
        .map(|(_, p)| p)
        .filter(|p| trained.contains(&normalised(p)))
        .collect();
    assert!(leaked.is_empty(), "test prompts in the corpus: {leaked:#?}");
}

#[test]
fn the_corpus_is_labelled_and_balanced() {
    for (name, set) in corpus() {
        let insight = set.iter().filter(|(l, _)| *l == Level::Insight).count();
        assert!(set.len() >= 50, "{name}: {} prompts", set.len());
        let share = insight as f64 / set.len() as f64;
        assert!(
            (0.35..=0.65).contains(&share),
            "{name}: {insight} of {} are insight",
            set.len()
        );
    }
}

/// Leave one author's set out, train on the rest, score it: what a new operator's words should
/// get. The shipped model is trained on all of them.
#[test]
fn an_unseen_authors_prompts() {
    let scores = avery_intent::leave_one_author_out();
    let mean = scores.iter().map(|s| s.1).sum::<f64>() / scores.len() as f64;
    assert!(
        scores.iter().all(|s| s.1 >= 0.88) && mean >= 0.95,
        "leave-one-author-out accuracy: {scores:?}, mean {mean:.3}"
    );
}

/// `unsure` means something: the verdicts it leaves alone are right more often than the ones it
/// flags.
#[test]
fn unsure_verdicts_are_the_doubtful_ones() {
    let (mut sure, mut unsure) = ((0, 0), (0, 0));
    for (want, prompt) in ALL_TEST_SETS.iter().flat_map(|t| labelled(t)) {
        let c = classify(&prompt);
        let tally = if c.unsure { &mut unsure } else { &mut sure };
        tally.0 += usize::from(c.level == want);
        tally.1 += 1;
    }
    let (sure_acc, unsure_acc) = (
        sure.0 as f64 / sure.1 as f64,
        unsure.0 as f64 / unsure.1.max(1) as f64,
    );
    assert!(
        sure_acc >= 0.98 && sure_acc > unsure_acc,
        "sure {sure:?} ({sure_acc:.3}), unsure {unsure:?} ({unsure_acc:.3})"
    );
    assert!(
        unsure.1 * 10 < sure.1,
        "too many unsure: {unsure:?} of {}",
        sure.1 + unsure.1
    );
}

#[test]
fn training_is_deterministic_and_explains_itself() {
    let examples: Vec<_> = corpus().into_iter().flat_map(|(_, s)| s).collect();
    let (a, b) = (
        Model::train(&examples, TrainOptions::default()),
        Model::train(&examples, TrainOptions::default()),
    );
    for (_, p) in ALL_TEST_SETS.iter().flat_map(|t| labelled(t)).take(100) {
        assert_eq!(classify_with(&a, &p), classify_with(&b, &p), "{p:?}");
    }
    let c = classify("Which boats are adrift? Point them out.");
    assert_eq!(c.level, Level::Insight, "{c:?}");
    assert!(
        (0.5..=1.0).contains(&c.confidence) && !c.reasons.is_empty() && c.reasons.len() <= 8,
        "{c:?}"
    );
    assert!(
        c.reasons
            .windows(2)
            .all(|w| w[0].pull.abs() >= w[1].pull.abs()),
        "strongest first: {:?}",
        c.reasons
    );
    assert!(c.reasons.iter().all(|r| !r.describe().is_empty()));
}

#[test]
fn a_malformed_set_names_its_line() {
    let e = parse_labelled("x.tsv", "# c\ninsight\tok\nmaybe\twhat\n").unwrap_err();
    assert_eq!((e.line, e.set.as_str()), (3, "x.tsv"), "{e}");
    assert!(parse_labelled("x.tsv", "no tab here").is_err());
}
