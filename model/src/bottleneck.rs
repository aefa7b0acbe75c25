//! Learned bottlenecks at the split (BottleFit-style), one per compression ratio, and the 8-bit
//! per-channel quantization of what crosses the link.
//!
//! Drone: `[1, H, W, C]` activation -> encoder -> `[1, c, H, W]`, `c = round(r * C)` -> u8 codes.
//! Server: codes -> dequantize -> decoder -> `[1, H, W, C]` -> rest of the image encoder.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::config::QuantStep;
use crate::conv::{Conv2d, ConvGeometry};
use crate::{Error, Result};

/// Channels a bottleneck of ratio `r` keeps out of `c` (at least one).
pub fn kept_channels(ratio: f64, c: usize) -> usize {
    ((ratio * c as f64).round() as usize).clamp(1, c)
}

/// Tensor-name prefix of the bottleneck for split `k` and ratio `r`, e.g. `bottleneck.k1.r0250`.
pub fn bottleneck_prefix(k: usize, ratio: f64) -> String {
    format!("bottleneck.k{k}.r{:04}", (ratio * 1000.0).round() as u32)
}

/// One encoder/decoder pair.
#[derive(Debug, Clone)]
pub struct Bottleneck {
    ratio: f64,
    levels: u16,
    step: QuantStep,
    channels: usize,
    full_channels: usize,
    enc1: Conv2d,
    enc2: Conv2d,
    dec1: Conv2d,
    dec2: Conv2d,
}

impl Bottleneck {
    /// A bottleneck keeping `round(ratio * c)` of `c` channels, its encoder per position.
    pub fn new(ratio: f64, c: usize, vb: VarBuilder) -> Result<Self> {
        Self::with_encoder_kernel(ratio, c, 1, vb)
    }

    /// Like [`Self::new`], with a `kernel x kernel` first encoder convolution (odd), so each
    /// code can also summarise its neighbours.
    pub fn with_encoder_kernel(
        ratio: f64,
        c: usize,
        kernel: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if kernel.is_multiple_of(2) {
            return Err(Error::Config(format!(
                "bottleneck encoder kernel {kernel} is not odd"
            )));
        }
        let k = kept_channels(ratio, c);
        let same = |kernel| ConvGeometry {
            kernel,
            stride: 1,
            padding: kernel / 2,
        };
        let enc = vb.pp("encoder");
        let dec = vb.pp("decoder");
        Ok(Self {
            ratio,
            levels: 256,
            step: QuantStep::PerChannel,
            channels: k,
            full_channels: c,
            enc1: Conv2d::new(c, c, same(kernel), true, enc.pp("0"))?,
            enc2: Conv2d::new(c, k, same(1), true, enc.pp("2"))?,
            dec1: Conv2d::new(k, c, same(3), true, dec.pp("0"))?,
            dec2: Conv2d::new(c, c, same(1), true, dec.pp("2"))?,
        })
    }

    /// The same bottleneck quantizing to `levels` codes per channel (2..=256).
    pub fn with_levels(mut self, levels: u16) -> Result<Self> {
        check_levels(levels)?;
        self.levels = levels;
        Ok(self)
    }

    /// The same bottleneck spacing its codes by `step`.
    pub fn with_step(mut self, step: QuantStep) -> Self {
        self.step = step;
        self
    }

    /// How the quantizer spaces each channel's codes.
    pub fn step(&self) -> QuantStep {
        self.step
    }

    /// The compression ratio `r`.
    pub fn ratio(&self) -> f64 {
        self.ratio
    }

    /// Quantization levels per channel.
    pub fn levels(&self) -> u16 {
        self.levels
    }

    /// Drone side: the codes of an encoded `[1, c, H, W]` latent at this tier's levels and step.
    pub fn quantize(&self, latent: &Tensor) -> Result<QuantizedLatent> {
        QuantizedLatent::quantize_with(latent, self.levels, self.step)
    }

    /// Training: the quantize-dequantize round trip at this tier's levels and step, straight-through.
    pub fn fake_quantize(&self, latent: &Tensor) -> Result<Tensor> {
        fake_quantize_with(latent, self.levels, self.step)
    }

