//! The training scripts under `scripts/` on small made-up inputs: what they print or write (the
//! model card, in a copied layout), and that bad input is a clear error, not a silent change.
//! They need python3, which CI has.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../scripts")
        .join(name)
}

fn python(name: &str, args: &[&Path]) -> Output {
    Command::new("python3")
        .arg(script(name))
        .args(args)
        .output()
        .expect("python3 runs")
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// Two invocations as `scripts/retrain.sh` logs them: cargo's `Running` line, then tracing's.
const LOG: &str = "\
     Running `target/release/avery train --out /runs/first --seed 1`
2026-12-22T00:00:00.000000Z  INFO avery::train: phase phase=\"stage0\" done=0 total=300
2026-12-22T00:01:00.000000Z  INFO avery::train: training step=100 loss=3.5
2026-12-22T00:02:00.000000Z  INFO avery::train: training step=200 loss=2.5
2026-12-22T00:03:00.000000Z  INFO avery::train: training step=300 loss=2.0
2026-12-22T00:03:30.000000Z  INFO avery::train: phase phase=\"distill-high_accuracy\" done=0 total=200
2026-12-22T00:04:00.000000Z  INFO avery::train: training step=100 loss=0.5
2026-12-22T00:04:40.000000Z  INFO avery::train: training step=200 loss=0.4
2026-12-22T00:06:00.000000Z  INFO avery::train: evaluated
     Running `target/release/avery train --out /runs/second --from /runs/first/avery-tiny.safetensors`
2026-12-22T01:00:00.000000Z  INFO avery::train: phase phase=\"answers\" done=1000 total=3000
2026-12-22T01:10:00.000000Z  INFO avery::train: training step=1100 loss=1.0
2026-12-22T01:10:30.000000Z  INFO avery::train: training step=1200 loss=0.9
";

#[test]
fn phase_times_splits_a_log_by_invocation_and_phase() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("retrain.log");
    std::fs::write(&log, LOG).unwrap();
    let out = python("phase-times.py", &[&log]);
    let printed = text(&out);
    assert!(out.status.success(), "{printed}");
    let line = |name: &str| {
        printed
            .lines()
            .find(|l| l.trim_start().starts_with(name))
            .unwrap_or_else(|| panic!("no {name} line in\n{printed}"))
            .to_string()
    };
    // 3.5 min to the next phase's line; 60 s between its step lines.
    let stage0 = line("stage0");
    assert!(
        stage0.contains("300 steps")
            && stage0.contains("3.5 min")
            && stage0.contains("60.0 s per 100 steps"),
        "{stage0}"
    );
    // Its last phase ends at the invocation's last line (the evaluation): 2.5 min; 40 s a step line.
    let distill = line("distill-high_accuracy");
    assert!(
        distill.contains("200 steps")
            && distill.contains("2.5 min")
            && distill.contains("40.0 s per 100 steps"),
        "{distill}"
    );
    // A resumed phase counts only the steps it ran.
    let answers = line("answers");
    assert!(
        answers.contains("2000 steps")
            && answers.contains("10.5 min")
            && answers.contains("30.0 s per 100 steps"),
        "{answers}"
    );
    assert!(
        printed.contains("invocation --out /runs/first")
            && printed.contains("invocation --out /runs/second"),
        "{printed}"
    );
    assert!(printed.contains("all invocations: 16.5 min"), "{printed}");
}

