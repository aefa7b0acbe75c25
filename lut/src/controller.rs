//! The onboard controller: Algorithm 1 of the paper, plus the fidelity floor `Q_I`.

use serde::{Deserialize, Serialize};

use crate::{Lut, TierRow};

/// Operator intent level.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Level {
    /// A text answer suffices.
    Context,
    /// Needs a mask.
    Insight,
}

/// Mission goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MissionGoal {
    /// `PRIORITIZE_ACCURACY`: the highest-fidelity feasible tier.
    Accuracy,
    /// `PRIORITIZE_THROUGHPUT`: the highest-throughput feasible tier.
    Throughput,
}

/// What the controller sees at one decision epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inputs {
    /// Sensed uplink bandwidth `B`, Mbps (10^6 bit/s).
    pub bandwidth_mbps: f64,
    /// The intent's level.
    pub level: Level,
    /// Mission goal.
    pub goal: MissionGoal,
    /// Minimum update rate `F_I`, packets per second.
    pub min_rate_pps: f64,
    /// Minimum fidelity `Q_I` (Average IoU), Insight only.
    pub min_fidelity: Option<f64>,
}

/// The controller's choice.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "stream", rename_all = "snake_case")]
pub enum Decision {
    /// Context stream; `max_pps` when the LUT knows the Context packet size.
    Context {
        /// Highest Context rate the bandwidth allows.
        max_pps: Option<f64>,
    },
    /// Insight stream with a tier.
    Insight {
        /// Chosen tier.
        tier: String,
        /// Its rate at this bandwidth, `(B / 8) / size`.
        pps: f64,
    },
    /// No tier meets `F_I` (and `Q_I`): the operator is told; Context keeps flowing.
    NoFeasibleTier {
        /// The fastest tier's rate, to show how far off it is.
        best_pps: f64,
        /// Bandwidth the smallest admissible tier would need for `F_I`, Mbps.
        needed_mbps: Option<f64>,
    },
}

/// `(B / 8) / size` in packets per second, with `B` in Mbps and `size` in bytes.
pub fn max_rate_pps(bandwidth_mbps: f64, payload_bytes: f64) -> f64 {
    if payload_bytes <= 0.0 {
        return f64::INFINITY;
    }
    bandwidth_mbps.max(0.0) * 1e6 / 8.0 / payload_bytes
}

/// Bandwidth needed to send `payload_bytes` at `pps`, Mbps.
pub fn required_mbps(payload_bytes: f64, pps: f64) -> f64 {
    payload_bytes * 8.0 * pps / 1e6
}

