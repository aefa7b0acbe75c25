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
        })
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
        self.trace.at(self.fold(t * self.time_scale).0) * self.bandwidth_scale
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
        let mut bits = bytes as f64 * 8.0;
        let mut t = start;
        while bits > 0.0 {
            let (mbps, end_trace) = self.segment(t * self.time_scale);
            let end = end_trace / self.time_scale;
            let rate = mbps * self.bandwidth_scale * 1e6;
            if rate <= 0.0 {
                if end.is_infinite() {
                    t = f64::INFINITY;
                    break;
                }
                t = end;
                continue;
            }
            let can = rate * (end - t);
            if can >= bits {
                t += bits / rate;
                break;
            }
            bits -= can;
            t = end;
        }
        self.busy_until = t;
        (start, t)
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
    fn a_dead_link_never_finishes() {
        let mut l = Link::new(Trace::from_per_second(&[0.0]), 1.0, 1.0).unwrap();
        let (_, d) = l.send(10, 0.0);
        assert!(d.is_infinite());
    }
}