    /// Channels on the wire, `round(r * C)`.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Drone side, before quantization: `[B, H, W, C]` -> `[B, c, H, W]`.
    pub fn encode(&self, act: &Tensor) -> Result<Tensor> {
        let c = act.dim(3)?;
        if c != self.full_channels {
            return Err(Error::BadShape {
                what: "bottleneck input",
                expected: format!("[B, H, W, {}]", self.full_channels),
                got: format!("{:?}", act.dims()),
            });
        }
        let xs = crate::nn::gelu(&self.enc1.forward_channels_last(act)?)?;
        Ok(self
            .enc2
            .forward_channels_last(&xs)?
            .permute((0, 3, 1, 2))?)
    }

    /// Server side, after dequantization: `[B, c, H, W]` -> `[B, H, W, C]`.
    pub fn decode(&self, latent: &Tensor) -> Result<Tensor> {
        let c = latent.dim(1)?;
        if c != self.channels {
            return Err(Error::BadShape {
                what: "bottleneck latent",
                expected: format!("[B, {}, H, W]", self.channels),
                got: format!("{:?}", latent.dims()),
            });
        }
        let xs = crate::nn::gelu(
            &self
                .dec1
                .forward_channels_last(&latent.permute((0, 2, 3, 1))?)?,
        )?;
        Ok(self.dec2.forward_channels_last(&xs)?)
    }
}

/// Quantization parameters and codes of one `[c, H, W]` latent.
#[derive(Debug, Clone, PartialEq)]
pub struct QuantizedLatent {
    /// Channels `c`.
    pub channels: usize,
    /// Rows `H`.
    pub height: usize,
    /// Columns `W`.
    pub width: usize,
    /// Per-channel step.
    pub scales: Vec<f32>,
    /// Per-channel code of the value 0.
    pub zero_points: Vec<u8>,
    /// `c * H * W` codes, channel-major.
    pub codes: Vec<u8>,
}

/// Bytes of the fixed part of [`QuantizedLatent::to_bytes`]: magic, c, H, W.
pub const HEADER_BYTES: usize = 8;
/// Bytes per channel of quantization parameters: f32 scale and u8 zero point.
pub const PER_CHANNEL_BYTES: usize = 5;
/// The codes position-major: each of the `H * W` positions' `c` codes together, so zstd sees a
/// position's channels side by side (5-8% fewer bytes than channel-major for avery-tiny's tiers,
/// `train/EXPERIMENTS.md`, "Position-major codes").
const MAGIC: [u8; 2] = *b"QP";
/// The channel-major layout protocol version 2 sent, refused by name rather than misread.
const CHANNEL_MAJOR_MAGIC: [u8; 2] = *b"Q8";

impl QuantizedLatent {
    /// Quantizes a `[1, c, H, W]` latent to 256 levels (see [`Self::quantize_levels`]).
    pub fn quantize(latent: &Tensor) -> Result<Self> {
        Self::quantize_levels(latent, 256)
    }

    /// Quantizes a `[1, c, H, W]` latent to `L = levels` codes: per channel,
    /// `scale = (max - min) / (L - 1)`, `zero_point = round(-min / scale)`,
    /// `code = clamp(round(x / scale) + zero_point, 0, L - 1)`. The layout is the same for every
    /// `L`, so the server needs no flag. Rounds before converting, since candle's `to_dtype(U8)`
    /// truncates.
    pub fn quantize_levels(latent: &Tensor, levels: u16) -> Result<Self> {
        Self::quantize_with(latent, levels, QuantStep::PerChannel)
    }

