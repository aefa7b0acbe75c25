//! Scores exactly as LISA computes them.
//!
//! Per sample, over pixels not labelled ignore: `I = |pred ∧ target|`, `U = |pred ∨ target|`,
//! `IoU = I / (U + 1e-5)`, plus 1 when `U = 0` (an empty prediction of an empty target is
//! perfect). gIoU is the mean per-sample IoU; cIoU is `ΣI / (ΣU + 1e-10)` over the split; the
//! paper's "Average IoU" is the mean of the two.

use serde::{Deserialize, Serialize};

/// Why a sample could not be scored.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("mask sizes differ: prediction {prediction}, target {target}, ignore {ignore}")]
pub struct SizeMismatch {
    /// Pixels of the prediction.
    pub prediction: usize,
    /// Pixels of the target.
    pub target: usize,
    /// Pixels of the ignore mask.
    pub ignore: usize,
}

/// Intersection and union of one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Overlap {
    /// Foreground pixels in both.
    pub intersection: u64,
    /// Foreground pixels in either.
    pub union: u64,
}

impl Overlap {
    /// Counts over 0/1 masks (any non-zero is foreground); `ignore` pixels are skipped.
    pub fn of(
        prediction: &[u8],
        target: &[u8],
        ignore: Option<&[u8]>,
    ) -> Result<Self, SizeMismatch> {
        let n = prediction.len();
        if target.len() != n || ignore.is_some_and(|i| i.len() != n) {
            return Err(SizeMismatch {
                prediction: n,
                target: target.len(),
                ignore: ignore.map_or(n, <[u8]>::len),
            });
        }
        let (mut intersection, mut union) = (0u64, 0u64);
        for i in 0..n {
            if ignore.is_some_and(|m| m[i] != 0) {
                continue;
            }
            let (p, t) = (prediction[i] != 0, target[i] != 0);
            intersection += (p && t) as u64;
            union += (p || t) as u64;
        }
        Ok(Self {
            intersection,
            union,
        })
    }

    /// LISA's per-sample IoU.
    pub fn iou(&self) -> f64 {
        let iou = self.intersection as f64 / (self.union as f64 + 1e-5);
        if self.union == 0 {
            iou + 1.0
        } else {
            iou
        }
    }
}

/// Accumulates gIoU and cIoU over a split.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SegmentationMeter {
    iou_sum: f64,
    intersection: u64,
    union: u64,
    samples: u64,
}

impl SegmentationMeter {
    /// An empty meter.
    pub fn new() -> Self {
        Self::default()
    }

    /// Scores one sample and returns its IoU.
    pub fn push(
        &mut self,
        prediction: &[u8],
        target: &[u8],
        ignore: Option<&[u8]>,
    ) -> Result<f64, SizeMismatch> {
        let o = Overlap::of(prediction, target, ignore)?;
        Ok(self.push_overlap(o))
    }

    /// Adds an already counted sample.
    pub fn push_overlap(&mut self, o: Overlap) -> f64 {
        let iou = o.iou();
        self.iou_sum += iou;
        self.intersection += o.intersection;
        self.union += o.union;
        self.samples += 1;
        iou
    }

    /// Samples scored.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Mean per-sample IoU (0 before any sample).
    pub fn giou(&self) -> f64 {
        if self.samples == 0 {
            0.0
        } else {
            self.iou_sum / self.samples as f64
        }
    }

    /// Cumulative intersection over cumulative union.
    pub fn ciou(&self) -> f64 {
        self.intersection as f64 / (self.union as f64 + 1e-10)
    }

    /// The paper's accuracy figure: mean of gIoU and cIoU.
    pub fn average_iou(&self) -> f64 {
        (self.giou() + self.ciou()) / 2.0
    }
}

/// Exact-match accuracy of Context answers on their key facts
/// ([`flood_synth::ContextAnswer::key_matches`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AnswerMeter {
    correct: u64,
    total: u64,
}

impl AnswerMeter {
    /// An empty meter.
    pub fn new() -> Self {
        Self::default()
    }

    /// Scores one answer against the truth; returns whether it was right.
    pub fn push(
        &mut self,
        predicted: &flood_synth::ContextAnswer,
        truth: &flood_synth::ContextAnswer,
    ) -> bool {
        let ok = truth.key_matches(predicted);
        self.correct += ok as u64;
        self.total += 1;
        ok
    }

    /// Questions scored.
    pub fn total(&self) -> u64 {
        self.total
    }

    /// Fraction right (0 before any answer).
    pub fn accuracy(&self) -> f64 {
        if self.total == 0 {
            0.0
        } else {
            self.correct as f64 / self.total as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn hand_computed_split() {
        // Sample 1: 4 pixels, pred {0,1}, target {1,2}: I = 1, U = 3.
        // Sample 2: empty prediction of an empty target: I = 0, U = 0 -> IoU 1.
        // Sample 3: pred {0}, target {0, 1}, pixel 1 ignored: I = 1, U = 1.
        let mut m = SegmentationMeter::new();
        let s1 = m.push(&[1, 1, 0, 0], &[0, 1, 1, 0], None).unwrap();
        let s2 = m.push(&[0, 0], &[0, 0], None).unwrap();
        let s3 = m.push(&[1, 0, 0], &[1, 1, 0], Some(&[0, 1, 0])).unwrap();
        assert!(close(s1, 1.0 / (3.0 + 1e-5)));
        assert!(close(s2, 1.0));
        assert!(close(s3, 1.0 / (1.0 + 1e-5)));
        assert_eq!(m.samples(), 3);
        assert!(close(m.giou(), (s1 + s2 + s3) / 3.0));
        // cIoU = (1 + 0 + 1) / (3 + 0 + 1)
        assert!(close(m.ciou(), 2.0 / (4.0 + 1e-10)));
        assert!(close(m.average_iou(), (m.giou() + m.ciou()) / 2.0));
    }

    #[test]
    fn false_positive_on_empty_target_scores_zero() {
        let o = Overlap::of(&[1, 0], &[0, 0], None).unwrap();
        assert_eq!(
            o,
            Overlap {
                intersection: 0,
                union: 1
            }
        );
        assert!(close(o.iou(), 0.0));
    }

    #[test]
    fn ignored_pixels_count_for_nothing() {
        let a = Overlap::of(&[1, 1, 1], &[1, 0, 0], Some(&[0, 1, 1])).unwrap();
        assert_eq!(
            a,
            Overlap {
                intersection: 1,
                union: 1
            }
        );
    }

    #[test]
    fn size_mismatch_is_an_error() {
        assert!(Overlap::of(&[1, 0], &[1], None).is_err());
        assert!(Overlap::of(&[1, 0], &[1, 0], Some(&[0])).is_err());
    }

    #[test]
    fn empty_meter_is_zero_not_nan() {
        let m = SegmentationMeter::new();
        assert_eq!(m.giou(), 0.0);
        assert_eq!(m.ciou(), 0.0);
        assert_eq!(AnswerMeter::new().accuracy(), 0.0);
    }
}
