//! Whether the Insight stream held its minimum update rate `F_I`, judged over a trailing window.
//!
//! At 0.7 packets/s a second with no delivery is normal, so counting the seconds whose own
//! deliveries fall short of `F_I` calls a third of any trace a violation, whatever the
//! controller does. A second violates `F_I` here when the packets delivered in the window that
//! ends with it fall below `F_I` times the window, and it counts at all only when the trace
//! allowed `F_I` through that whole window (some tier was feasible by the trace in each of its
//! seconds): a controller is not blamed for an outage, nor for the seconds right after one.

use serde::Serialize;

/// The trailing window, seconds, unless told otherwise.
pub const DEFAULT_WINDOW_S: usize = 10;

/// `F_I` over a run, judged second by second on trailing windows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct RateCheck {
    /// Seconds whose whole trailing window had some tier feasible by the trace (and which have a
    /// whole window behind them).
    pub feasible_seconds: u64,
    /// Feasible seconds whose window delivered fewer than `F_I` times its length.
    pub window_violations: u64,
}

impl RateCheck {
    /// The share of feasible seconds that held `F_I` (1 when none was feasible).
    pub fn held_share(&self) -> f64 {
        if self.feasible_seconds == 0 {
            1.0
        } else {
            1.0 - self.window_violations as f64 / self.feasible_seconds as f64
        }
    }
}

/// Judges `delivered[s]` (Insight packets delivered in second `s`) against `min_rate_pps` over
/// trailing windows of `window_s` seconds; `feasible[s]` says whether some tier met `F_I` by the
/// trace in second `s`. The two slices are per second of the same run (the shorter one bounds
/// it).
pub fn trailing_window(
    delivered: &[u64],
    feasible: &[bool],
    min_rate_pps: f64,
    window_s: usize,
) -> RateCheck {
    let n = delivered.len().min(feasible.len());
    let w = window_s.max(1);
    let need = min_rate_pps * w as f64;
    let mut check = RateCheck::default();
    let (mut in_window, mut infeasible_in_window) = (0u64, 0usize);
    for s in 0..n {
        in_window += delivered[s];
        infeasible_in_window += usize::from(!feasible[s]);
        if s >= w {
            in_window -= delivered[s - w];
            infeasible_in_window -= usize::from(!feasible[s - w]);
        }
        if s + 1 < w || infeasible_in_window > 0 {
            continue;
        }
        check.feasible_seconds += 1;
        check.window_violations += u64::from((in_window as f64) < need);
    }
    check
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sparse_but_steady_stream_holds_its_rate() {
        // 0.7 packets/s as whole packets: most seconds have 1, some 0.
        let delivered: Vec<u64> = (0..100).map(|s| u64::from(s % 10 < 7)).collect();
        let feasible = vec![true; 100];
        let per_second = delivered.iter().filter(|&&d| (d as f64) < 0.5).count();
        assert_eq!(
            per_second, 30,
            "the old per-second measure calls 30 s violations"
        );
        let c = trailing_window(&delivered, &feasible, 0.5, 10);
        assert_eq!(
            c,
            RateCheck {
                feasible_seconds: 91,
                window_violations: 0
            }
        );
        assert_eq!(c.held_share(), 1.0);
    }

    #[test]
    fn a_stall_counts_for_the_windows_it_starves_and_an_outage_for_none() {
        let mut delivered = vec![1u64; 60];
        // Nothing delivered in seconds 20..30 although the trace allowed it: the windows ending
        // in 25..=33 hold fewer than 5 packets (6 or more of their seconds are in the stall).
        delivered[20..30].iter_mut().for_each(|d| *d = 0);
        let feasible = vec![true; 60];
        let c = trailing_window(&delivered, &feasible, 0.5, 10);
        assert_eq!(c.feasible_seconds, 51);
        assert_eq!(c.window_violations, 9, "{c:?}");
        // The same stall during an outage of the trace is nobody's fault, nor are the windows
        // that still hold part of the outage.
        let mut outage = feasible.clone();
        outage[20..30].iter_mut().for_each(|f| *f = false);
        let c = trailing_window(&delivered, &outage, 0.5, 10);
        assert_eq!(c.window_violations, 0, "{c:?}");
        assert_eq!(c.feasible_seconds, 51 - 19);
        assert!((c.held_share() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn edge_cases_are_counted_not_panicked_on() {
        assert_eq!(trailing_window(&[], &[], 0.5, 10), RateCheck::default());
        assert_eq!(
            trailing_window(&[0, 0, 0], &[true; 3], 0.5, 0),
            RateCheck {
                feasible_seconds: 3,
                window_violations: 3
            },
            "a window of 0 is one second"
        );
        assert_eq!(
            trailing_window(&[1; 5], &[true; 3], 0.5, 2).feasible_seconds,
            2
        );
    }
}