    /// [`Self::quantize_levels`] with each channel's step chosen by `step`: with
    /// [`QuantStep::Shared`] every channel takes the widest channel's `scale` (so the others use
    /// fewer of the `L` codes) and its own zero point. Both fill the same layout: the server
    /// dequantizes either without knowing which.
    pub fn quantize_with(latent: &Tensor, levels: u16, step: QuantStep) -> Result<Self> {
        check_levels(levels)?;
        let top = (levels - 1) as f32;
        let (b, c, h, w) = latent.dims4()?;
        if b != 1 {
            return Err(Error::BadShape {
                what: "latent to quantize",
                expected: "[1, c, H, W]".into(),
                got: format!("{:?}", latent.dims()),
            });
        }
        let values: Vec<f32> = latent.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let plane = h * w;
        let ranges: Vec<(f32, f32)> = values
            .chunks_exact(plane)
            .map(|ch| {
                let (lo, hi) = ch
                    .iter()
                    .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                        (lo.min(v), hi.max(v))
                    });
                (lo.min(0.0), hi.max(0.0)) // 0 is exactly representable
            })
            .collect();
        let widest = ranges.iter().map(|(lo, hi)| hi - lo).fold(0f32, f32::max);
        let mut scales = Vec::with_capacity(c);
        let mut zero_points = Vec::with_capacity(c);
        let mut codes = Vec::with_capacity(c * plane);
        for (ch, &(lo, hi)) in values.chunks_exact(plane).zip(&ranges) {
            let span = match step {
                QuantStep::PerChannel => hi - lo,
                QuantStep::Shared => widest,
            };
            let scale = if span > 0.0 { span / top } else { 1.0 };
            let zp = (-lo / scale).round().clamp(0.0, top);
            scales.push(scale);
            zero_points.push(zp as u8);
            codes.extend(
                ch.iter()
                    .map(|&v| ((v / scale).round() + zp).clamp(0.0, top) as u8),
            );
        }
        Ok(Self {
            channels: c,
            height: h,
            width: w,
            scales,
            zero_points,
            codes,
        })
    }

    /// The `[1, c, H, W]` f32 latent the codes stand for.
    pub fn dequantize(&self, device: &Device) -> Result<Tensor> {
        self.check()?;
        let plane = self.height * self.width;
        let mut values = Vec::with_capacity(self.codes.len());
        for (i, ch) in self.codes.chunks_exact(plane).enumerate() {
            let (s, z) = (self.scales[i], self.zero_points[i] as f32);
            values.extend(ch.iter().map(|&q| (q as f32 - z) * s));
        }
        Ok(Tensor::from_vec(
            values,
            (1, self.channels, self.height, self.width),
            device,
        )?)
    }

    fn check(&self) -> Result<()> {
        let n = self.channels * self.height * self.width;
        if self.codes.len() != n
            || self.scales.len() != self.channels
            || self.zero_points.len() != self.channels
        {
            return Err(Error::Payload(format!(
                "{} codes, {} scales, {} zero points for shape {}x{}x{}",
                self.codes.len(),
                self.scales.len(),
                self.zero_points.len(),
                self.channels,
                self.height,
                self.width
            )));
        }
        if let Some(s) = self.scales.iter().find(|s| !s.is_finite() || **s <= 0.0) {
            return Err(Error::Payload(format!(
                "scale {s} is not a positive finite number"
            )));
        }
        Ok(())
    }

    /// Bytes on the wire: `c * H * W` codes plus `HEADER_BYTES + 5 c` of header.
    pub fn wire_len(&self) -> usize {
        HEADER_BYTES + PER_CHANNEL_BYTES * self.channels + self.codes.len()
    }

    /// Canonical little-endian layout: `"QP"`, c, H, W (u16 each), scales (f32 x c),
    /// zero points (u8 x c), codes position-major (`[H * W][c]`; [`Self::codes`] is channel-major).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.wire_len());
        out.extend_from_slice(&MAGIC);
        for d in [self.channels, self.height, self.width] {
            out.extend_from_slice(&(d as u16).to_le_bytes());
        }
        for s in &self.scales {
            out.extend_from_slice(&s.to_le_bytes());
        }
        out.extend_from_slice(&self.zero_points);
        let plane = self.height * self.width;
        out.extend(
            (0..plane)
                .flat_map(|p| (0..self.channels).map(move |c| c * plane + p))
                .map(|i| self.codes[i]),
        );
        out
    }

    /// Parses [`Self::to_bytes`]; rejects anything malformed, never panics.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let bad = |m: String| Error::Payload(m);
        if bytes.len() >= 2 && bytes[..2] == CHANNEL_MAJOR_MAGIC {
            return Err(bad("a channel-major latent (\"Q8\", protocol version 2): this side reads the position-major layout (\"QP\")".into()));
        }
        if bytes.len() < HEADER_BYTES || bytes[..2] != MAGIC {
            return Err(bad("missing QP header".into()));
        }
        let dim = |i: usize| u16::from_le_bytes([bytes[2 + 2 * i], bytes[3 + 2 * i]]) as usize;
        let (c, h, w) = (dim(0), dim(1), dim(2));
        if c == 0 || h == 0 || w == 0 {
            return Err(bad(format!("empty shape {c}x{h}x{w}")));
        }
        let need = HEADER_BYTES + PER_CHANNEL_BYTES * c + c * h * w;
        if bytes.len() != need {
            return Err(bad(format!(
                "{} bytes for shape {c}x{h}x{w}, expected {need}",
                bytes.len()
            )));
        }
        let mut at = HEADER_BYTES;
        let scales = (0..c)
            .map(|i| {
                f32::from_le_bytes(
                    bytes[at + 4 * i..at + 4 * i + 4]
                        .try_into()
                        .unwrap_or([0; 4]),
                )
            })
            .collect();
        at += 4 * c;
        let zero_points = bytes[at..at + c].to_vec();
        at += c;
        let (plane, sent) = (h * w, &bytes[at..]);
        let codes = (0..c)
            .flat_map(|ch| (0..plane).map(move |p| p * c + ch))
            .map(|i| sent[i])
            .collect();
        let q = Self {
            channels: c,
            height: h,
            width: w,
            scales,
            zero_points,
            codes,
        };
        q.check()?;
        Ok(q)
    }
}