#[test]
fn phase_times_refuses_what_is_not_a_training_log() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("none.log");
    let out = python("phase-times.py", &[&missing]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    assert!(
        text(&out).contains("error:") && !text(&out).contains("Traceback"),
        "{}",
        text(&out)
    );
    let other = dir.path().join("other.log");
    std::fs::write(&other, "2026-12-22T00:00:00.000000Z  INFO something else\n").unwrap();
    let out = python("phase-times.py", &[&other]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    assert!(
        text(&out).contains("not a log of `avery train`"),
        "{}",
        text(&out)
    );
}

fn state(dir: &Path, name: &str, losses: &[(&str, u64, f32)], lr: f64) -> PathBuf {
    let run = dir.join(name);
    std::fs::create_dir_all(&run).unwrap();
    let losses: Vec<serde_json::Value> = losses
        .iter()
        .map(|(p, s, l)| serde_json::json!([p, s, l]))
        .collect();
    let state = serde_json::json!({ "config": { "lr": lr, "seed": 1, "eval_scenes": 100 }, "losses": losses });
    std::fs::write(run.join("state.json"), state.to_string()).unwrap();
    run
}

#[test]
fn compare_trajectory_tells_equal_losses_from_the_first_difference() {
    let dir = tempfile::tempdir().unwrap();
    let steps = [("stage0", 1, 9.5f32), ("stage0", 2, 7.25), ("mask", 1, 0.5)];
    let a = state(dir.path(), "a", &steps, 0.0015);
    // The same losses, fewer steps: equal where both have them.
    let b = state(dir.path(), "b", &steps[..2], 0.0015);
    let out = python("compare-trajectory.py", &[&a, &b]);
    assert!(out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("equal losses at all 2 steps in common"),
        "{}",
        text(&out)
    );
    // One loss one bit off, under another learning rate: status 1, the step named.
    let off = f32::from_bits(7.25f32.to_bits() + 1);
    let c = state(
        dir.path(),
        "c",
        &[("stage0", 1, 9.5), ("stage0", 2, off)],
        0.003,
    );
    let out = python("compare-trajectory.py", &[&a, &c]);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(
        text(&out).contains("first differ at stage0 step 2")
            && text(&out).contains("differ in: lr"),
        "{}",
        text(&out)
    );
    // The first difference in training order, not by phase name: the mask phase runs before the
    // answers phase, though "answers" sorts first.
    let later = [("stage0", 1, 9.5f32), ("mask", 1, 0.5), ("answers", 1, 4.0)];
    let d = state(dir.path(), "d", &later, 0.0015);
    let e = state(
        dir.path(),
        "e",
        &[("stage0", 1, 9.5), ("mask", 1, 0.25), ("answers", 1, 3.0)],
        0.0015,
    );
    let out = python("compare-trajectory.py", &[&d, &e]);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(
        text(&out).contains("first differ at mask step 1"),
        "{}",
        text(&out)
    );
}

#[test]
fn compare_trajectory_refuses_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let a = state(dir.path(), "a", &[("stage0", 1, 1.0)], 0.0015);
    let none = state(dir.path(), "none", &[("stage0", 9, 1.0)], 0.0015);
    let out = python("compare-trajectory.py", &[&a, &none]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    assert!(text(&out).contains("no step in common"), "{}", text(&out));
    let junk = dir.path().join("junk.json");
    std::fs::write(&junk, "not json").unwrap();
    let out = python("compare-trajectory.py", &[&a, &junk]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    assert!(
        text(&out).contains("not a run's state.json") && !text(&out).contains("Traceback"),
        "{}",
        text(&out)
    );
}

/// An evaluation as `avery eval --json` writes it: uncompressed and three tiers, answers.
fn evaluation(scenes: u64, uncompressed: f64, tiers: [f64; 3], answers: f64) -> serde_json::Value {
    let scores = |iou: f64| serde_json::json!({ "giou": iou - 0.05, "ciou": iou + 0.05, "avg_iou": iou, "samples": 4 * scenes });
    let names = [
        ("high_accuracy", 0.25, 1500.0),
        ("balanced", 0.1, 900.0),
        ("high_throughput", 0.05, 700.0),
    ];
    let tiers: Vec<_> = names
        .iter()
        .zip(tiers)
        .map(|((name, ratio, bytes), iou)| {
            serde_json::json!({ "name": name, "ratio": ratio, "scores": scores(iou), "levels": 24, "step": "shared", "latent_bytes_mean": bytes, "latent_bytes_max": 2000 })
        })
        .collect();
    serde_json::json!({
        "split": "val", "base_seed": 0, "scenes": scenes, "uncompressed": scores(uncompressed), "tiers": tiers,
        "answer_accuracy": answers, "answer_questions": 4 * scenes, "intent_accuracy": 1.0,
    })
}

/// A finished run folder: `train-report.json` and the `state.json` the card reads its decoder from.
fn finished_run(
    dir: &Path,
    name: &str,
    config: serde_json::Value,
    eval: serde_json::Value,
    seconds: f64,
) -> PathBuf {
    let run = dir.join(name);
    std::fs::create_dir_all(&run).unwrap();
    let report = serde_json::json!({
        "config": config, "weights": format!("/runs/{name}/avery-tiny.safetensors"), "eval": eval, "seconds": seconds,
        "final_losses": [["stage0", 2.25], ["mask", 0.1875]], "cpu": "test CPU",
    });
    std::fs::write(run.join("train-report.json"), report.to_string()).unwrap();
    let state = serde_json::json!({ "model": { "decoder": { "refine_kernel": 3 } }, "losses": [["stage0", 1, 9.5], ["stage0", 2, 7.25]] });
    std::fs::write(run.join("state.json"), state.to_string()).unwrap();
    run
}

fn update_card(cwd: &Path, args: &[&str]) -> Output {
    Command::new("python3")
        .arg(script("update-card.py"))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("python3 runs")
}

/// `update-card.py` writes the card from a run's report, with nothing typed in: a from-scratch run
/// whose later phases have their own batch, then a `--from` run joining its chain; a `--from` run
/// that starts from weights outside the chain is refused and leaves the card alone.
#[test]
fn update_card_writes_the_card_from_the_runs_reports() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("model/weights");
    std::fs::create_dir_all(&weights).unwrap();
    let old = serde_json::json!({
        "version": "v1", "command": "avery train --out /runs/old", "train_config": { "seed": 0, "batch": 8 },
        "train_seconds": 6000.0, "eval": evaluation(300, 0.70, [0.69, 0.68, 0.66], 0.80),
    });
    let card_path = weights.join("avery-tiny.card.json");
    std::fs::write(&card_path, old.to_string()).unwrap();
    let base = serde_json::json!({
        "seed": 1, "batch": 8, "later_batch": 4, "stage0_steps": 4500, "distill_steps": 500, "finetune_steps": 200,
        "lr": 0.0015, "lr_bottleneck": 0.002, "weight_decay": 0.01, "warmup": 100, "train_scenes": 50000,
        "checkpoint_every": 250, "eval_scenes": 20, "per_scene": 6, "shards": 2, "mask_steps": 800, "mask_lr": 0.0005,
    });
    let a = finished_run(
        dir.path(),
        "a",
        base,
        evaluation(20, 0.74, [0.73, 0.72, 0.70], 0.78),
        1800.0,
    );
    let slice = dir.path().join("slice.json");
    std::fs::write(
        &slice,
        evaluation(20, 0.74, [0.73, 0.72, 0.70], 0.78).to_string(),
    )
    .unwrap();
    let (cmd_a, cmd_b) = (
        "avery train --out /runs/a --later-batch 4",
        "avery train --out /runs/b --from /runs/a/avery-tiny.safetensors",
    );
    let out = update_card(
        dir.path(),
        &[a.to_str().unwrap(), slice.to_str().unwrap(), cmd_a, "v2"],
    );
    assert!(out.status.success(), "{}", text(&out));
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&card_path).unwrap()).unwrap();
    assert_eq!(card["version"], "v2");
    assert_eq!(card["history"][0]["version"], "v1");
    assert!(
        card["status"].as_str().unwrap().starts_with("below"),
        "{}",
        card["status"]
    );
    assert!(
        card["data"]
            .as_str()
            .unwrap()
            .contains("each step 8 scenes (stage 0; 4 in every later phase)"),
        "{}",
        card["data"]
    );
    assert_eq!(
        card["stage0_trace"],
        serde_json::json!([["stage0", 1, 9.5], ["stage0", 2, 7.25]])
    );
    assert_eq!(card["tier_loss_points"]["high_throughput"], 4.0);
    let readme = std::fs::read_to_string(weights.join("README.md")).unwrap();
    assert!(
        readme.contains("Every phase after stage 0 trains on batches of 4 scenes"),
        "{readme}"
    );
    assert!(
        readme.contains(
            "| high_throughput | 0.05 | 24 (shared step) | 0.6500 | 0.7500 | 0.7000 | 700 |"
        ),
        "{readme}"
    );

    // The `--from` run joins the chain; the card's evaluation is the larger one given.
    let tuned = serde_json::json!({
        "seed": 1, "batch": 8, "later_batch": 4, "stage0_steps": 0, "distill_steps": 0, "finetune_steps": 0, "lr": 0.0,
        "lr_bottleneck": 0.0, "weight_decay": 0.01, "warmup": 100, "train_scenes": 50000, "checkpoint_every": 250,
        "eval_scenes": 20, "per_scene": 6, "shards": 2, "answer_steps": 3000, "answer_lr": 0.0015, "answer_seg_weight": 10.0,
        "answer_cell_weight": 20.0, "answer_requests": 1, "answer_questions": 12, "from": "/runs/a/avery-tiny.safetensors",
    });
    let b = finished_run(
        dir.path(),
        "b",
        tuned.clone(),
        evaluation(20, 0.76, [0.75, 0.74, 0.72], 0.87),
        600.0,
    );
    let full = dir.path().join("full.json");
    std::fs::write(
        &full,
        evaluation(300, 0.755, [0.745, 0.735, 0.715], 0.86).to_string(),
    )
    .unwrap();
    let args = [
        b.to_str().unwrap(),
        slice.to_str().unwrap(),
        cmd_b,
        "v2",
        full.to_str().unwrap(),
        "1800",
        "command 1",
    ];
    let out = update_card(dir.path(), &args);
    assert!(out.status.success(), "{}", text(&out));
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&card_path).unwrap()).unwrap();
    assert_eq!(card["command"], format!("{cmd_a} && {cmd_b}"));
    assert_eq!(card["from_runs"][0]["command"], cmd_b);
    assert_eq!(card["train_seconds"], 2400.0);
    assert_eq!(card["eval"]["scenes"], 300);
    assert!(
        card["status"].as_str().unwrap().starts_with("meets"),
        "{}",
        card["status"]
    );
    let from_run = card["recipe"]["from_runs"][0].as_str().unwrap();
    assert!(
        from_run.ends_with("up to 12 Context questions, at batch 4"),
        "{from_run}"
    );
    assert!(
        from_run.contains("each scene giving it 1 Insight request (for the `<SEG>` MSE)"),
        "{from_run}"
    );
    let readme = std::fs::read_to_string(weights.join("README.md")).unwrap();
    assert!(readme.contains("The run took 40.0 min here, within the issue's 60 and no tier loses over 5 points (1.00 / 2.00 / 4.00)."), "{readme}");

    // Weights from outside the chain: refused, the card as it was.
    let before = std::fs::read_to_string(&card_path).unwrap();
    let mut stray = tuned;
    stray["from"] = "/runs/elsewhere/avery-tiny.safetensors".into();
    let c = finished_run(
        dir.path(),
        "c",
        stray,
        evaluation(20, 0.76, [0.75, 0.74, 0.72], 0.87),
        600.0,
    );
    let out = update_card(
        dir.path(),
        &[
            c.to_str().unwrap(),
            slice.to_str().unwrap(),
            "avery train --out /runs/c",
            "v3",
        ],
    );
    assert!(!out.status.success(), "{}", text(&out));
    assert!(
        text(&out).contains("is none of the chain's weights"),
        "{}",
        text(&out)
    );
    assert_eq!(std::fs::read_to_string(&card_path).unwrap(), before);
}

