//! The Insight latent's entropy coder: the model's raw `QP` layout in, fewer bytes out, and back,
//! bit for bit.
//!
//! The raw layout (`avery_model::QuantizedLatent::to_bytes`) is `"QP"`, c, H, W (u16 LE each),
//! scales (f32 LE x c), zero points (u8 x c), then the `c * H * W` codes position-major. Coded
//! (`"QR"`): c, H, W, the alphabet `A` (u16: every code and zero point is below it), one byte that
//! says whether every channel shares one scale (then one f32, else c), the CRC-32 of the raw bytes
//! (u32; a range coder turns any bytes into some codes, so damage is caught here rather than as a
//! wrong mask), the zero points, then the codes range-coded (`constriction`, 32-bit words LE).
//!
//! Each code is predicted from its channel's left, upper and upper-left neighbours (LOCO-I's
//! median predictor; outside the plane a neighbour is the channel's zero point), and the residual
//! modulo `A` is coded under an adaptive count model chosen by the neighbourhood's activity
//! (five buckets shared by every channel). Nothing is shipped with the model: both sides learn the
//! counts as the frame goes. On avery-tiny's tiers this takes 15-20% fewer bytes than zstd at
//! level 12 (`cargo run --release -p avery-probes --bin latent_entropy_probe`).

use std::borrow::Borrow;
use std::num::NonZeroU32;

use constriction::stream::model::{DecoderModel, EncoderModel, EntropyModel};
use constriction::stream::queue::{DefaultRangeDecoder, DefaultRangeEncoder};
use constriction::stream::{Decode, Encode};

use crate::Error;

const RAW_MAGIC: [u8; 2] = *b"QP";
const CODED_MAGIC: [u8; 2] = *b"QR";
/// Fixed-point bits of every probability the range coder sees.
const PRECISION: usize = 24;
/// Counts are halved once a context's total passes this, so the model keeps adapting and every
/// count stays far below `2^PRECISION` (each symbol's probability is at least `2^(24-16)` units).
const MAX_TOTAL: u32 = 1 << 16;
/// What one occurrence adds to a count that starts at 1: the learnt counts outweigh the flat start
/// after a few symbols (the probe's best start, 0.2 pseudo-counts per symbol).
const INCREMENT: u32 = 5;
const BUCKETS: usize = 5;

/// The raw layout's geometry and quantization parameters.
struct Header {
    channels: usize,
    height: usize,
    width: usize,
    scales: Vec<[u8; 4]>,
    zero_points: Vec<u8>,
}

impl Header {
    fn raw_len(&self) -> usize {
        8 + 5 * self.channels + self.channels * self.height * self.width
    }
}

fn u16_at(bytes: &[u8], at: usize) -> usize {
    u16::from_le_bytes([bytes[at], bytes[at + 1]]) as usize
}

fn shape(c: usize, h: usize, w: usize, limit: usize) -> Result<(), Error> {
    if c == 0 || h == 0 || w == 0 {
        return Err(Error::Shape(format!("latent of shape {c}x{h}x{w}")));
    }
    if 8 + 5 * c + c * h * w > limit {
        return Err(Error::TooLarge {
            what: "latent",
            limit,
        });
    }
    Ok(())
}

/// Codes the raw `QP` bytes.
pub(crate) fn encode(raw: &[u8]) -> Result<Vec<u8>, Error> {
    let bad = |m: String| Error::Shape(format!("raw latent: {m}"));
    if raw.len() > crate::MAX_LATENT_BYTES {
        return Err(Error::TooLarge {
            what: "latent",
            limit: crate::MAX_LATENT_BYTES,
        });
    }
    if raw.len() < 8 || raw[..2] != RAW_MAGIC {
        return Err(bad("missing QP header".into()));
    }
    let (c, h, w) = (u16_at(raw, 2), u16_at(raw, 4), u16_at(raw, 6));
    shape(c, h, w, crate::MAX_LATENT_BYTES)?;
    let header = Header {
        channels: c,
        height: h,
        width: w,
        scales: raw
            .get(8..8 + 4 * c)
            .unwrap_or_default()
            .chunks_exact(4)
            .map(|s| [s[0], s[1], s[2], s[3]])
            .collect(),
        zero_points: raw.get(8 + 4 * c..8 + 5 * c).unwrap_or_default().to_vec(),
    };
    if raw.len() != header.raw_len() {
        return Err(bad(format!(
            "{} bytes for shape {c}x{h}x{w}, expected {}",
            raw.len(),
            header.raw_len()
        )));
    }
    let codes = &raw[8 + 5 * c..];
    let alphabet = codes
        .iter()
        .chain(&header.zero_points)
        .map(|&v| v as usize)
        .max()
        .unwrap_or(0)
        + 1;
    let shared = header.scales.windows(2).all(|p| p[0] == p[1]);

    let mut out = Vec::with_capacity(16 + 5 * c + codes.len() / 2);
    out.extend_from_slice(&CODED_MAGIC);
    for d in [c, h, w, alphabet] {
        out.extend_from_slice(&(d as u16).to_le_bytes());
    }
    out.push(shared as u8);
    out.extend_from_slice(&crc32fast::hash(raw).to_le_bytes());
    for s in if shared {
        &header.scales[..1]
    } else {
        &header.scales[..]
    } {
        out.extend_from_slice(s);
    }
    out.extend_from_slice(&header.zero_points);

    let mut coder = DefaultRangeEncoder::new();
    let mut models = Models::new(alphabet);
    for ch in 0..c {
        let zp = header.zero_points[ch] as i32;
        let at = |i: usize| codes[i * c + ch] as i32;
        for_each_prediction(h, w, zp, at, |p, bucket, predicted| -> Result<(), Error> {
            let symbol = (at(p) - predicted).rem_euclid(alphabet as i32) as usize;
            coder
                .encode_symbol(symbol, &models.0[bucket])
                .map_err(|e| Error::Compression(e.to_string()))?;
            models.0[bucket].learn(symbol);
            Ok(())
        })?;
    }
    let words = coder
        .into_compressed()
        .map_err(|e| Error::Compression(format!("{e:?}")))?;
    out.extend(words.iter().flat_map(|w| w.to_le_bytes()));
    Ok(out)
}