fn check_levels(levels: u16) -> Result<()> {
    if !(2..=256).contains(&levels) {
        return Err(Error::Config(format!(
            "{levels} quantization levels: a one-byte code holds 2 to 256"
        )));
    }
    Ok(())
}

/// Quantize-dequantize with a straight-through gradient: forward is the 8-bit round trip,
/// backward is the identity (for training the bottleneck with the quantizer in the loop).
pub fn fake_quantize(latent: &Tensor) -> Result<Tensor> {
    fake_quantize_levels(latent, 256)
}

/// [`fake_quantize`] at `levels` codes per channel, the forward of
/// [`QuantizedLatent::quantize_levels`].
pub fn fake_quantize_levels(latent: &Tensor, levels: u16) -> Result<Tensor> {
    fake_quantize_with(latent, levels, QuantStep::PerChannel)
}

/// [`fake_quantize`] at `levels` codes and `step`, the forward of [`QuantizedLatent::quantize_with`].
pub fn fake_quantize_with(latent: &Tensor, levels: u16, step: QuantStep) -> Result<Tensor> {
    check_levels(levels)?;
    let top = (levels - 1) as f64;
    let (b, c, _, _) = latent.dims4()?;
    let detached = latent.detach();
    let lo = detached
        .flatten_from(2)?
        .min_keepdim(2)?
        .minimum(0.0)?
        .reshape((b, c, 1, 1))?;
    let hi = detached
        .flatten_from(2)?
        .max_keepdim(2)?
        .maximum(0.0)?
        .reshape((b, c, 1, 1))?;
    let span = (hi - &lo)?;
    let span = match step {
        QuantStep::PerChannel => span,
        QuantStep::Shared => span.max_keepdim(1)?,
    };
    let scale = (span / top)?.maximum(1e-8)?;
    let zp = lo
        .neg()
        .and_then(|l| l.broadcast_div(&scale))?
        .round()?
        .clamp(0.0, top)?;
    let q = detached
        .broadcast_div(&scale)?
        .round()?
        .broadcast_add(&zp)?
        .clamp(0.0, top)?;
    let deq = q.broadcast_sub(&zp)?.broadcast_mul(&scale)?;
    Ok((latent + (deq - &detached)?)?)
}