fn add_reproduction(cwd: &Path, args: &[&str]) -> Output {
    Command::new("python3")
        .arg(script("add-reproduction.py"))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("python3 runs")
}

/// `add-reproduction.py` records a fresh run of the card's recipe next to the shipped numbers,
/// from the run's own report and evaluation; the same run again replaces its entry, and an
/// evaluation on another slice than the card's is refused and changes nothing.
#[test]
fn add_reproduction_records_a_run_of_the_cards_recipe_from_its_reports() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("model/weights");
    std::fs::create_dir_all(&weights).unwrap();
    let recipe = serde_json::json!({ "seed": 1, "batch": 8, "stage0_steps": 4500, "lr": 0.0015 });
    let card = serde_json::json!({
        "version": "v9", "command": "avery train --out /root/avery-runs/v9 --seed 1", "train_config": recipe,
        "train_seconds": 3570.0, "eval": evaluation(20, 0.75, [0.74, 0.73, 0.71], 0.85),
    });
    let card_path = weights.join("avery-tiny.card.json");
    std::fs::write(&card_path, card.to_string()).unwrap();
    std::fs::write(
        weights.join("README.md"),
        "# The card\n\nText.\n\n## Earlier runs\n\nOld.\n",
    )
    .unwrap();
    std::fs::write(weights.join("avery-tiny.safetensors"), b"the shipped bytes").unwrap();
    let eval = evaluation(20, 0.7512, [0.7401, 0.7302, 0.7103], 0.8421);
    let run = finished_run(dir.path(), "again", recipe.clone(), eval.clone(), 1800.0);
    std::fs::write(run.join("avery-tiny.safetensors"), b"the shipped bytes").unwrap();
    let eval_path = dir.path().join("eval.json");
    std::fs::write(&eval_path, eval.to_string()).unwrap();
    let args = [
        run.to_str().unwrap(),
        eval_path.to_str().unwrap(),
        "another machine",
        "60",
    ];
    for _ in 0..2 {
        let out = add_reproduction(dir.path(), &args);
        assert!(out.status.success(), "{}", text(&out));
    }
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&card_path).unwrap()).unwrap();
    let entries = card["reproductions"].as_array().unwrap();
    assert_eq!(
        entries.len(),
        1,
        "the same run replaces its entry: {entries:?}"
    );
    let e = &entries[0];
    assert_eq!(e["note"], "another machine");
    assert_eq!(
        e["train_seconds"], 1860.0,
        "this invocation plus the prior one's seconds"
    );
    assert_eq!(
        (
            e["same_recipe_as_card"].as_bool(),
            e["weights_identical"].as_bool()
        ),
        (Some(true), Some(true))
    );
    assert_eq!(e["avg_iou"], 0.7512);
    assert_eq!(
        e["tiers_avg_iou"],
        serde_json::json!([0.7401, 0.7302, 0.7103])
    );
    assert_eq!(
        card["train_seconds"], 3570.0,
        "a single run never retimes the card"
    );
    let readme = std::fs::read_to_string(weights.join("README.md")).unwrap();
    assert_eq!(readme.matches("## Reproductions (").count(), 1, "{readme}");
    let (section, earlier) = (
        readme.find("## Reproductions (").unwrap(),
        readme.find("## Earlier runs").unwrap(),
    );
    assert!(section < earlier, "{readme}");
    assert!(
        readme.contains(
            "| 1 | 31.0 min | 0.7512 | 0.7401 / 0.7302 / 0.7103 | 0.8421 | another machine |"
        ),
        "{readme}"
    );

    // Scored on another slice than the card's: refused, the card as it was.
    let before = std::fs::read_to_string(&card_path).unwrap();
    std::fs::write(
        &eval_path,
        evaluation(50, 0.75, [0.74, 0.73, 0.71], 0.85).to_string(),
    )
    .unwrap();
    let out = add_reproduction(dir.path(), &args);
    assert!(
        !out.status.success() && text(&out).contains("the card's slice"),
        "{}",
        text(&out)
    );
    assert_eq!(std::fs::read_to_string(&card_path).unwrap(), before);
}
