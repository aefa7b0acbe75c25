//! The drone's sending policy, in one place: which Insight tier (Algorithm 1 over the LUT, or a
//! probe with the smallest tier while no bandwidth sample exists), and when the standing Context
//! stream sends next (thinned to a tenth of the sensed bandwidth while Insight runs). The agent
//! runs it on the wall clock and [`crate::replay`] on trace time; both pass the time in, so the
//! policy never reads a clock and a test can drive it with any.

use std::collections::VecDeque;

use avery_lut::{decide, Decision, Inputs, Level, Lut, MissionGoal};
use serde::Serialize;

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

/// Which controller picks the Insight tier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Controller {
    /// The paper's Algorithm 1 on the sensed bandwidth, exactly (the reference).
    #[default]
    Alg1,
    /// Algorithm 1 on what the Insight stream really gets: the sensed bandwidth less the
    /// standing Context stream's share, discounted by how far the estimate recently over-shot
    /// what the link delivered (RobustMPC's `1 / (1 + max error)` over the last
    /// [`ROBUST_ERRORS`] sends); and stepping up to a larger tier only with [`UP_MARGIN`] to
    /// spare, so a drop costs one late packet instead of several and an estimate at a tier's
    /// edge does not flap. With the accuracy goal it then spends window credit
    /// ([`Schedule::decide_at`]): a more accurate tier whenever the trailing windows, F_I's
    /// measure, can afford its slower packet.
    Robust,
    /// The LUT's first tier whatever the bandwidth: the paper's static baselines (give the
    /// drone a LUT of that one tier). Not adaptive: its stream slows with the link instead.
    Static,
}

impl Controller {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Controller::Alg1 => "alg1",
            Controller::Robust => "robust",
            Controller::Static => "static",
        }
    }
}

/// Sends whose estimate errors the robust controller remembers.
pub const ROBUST_ERRORS: usize = 5;

/// Insight deliveries the schedule remembers for its window credit.
const MAX_DELIVERIES: usize = 512;

/// Packets the window credit keeps in hand beyond `F_I` times the window: the estimate errs,
/// and the windows are judged on whole seconds.
const CREDIT_SLACK: f64 = 1.0;

/// Packets the window credit looks ahead at most.
const MAX_LOOKAHEAD: usize = 1000;

/// A larger tier than the current one must stay feasible on this much less bandwidth.
pub const UP_MARGIN: f64 = 0.15;

/// The policy's state: the tier it is in and when Context is due.
#[derive(Debug, Clone)]
pub struct Schedule {
    context_pps: f64,
    controller: Controller,
    tier: Option<String>,
    decided: bool,
    switches: u64,
    next_context_s: f64,
    /// The last sensed bandwidth a decision used (what the next send is judged against).
    predicted_mbps: Option<f64>,
    /// Recent over-estimates, `(predicted - delivered) / delivered`, at least 0.
    errors: VecDeque<f64>,
    /// Size of the last standing Context packet, bytes (its share of the link).
    context_bytes: f64,
    /// When recent Insight packets were (or will be) delivered, seconds on the caller's clock:
    /// the robust controller's window credit.
    deliveries: VecDeque<f64>,
    /// The trailing window `F_I` is judged over, seconds.
    window_s: f64,
    /// When the next Insight packet can start (the decision's `start_s`), if the caller said.
    start_s: Option<f64>,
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
    /// A schedule whose standing Context stream runs at `context_pps` (0: none), choosing tiers
    /// by Algorithm 1.
    pub fn new(context_pps: f64) -> Self {
        Self {
            context_pps,
            controller: Controller::Alg1,
            tier: None,
            decided: false,
            switches: 0,
            next_context_s: 0.0,
            predicted_mbps: None,
            errors: VecDeque::new(),
            context_bytes: 0.0,
            deliveries: VecDeque::new(),
            window_s: crate::rate::DEFAULT_WINDOW_S as f64,
            start_s: None,
        }
    }

    /// Judges `F_I` over trailing windows of `seconds` (the robust controller's window credit).
    pub fn with_window(mut self, seconds: f64) -> Self {
        self.window_s = seconds;
        self
    }

    /// An Insight packet was (or, on a simulated link, will be) delivered at `at`.
    pub fn delivered(&mut self, at: f64) {
        if !at.is_finite() {
            return;
        }
        self.deliveries.push_back(at);
        let keep_from = at - 2.0 * self.window_s;
        while self.deliveries.len() > MAX_DELIVERIES
            || self.deliveries.front().is_some_and(|&t| t < keep_from)
        {
            self.deliveries.pop_front();
        }
    }

