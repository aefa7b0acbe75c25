//! Tensor and mask payloads: features as per-row 8-bit codes (or f16) zstd-compressed, masks
//! run-length encoded.

use serde::{Deserialize, Serialize};

use crate::Error;

/// Elements of `shape`, or an error past [`crate::MAX_TENSOR_ELEMENTS`] (checked as it multiplies,
/// so a hostile shape cannot overflow).
fn elements(shape: &[u32]) -> Result<usize, Error> {
    let mut n: usize = 1;
    for &d in shape {
        n = n
            .checked_mul(d as usize)
            .filter(|&n| n <= crate::MAX_TENSOR_ELEMENTS)
            .ok_or(Error::TooLarge {
                what: "tensor",
                limit: crate::MAX_TENSOR_ELEMENTS,
            })?;
    }
    Ok(n)
}

/// A small f32 tensor sent as little-endian f16, zstd-compressed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct F16Tensor {
    /// Dimensions.
    pub shape: Vec<u32>,
    /// zstd frame of `2 * prod(shape)` bytes.
    pub zstd: Vec<u8>,
}

impl F16Tensor {
    /// Encodes `values` of `shape` (lengths must agree).
    pub fn encode(shape: &[usize], values: &[f32]) -> Result<Self, Error> {
        let n: usize = shape.iter().product();
        if n != values.len() {
            return Err(Error::Shape(format!(
                "{} values for shape {shape:?}",
                values.len()
            )));
        }
        let mut raw = Vec::with_capacity(2 * n);
        for v in values {
            raw.extend_from_slice(&half::f16::from_f32(*v).to_le_bytes());
        }
        let zstd = zstd::bulk::compress(&raw, 3).map_err(|e| Error::Compression(e.to_string()))?;
        Ok(Self {
            shape: shape.iter().map(|&d| d as u32).collect(),
            zstd,
        })
    }

    /// Elements the shape implies, or an error if it overflows the cap.
    pub fn len(&self) -> Result<usize, Error> {
        elements(&self.shape)
    }

    /// Whether the tensor has no elements.
    pub fn is_empty(&self) -> bool {
        self.len().map(|n| n == 0).unwrap_or(true)
    }

    /// Decodes to f32, with the decompressed size bounded by the shape.
    pub fn decode(&self) -> Result<Vec<f32>, Error> {
        let n = self.len()?;
        let raw = crate::codec::decompress_exact(&self.zstd, 2 * n)?;
        Ok(raw
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect())
    }
}

/// A small f32 tensor sent as one byte per value: each row (the last dimension) is quantized to
/// 256 levels between its own minimum and maximum, and the codes are zstd-compressed. Half the
/// bytes of [`F16Tensor`]; the error is at most half a step, `(max - min) / 510`, of the row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Q8Rows {
    /// Dimensions (at least one); rows are everything but the last.
    pub shape: Vec<u32>,
    /// Per row: the value of code 0.
    pub offsets: Vec<f32>,
    /// Per row: the step between codes (0 for a constant row).
    pub steps: Vec<f32>,
    /// zstd frame of `prod(shape)` codes, row-major.
    pub codes_zstd: Vec<u8>,
}

