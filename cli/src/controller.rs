//! `avery controller replay`: a bandwidth trace through the controller and the link model.

use std::path::PathBuf;

use avery_lut::{Lut, MissionGoal};
use avery_uplink::{replay, BandwidthMode, Controller, ReplayConfig, Trace};
use clap::{Subcommand, ValueEnum};

/// Subcommands of `avery controller`.
#[derive(Subcommand)]
pub enum ControllerCommand {
    /// Replay a trace (CSV `t_s,bandwidth_mbps`) and print, per second, the bandwidth, the estimate,
    /// the chosen tier (or none feasible) and the delivered packets/s, plus totals.
    Replay {
        /// Bandwidth trace.
        #[arg(long)]
        trace: PathBuf,
        /// LUT file (default: the paper's LISA-7B table, `lut/paper-lisa7b.json`).
        #[arg(long)]
        lut: Option<PathBuf>,
        /// Mission goal.
        #[arg(long)]
        goal: Goal,
        /// Minimum Insight update rate F_I, packets per second.
        #[arg(long)]
        min_rate: f64,
        /// Minimum fidelity Q_I (Average IoU in [0, 1]).
        #[arg(long)]
        min_fidelity: Option<f64>,
        /// Where the controller's bandwidth comes from.
        #[arg(long, default_value = "estimated")]
        bandwidth: Bandwidth,
        /// Trace seconds per wall second (reported with the results).
        #[arg(long, default_value_t = 1.0)]
        time_scale: f64,
        /// Multiplier on the trace's rates, or `auto` to scale the LUT's largest tier to the paper's 2.92 MB.
        #[arg(long, default_value = "1")]
        bandwidth_scale: String,
        /// Context packets per second sent alongside.
        #[arg(long, default_value_t = 2.0)]
        context_pps: f64,
        /// Which controller picks the tier: the paper's Algorithm 1 exactly, or the robust one
        /// (the estimate discounted by its recent over-estimates; steps up only with a margin).
        #[arg(long, value_enum, default_value = "alg1")]
        controller: ControllerFlag,
        /// The trailing window F_I is judged over, seconds (`window_violations`).
        #[arg(long, default_value_t = avery_uplink::rate::DEFAULT_WINDOW_S)]
        fi_window: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
}

/// Controller flag.
#[derive(Clone, Copy, ValueEnum)]
pub enum ControllerFlag {
    /// The paper's Algorithm 1, exactly.
    Alg1,
    /// Algorithm 1 on a discounted estimate, with a margin to step up.
    Robust,
    /// The LUT's first tier whatever the bandwidth (a static baseline: pass a one-tier LUT).
    Static,
}

impl From<ControllerFlag> for Controller {
    fn from(c: ControllerFlag) -> Self {
        match c {
            ControllerFlag::Alg1 => Controller::Alg1,
            ControllerFlag::Robust => Controller::Robust,
            ControllerFlag::Static => Controller::Static,
        }
    }
}

/// Mission goal flag.
#[derive(Clone, Copy, ValueEnum)]
pub enum Goal {
    /// PRIORITIZE_ACCURACY.
    Accuracy,
    /// PRIORITIZE_THROUGHPUT.
    Throughput,
}

/// Bandwidth source flag.
#[derive(Clone, Copy, ValueEnum)]
pub enum Bandwidth {
    /// Read the trace (the paper's oracle).
    Oracle,
    /// Estimate from transmissions.
    Estimated,
}

/// Runs a controller subcommand.
pub fn run(command: ControllerCommand) -> anyhow::Result<()> {
    let ControllerCommand::Replay {
        trace,
        lut,
        goal,
        min_rate,
        min_fidelity,
        bandwidth,
        time_scale,
        bandwidth_scale,
        context_pps,
        controller,
        fi_window,
        json,
    } = command;
    anyhow::ensure!(fi_window >= 1, "--fi-window must be at least 1 second");
    let trace = Trace::load(&trace)?;
    let lut = match lut {
        Some(p) => Lut::load(&p)?,
        None => Lut::paper_lisa7b(),
    };
    let bandwidth_scale = crate::mesh::bandwidth_scale(&bandwidth_scale, &lut)?;
    if let Some(q) = min_fidelity {
        anyhow::ensure!(
            (0.0..=1.0).contains(&q),
            "--min-fidelity {q} must be in [0, 1]"
        );
    }
    let cfg = ReplayConfig {
        goal: match goal {
            Goal::Accuracy => MissionGoal::Accuracy,
            Goal::Throughput => MissionGoal::Throughput,
        },
        min_rate_pps: min_rate,
        min_fidelity,
        bandwidth: match bandwidth {
            Bandwidth::Oracle => BandwidthMode::Oracle,
            Bandwidth::Estimated => BandwidthMode::Estimated,
        },
        time_scale,
        bandwidth_scale,
        estimator_window: 5,
        context_pps,
        controller: controller.into(),
        fi_window_s: fi_window,
    };
    let report = replay(&trace, &lut, &cfg)?;
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        for s in &report.seconds {
            println!(
                "{:>5}s {:>7.2} Mbps  estimate {:>7}  tier {:<16} {:.0} pps",
                s.t_s,
                s.bandwidth_mbps,
                s.estimate_mbps
                    .map_or("-".to_string(), |e| format!("{e:.2}")),
                s.tier.as_deref().unwrap_or("(none feasible)"),
                s.pps
            );
        }
        let t = &report.totals;
        println!(
            "{} s, {} packets, {:.3} pps mean, {} switches, {} s with no feasible tier, mean Average IoU {:.4}; F_I over {} s windows: {} violations in {} feasible seconds; controller {}, time scale {}, bandwidth scale {}",
            t.seconds, t.packets, t.mean_pps, t.switches, t.no_feasible_seconds, t.mean_avg_iou, fi_window, t.window_violations, t.feasible_seconds, cfg.controller.name(), time_scale, bandwidth_scale
        );
    }
    Ok(())
}
