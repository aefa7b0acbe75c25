//! `avery experiment dynamic` end to end on a short trace: the live mesh in one process, one
//! drone per configuration, every answered mask scored. What a slow link must do to each
//! configuration is checked from the outside, on the files it writes.

#[path = "support/namespaces.rs"]
mod support;

use std::path::Path;
use std::process::Command;

/// `avery experiment dynamic --trace TRACE --out OUT --json ARGS...`, which must succeed: its JSON.
fn experiment(trace: &Path, out: &Path, args: &[&str]) -> serde_json::Value {
    let run = Command::new(env!("CARGO_BIN_EXE_avery"))
        .args(["experiment", "dynamic", "--json", "--trace"])
        .arg(trace)
        .arg("--out")
        .arg(out)
        .args(args)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    serde_json::from_slice(&run.stdout).unwrap()
}

#[test]
fn a_short_dynamic_experiment_scores_every_configuration_and_writes_its_figure() {
    let dir = tempfile::tempdir().unwrap();
    // 12 trace seconds at 16 Mbps (paper units: High Accuracy feasible), then 28 at 6
    // (High Accuracy is not; the smaller tiers are), at 4 trace seconds per wall second.
    let trace = dir.path().join("trace.csv");
    let mut csv = String::from("t_s,bandwidth_mbps\n");
    for t in 0..40 {
        csv.push_str(&format!("{t},{}\n", if t < 12 { 16.0 } else { 6.0 }));
    }
    std::fs::write(&trace, csv).unwrap();
    let out = dir.path().join("run");
    let report = experiment(
        &trace,
        &out,
        &["--time-scale", "4", "--fi-window", "3", "--frames", "40"],
    );
    assert_eq!(report["duration_s"], 40.0);
    let configs = report["configs"].as_array().unwrap();
    let names: Vec<&str> = configs
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["adaptive", "high_accuracy", "balanced", "high_throughput"]
    );
    let by = |name: &str| configs.iter().find(|c| c["name"] == name).unwrap();
    for c in configs {
        for field in [
            "avg_iou",
            "giou",
            "ciou",
            "pps",
            "packets",
            "window_violations",
            "feasible_seconds",
            "tier_seconds",
        ] {
            assert!(!c[field].is_null(), "{} has no {field}", c["name"]);
        }
        assert!(c["packets"].as_u64().unwrap() > 0, "{c}");
        let iou = c["avg_iou"].as_f64().unwrap();
        assert!(iou > 0.3 && iou <= 1.0, "{c}");
    }
    // Static tiers stay in their tier; the smaller one sends more often.
    assert!(
        by("high_accuracy")["tier_seconds"]["high_accuracy"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    assert!(by("high_accuracy")["tier_seconds"]
        .get("balanced")
        .is_none());
    assert!(
        by("high_throughput")["pps"].as_f64().unwrap()
            > by("high_accuracy")["pps"].as_f64().unwrap()
    );
    // A static drone's answers are worth its tier's LUT accuracy, the smaller tier's less.
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../lut/avery-tiny.json");
    let lut: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shipped).unwrap()).unwrap();
    for tier in lut["tiers"].as_array().unwrap() {
        let name = tier["name"].as_str().unwrap();
        let want = tier["avg_iou"].as_f64().unwrap();
        let got = by(name)["tier_iou"].as_f64().unwrap();
        assert!((got - want).abs() < 1e-9, "{name}: {got} {want}");
    }
    let adaptive_iou = by("adaptive")["tier_iou"].as_f64().unwrap();
    assert!(
        adaptive_iou <= by("high_accuracy")["tier_iou"].as_f64().unwrap() + 1e-9
            && adaptive_iou >= by("high_throughput")["tier_iou"].as_f64().unwrap() - 1e-9,
        "{adaptive_iou}"
    );
    // When the link drops below High Accuracy's need, the adaptive drone steps down.
    let adaptive = &by("adaptive")["tier_seconds"];
    assert!(
        adaptive["high_accuracy"].as_f64().unwrap_or(0.0) > 0.0,
        "{adaptive}"
    );
    assert!(
        adaptive["balanced"].as_f64().unwrap_or(0.0)
            + adaptive["high_throughput"].as_f64().unwrap_or(0.0)
            > 0.0,
        "{adaptive}"
    );
    for f in [
        "report.json",
        "timeline.csv",
        "answers.csv",
        "dynamic.svg",
        "tradeoff.svg",
    ] {
        let bytes = std::fs::read(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(bytes.len() > 100, "{f} is nearly empty");
    }
    let plots = report["plots"].as_array().unwrap();
    assert_eq!(plots.len(), 2);
    let svg = std::fs::read_to_string(out.join("dynamic.svg")).unwrap();
    for panel in ["(a)", "(b)", "(c)", "(d)"] {
        assert!(svg.contains(panel), "the figure has no panel {panel}");
    }
    // Every scored answer is in answers.csv, one line each.
    let answers = std::fs::read_to_string(out.join("answers.csv")).unwrap();
    let scored: u64 = configs
        .iter()
        .map(|c| c["packets"].as_u64().unwrap() - c["unscored"].as_u64().unwrap())
        .sum();
    assert_eq!(answers.lines().count() as u64 - 1, scored);
}

