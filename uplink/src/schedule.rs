//! The drone's sending policy, in one place: which Insight tier (Algorithm 1 over the LUT, or a
//! probe with the smallest tier while no bandwidth sample exists), and when the standing Context
//! stream sends next (thinned to a tenth of the sensed bandwidth while Insight runs). The agent
//! runs it on the wall clock and [`crate::replay`] on trace time; both pass the time in, so the
//! policy never reads a clock and a test can drive it with any.

use avery_lut::{decide, Decision, Inputs, Level, Lut, MissionGoal};

/// What an Insight intent asks of the controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Request {
    /// Mission goal.
    pub goal: MissionGoal,
    /// `F_I`, packets per second.
    pub min_rate_pps: f64,
    /// `Q_I`, Average IoU.
    pub min_fidelity: Option<f64>,
}

/// Share of the sensed bandwidth the standing Context stream may use while Insight runs.
pub const CONTEXT_SHARE_DURING_INSIGHT: f64 = 0.1;

/// The policy's state: the tier it is in and when Context is due.
#[derive(Debug, Clone)]
pub struct Schedule {
    context_pps: f64,
    tier: Option<String>,
    decided: bool,
    switches: u64,
    next_context_s: f64,
}

/// One decision: the controller's output and whether it changed the tier.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Algorithm 1's output (or the probe).
    pub decision: Decision,
    /// The tier now (`None`: no feasible tier).
    pub tier: Option<String>,
    /// The tier differs from the previous decision's.
    pub changed: bool,
}

impl Schedule {
    /// A schedule whose standing Context stream runs at `context_pps` (0: none).
    pub fn new(context_pps: f64) -> Self {
        Self {
            context_pps,
            tier: None,
            decided: false,
            switches: 0,
            next_context_s: 0.0,
        }
    }

    /// Chooses the tier for `request` at the sensed bandwidth. Each tier's size is raised by
    /// `overhead_bytes`, what the drone adds to a packet beyond the profiled payload.
    pub fn decide(
        &mut self,
        lut: &Lut,
        request: &Request,
        sensed_mbps: Option<f64>,
        overhead_bytes: f64,
    ) -> Step {
        let decision = choose(lut, request, sensed_mbps, overhead_bytes);
        let tier = match &decision {
            Decision::Insight { tier, .. } => Some(tier.clone()),
            _ => None,
        };
        let changed = self.decided && tier != self.tier;
        self.switches += u64::from(changed);
        self.decided = true;
        self.tier = tier.clone();
        Step {
            decision,
            tier,
            changed,
        }
    }

    /// Forgets the tier (the Insight intent ended): the next decision is not a switch.
    pub fn stop_insight(&mut self) {
        self.tier = None;
        self.decided = false;
    }

    /// Tier changes so far.
    pub fn switches(&self) -> u64 {
        self.switches
    }

    /// Whether the standing Context stream sends at `now`.
    pub fn context_due(&self, now: f64) -> bool {
        self.context_pps > 0.0 && now >= self.next_context_s
    }

    /// A Context packet of `bytes` started at `at`: the next is due one interval later.
    pub fn context_sent(
        &mut self,
        at: f64,
        bytes: f64,
        insight_running: bool,
        sensed_mbps: Option<f64>,
    ) {
        self.next_context_s = at + self.context_interval_s(bytes, insight_running, sensed_mbps);
    }

    /// When the standing Context stream sends next, `None` when it does not run.
    pub fn next_context_s(&self) -> Option<f64> {
        (self.context_pps > 0.0).then_some(self.next_context_s)
    }

    /// Seconds between standing Context packets: `1 / context_pps`, and while Insight runs at
    /// least what keeps them within a tenth of the sensed bandwidth.
    pub fn context_interval_s(
        &self,
        bytes: f64,
        insight_running: bool,
        sensed_mbps: Option<f64>,
    ) -> f64 {
        let base = 1.0 / self.context_pps;
        match sensed_mbps {
            Some(b) if insight_running && b > 0.0 => {
                base.max(bytes * 8.0 / (CONTEXT_SHARE_DURING_INSIGHT * b * 1e6))
            }
            _ => base,
        }
    }
}

