//! The classifier on prompts it was never tuned on, and on everything flood-synth asks.

use avery_intent::{classify, level_name};
use avery_protocol::Level;

fn labelled(text: &str) -> Vec<(Level, String)> {
    text.lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|l| {
            let (label, prompt) = l.split_once('\t').expect("label<TAB>prompt");
            let level = match label {
                "insight" => Level::Insight,
                "context" => Level::Context,
                other => panic!("bad label {other}"),
            };
            (level, prompt.to_string())
        })
        .collect()
}

fn accuracy(set: &[(Level, String)]) -> (f64, Vec<String>) {
    let mut wrong = vec![];
    for (want, prompt) in set {
        let got = classify(prompt);
        if got.level != *want {
            wrong.push(format!("{} <- {prompt:?} {:?}", level_name(*want), got.cues));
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
        assert!(acc >= 0.95, "{name}: accuracy {acc:.3} on {} prompts; wrong: {wrong:#?}", set.len());
    }
}

/// The never-tuned set (200 prompts, 100 per level, by an author who never saw the classifier
/// or the other sets): scored once as it arrived, 195 of 200 (97.5%). Tuning on it would make it
/// seen: write a new blind set first.
#[test]
fn never_tuned_prompts() {
    let set = labelled(include_str!("data/blind5.tsv"));
    assert_eq!(set.len(), 200);
    let (acc, wrong) = accuracy(&set);
    assert!(acc >= 0.95, "accuracy {acc:.3} on the never-tuned set; wrong: {wrong:#?}");
}

#[test]
fn every_generated_request_and_question() {
    let mut set = vec![];
    for seed in 0..300 {
        let scene = flood_synth::Scene::generate(seed, &flood_synth::SceneConfig { width: 32, height: 32 });
        set.extend(scene.insight_requests().into_iter().map(|r| (Level::Insight, r.prompt)));
        set.extend(scene.context_questions().into_iter().map(|q| (Level::Context, q.prompt)));
    }
    let (acc, wrong) = accuracy(&set);
    assert!(acc >= 0.95, "accuracy {acc:.3} on {} generated prompts; first wrong: {:#?}", set.len(), &wrong[..wrong.len().min(15)]);
}

#[test]
fn negations_and_indirect_requests() {
    for (p, want) in [
        ("no mask needed, just tell me how many people", Level::Context),
        ("don't highlight them, are they safe?", Level::Context),
        ("show me where the boats are", Level::Insight),
        ("highlight the people on that roof", Level::Insight),
        ("", Level::Context),
        ("???", Level::Context),
    ] {
        assert_eq!(classify(p).level, want, "{p:?}: {:?}", classify(p));
    }
}
