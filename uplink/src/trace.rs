//! Bandwidth traces: CSV `t_s,bandwidth_mbps`, one sample per row, held until the next.

use crate::Error;

/// A piecewise-constant bandwidth trace.
#[derive(Debug, Clone, PartialEq)]
pub struct Trace {
    /// `(t_s, mbps)`, strictly increasing in time, starting at 0.
    samples: Vec<(f64, f64)>,
    /// End of the last sample's hold.
    end: f64,
}

impl Trace {
    /// Parses the CSV (header `t_s,bandwidth_mbps` required).
    pub fn parse(text: &str) -> Result<Self, Error> {
        let mut lines = text.lines().enumerate();
        match lines.next() {
            Some((_, h)) if h.trim().replace(' ', "") == "t_s,bandwidth_mbps" => {}
            _ => {
                return Err(Error::Trace {
                    line: 1,
                    message: "header must be `t_s,bandwidth_mbps`".into(),
                })
            }
        }
        let mut samples: Vec<(f64, f64)> = Vec::new();
        for (i, line) in lines {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let bad = |m: String| Error::Trace {
                line: i + 1,
                message: m,
            };
            let (t, b) = line
                .split_once(',')
                .ok_or_else(|| bad(format!("expected two columns, got {line:?}")))?;
            let t: f64 = t
                .trim()
                .parse()
                .map_err(|_| bad(format!("t_s {t:?} is not a number")))?;
            let b: f64 = b
                .trim()
                .parse()
                .map_err(|_| bad(format!("bandwidth_mbps {b:?} is not a number")))?;
            if !t.is_finite() || !b.is_finite() || b < 0.0 {
                return Err(bad(format!(
                    "t_s {t} / bandwidth {b} must be finite and bandwidth >= 0"
                )));
            }
            if samples.last().is_some_and(|&(pt, _)| t <= pt) {
                return Err(bad(format!("t_s {t} does not increase")));
            }
            if samples.is_empty() && t != 0.0 {
                return Err(bad(format!("the first sample must be at t_s = 0, got {t}")));
            }
            samples.push((t, b));
        }
        if samples.is_empty() {
            return Err(Error::Trace {
                line: 2,
                message: "no samples".into(),
            });
        }
        let n = samples.len();
        let step = if n > 1 {
            samples[n - 1].0 - samples[n - 2].0
        } else {
            1.0
        };
        let end = samples[n - 1].0 + step;
        Ok(Self { samples, end })
    }

