//! How many Insight packets a drone lets the workers hold: a window that grows by one packet per
//! window of answers and halves when a worker says it is busy or misses a deadline (additive
//! increase, multiplicative decrease, as TCP does), with a hold on new frames after a busy reply.
//!
//! Why: a fleet's drones together offer more frames than the workers can finish. With a fixed
//! window every drone kept its packets in the workers' queues, the queues overflowed, and each
//! busy reply or missed deadline sent the packet again: 100 drones and one worker made 1,160
//! sends a second for 4.6 answers (`avery bench fleet`, EXPERIMENTS.md "Congestion"). Backing
//! off turns the excess into frames not taken instead of packets sent twice.
//!
//! Times are seconds on the agent's clock, passed in, so the policy is a pure function of its
//! inputs (and tested that way).

/// The longest hold after a busy reply, seconds.
pub const MAX_HOLD_S: f64 = 4.0;

/// The AIMD window and the hold on new frames.
#[derive(Debug, Clone)]
pub struct Window {
    cwnd: f64,
    max: f64,
    /// No new frame before this (agent seconds).
    hold_until_s: f64,
    /// The window is cut at most once per this long: one crowded queue answers several of
    /// the drone's packets busy at once, and that is one signal, not several.
    cut_until_s: f64,
    /// Busy replies since the last answer: each doubles the next hold, as Ethernet backs off.
    busy_streak: u32,
}

impl Window {
    /// A window of `max` packets (at least one), fully open.
    pub fn new(max: usize) -> Self {
        let max = max.max(1) as f64;
        Self {
            cwnd: max,
            max,
            hold_until_s: 0.0,
            cut_until_s: 0.0,
            busy_streak: 0,
        }
    }

    /// Packets the workers may hold now (at least one).
    pub fn size(&self) -> usize {
        self.cwnd.floor().max(1.0) as usize
    }

    /// A worker said it was busy: the hold `base_s` becomes, doubled for each busy reply since
    /// the last answer (at most 4 times, and at most [`MAX_HOLD_S`]: a drone held longer than
    /// the queue it was refused by takes to drain twice over leaves the worker idle).
    pub fn busy_hold(&mut self, base_s: f64) -> f64 {
        let hold = (base_s * f64::from(1u32 << self.busy_streak.min(2))).min(MAX_HOLD_S);
        self.busy_streak = self.busy_streak.saturating_add(1);
        hold
    }

    /// When a new frame may go while `unanswered` packets are out: at the end of the hold
    /// after a busy reply (in the past when none holds), or never while the window is full
    /// (an answer reopens it).
    pub fn free_at(&self, unanswered: usize) -> Option<f64> {
        (unanswered < self.size()).then_some(self.hold_until_s)
    }

    /// Whether a new frame may go now (what the tests ask; the agent wants the time).
    #[cfg(test)]
    fn allows(&self, unanswered: usize, now: f64) -> bool {
        self.free_at(unanswered).is_some_and(|t| now >= t)
    }

    /// An answer came: one more packet per window's worth of answers.
    pub fn answered(&mut self) {
        self.busy_streak = 0;
        self.cwnd = (self.cwnd + 1.0 / self.cwnd).min(self.max);
    }

    /// A worker was busy or missed a deadline at `now`: halve the window (once per `rtt_s`)
    /// and take no new frame for `hold_s`.
    pub fn congested(&mut self, now: f64, hold_s: f64, rtt_s: f64) {
        if now >= self.cut_until_s {
            self.cwnd = (self.cwnd / 2.0).max(1.0);
            self.cut_until_s = now + rtt_s.max(0.05);
        }
        self.hold_until_s = self.hold_until_s.max(now + hold_s.max(0.0));
    }
}

/// How long to hold off after a busy reply from a worker with `queue_depth` packets waiting,
/// each taking about `per_packet_s`: the time its queue takes to drain, spread over
/// [0.5, 1.5) of that by `spread` (a packet id) so that the drones it refused together do not
/// come back together; at least `floor_s`.
pub fn busy_hold_s(queue_depth: u32, per_packet_s: f64, spread: u64, floor_s: f64) -> f64 {
    // A multiplicative hash of the id: the drones' packet ids differ in their low digits.
    let unit = (spread.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 11) as f64 / (1u64 << 53) as f64;
    (f64::from(queue_depth) * per_packet_s.max(0.0) * (0.5 + unit)).max(floor_s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn halves_on_congestion_once_per_round_trip_and_grows_back_by_one_per_window() {
        let mut w = Window::new(4);
        assert_eq!(w.size(), 4);
        assert!(w.allows(3, 0.0));
        assert!(!w.allows(4, 0.0));
        w.congested(1.0, 0.0, 0.5);
        assert_eq!(w.size(), 2);
        // The same crowded queue again within the round trip: one signal.
        w.congested(1.2, 0.0, 0.5);
        assert_eq!(w.size(), 2);
        w.congested(1.6, 0.0, 0.5);
        assert_eq!(w.size(), 1);
        w.congested(2.2, 0.0, 0.5);
        assert_eq!(w.size(), 1, "never below one packet");
        // Additive increase: about `cwnd` answers per packet of window.
        let mut answers = 0;
        while w.size() < 4 {
            w.answered();
            answers += 1;
        }
        assert!(
            (5..=8).contains(&answers),
            "{answers} answers to grow from 1 to 4"
        );
        for _ in 0..100 {
            w.answered();
        }
        assert_eq!(w.size(), 4, "never past its maximum");
    }

    #[test]
    fn a_hold_stops_new_frames_until_it_ends() {
        let mut w = Window::new(4);
        w.congested(10.0, 0.8, 0.5);
        assert!(!w.allows(0, 10.5));
        assert!(!w.allows(0, 10.79));
        assert!(w.allows(0, 10.8));
        // A shorter hold later does not shorten the one in force.
        w.congested(10.1, 0.1, 0.5);
        assert!(!w.allows(0, 10.79));
    }

    #[test]
    fn busy_holds_double_until_an_answer() {
        let mut w = Window::new(4);
        let holds: Vec<f64> = (0..6).map(|_| w.busy_hold(0.1)).collect();
        assert_eq!(holds, [0.1, 0.2, 0.4, 0.4, 0.4, 0.4]);
        assert_eq!(w.busy_hold(3.0), MAX_HOLD_S, "never past the cap");
        w.answered();
        assert_eq!(w.busy_hold(0.1), 0.1);
    }

    #[test]
    fn busy_holds_scale_with_the_queue_and_spread_the_drones() {
        let holds: Vec<f64> = (0..100u64)
            .map(|id| busy_hold_s(32, 0.025, 1_000_000 * 7 + id, 0.25))
            .collect();
        let (lo, hi) = holds
            .iter()
            .fold((f64::MAX, 0.0f64), |(l, h), &x| (l.min(x), h.max(x)));
        assert!(lo >= 0.4 - 1e-9 && hi < 1.2, "{lo}..{hi}");
        assert!(hi - lo > 0.5, "spread over the range: {lo}..{hi}");
        assert_eq!(busy_hold_s(0, 0.025, 3, 0.25), 0.25, "at least the floor");
        assert_eq!(
            busy_hold_s(32, 0.025, 3, 0.25),
            busy_hold_s(32, 0.025, 3, 0.25)
        );
    }
}