/// Algorithm 1. Sense is the caller's (it passes the bandwidth); Gate returns early for Context;
/// Evaluate keeps tiers with `rate >= F_I` and `avg_iou >= Q_I`; Select ranks by the goal.
pub fn decide(lut: &Lut, inputs: &Inputs) -> Decision {
    let b = if inputs.bandwidth_mbps.is_finite() {
        inputs.bandwidth_mbps.max(0.0)
    } else {
        0.0
    };
    if inputs.level == Level::Context {
        return Decision::Context {
            max_pps: lut.context_payload_bytes.map(|s| max_rate_pps(b, s)),
        };
    }
    let rate = |t: &TierRow| max_rate_pps(b, t.payload_bytes_mean);
    let fidelity_ok = |t: &TierRow| inputs.min_fidelity.is_none_or(|q| t.avg_iou >= q);
    // A tiny tolerance so "exactly enough" bandwidth counts as feasible despite float rounding.
    let feasible: Vec<&TierRow> = lut
        .tiers
        .iter()
        .filter(|t| fidelity_ok(t) && rate(t) >= inputs.min_rate_pps * (1.0 - 1e-9))
        .collect();
    let chosen = match inputs.goal {
        MissionGoal::Accuracy => feasible.iter().max_by(|a, b| {
            a.avg_iou
                .total_cmp(&b.avg_iou)
                .then(rate(b).total_cmp(&rate(a)))
        }),
        MissionGoal::Throughput => feasible.iter().max_by(|a, b| {
            rate(a)
                .total_cmp(&rate(b))
                .then(a.avg_iou.total_cmp(&b.avg_iou))
        }),
    };
    match chosen {
        Some(t) => Decision::Insight {
            tier: t.name.clone(),
            pps: rate(t),
        },
        None => {
            let best_pps = lut.tiers.iter().map(rate).fold(0.0, f64::max);
            let needed_mbps = lut
                .tiers
                .iter()
                .filter(|t| fidelity_ok(t))
                .map(|t| required_mbps(t.payload_bytes_mean, inputs.min_rate_pps))
                .min_by(|a, b| a.total_cmp(b));
            Decision::NoFeasibleTier {
                best_pps,
                needed_mbps,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn insight(b: f64, goal: MissionGoal) -> Inputs {
        Inputs {
            bandwidth_mbps: b,
            level: Level::Insight,
            goal,
            min_rate_pps: 0.5,
            min_fidelity: None,
        }
    }

    fn tier(d: &Decision) -> Option<&str> {
        match d {
            Decision::Insight { tier, .. } => Some(tier),
            _ => None,
        }
    }

    #[test]
    fn the_papers_figures() {
        // 2.92 MB at 0.5 PPS needs 11.68 Mbps.
        assert!((required_mbps(2.92e6, 0.5) - 11.68).abs() < 1e-9);
        let lut = Lut::paper_lisa7b();
        assert_eq!(
            tier(&decide(&lut, &insight(11.68, MissionGoal::Accuracy))),
            Some("high_accuracy")
        );
        assert_eq!(
            tier(&decide(&lut, &insight(11.67, MissionGoal::Accuracy))),
            Some("balanced")
        );
        assert_eq!(
            tier(&decide(&lut, &insight(20.0, MissionGoal::Accuracy))),
            Some("high_accuracy")
        );
        // Balanced needs 5.4 Mbps, High Throughput 3.32 Mbps.
        assert_eq!(
            tier(&decide(&lut, &insight(5.4, MissionGoal::Accuracy))),
            Some("balanced")
        );
        assert_eq!(
            tier(&decide(&lut, &insight(5.3, MissionGoal::Accuracy))),
            Some("high_throughput")
        );
        let Decision::Insight { pps, .. } = decide(&lut, &insight(20.0, MissionGoal::Throughput))
        else {
            panic!()
        };
        assert!((pps - 20e6 / 8.0 / 0.83e6).abs() < 1e-9);
        assert_eq!(
            tier(&decide(&lut, &insight(8.0, MissionGoal::Throughput))),
            Some("high_throughput")
        );
    }

    #[test]
    fn no_feasible_tier_is_explicit() {
        let lut = Lut::paper_lisa7b();
        let d = decide(&lut, &insight(3.0, MissionGoal::Accuracy));
        let Decision::NoFeasibleTier {
            best_pps,
            needed_mbps,
        } = d
        else {
            panic!("{d:?}")
        };
        assert!((best_pps - 3e6 / 8.0 / 0.83e6).abs() < 1e-9);
        assert!((needed_mbps.unwrap() - 3.32).abs() < 1e-9);
        for b in [0.0, -1.0, f64::NAN] {
            assert!(matches!(
                decide(&lut, &insight(b, MissionGoal::Throughput)),
                Decision::NoFeasibleTier { .. }
            ));
        }
    }

    #[test]
    fn context_intents_skip_the_tiers() {
        let lut = Lut::paper_lisa7b();
        let i = Inputs {
            level: Level::Context,
            ..insight(1.0, MissionGoal::Accuracy)
        };
        assert_eq!(decide(&lut, &i), Decision::Context { max_pps: None });
    }

    #[test]
    fn the_fidelity_floor_removes_tiers() {
        let lut = Lut::paper_lisa7b();
        let floor = |q: f64, b: f64| Inputs {
            min_fidelity: Some(q),
            ..insight(b, MissionGoal::Throughput)
        };
        assert_eq!(tier(&decide(&lut, &floor(0.82, 20.0))), Some("balanced"));
        assert_eq!(
            tier(&decide(&lut, &floor(0.84, 20.0))),
            Some("high_accuracy")
        );
        // Bandwidth for Balanced only, but the floor demands High Accuracy: none feasible.
        let d = decide(&lut, &floor(0.84, 8.0));
        let Decision::NoFeasibleTier { needed_mbps, .. } = d else {
            panic!("{d:?}")
        };
        assert!((needed_mbps.unwrap() - 11.68).abs() < 1e-9);
    }

    #[test]
    fn bad_luts_are_refused() {
        let good = include_str!("../paper-lisa7b.json");
        assert!(Lut::from_json(good).is_ok());
        assert!(
            Lut::from_json(&good.replace("0.8442", "84.42")).is_err(),
            "percent instead of fraction"
        );
        assert!(Lut::from_json(&good.replace("\"balanced\"", "\"high_accuracy\"")).is_err());
        assert!(Lut::from_json("{}").is_err());
        assert!(matches!(
            Lut::paper_lisa7b().check_model("avery-tiny"),
            Err(crate::Error::WrongModel { .. })
        ));
    }
}
