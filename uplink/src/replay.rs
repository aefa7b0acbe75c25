//! Replays a bandwidth trace through the controller and the link model in simulated time:
//! what the drone would have sent, second by second.

use std::collections::BTreeMap;

use avery_lut::{Lut, MissionGoal};
use serde::Serialize;

use crate::rate::{trailing_window, RateCheck};
use crate::{Controller, Estimator, Link, Request, Schedule, Trace};

/// Where the controller's bandwidth comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BandwidthMode {
    /// The trace itself (the paper's setting).
    Oracle,
    /// Estimated from the drone's own transmissions.
    Estimated,
}

/// Settings of a replay.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplayConfig {
    /// Mission goal.
    pub goal: MissionGoal,
    /// `F_I`, packets per second.
    pub min_rate_pps: f64,
    /// `Q_I`, Average IoU.
    pub min_fidelity: Option<f64>,
    /// Oracle or estimated bandwidth.
    pub bandwidth: BandwidthMode,
    /// Trace seconds per wall second (reported; the replay itself runs in simulated time).
    pub time_scale: f64,
    /// Multiplier on every trace rate.
    pub bandwidth_scale: f64,
    /// Samples in the estimator's window.
    pub estimator_window: usize,
    /// Context packets per second sent alongside (they keep the estimate fresh when no tier fits);
    /// while Insight runs they are thinned to at most a tenth of the sensed bandwidth.
    pub context_pps: f64,
    /// Which controller picks the tier.
    pub controller: Controller,
    /// The trailing window `F_I` is judged over, seconds ([`crate::rate`]).
    pub fi_window_s: usize,
}

/// One second of the replay.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplaySecond {
    /// Trace time.
    pub t_s: u64,
    /// The (scaled) trace bandwidth.
    pub bandwidth_mbps: f64,
    /// What the controller used: the estimate (or the oracle value).
    pub estimate_mbps: Option<f64>,
    /// Chosen tier, `None` when none is feasible.
    pub tier: Option<String>,
    /// Insight packets delivered in this second.
    pub pps: f64,
}

/// Totals of a replay.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplayTotals {
    /// Seconds replayed.
    pub seconds: u64,
    /// Insight packets delivered.
    pub packets: u64,
    /// Mean delivered packets per second.
    pub mean_pps: f64,
    /// Seconds spent in each tier.
    pub tier_seconds: BTreeMap<String, u64>,
    /// Seconds with no feasible tier.
    pub no_feasible_seconds: u64,
    /// Tier changes.
    pub switches: u64,
    /// Mean LUT Average IoU over delivered packets.
    pub mean_avg_iou: f64,
    /// Seconds whose own deliveries fell below `F_I` (a sparse stream's normal seconds count:
    /// see `window_violations`).
    pub seconds_below_min_rate: u64,
    /// Seconds whose trailing window (`fi_window_s`) delivered fewer than `F_I` times its
    /// length, among the feasible seconds.
    pub window_violations: u64,
    /// Seconds whose whole trailing window had some tier feasible by the trace.
    pub feasible_seconds: u64,
    /// The settings, echoed.
    pub config: ReplayConfig,
    /// The LUT's model.
    pub model: String,
}

/// The whole replay.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplayReport {
    /// Per second.
    pub seconds: Vec<ReplaySecond>,
    /// Totals.
    pub totals: ReplayTotals,
}