/// The raw `QP` bytes of a coded latent, refused before any work if they would pass `limit`.
pub(crate) fn decode(coded: &[u8], limit: usize) -> Result<Vec<u8>, Error> {
    let bad = |m: String| Error::Compression(format!("coded latent: {m}"));
    if coded.len() < 15 || coded[..2] != CODED_MAGIC {
        return Err(bad("missing QR header".into()));
    }
    let (c, h, w, alphabet) = (
        u16_at(coded, 2),
        u16_at(coded, 4),
        u16_at(coded, 6),
        u16_at(coded, 8),
    );
    shape(c, h, w, limit)?;
    if !(1..=256).contains(&alphabet) {
        return Err(bad(format!("alphabet of {alphabet} codes (1 to 256)")));
    }
    let shared = match coded[10] {
        0 => false,
        1 => true,
        other => return Err(bad(format!("scale flag {other}"))),
    };
    let checksum = u32::from_le_bytes([coded[11], coded[12], coded[13], coded[14]]);
    let scale_count = if shared { 1 } else { c };
    let body = 15 + 4 * scale_count + c;
    if coded.len() < body || !(coded.len() - body).is_multiple_of(4) {
        return Err(bad(format!(
            "{} bytes after a {c}-channel header",
            coded.len()
        )));
    }
    let scales: Vec<&[u8]> = coded[15..15 + 4 * scale_count].chunks_exact(4).collect();
    let zero_points = &coded[15 + 4 * scale_count..body];
    if let Some(z) = zero_points.iter().find(|&&z| z as usize >= alphabet) {
        return Err(bad(format!(
            "zero point {z} outside an alphabet of {alphabet}"
        )));
    }
    let words: Vec<u32> = coded[body..]
        .chunks_exact(4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();

    let mut raw = Vec::with_capacity(8 + 5 * c + c * h * w);
    raw.extend_from_slice(&RAW_MAGIC);
    for d in [c, h, w] {
        raw.extend_from_slice(&(d as u16).to_le_bytes());
    }
    for ch in 0..c {
        raw.extend_from_slice(scales[if shared { 0 } else { ch }]);
    }
    raw.extend_from_slice(zero_points);
    let start = raw.len();
    raw.resize(start + c * h * w, 0);

    let mut coder =
        DefaultRangeDecoder::from_compressed(words).map_err(|e| bad(format!("{e:?}")))?;
    let mut models = Models::new(alphabet);
    for (ch, &zp) in zero_points.iter().enumerate() {
        decode_channel(
            h,
            w,
            zp as i32,
            &mut raw[start..],
            c,
            ch,
            alphabet,
            |bucket| {
                let symbol = coder
                    .decode_symbol(&models.0[bucket])
                    .map_err(|e| bad(format!("{e:?}")))?;
                models.0[bucket].learn(symbol);
                Ok(symbol)
            },
        )?;
    }
    if !coder.maybe_exhausted() {
        return Err(bad("bytes left over after every code".into()));
    }
    if crc32fast::hash(&raw) != checksum {
        return Err(bad("checksum mismatch: the bytes were damaged".into()));
    }
    Ok(raw)
}

/// Calls `code(p, bucket, predicted)` for each position `p` of one channel in raster order.
fn for_each_prediction<E>(
    h: usize,
    w: usize,
    zp: i32,
    at: impl Fn(usize) -> i32,
    mut code: impl FnMut(usize, usize, i32) -> Result<(), E>,
) -> Result<(), E> {
    for y in 0..h {
        for x in 0..w {
            let near = |dy: usize, dx: isize| -> i32 {
                let nx = x as isize + dx;
                if y < dy || nx < 0 || nx >= w as isize {
                    zp
                } else {
                    at((y - dy) * w + nx as usize)
                }
            };
            let (bucket, predicted) = predict(near(0, -1), near(1, 0), near(1, -1), near(1, 1));
            code(y * w + x, bucket, predicted)?;
        }
    }
    Ok(())
}

/// The decoder's walk, in [`for_each_prediction`]'s order: each code is written as soon as
/// `decode(bucket)` gives its residual, so the predictions after it read it.
#[allow(clippy::too_many_arguments)]
fn decode_channel(
    h: usize,
    w: usize,
    zp: i32,
    codes: &mut [u8],
    c: usize,
    ch: usize,
    alphabet: usize,
    mut decode: impl FnMut(usize) -> Result<usize, Error>,
) -> Result<(), Error> {
    for y in 0..h {
        for x in 0..w {
            let near = |codes: &[u8], dy: usize, dx: isize| -> i32 {
                let nx = x as isize + dx;
                if y < dy || nx < 0 || nx >= w as isize {
                    zp
                } else {
                    codes[((y - dy) * w + nx as usize) * c + ch] as i32
                }
            };
            let (bucket, predicted) = predict(
                near(codes, 0, -1),
                near(codes, 1, 0),
                near(codes, 1, -1),
                near(codes, 1, 1),
            );
            let residual = decode(bucket)? as i32;
            codes[(y * w + x) * c + ch] = (predicted + residual).rem_euclid(alphabet as i32) as u8;
        }
    }
    Ok(())
}

/// LOCO-I's median predictor from left `a`, above `b`, upper-left `d`, and the activity bucket
/// from those and upper-right `e`.
fn predict(a: i32, b: i32, d: i32, e: i32) -> (usize, i32) {
    let predicted = if d >= a.max(b) {
        a.min(b)
    } else if d <= a.min(b) {
        a.max(b)
    } else {
        a + b - d
    };
    let activity = (a - d).abs() + (b - d).abs() + (b - e).abs();
    let bucket = match activity {
        0 => 0,
        1..=2 => 1,
        3..=5 => 2,
        6..=10 => 3,
        _ => 4,
    };
    (bucket, predicted)
}

/// One adaptive model per activity bucket.
struct Models([Adaptive; BUCKETS]);

impl Models {
    fn new(alphabet: usize) -> Self {
        Self(std::array::from_fn(|_| Adaptive::new(alphabet)))
    }
}

/// Counts of each residual, with their running cumulative sums (so a symbol's interval is two
/// reads and the decoder's search a binary search).
struct Adaptive {
    counts: Vec<u32>,
    /// `cumulative[s]` = sum of `counts[..s]`; `alphabet + 1` entries.
    cumulative: Vec<u32>,
}

impl Adaptive {
    fn new(alphabet: usize) -> Self {
        let counts = vec![1; alphabet];
        let cumulative = (0..=alphabet as u32).collect();
        Self { counts, cumulative }
    }

    fn total(&self) -> u32 {
        self.cumulative[self.counts.len()]
    }

    fn learn(&mut self, symbol: usize) {
        self.counts[symbol] += INCREMENT;
        for c in &mut self.cumulative[symbol + 1..] {
            *c += INCREMENT;
        }
        if self.total() > MAX_TOTAL {
            let mut sum = 0;
            for (count, cum) in self.counts.iter_mut().zip(&mut self.cumulative) {
                *cum = sum;
                *count = count.div_ceil(2);
                sum += *count;
            }
            let n = self.counts.len();
            self.cumulative[n] = sum;
        }
    }

    /// `cumulative[s]` scaled to `2^PRECISION`: monotone, 0 at 0 and `2^PRECISION` at the end, and
    /// strictly increasing since every count is at least 1 and the total at most `MAX_TOTAL`.
    fn scaled(&self, s: usize) -> u32 {
        ((self.cumulative[s] as u64) << PRECISION).div_euclid(self.total() as u64) as u32
    }
}

impl EntropyModel<PRECISION> for Adaptive {
    type Symbol = usize;
    type Probability = u32;
}

impl EncoderModel<PRECISION> for Adaptive {
    fn left_cumulative_and_probability(
        &self,
        symbol: impl Borrow<usize>,
    ) -> Option<(u32, NonZeroU32)> {
        let s = *symbol.borrow();
        if s >= self.counts.len() {
            return None;
        }
        let left = self.scaled(s);
        NonZeroU32::new(self.scaled(s + 1) - left).map(|p| (left, p))
    }
}

impl DecoderModel<PRECISION> for Adaptive {
    fn quantile_function(&self, quantile: u32) -> (usize, u32, NonZeroU32) {
        // The last symbol whose scaled left edge is at most `quantile`.
        let n = self.counts.len();
        let (mut lo, mut hi) = (0, n);
        while hi - lo > 1 {
            let mid = (lo + hi) / 2;
            if self.scaled(mid) <= quantile {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let left = self.scaled(lo);
        let p = NonZeroU32::new(self.scaled(lo + 1) - left).unwrap_or(NonZeroU32::MIN);
        (lo, left, p)
    }
}
