//! `avery bench controllers`: the robust controller against Algorithm 1, replayed with estimated
//! bandwidth on the given traces and on seeded regime traces nobody tuned either controller to
//! (`Trace::regimes`), for the paper's LUT and the model's own. Not a test: it prints what it
//! measured, with the goals beside.

use std::path::PathBuf;

use avery_lut::{Lut, MissionGoal};
use avery_uplink::{replay, BandwidthMode, Controller, ReplayConfig, Trace};
use serde::Serialize;

#[derive(Serialize)]
struct Run {
    trace: String,
    controller: &'static str,
    window_violations: u64,
    feasible_seconds: u64,
    held_share: f64,
    avg_iou: f64,
    pps: f64,
    switches: u64,
}

#[derive(Serialize)]
struct Table {
    lut: String,
    bandwidth_scale: f64,
    runs: Vec<Run>,
    /// Over every trace: robust's violations over Algorithm 1's (goal at most 0.5).
    violation_ratio: f64,
    /// The robust controller's worst held share over the traces (goal at least 0.99).
    robust_min_held_share: f64,
    /// Mean Average IoU, robust minus Algorithm 1, points (goal at least -0.5).
    iou_delta_points: f64,
}

/// Runs the comparison and prints it.
pub fn run(
    traces: &[PathBuf],
    generated: u32,
    first_seed: u32,
    min_rate: f64,
    goal_throughput: bool,
    json: bool,
) -> anyhow::Result<()> {
    let mut named: Vec<(String, Trace)> = Vec::new();
    for p in traces {
        named.push((p.display().to_string(), Trace::load(p)?));
    }
    for seed in first_seed..first_seed + generated {
        named.push((format!("regimes-{seed}"), Trace::regimes(seed as u64, 1200)));
    }
    anyhow::ensure!(!named.is_empty(), "no trace: give --trace or --generated N");
    let own = Lut::load(&Lut::default_path(
        avery_model::ModelConfig::avery_tiny().name.as_str(),
    ))?;
    let luts = [
        (Lut::paper_lisa7b(), 1.0),
        (own.clone(), own.paper_bandwidth_scale()),
    ];
    let mut tables = Vec::new();
    for (lut, scale) in luts {
        let mut runs = Vec::new();
        for (name, trace) in &named {
            for controller in [Controller::Alg1, Controller::Robust] {
                let cfg = ReplayConfig {
                    goal: if goal_throughput {
                        MissionGoal::Throughput
                    } else {
                        MissionGoal::Accuracy
                    },
                    min_rate_pps: min_rate,
                    min_fidelity: None,
                    bandwidth: BandwidthMode::Estimated,
                    time_scale: 1.0,
                    bandwidth_scale: scale,
                    estimator_window: 5,
                    context_pps: 2.0,
                    controller,
                    fi_window_s: avery_uplink::rate::DEFAULT_WINDOW_S,
                };
                let t = replay(trace, &lut, &cfg)?.totals;
                runs.push(Run {
                    trace: name.clone(),
                    controller: controller.name(),
                    window_violations: t.window_violations,
                    feasible_seconds: t.feasible_seconds,
                    held_share: avery_uplink::rate::RateCheck {
                        feasible_seconds: t.feasible_seconds,
                        window_violations: t.window_violations,
                    }
                    .held_share(),
                    avg_iou: t.mean_avg_iou,
                    pps: t.mean_pps,
                    switches: t.switches,
                });
            }
        }
        let of = |c: &'static str| runs.iter().filter(move |r| r.controller == c);
        let violations = |c: &'static str| of(c).map(|r| r.window_violations).sum::<u64>();
        let mean_iou = |c: &'static str| of(c).map(|r| r.avg_iou).sum::<f64>() / named.len() as f64;
        let (a, r) = (violations("alg1"), violations("robust"));
        tables.push(Table {
            lut: lut.model.clone(),
            bandwidth_scale: scale,
            violation_ratio: match (a, r) {
                (_, 0) => 0.0,
                (0, _) => f64::INFINITY,
                _ => r as f64 / a as f64,
            },
            robust_min_held_share: of("robust").map(|r| r.held_share).fold(1.0, f64::min),
            iou_delta_points: 100.0 * (mean_iou("robust") - mean_iou("alg1")),
            runs,
        });
    }
    if json {
        println!("{}", serde_json::to_string(&tables)?);
        return Ok(());
    }
    for t in &tables {
        println!("LUT {} (bandwidth scale {:.3}), estimated bandwidth, F_I {min_rate} pps over 10 s windows:", t.lut, t.bandwidth_scale);
        println!(
            "  {:<44} {:<7} {:>10} {:>9} {:>8} {:>8} {:>6} {:>8}",
            "trace", "ctrl", "violations", "feasible", "held", "avg_iou", "pps", "switches"
        );
        for r in &t.runs {
            println!(
                "  {:<44} {:<7} {:>10} {:>9} {:>7.2}% {:>8.4} {:>6.3} {:>8}",
                r.trace,
                r.controller,
                r.window_violations,
                r.feasible_seconds,
                100.0 * r.held_share,
                r.avg_iou,
                r.pps,
                r.switches
            );
        }
        println!(
            "  robust / alg1 violations {:.2} (goal <= 0.5); robust's worst held share {:.2}% (goal >= 99%); mean Average IoU {:+.2} points (goal >= -0.5)",
            t.violation_ratio, 100.0 * t.robust_min_held_share, t.iou_delta_points
        );
    }
    Ok(())
}