    /// The same, choosing tiers with `controller`.
    pub fn with_controller(mut self, controller: Controller) -> Self {
        self.controller = controller;
        self
    }

    /// The controller choosing tiers.
    pub fn controller(&self) -> Controller {
        self.controller
    }

    /// A send finished having delivered `mbps`: how far the estimate the last decision used
    /// over-shot it (the robust controller's discount).
    pub fn observe(&mut self, mbps: f64) {
        let Some(predicted) = self.predicted_mbps else {
            return;
        };
        if !(mbps.is_finite() && mbps > 0.0) {
            return;
        }
        if self.errors.len() == ROBUST_ERRORS {
            self.errors.pop_front();
        }
        self.errors.push_back(((predicted - mbps) / mbps).max(0.0));
    }

    /// The bandwidth the controller plans with: the sensed one, or for the robust controller
    /// that less the standing Context stream's share while Insight runs, discounted by its
    /// largest recent over-estimate.
    pub fn planning_mbps(&self, sensed_mbps: Option<f64>) -> Option<f64> {
        let b = sensed_mbps?;
        Some(match self.controller {
            Controller::Alg1 | Controller::Static => b,
            Controller::Robust => {
                let interval = self.context_interval_s(self.context_bytes, true, Some(b));
                let context_share = if self.context_pps > 0.0 && b > 0.0 {
                    (self.context_bytes * 8.0 / interval / (b * 1e6)).min(1.0)
                } else {
                    0.0
                };
                let overshoot = self.errors.iter().copied().fold(0.0, f64::max);
                b * (1.0 - context_share) / (1.0 + overshoot)
            }
        })
    }

