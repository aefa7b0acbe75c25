//! Bandwidth estimation from the drone's own transmissions: the harmonic mean of the last few
//! throughput samples, which low outliers pull down and high ones barely lift (robust, as in
//! video-streaming rate controllers).

use std::collections::VecDeque;

/// Harmonic-mean throughput estimator over a sliding window.
#[derive(Debug, Clone)]
pub struct Estimator {
    window: usize,
    max_age_s: f64,
    samples: VecDeque<(f64, f64)>,
}

impl Estimator {
    /// Keeps the last `window` samples (at least one).
    pub fn new(window: usize) -> Self {
        Self {
            window: window.max(1),
            max_age_s: f64::INFINITY,
            samples: VecDeque::new(),
        }
    }

    /// Also forgets samples older than `seconds` (the newest one is always kept), so a drone
    /// whose packets are seconds apart follows a change within a few packets.
    pub fn with_max_age(mut self, seconds: f64) -> Self {
        self.max_age_s = seconds;
        self
    }

    /// Records `bytes` sent in `seconds`, finished at time `at` (for the age limit).
    pub fn record_at(&mut self, bytes: usize, seconds: f64, at: f64) {
        if bytes == 0 || !(seconds.is_finite() && seconds > 0.0) {
            return;
        }
        let mbps = bytes as f64 * 8.0 / seconds / 1e6;
        if self.samples.len() == self.window {
            self.samples.pop_front();
        }
        self.samples.push_back((at, mbps));
        while self.samples.len() > 1
            && self
                .samples
                .front()
                .is_some_and(|&(t, _)| t < at - self.max_age_s)
        {
            self.samples.pop_front();
        }
    }

    /// Records `bytes` sent in `seconds`; ignores empty or instant transfers.
    pub fn record(&mut self, bytes: usize, seconds: f64) {
        let at = self.samples.back().map_or(0.0, |&(t, _)| t);
        self.record_at(bytes, seconds, at);
    }

    /// The estimate in Mbps, or `None` before any sample.
    pub fn estimate_mbps(&self) -> Option<f64> {
        if self.samples.is_empty() {
            return None;
        }
        let inv: f64 = self.samples.iter().map(|(_, s)| 1.0 / s).sum();
        Some(self.samples.len() as f64 / inv)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn harmonic_mean_of_the_window() {
        let mut e = Estimator::new(3);
        assert_eq!(e.estimate_mbps(), None);
        e.record(1_000_000, 1.0); // 8 Mbps
        assert!((e.estimate_mbps().unwrap() - 8.0).abs() < 1e-9);
        e.record(1_000_000, 0.5); // 16 Mbps
        assert!((e.estimate_mbps().unwrap() - 2.0 / (1.0 / 8.0 + 1.0 / 16.0)).abs() < 1e-9);
        e.record(1_000_000, 0.5);
        e.record(1_000_000, 0.5); // the 8 Mbps sample leaves the window
        assert!((e.estimate_mbps().unwrap() - 16.0).abs() < 1e-9);
        e.record(0, 1.0);
        e.record(10, 0.0);
        assert!((e.estimate_mbps().unwrap() - 16.0).abs() < 1e-9);
    }

    #[test]
    fn old_samples_age_out() {
        let mut e = Estimator::new(5).with_max_age(3.0);
        e.record_at(1_000_000, 0.5, 0.0); // 16 Mbps
        e.record_at(1_000_000, 0.5, 1.0);
        e.record_at(1_000_000, 1.0, 5.0); // 8 Mbps; the two 16s are older than 3 s
        assert!((e.estimate_mbps().unwrap() - 8.0).abs() < 1e-9);
        e.record_at(1_000_000, 1.0, 100.0);
        assert!(
            (e.estimate_mbps().unwrap() - 8.0).abs() < 1e-9,
            "the newest sample is always kept"
        );
    }
}