#[test]
fn bad_experiment_flags_are_refused_with_a_reason() {
    let dir = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_avery"))
            .args(["experiment", "dynamic", "--out"])
            .arg(dir.path().join("x"))
            .args(args)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{args:?} was accepted");
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    assert!(run(&["--trace", "/nonexistent.csv"]).contains("trace"));
    let trace = dir.path().join("t.csv");
    std::fs::write(&trace, "t_s,bandwidth_mbps\n0,10\n").unwrap();
    let t = trace.to_str().unwrap();
    assert!(run(&["--trace", t, "--time-scale", "0"]).contains("--time-scale"));
    assert!(run(&["--trace", t, "--min-rate=0"]).contains("--min-rate"));
}

#[test]
fn on_a_kernel_link_the_qdisc_follows_the_trace_and_the_estimator_tracks_it() {
    if !support::may_make_namespaces("the kernel link test") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // Four trace minutes: one at 16 Mbps (paper units), two at 6, one at 16 again, at 10 trace s
    // per wall s: High Accuracy's packet takes about 4 s at 6, so the drone has time to see it.
    let trace = dir.path().join("trace.csv");
    let mut csv = String::from("t_s,bandwidth_mbps\n");
    for t in 0..240 {
        let mbps = if (60..180).contains(&t) { 6.0 } else { 16.0 };
        csv.push_str(&format!("{t},{}\n", mbps + 0.2 * (t % 3) as f64));
    }
    std::fs::write(&trace, csv).unwrap();
    let out = dir.path().join("run");
    let report = experiment(
        &trace,
        &out,
        &["--link", "kernel", "--time-scale", "10", "--fi-window", "3"],
    );
    assert_eq!(report["link"], "kernel");
    // The kernel's qdiscs held the rates the trace set, read back once a wall second.
    let q = &report["qdisc"];
    assert!(q["samples"].as_u64().unwrap() >= 4 * 20, "{q}");
    assert!(q["max_relative_error"].as_f64().unwrap() < 0.01, "{q}");
    let scale = report["bandwidth_scale"].as_f64().unwrap();
    let (lo, hi) = (
        q["set_bps"][0].as_f64().unwrap(),
        q["set_bps"][1].as_f64().unwrap(),
    );
    assert!((lo / (6.0e6 * scale) - 1.0).abs() < 0.05, "{q}");
    assert!((hi / (16.4e6 * scale) - 1.0).abs() < 0.05, "{q}");
    let qdisc = std::fs::read_to_string(out.join("qdisc.csv")).unwrap();
    assert!(qdisc.lines().count() > 1);
    let configs = report["configs"].as_array().unwrap();
    for c in configs {
        assert!(c["packets"].as_u64().unwrap() > 0, "{c}");
        // The drones' estimates, from their own sends through the shaped veth, follow the link,
        // and the link gives no more than it is set to (tbf, refilled on each of the trace's
        // changes, gave 1.4x at 13 kbit/s).
        let ratio = c["estimate_over_link"].as_f64().unwrap();
        assert!((0.7..1.2).contains(&ratio), "{c}");
    }
    // The adaptive drone left High Accuracy while the link was at 6 Mbps.
    let adaptive = &configs.iter().find(|c| c["name"] == "adaptive").unwrap()["tier_seconds"];
    assert!(
        adaptive["high_accuracy"].as_f64().unwrap_or(0.0) > 0.0,
        "{adaptive}"
    );
    assert!(
        adaptive["balanced"].as_f64().unwrap_or(0.0) > 0.0,
        "{adaptive}"
    );
    // One log per drone process, and none of their namespaces is left behind.
    let logs = std::fs::read_dir(out.join("logs")).unwrap().count();
    assert_eq!(logs, configs.len());
    let names = q["namespaces"].as_array().unwrap();
    assert_eq!(names.len(), configs.len());
    let left = Command::new("ip").args(["netns", "list"]).output().unwrap();
    let left = String::from_utf8_lossy(&left.stdout);
    for ns in names {
        let ns = ns.as_str().unwrap();
        assert!(
            !left
                .lines()
                .any(|l| l.split_whitespace().next() == Some(ns)),
            "{ns} is left"
        );
    }
}

#[test]
fn the_demo_runs_its_drones_behind_kernel_shaped_links() {
    if !support::may_make_namespaces("the kernel-link demo test") {
        return;
    }
    let run = Command::new(env!("CARGO_BIN_EXE_avery"))
        .args([
            "demo",
            "--link",
            "kernel",
            "--duration",
            "25",
            "--router-port",
            "0",
        ])
        .args(["--http", "127.0.0.1:0", "--time-scale", "10"])
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let namespaces: Vec<&str> = out
        .lines()
        .filter(|l| l.contains("its own network namespace"))
        .collect();
    assert_eq!(namespaces.len(), 3, "{out}");
    // Real answers came back through the shaped veths, masks among them.
    let done = out
        .lines()
        .find_map(|l| l.strip_prefix("done: "))
        .unwrap_or_else(|| panic!("{out}"));
    let answers: u64 = done.split_whitespace().next().unwrap().parse().unwrap();
    assert!(answers > 0, "{out}");
    assert!(
        out.lines()
            .any(|l| l.starts_with("answer") && l.contains("mask")),
        "{out}"
    );
    // Its namespaces went with it.
    for line in namespaces {
        let ns = line
            .split("namespace ")
            .nth(1)
            .unwrap()
            .split(',')
            .next()
            .unwrap();
        let left = Command::new("ip").args(["netns", "list"]).output().unwrap();
        assert!(
            !String::from_utf8_lossy(&left.stdout).contains(ns),
            "{ns} is left"
        );
    }
}
