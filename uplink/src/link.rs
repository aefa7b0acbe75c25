//! A link whose rate follows a trace: sending `n` bytes takes the time the trace's capacity
//! needs to carry `8 n` bits, packets queue behind each other (a token bucket with no burst
//! allowance, refilled at the trace's rate).

use crate::Trace;

/// The simulated uplink.
#[derive(Debug, Clone)]
pub struct Link {
    trace: Trace,
    time_scale: f64,
    bandwidth_scale: f64,
    busy_until: f64,
    repeat: bool,
    /// Wall time at which trace time 0 is reached (before it, the trace's first rate holds).
    start_s: f64,
}

impl Link {
    /// `time_scale` > 1 plays the trace faster (20 minutes in one with 20); `bandwidth_scale`
    /// multiplies every rate (to drive a model whose packets are smaller than the paper's).
    pub fn new(trace: Trace, time_scale: f64, bandwidth_scale: f64) -> Result<Self, crate::Error> {
        if !(time_scale.is_finite()
            && time_scale > 0.0
            && bandwidth_scale.is_finite()
            && bandwidth_scale > 0.0)
        {
            return Err(crate::Error::Config(format!(
                "time scale {time_scale} and bandwidth scale {bandwidth_scale} must be positive"
            )));
        }
        Ok(Self {
            trace,
            time_scale,
            bandwidth_scale,
            busy_until: 0.0,
            repeat: false,
            start_s: 0.0,
        })
    }

    /// The trace starts at wall time `start_s` instead of 0 (negative: it is already that far
    /// in), so drones started at different moments can play one trace in step.
    pub fn starting_at(mut self, start_s: f64) -> Self {
        if start_s.is_finite() {
            self.start_s = start_s;
        }
        self
    }

    /// Trace time at wall time `t`.
    fn trace_time(&self, t: f64) -> f64 {
        (t - self.start_s).max(0.0) * self.time_scale
    }

    /// Plays the trace again from the start when it ends (a drone flies longer than its trace).
    pub fn repeating(mut self) -> Self {
        self.repeat = true;
        self
    }

    /// Trace time `t` folded into the trace when repeating, and the offset that was removed.
    fn fold(&self, t: f64) -> (f64, f64) {
        let period = self.trace.duration_s();
        if self.repeat && t.is_finite() && period > 0.0 && t >= period {
            let offset = (t / period).floor() * period;
            (t - offset, offset)
        } else {
            (t, 0.0)
        }
    }

    /// The trace segment holding trace time `t`: its rate and where it ends (trace time).
    fn segment(&self, t: f64) -> (f64, f64) {
        let (local, offset) = self.fold(t);
        let (mbps, end) = self.trace.segment(local);
        let end = if self.repeat {
            end.min(self.trace.duration_s())
        } else {
            end
        };
        (mbps, end + offset)
    }

    /// Rate at wall time `t`, Mbps (already scaled): what an oracle would read.
    pub fn rate_mbps(&self, t: f64) -> f64 {
        self.trace.at(self.fold(self.trace_time(t)).0) * self.bandwidth_scale
    }

    /// How long the trace lasts in wall time.
    pub fn duration_s(&self) -> f64 {
        self.trace.duration_s() / self.time_scale
    }

    /// Queues `bytes` at wall time `now`; returns `(start, done)` wall times of its transmission.
    /// The rate in wall time is the trace's value (times the bandwidth scale); the time scale
    /// only makes the trace's segments shorter.
    pub fn send(&mut self, bytes: usize, now: f64) -> (f64, f64) {
        let start = now.max(self.busy_until);
        let done = self.carry(bytes as f64 * 8.0, start);
        self.busy_until = done;
        (start, done)
    }

    /// When `bits` sent from wall time `start` are through. Walks the trace in trace time, so
    /// each segment's end is exactly where the next one starts (in wall time the round trip
    /// through the time scale and the start could stall on a segment's edge).
    fn carry(&self, mut bits: f64, start: f64) -> f64 {
        let wall = |tau: f64| tau / self.time_scale + self.start_s;
        // Before the trace starts, its first rate holds.
        if start < self.start_s {
            let rate = self.trace.at(0.0) * self.bandwidth_scale * 1e6;
            let can = rate * (self.start_s - start);
            if rate > 0.0 && can >= bits {
                return start + bits / rate;
            }
            bits -= can.max(0.0);
        }
        let mut tau = self.trace_time(start);
        while bits > 0.0 {
            let (mbps, end) = self.segment(tau);
            if end.is_infinite() && mbps <= 0.0 {
                return f64::INFINITY;
            }
            let rate = mbps * self.bandwidth_scale * 1e6;
            let can = rate * (end - tau) / self.time_scale;
            if rate > 0.0 && can >= bits {
                tau += bits / rate * self.time_scale;
                break;
            }
            bits -= can.max(0.0);
            // A segment always ends after where it was looked up; the nudge only guards that.
            tau = if end > tau { end } else { tau + 1e-9 };
        }
        wall(tau)
    }