impl Q8Rows {
    /// Encodes `values` of `shape` (lengths must agree; no NaN or infinity).
    pub fn encode(shape: &[usize], values: &[f32]) -> Result<Self, Error> {
        let n: usize = shape.iter().product();
        let cols = *shape
            .last()
            .ok_or_else(|| Error::Shape("a tensor needs at least one dimension".into()))?;
        if n != values.len() {
            return Err(Error::Shape(format!(
                "{} values for shape {shape:?}",
                values.len()
            )));
        }
        if let Some(v) = values.iter().find(|v| !v.is_finite()) {
            return Err(Error::Content(format!("feature value {v} is not finite")));
        }
        let (mut offsets, mut steps, mut codes) = (Vec::new(), Vec::new(), Vec::with_capacity(n));
        if cols > 0 {
            for row in values.chunks_exact(cols) {
                let (lo, hi) = row
                    .iter()
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                        (lo.min(v), hi.max(v))
                    });
                let step = (hi - lo) / 255.0;
                offsets.push(lo);
                steps.push(step);
                codes.extend(row.iter().map(|&v| {
                    if step > 0.0 {
                        ((v - lo) / step).round().clamp(0.0, 255.0) as u8
                    } else {
                        0
                    }
                }));
            }
        }
        let codes_zstd =
            zstd::bulk::compress(&codes, 3).map_err(|e| Error::Compression(e.to_string()))?;
        Ok(Self {
            shape: shape.iter().map(|&d| d as u32).collect(),
            offsets,
            steps,
            codes_zstd,
        })
    }

    /// Elements the shape implies, or an error if it overflows the cap.
    pub fn len(&self) -> Result<usize, Error> {
        elements(&self.shape)
    }

    /// Whether the tensor has no elements.
    pub fn is_empty(&self) -> bool {
        self.len().map(|n| n == 0).unwrap_or(true)
    }

    /// Rows the shape implies.
    fn rows(&self) -> Result<usize, Error> {
        let n = self.len()?;
        let cols = *self
            .shape
            .last()
            .ok_or_else(|| Error::Shape("a tensor needs at least one dimension".into()))?
            as usize;
        Ok(n.checked_div(cols).unwrap_or(0))
    }

    /// Checks the shape and the per-row parameters without decompressing.
    pub fn check(&self) -> Result<(), Error> {
        let rows = self.rows()?;
        if self.offsets.len() != rows || self.steps.len() != rows {
            return Err(Error::Shape(format!(
                "{} offsets and {} steps for {rows} rows",
                self.offsets.len(),
                self.steps.len()
            )));
        }
        if let Some(v) = self
            .offsets
            .iter()
            .chain(&self.steps)
            .find(|v| !v.is_finite())
        {
            return Err(Error::Content(format!(
                "quantization parameter {v} is not finite"
            )));
        }
        if let Some(s) = self.steps.iter().find(|s| **s < 0.0) {
            return Err(Error::Content(format!("negative quantization step {s}")));
        }
        // Finite parameters can still overflow at the top code: refuse a row that would.
        if let Some((o, s)) = self
            .offsets
            .iter()
            .zip(&self.steps)
            .find(|(o, s)| !(**o + 255.0 * **s).is_finite())
        {
            return Err(Error::Content(format!(
                "quantization offset {o} and step {s} overflow at code 255"
            )));
        }
        Ok(())
    }

    /// Decodes to f32, with the decompressed size bounded by the shape.
    pub fn decode(&self) -> Result<Vec<f32>, Error> {
        self.check()?;
        let n = self.len()?;
        let codes = crate::codec::decompress_exact(&self.codes_zstd, n)?;
        let cols = self.shape.last().copied().unwrap_or(0) as usize;
        if cols == 0 {
            return Ok(vec![]);
        }
        Ok(codes
            .chunks_exact(cols)
            .zip(self.offsets.iter().zip(&self.steps))
            .flat_map(|(row, (&lo, &step))| row.iter().map(move |&q| lo + q as f32 * step))
            .collect())
    }
}

/// A 0/1 mask as alternating run lengths, starting with a run of zeros (possibly empty).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MaskRle {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Run lengths, row-major; they sum to `width * height`.
    pub runs: Vec<u32>,
}

impl MaskRle {
    /// Encodes a row-major mask (non-zero is foreground).
    pub fn encode(width: u32, height: u32, mask: &[u8]) -> Result<Self, Error> {
        if mask.len() != width as usize * height as usize {
            return Err(Error::Shape(format!(
                "{} pixels for a {width}x{height} mask",
                mask.len()
            )));
        }
        let mut runs = Vec::new();
        let mut current = false;
        let mut run = 0u32;
        for &m in mask {
            if (m != 0) != current {
                runs.push(run);
                run = 0;
                current = !current;
            }
            run += 1;
        }
        runs.push(run);
        Ok(Self {
            width,
            height,
            runs,
        })
    }

    /// Decodes, checking that the runs cover the mask exactly.
    pub fn decode(&self) -> Result<Vec<u8>, Error> {
        let n = self.width as usize * self.height as usize;
        if n > crate::MAX_TENSOR_ELEMENTS {
            return Err(Error::TooLarge {
                what: "mask",
                limit: crate::MAX_TENSOR_ELEMENTS,
            });
        }
        let total: u64 = self.runs.iter().map(|&r| r as u64).sum();
        if total != n as u64 {
            return Err(Error::Shape(format!(
                "mask runs cover {total} pixels, expected {n}"
            )));
        }
        let mut out = Vec::with_capacity(n);
        for (i, &r) in self.runs.iter().enumerate() {
            out.extend(std::iter::repeat_n((i % 2) as u8, r as usize));
        }
        Ok(out)
    }
}