    /// [`Schedule::decide`] for a packet that can start at `start_s` (the caller's clock, the
    /// one [`Schedule::delivered`] uses): the robust controller may then spend window credit.
    pub fn decide_at(
        &mut self,
        lut: &Lut,
        request: &Request,
        sensed_mbps: Option<f64>,
        overhead_bytes: f64,
        start_s: f64,
    ) -> Step {
        self.start_s = Some(start_s);
        let step = self.decide(lut, request, sensed_mbps, overhead_bytes);
        self.start_s = None;
        step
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
        self.predicted_mbps = sensed_mbps;
        let decision = match (self.controller, lut.tiers.first()) {
            (Controller::Static, Some(first)) => Decision::Insight {
                tier: first.name.clone(),
                pps: sensed_mbps.map_or(0.0, |b| {
                    avery_lut::max_rate_pps(b, first.payload_bytes_mean + overhead_bytes)
                }),
            },
            _ => self.adapt(lut, request, sensed_mbps, overhead_bytes),
        };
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

    /// Algorithm 1's choice, or the robust controller's.
    fn adapt(
        &self,
        lut: &Lut,
        request: &Request,
        sensed_mbps: Option<f64>,
        overhead_bytes: f64,
    ) -> Decision {
        let mut decision = choose(
            lut,
            request,
            self.planning_mbps(sensed_mbps),
            overhead_bytes,
        );
        if self.controller == Controller::Robust {
            decision = self.hold_back(decision, lut, request, sensed_mbps, overhead_bytes);
            decision = self.spend_credit(decision, lut, request, sensed_mbps, overhead_bytes);
            // Never quieter than Algorithm 1: where its caution finds no tier but the sensed
            // bandwidth does, the smallest tier still goes (a stream a little below F_I beats none).
            if matches!(decision, Decision::NoFeasibleTier { .. }) {
                if let Decision::Insight { .. } = choose(lut, request, sensed_mbps, overhead_bytes)
                {
                    let throughput = Request {
                        goal: MissionGoal::Throughput,
                        ..*request
                    };
                    decision = choose(lut, &throughput, sensed_mbps, overhead_bytes);
                }
            }
        }
        decision
    }

    /// A step up to a larger tier than the current one stands only if that tier is also chosen
    /// on [`UP_MARGIN`] less bandwidth; otherwise the current tier stays while it is feasible.
    fn hold_back(
        &self,
        decision: Decision,
        lut: &Lut,
        request: &Request,
        sensed_mbps: Option<f64>,
        overhead_bytes: f64,
    ) -> Decision {
        let (Decision::Insight { tier: up, .. }, Some(current)) = (&decision, &self.tier) else {
            return decision;
        };
        let size = |name: &str| lut.tier(name).map(|t| t.payload_bytes_mean);
        let larger = matches!((size(up), size(current)), (Some(u), Some(c)) if u > c);
        if !larger || sensed_mbps.is_none() {
            return decision;
        }
        let careful = self
            .planning_mbps(sensed_mbps)
            .map(|b| b * (1.0 - UP_MARGIN));
        let with_margin = choose(lut, request, careful, overhead_bytes);
        if matches!(&with_margin, Decision::Insight { tier, .. } if tier == up) {
            return decision;
        }
        // Not sure enough to step up: keep the current tier if it is still feasible.
        let planning = self.planning_mbps(sensed_mbps).unwrap_or(0.0);
        match lut.tier(current) {
            Some(t)
                if request.min_fidelity.is_none_or(|q| t.avg_iou >= q)
                    && avery_lut::max_rate_pps(planning, t.payload_bytes_mean + overhead_bytes)
                        >= request.min_rate_pps =>
            {
                Decision::Insight {
                    tier: current.clone(),
                    pps: avery_lut::max_rate_pps(planning, t.payload_bytes_mean + overhead_bytes),
                }
            }
            _ => with_margin,
        }
    }

    /// With the accuracy goal, a more accurate tier than `decision`'s when the trailing windows
    /// can afford it: F_I is judged over windows, so packets delivered early (a good minute)
    /// pay for a slower, better one now, as long as every window, this packet's and those of
    /// the smallest tier's packets after it, still counts `F_I` times its length.
    fn spend_credit(
        &self,
        decision: Decision,
        lut: &Lut,
        request: &Request,
        sensed_mbps: Option<f64>,
        overhead_bytes: f64,
    ) -> Decision {
        let (Some(start), MissionGoal::Accuracy) = (self.start_s, request.goal) else {
            return decision;
        };
        let Some(b) = self.planning_mbps(sensed_mbps).filter(|b| *b > 0.0) else {
            return decision;
        };
        if request.min_rate_pps <= 0.0 || self.window_s <= 0.0 {
            return decision;
        }
        let floor = match &decision {
            Decision::Insight { tier, .. } => lut.tier(tier).map_or(f64::INFINITY, |t| t.avg_iou),
            _ => f64::NEG_INFINITY,
        };
        let seconds = |bytes: f64| (bytes + overhead_bytes) * 8.0 / (b * 1e6);
        let Some(smallest) = lut
            .tiers
            .iter()
            .map(|t| t.payload_bytes_mean)
            .min_by(f64::total_cmp)
        else {
            return decision;
        };
        let mut better: Vec<_> = lut
            .tiers
            .iter()
            .filter(|t| t.avg_iou > floor && request.min_fidelity.is_none_or(|q| t.avg_iou >= q))
            .collect();
        better.sort_by(|x, y| y.avg_iou.total_cmp(&x.avg_iou));
        let need = request.min_rate_pps * self.window_s + CREDIT_SLACK;
        better
            .into_iter()
            .find(|t| {
                self.windows_hold(
                    start,
                    seconds(t.payload_bytes_mean),
                    seconds(smallest),
                    need,
                )
            })
            .map_or(decision, |t| Decision::Insight {
                tier: t.name.clone(),
                pps: avery_lut::max_rate_pps(b, t.payload_bytes_mean + overhead_bytes),
            })
    }

    /// Whether a packet taking `took` seconds from `start`, then the smallest tier's (`each`
    /// seconds) back to back, leaves at least `need` deliveries in every trailing window until
    /// the window holds only those new packets.
    fn windows_hold(&self, start: f64, took: f64, each: f64, need: f64) -> bool {
        let w = self.window_s;
        // The smallest tier alone must hold F_I, or there is no credit to spend.
        if !(each > 0.0 && took.is_finite()) || w / each < need {
            return false;
        }
        let first = start + took;
        for j in 0..MAX_LOOKAHEAD {
            // Just before the j-th new packet lands.
            let at = first + j as f64 * each;
            let from = at - w;
            let old = self
                .deliveries
                .iter()
                .filter(|&&t| t > from && t < at)
                .count();
            let new = (0..j).filter(|&i| first + i as f64 * each > from).count();
            if ((old + new) as f64) < need {
                return false;
            }
            if from >= first {
                return true;
            }
        }
        true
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
        self.context_bytes = bytes;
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
    fn a_static_controller_keeps_its_one_tier_whatever_the_bandwidth() {
        let mut lut = Lut::paper_lisa7b();
        lut.tiers.retain(|t| t.name == "balanced");
        let mut s = Schedule::new(2.0).with_controller(Controller::Static);
        for b in [None, Some(0.5), Some(9.0), Some(30.0)] {
            let step = s.decide(&lut, &request(), b, 0.0);
            assert_eq!(step.tier.as_deref(), Some("balanced"), "{b:?}");
            // Its rate is what the link gives that tier, below F_I or not.
            let Decision::Insight { pps, .. } = step.decision else {
                panic!("{step:?}")
            };
            let want = b.map_or(0.0, |b| avery_lut::max_rate_pps(b, 1_350_000.0));
            assert!((pps - want).abs() < 1e-9, "{pps} {want}");
        }
        assert_eq!(s.switches(), 0);
    }

    #[test]
    fn the_robust_controller_spends_window_credit_on_a_more_accurate_tier() {
        let lut = Lut::paper_lisa7b();
        let ha = lut.tier("high_accuracy").unwrap().payload_bytes_mean;
        // High Accuracy takes 2.2 s a packet: 0.45 pps, below F_I = 0.5.
        let b = ha * 8.0 / 2.2 / 1e6;
        let tier = |controller, deliveries: &[f64]| {
            let mut s = Schedule::new(0.0)
                .with_controller(controller)
                .with_window(10.0);
            for &t in deliveries {
                s.delivered(t);
            }
            s.decide_at(&lut, &request(), Some(b), 0.0, 8.0)
                .tier
                .unwrap()
        };
        let busy: Vec<f64> = (1..=8).map(f64::from).collect();
        // Eight packets in the last 8 s: one slower, better packet keeps every window at 5.
        assert_eq!(tier(Controller::Robust, &busy), "high_accuracy");
        // Algorithm 1 judges the rate alone.
        assert_eq!(tier(Controller::Alg1, &busy), "balanced");
        // No credit: five packets in the window, and one leaves it before a slow packet lands.
        assert_eq!(
            tier(Controller::Robust, &[0.0, 2.0, 4.0, 6.0, 8.0]),
            "balanced"
        );
        assert_eq!(tier(Controller::Robust, &[]), "balanced");
        // Without the time (plain `decide`) there is no credit either.
        let mut s = Schedule::new(0.0).with_controller(Controller::Robust);
        busy.iter().for_each(|&t| s.delivered(t));
        assert_eq!(
            s.decide(&lut, &request(), Some(b), 0.0).tier.as_deref(),
            Some("balanced")
        );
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

    #[test]
    fn the_robust_controller_discounts_an_estimate_that_overshot_and_steps_up_with_a_margin() {
        let lut = Lut::paper_lisa7b();
        let mut alg1 = Schedule::new(0.0);
        let mut robust = Schedule::new(0.0).with_controller(Controller::Robust);
        assert_eq!(robust.controller(), Controller::Robust);
        // Both at 16 Mbps pick High Accuracy; the link then delivers only 8.
        for s in [&mut alg1, &mut robust] {
            assert_eq!(
                s.decide(&lut, &request(), Some(16.0), 0.0).tier.as_deref(),
                Some("high_accuracy")
            );
            s.observe(8.0);
        }
        // The estimate still says 14: Algorithm 1 trusts it, the robust one plans with 7.
        assert_eq!(alg1.planning_mbps(Some(14.0)), Some(14.0));
        assert!((robust.planning_mbps(Some(14.0)).unwrap() - 7.0).abs() < 1e-9);
        assert_eq!(
            alg1.decide(&lut, &request(), Some(14.0), 0.0)
                .tier
                .as_deref(),
            Some("high_accuracy")
        );
        assert_eq!(
            robust
                .decide(&lut, &request(), Some(14.0), 0.0)
                .tier
                .as_deref(),
            Some("balanced")
        );
        // Good sends wash the error out (ROBUST_ERRORS of them)...
        for _ in 0..ROBUST_ERRORS {
            robust.observe(14.0);
        }
        assert_eq!(robust.planning_mbps(Some(14.0)), Some(14.0));
        // ...but a step up needs UP_MARGIN to spare: 12 Mbps makes High Accuracy feasible
        // (it needs 11.68) for Algorithm 1, not for a step up from Balanced.
        assert_eq!(
            robust
                .decide(&lut, &request(), Some(12.0), 0.0)
                .tier
                .as_deref(),
            Some("balanced")
        );
        assert_eq!(
            robust
                .decide(&lut, &request(), Some(14.0), 0.0)
                .tier
                .as_deref(),
            Some("high_accuracy")
        );
        // Staying put needs no margin.
        assert_eq!(
            robust
                .decide(&lut, &request(), Some(12.0), 0.0)
                .tier
                .as_deref(),
            Some("high_accuracy")
        );
        // Algorithm 1 is untouched by what it observed.
        let mut fresh = Schedule::new(0.0);
        for b in [16.0, 12.0, 9.0, 12.0] {
            assert_eq!(
                alg1.decide(&lut, &request(), Some(b), 0.0),
                fresh.decide(&lut, &request(), Some(b), 0.0)
            );
        }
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