/// Algorithm 1 at the sensed bandwidth, or, with no sample yet, a probe with the smallest tier
/// (its packets are what give the estimator its first samples).
pub fn choose(
    lut: &Lut,
    request: &Request,
    sensed_mbps: Option<f64>,
    overhead_bytes: f64,
) -> Decision {
    let Some(b) = sensed_mbps else {
        let smallest = lut
            .tiers
            .iter()
            .min_by(|a, b| a.payload_bytes_mean.total_cmp(&b.payload_bytes_mean));
        return Decision::Insight {
            tier: smallest.map(|t| t.name.clone()).unwrap_or_default(),
            pps: 0.0,
        };
    };
    let inputs = Inputs {
        bandwidth_mbps: b,
        level: Level::Insight,
        goal: request.goal,
        min_rate_pps: request.min_rate_pps,
        min_fidelity: request.min_fidelity,
    };
    if overhead_bytes == 0.0 {
        return decide(lut, &inputs);
    }
    let mut lut = lut.clone();
    for t in &mut lut.tiers {
        t.payload_bytes_mean += overhead_bytes;
    }
    decide(&lut, &inputs)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request() -> Request {
        Request {
            goal: MissionGoal::Accuracy,
            min_rate_pps: 0.5,
            min_fidelity: None,
        }
    }

    #[test]
    fn probes_with_the_smallest_tier_until_it_has_a_sample() {
        let lut = Lut::paper_lisa7b();
        let smallest = lut
            .tiers
            .iter()
            .min_by(|a, b| a.payload_bytes_mean.total_cmp(&b.payload_bytes_mean))
            .unwrap();
        let mut s = Schedule::new(2.0);
        let step = s.decide(&lut, &request(), None, 0.0);
        assert_eq!(
            step.decision,
            Decision::Insight {
                tier: smallest.name.clone(),
                pps: 0.0
            }
        );
        assert!(!step.changed, "the first decision is no switch");
    }

    #[test]
    fn counts_a_switch_each_time_the_tier_changes_and_not_after_a_stop() {
        let lut = Lut::paper_lisa7b();
        let mut s = Schedule::new(2.0);
        let tiers: Vec<Option<String>> = [16.0, 16.0, 9.0, 16.0]
            .iter()
            .map(|b| s.decide(&lut, &request(), Some(*b), 0.0).tier)
            .collect();
        assert_eq!(tiers[0].as_deref(), Some("high_accuracy"));
        assert_eq!(tiers[2].as_deref(), Some("balanced"));
        assert_eq!(s.switches(), 2);
        s.stop_insight();
        assert!(!s.decide(&lut, &request(), Some(9.0), 0.0).changed);
        // Too little bandwidth for any tier is a tier of its own (none).
        let none = s.decide(&lut, &request(), Some(0.5), 0.0);
        assert!(none.tier.is_none() && none.changed, "{none:?}");
        assert!(matches!(none.decision, Decision::NoFeasibleTier { .. }));
    }

    #[test]
    fn overhead_makes_a_tier_infeasible_sooner() {
        let lut = Lut::paper_lisa7b();
        let ha = lut.tier("high_accuracy").unwrap();
        // Exactly enough for High Accuracy at F_I = 0.5 without overhead.
        let b = ha.payload_bytes_mean * 8.0 * 0.5 / 1e6;
        let mut s = Schedule::new(0.0);
        assert_eq!(
            s.decide(&lut, &request(), Some(b), 0.0).tier.as_deref(),
            Some("high_accuracy")
        );
        assert_ne!(
            s.decide(&lut, &request(), Some(b), 10_000.0)
                .tier
                .as_deref(),
            Some("high_accuracy")
        );
    }

    /// A fake clock: Context every half second alone, thinned to a tenth of the bandwidth
    /// while Insight runs, and never without a rate.
    #[test]
    fn context_is_due_on_its_interval_and_thinned_while_insight_runs() {
        let mut s = Schedule::new(2.0);
        let mut sent = vec![];
        let mut t = 0.0;
        while t < 3.0 {
            if s.context_due(t) {
                sent.push(t);
                s.context_sent(t, 5_000.0, false, Some(1.0));
            }
            t += 0.01;
        }
        assert_eq!(sent.len(), 6, "{sent:?}");
        // 5 kB at 1 Mbps is 40 ms; a tenth of the link makes it 0.4 s... below 0.5 s: 0.5 stays.
        assert_eq!(s.context_interval_s(5_000.0, true, Some(1.0)), 0.5);
        // At 0.2 Mbps a tenth is 20 kbit/s: 5 kB every 2 s.
        assert!((s.context_interval_s(5_000.0, true, Some(0.2)) - 2.0).abs() < 1e-9);
        assert_eq!(s.context_interval_s(5_000.0, false, Some(0.2)), 0.5);
        assert_eq!(s.context_interval_s(5_000.0, true, None), 0.5);
        let off = Schedule::new(0.0);
        assert!(!off.context_due(100.0) && off.next_context_s().is_none());
    }
}