/// Replays `trace` (all of it) for an Insight intent.
pub fn replay(trace: &Trace, lut: &Lut, cfg: &ReplayConfig) -> Result<ReplayReport, crate::Error> {
    if !(cfg.min_rate_pps.is_finite() && cfg.min_rate_pps >= 0.0) {
        return Err(crate::Error::Config(format!(
            "--min-rate {} must be >= 0",
            cfg.min_rate_pps
        )));
    }
    // Simulate in trace seconds; the time scale only changes wall-clock duration.
    let mut link = Link::new(trace.clone(), 1.0, cfg.bandwidth_scale)?;
    let mut estimator = Estimator::new(cfg.estimator_window);
    let mut schedule = Schedule::new(cfg.context_pps)
        .with_controller(cfg.controller)
        .with_window(cfg.fi_window_s as f64);
    let request = Request {
        goal: cfg.goal,
        min_rate_pps: cfg.min_rate_pps,
        min_fidelity: cfg.min_fidelity,
    };
    let context_bytes = lut.context_payload_bytes.unwrap_or_else(|| {
        lut.tiers
            .iter()
            .map(|t| t.payload_bytes_mean)
            .fold(f64::INFINITY, f64::min)
            / 8.0
    });
    let total = trace.duration_s().floor() as u64;
    let mut delivered = vec![0u64; total as usize + 1];
    let mut seconds = Vec::with_capacity(total as usize);
    let (mut packets, mut iou_sum) = (0u64, 0f64);
    let mut plan = Vec::with_capacity(total as usize);
    for s in 0..total {
        let t0 = s as f64;
        let bandwidth = link.rate_mbps(t0);
        let sensed = match cfg.bandwidth {
            BandwidthMode::Oracle => Some(bandwidth),
            BandwidthMode::Estimated => estimator.estimate_mbps(),
        };
        let start = t0.max(link.busy_until());
        let tier = schedule.decide_at(lut, &request, sensed, 0.0, start).tier;
        // Send back to back within this second: Insight packets of the tier, interleaved with
        // the Context stream.
        let row = tier.as_ref().and_then(|n| lut.tier(n));
        let mut now = t0.max(link.busy_until());
        let mut guard = 0;
        while now < t0 + 1.0 && guard < 100_000 {
            guard += 1;
            if schedule.context_due(now) {
                let (st, done) = link.send(context_bytes as usize, now);
                estimator.record(context_bytes as usize, done - st);
                schedule.observe(context_bytes * 8.0 / (done - st) / 1e6);
                schedule.context_sent(st, context_bytes, row.is_some(), sensed);
                now = done;
                continue;
            }
            match row {
                Some(r) => {
                    let (st, done) = link.send(r.payload_bytes_mean as usize, now);
                    estimator.record(r.payload_bytes_mean as usize, done - st);
                    schedule.observe(r.payload_bytes_mean * 8.0 / (done - st) / 1e6);
                    schedule.delivered(done);
                    if done.is_finite() && (done as usize) < delivered.len() {
                        delivered[done as usize] += 1;
                        packets += 1;
                        iou_sum += r.avg_iou;
                    }
                    now = done;
                }
                None => {
                    now = schedule
                        .next_context_s()
                        .map_or(t0 + 1.0, |next| next.max(now))
                }
            }
        }
        plan.push((s, bandwidth, sensed, tier));
    }
    // Feasible by the trace: Algorithm 1 on the true rate finds a tier.
    let feasible: Vec<bool> = plan
        .iter()
        .map(|(_, bandwidth, _, _)| {
            let inputs = avery_lut::Inputs {
                bandwidth_mbps: *bandwidth,
                level: avery_lut::Level::Insight,
                goal: cfg.goal,
                min_rate_pps: cfg.min_rate_pps,
                min_fidelity: cfg.min_fidelity,
            };
            matches!(
                avery_lut::decide(lut, &inputs),
                avery_lut::Decision::Insight { .. }
            )
        })
        .collect();
    let RateCheck {
        feasible_seconds,
        window_violations,
    } = trailing_window(
        &delivered[..plan.len()],
        &feasible,
        cfg.min_rate_pps,
        cfg.fi_window_s,
    );
    let (mut tier_seconds, mut no_feasible, mut below) = (BTreeMap::new(), 0u64, 0u64);
    for (s, bandwidth, sensed, tier) in plan {
        let pps = delivered[s as usize] as f64;
        match &tier {
            Some(t) => *tier_seconds.entry(t.clone()).or_insert(0) += 1,
            None => no_feasible += 1,
        }
        below += (pps < cfg.min_rate_pps) as u64;
        seconds.push(ReplaySecond {
            t_s: s,
            bandwidth_mbps: bandwidth,
            estimate_mbps: sensed,
            tier,
            pps,
        });
    }
    let totals = ReplayTotals {
        seconds: total,
        packets,
        mean_pps: packets as f64 / total.max(1) as f64,
        tier_seconds,
        no_feasible_seconds: no_feasible,
        switches: schedule.switches(),
        mean_avg_iou: if packets == 0 {
            0.0
        } else {
            iou_sum / packets as f64
        },
        seconds_below_min_rate: below,
        window_violations,
        feasible_seconds,
        config: cfg.clone(),
        model: lut.model.clone(),
    };
    Ok(ReplayReport { seconds, totals })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(mode: BandwidthMode) -> ReplayConfig {
        ReplayConfig {
            goal: MissionGoal::Accuracy,
            min_rate_pps: 0.5,
            min_fidelity: None,
            bandwidth: mode,
            time_scale: 1.0,
            bandwidth_scale: 1.0,
            estimator_window: 5,
            context_pps: 2.0,
            controller: Controller::Alg1,
            fi_window_s: 10,
        }
    }

    #[test]
    fn crossing_11_68_mbps_switches_between_high_accuracy_and_balanced() {
        // 30 s at 16 Mbps, 30 s at 9 Mbps, 30 s at 16 Mbps.
        let mut b = vec![16.0; 30];
        b.extend(vec![9.0; 30]);
        b.extend(vec![16.0; 30]);
        let trace = Trace::from_per_second(&b);
        let lut = Lut::paper_lisa7b();
        for mode in [BandwidthMode::Oracle, BandwidthMode::Estimated] {
            let r = replay(&trace, &lut, &cfg(mode)).unwrap();
            let tier_at = |s: usize| r.seconds[s].tier.clone();
            assert_eq!(tier_at(20).as_deref(), Some("high_accuracy"), "{mode:?}");
            assert_eq!(tier_at(50).as_deref(), Some("balanced"), "{mode:?}");
            assert_eq!(tier_at(80).as_deref(), Some("high_accuracy"), "{mode:?}");
            assert!(r.totals.switches >= 2, "{mode:?}: {:?}", r.totals);
            assert!(r.totals.packets > 0);
            // At 16 Mbps High Accuracy delivers ~0.68 PPS (minus the Context share).
            let early: f64 = r.seconds[10..30].iter().map(|s| s.pps).sum::<f64>() / 20.0;
            assert!((0.5..0.7).contains(&early), "{mode:?}: {early}");
        }
    }

    #[test]
    fn a_collapse_is_reported_and_recovered_from() {
        let mut b = vec![12.0; 20];
        b.extend(vec![2.0; 20]);
        b.extend(vec![12.0; 20]);
        let r = replay(
            &Trace::from_per_second(&b),
            &Lut::paper_lisa7b(),
            &cfg(BandwidthMode::Estimated),
        )
        .unwrap();
        assert!(r.seconds[30].tier.is_none(), "{:?}", r.seconds[30]);
        // The estimate lags the drop by the time one large packet takes at the new rate.
        assert!(r.totals.no_feasible_seconds >= 10, "{:?}", r.totals);
        assert!(
            r.seconds[55].tier.is_some(),
            "context probes keep the estimate fresh: {:?}",
            r.seconds[55]
        );
        // F_I is judged only on windows the trace allowed it through: 9..=19 and 49..=59.
        assert_eq!(r.totals.feasible_seconds, 22, "{:?}", r.totals);
        assert!(r.totals.window_violations <= r.totals.feasible_seconds);
    }

    #[test]
    fn the_trailing_window_forgives_a_sparse_stream_the_per_second_count_does_not() {
        // 16 Mbps for 2 minutes: High Accuracy at about 0.6 packets/s, so many seconds have none.
        let r = replay(
            &Trace::from_per_second(&[16.0; 120]),
            &Lut::paper_lisa7b(),
            &cfg(BandwidthMode::Oracle),
        )
        .unwrap();
        let t = &r.totals;
        assert!(t.seconds_below_min_rate >= 30, "{t:?}");
        assert_eq!((t.feasible_seconds, t.window_violations), (111, 0), "{t:?}");
        // Both controllers replay; the robust one on a steady link keeps the rate too.
        let robust = replay(
            &Trace::from_per_second(&[16.0; 120]),
            &Lut::paper_lisa7b(),
            &ReplayConfig {
                controller: Controller::Robust,
                ..cfg(BandwidthMode::Estimated)
            },
        )
        .unwrap();
        assert_eq!(robust.totals.window_violations, 0, "{:?}", robust.totals);
        assert_eq!(robust.totals.config.controller, Controller::Robust);
    }
}