    /// Reads a CSV file.
    pub fn load(path: &std::path::Path) -> Result<Self, Error> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text)
    }

    /// A constant trace (tests, fixed links).
    pub fn constant(mbps: f64, duration_s: f64) -> Self {
        Self {
            samples: vec![(0.0, mbps.max(0.0))],
            end: duration_s.max(1e-9),
        }
    }

    /// From samples at 1 s spacing.
    pub fn from_per_second(mbps: &[f64]) -> Self {
        let samples: Vec<(f64, f64)> = mbps
            .iter()
            .enumerate()
            .map(|(i, &b)| (i as f64, b.max(0.0)))
            .collect();
        let samples = if samples.is_empty() {
            vec![(0.0, 0.0)]
        } else {
            samples
        };
        Self {
            end: samples.len() as f64,
            samples,
        }
    }

    /// A built-in trace in the paper's 8–20 Mbps envelope: a seeded, smooth random walk at
    /// one sample per second (for the demo when no trace file is given).
    pub fn envelope(seed: u64, duration_s: u32) -> Self {
        let mut next = uniform(seed ^ 0x9E37_79B9_7F4A_7C15);
        let (mut b, mut v) = (14.0f64, 0.0f64);
        let samples: Vec<f64> = (0..duration_s.max(1))
            .map(|_| {
                v = 0.85 * v + (next() - 0.5) * 1.2;
                b = (b + v).clamp(8.0, 20.0);
                if b <= 8.0 || b >= 20.0 {
                    v = -v * 0.5;
                }
                (b * 1000.0).round() / 1000.0
            })
            .collect();
        Self::from_per_second(&samples)
    }

    /// A built-in trace in the same 8–20 Mbps envelope with abrupt regime changes, like the
    /// shared 20-minute trace's: a level held for about 45 s (exponentially distributed), then a
    /// jump to a fresh uniform level, with a little AR(1) jitter on top. Seeded; for judging
    /// controllers on traces nobody tuned them to.
    pub fn regimes(seed: u64, duration_s: u32) -> Self {
        let mut next = uniform(seed ^ 0xD1B5_4A32_D192_ED03);
        let mut level = 8.0 + 12.0 * next();
        let mut left = -45.0 * (1.0 - next()).ln();
        let mut jitter = 0.0f64;
        let samples: Vec<f64> = (0..duration_s.max(1))
            .map(|_| {
                left -= 1.0;
                if left <= 0.0 {
                    level = 8.0 + 12.0 * next();
                    left = -45.0 * (1.0 - next()).ln();
                }
                jitter = 0.7 * jitter + (next() - 0.5) * 0.8;
                let b = (level + jitter).clamp(8.0, 20.0);
                (b * 1000.0).round() / 1000.0
            })
            .collect();
        Self::from_per_second(&samples)
    }

    /// The samples, `(t_s, mbps)`, each held until the next (the last until [`Trace::duration_s`]).
    pub fn samples(&self) -> &[(f64, f64)] {
        &self.samples
    }

    /// The trace as the CSV [`Trace::load`] reads (its end is the last sample plus one second
    /// when it was longer than that: a CSV has no end of its own).
    pub fn to_csv(&self) -> String {
        let mut out = String::from("t_s,bandwidth_mbps\n");
        for (t, mbps) in &self.samples {
            out.push_str(&format!("{t},{mbps}\n"));
        }
        out
    }

    /// The first `seconds` of the trace (all of it when it is shorter).
    pub fn truncated(&self, seconds: f64) -> Self {
        if !(seconds.is_finite() && seconds > 0.0 && seconds < self.end) {
            return self.clone();
        }
        let samples: Vec<(f64, f64)> = self
            .samples
            .iter()
            .copied()
            .filter(|&(t, _)| t < seconds)
            .collect();
        Self {
            samples,
            end: seconds,
        }
    }

    /// How long the trace lasts: the last sample is held for one sample period.
    pub fn duration_s(&self) -> f64 {
        self.end
    }

    /// Bandwidth at `t` (held from the sample at or before `t`; the last one past the end).
    pub fn at(&self, t: f64) -> f64 {
        let i = self.samples.partition_point(|&(st, _)| st <= t);
        self.samples[i.saturating_sub(1)].1
    }

    /// Index of the segment holding `t` and where that segment ends.
    pub(crate) fn segment(&self, t: f64) -> (f64, f64) {
        let i = self
            .samples
            .partition_point(|&(st, _)| st <= t)
            .saturating_sub(1);
        let end = self.samples.get(i + 1).map_or(f64::INFINITY, |s| s.0);
        (self.samples[i].1, end)
    }
}
/// Uniform draws in [0, 1) from splitmix64: deterministic on every platform.
fn uniform(mut state: u64) -> impl FnMut() -> f64 {
    move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_truncated_trace_keeps_its_first_seconds() {
        let t = Trace::from_per_second(&[8.0, 12.0, 16.0, 20.0]);
        let head = t.truncated(2.5);
        assert_eq!(head.duration_s(), 2.5);
        assert_eq!(head.at(2.2), 16.0);
        assert_eq!(head.at(1.0), 12.0);
        // Longer than the trace, or nonsense: the whole trace.
        assert_eq!(t.truncated(10.0), t);
        assert_eq!(t.truncated(f64::NAN), t);
    }
}
