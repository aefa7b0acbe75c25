//! The training scripts under `scripts/` on small made-up inputs: what they print, and that bad
//! input is a clear error (exit status 2), not a traceback. They need python3, which CI has.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts").join(name)
}

fn python(name: &str, args: &[&Path]) -> Output {
    Command::new("python3").arg(script(name)).args(args).output().expect("python3 runs")
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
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
    let line = |name: &str| printed.lines().find(|l| l.trim_start().starts_with(name)).unwrap_or_else(|| panic!("no {name} line in\n{printed}")).to_string();
    // 3.5 min to the next phase's line; 60 s between its step lines.
    let stage0 = line("stage0");
    assert!(stage0.contains("300 steps") && stage0.contains("3.5 min") && stage0.contains("60.0 s per 100 steps"), "{stage0}");
    // Its last phase ends at the invocation's last line (the evaluation): 2.5 min; 40 s a step line.
    let distill = line("distill-high_accuracy");
    assert!(distill.contains("200 steps") && distill.contains("2.5 min") && distill.contains("40.0 s per 100 steps"), "{distill}");
    // A resumed phase counts only the steps it ran.
    let answers = line("answers");
    assert!(answers.contains("2000 steps") && answers.contains("10.5 min") && answers.contains("30.0 s per 100 steps"), "{answers}");
    assert!(printed.contains("invocation --out /runs/first") && printed.contains("invocation --out /runs/second"), "{printed}");
    assert!(printed.contains("all invocations: 16.5 min"), "{printed}");
}

#[test]
fn phase_times_refuses_what_is_not_a_training_log() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("none.log");
    let out = python("phase-times.py", &[&missing]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    assert!(text(&out).contains("error:") && !text(&out).contains("Traceback"), "{}", text(&out));
    let other = dir.path().join("other.log");
    std::fs::write(&other, "2026-12-22T00:00:00.000000Z  INFO something else\n").unwrap();
    let out = python("phase-times.py", &[&other]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out));
    assert!(text(&out).contains("not a log of `avery train`"), "{}", text(&out));
}

fn state(dir: &Path, name: &str, losses: &[(&str, u64, f32)], lr: f64) -> PathBuf {
    let run = dir.join(name);
    std::fs::create_dir_all(&run).unwrap();
    let losses: Vec<serde_json::Value> = losses.iter().map(|(p, s, l)| serde_json::json!([p, s, l])).collect();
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
    assert!(text(&out).contains("equal losses at all 2 steps in common"), "{}", text(&out));
    // One loss one bit off, under another learning rate: status 1, the step named.
    let off = f32::from_bits(7.25f32.to_bits() + 1);
    let c = state(dir.path(), "c", &[("stage0", 1, 9.5), ("stage0", 2, off)], 0.003);
    let out = python("compare-trajectory.py", &[&a, &c]);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(text(&out).contains("first differ at stage0 step 2") && text(&out).contains("differ in: lr"), "{}", text(&out));
    // The first difference in training order, not by phase name: the mask phase runs before the
    // answers phase, though "answers" sorts first.
    let later = [("stage0", 1, 9.5f32), ("mask", 1, 0.5), ("answers", 1, 4.0)];
    let d = state(dir.path(), "d", &later, 0.0015);
    let e = state(dir.path(), "e", &[("stage0", 1, 9.5), ("mask", 1, 0.25), ("answers", 1, 3.0)], 0.0015);
    let out = python("compare-trajectory.py", &[&d, &e]);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out));
    assert!(text(&out).contains("first differ at mask step 1"), "{}", text(&out));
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
    assert!(text(&out).contains("not a run's state.json") && !text(&out).contains("Traceback"), "{}", text(&out));
}