    /// When the link is next free (wall time).
    pub fn busy_until(&self) -> f64 {
        self.busy_until
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_link_takes_size_over_rate() {
        let mut l = Link::new(Trace::constant(8.0, 100.0), 1.0, 1.0).unwrap();
        let (s, d) = l.send(1_000_000, 0.0); // 8 Mbit at 8 Mbps
        assert_eq!(s, 0.0);
        assert!((d - 1.0).abs() < 1e-9, "{d}");
        let (s2, d2) = l.send(500_000, 0.2); // queues behind the first
        assert!((s2 - 1.0).abs() < 1e-9 && (d2 - 1.5).abs() < 1e-9);
    }

    #[test]
    fn rate_changes_mid_packet_are_integrated() {
        // 8 Mbps for 1 s then 16 Mbps: 16 Mbit = 8 in the first second + 8 in half a second.
        let mut l = Link::new(Trace::from_per_second(&[8.0, 16.0, 16.0]), 1.0, 1.0).unwrap();
        let (_, d) = l.send(2_000_000, 0.0);
        assert!((d - 1.5).abs() < 1e-9, "{d}");
    }

    #[test]
    fn time_and_bandwidth_scales() {
        // 20x faster playback: the trace's 1 s segment lasts 0.05 s of wall time, rate unchanged.
        let mut l = Link::new(Trace::constant(8.0, 1200.0), 20.0, 1.0).unwrap();
        let (_, d) = l.send(1_000_000, 0.0);
        assert!((d - 1.0).abs() < 1e-9, "{d}");
        assert!((l.duration_s() - 60.0).abs() < 1e-6);
        let mut l = Link::new(Trace::constant(8.0, 10.0), 1.0, 0.5).unwrap();
        let (_, d) = l.send(1_000_000, 0.0);
        assert!((d - 2.0).abs() < 1e-9, "{d}");
        assert!(Link::new(Trace::constant(8.0, 1.0), 0.0, 1.0).is_err());
    }

    #[test]
    fn a_repeating_link_plays_the_trace_again() {
        let mut l = Link::new(Trace::from_per_second(&[8.0, 16.0]), 1.0, 1.0)
            .unwrap()
            .repeating();
        assert_eq!(l.rate_mbps(2.5), 8.0);
        assert_eq!(l.rate_mbps(3.5), 16.0);
        // 1 MB from t = 1.5: 0.5 s at 16 Mbps (1 MB) ends at 2.0 exactly.
        let (_, d) = l.send(1_000_000, 1.5);
        assert!((d - 2.0).abs() < 1e-9, "{d}");
        let (_, d) = l.send(1_000_000, 2.0); // 8 Mbps again
        assert!((d - 3.0).abs() < 1e-9, "{d}");
    }

    #[test]
    fn a_link_started_later_holds_the_first_rate_until_then() {
        // Trace time 0 at wall time 2: 8 Mbps until wall 3, then 16.
        let mut l = Link::new(Trace::from_per_second(&[8.0, 16.0]), 1.0, 1.0)
            .unwrap()
            .starting_at(2.0);
        assert_eq!(l.rate_mbps(0.5), 8.0);
        assert_eq!(l.rate_mbps(2.5), 8.0);
        assert_eq!(l.rate_mbps(3.5), 16.0);
        // 2 MB from wall 1: 2 s at 8 Mbps (to wall 3), then the rest at 16 Mbps by wall 3.5.
        let (_, d) = l.send(3_000_000, 1.0);
        assert!((d - 3.5).abs() < 1e-9, "{d}");
        // A start in the past: the trace is already 1 s in.
        let l = Link::new(Trace::from_per_second(&[8.0, 16.0]), 1.0, 1.0)
            .unwrap()
            .starting_at(-1.0);
        assert_eq!(l.rate_mbps(0.5), 16.0);
    }

    #[test]
    fn a_shifted_fast_trace_crosses_every_segment_edge() {
        // Segment edges at wall 0.3 + k/7 are not exact in binary; the send must not stall on one.
        let mut l = Link::new(Trace::from_per_second(&[8.0; 100]), 7.0, 1.0)
            .unwrap()
            .repeating()
            .starting_at(0.3);
        let (_, d) = l.send(100_000_000, 0.0); // 800 Mbit at 8 Mbps
        assert!((d - 100.0).abs() < 1e-6, "{d}");
    }

    #[test]
    fn a_dead_link_never_finishes() {
        let mut l = Link::new(Trace::from_per_second(&[0.0]), 1.0, 1.0).unwrap();
        let (_, d) = l.send(10, 0.0);
        assert!(d.is_infinite());
    }
}
