//! Could a context-modelling entropy coder beat zstd on a tier's codes? On the shipped weights
//! (val scenes `0..N`), the bytes each scheme's ideal code length gives (an arithmetic coder comes
//! within a few bytes of it), against zstd at level 12 (protocol version 3's coder) on the same
//! codes, and the bytes the protocol's own coder sends (`protocol/src/latent.rs`: the scheme
//! `med/shared+act` at `ALPHA=0.2`). Every model is adaptive (counts start at `ALPHA`, plus
//! `WEIGHT` pseudo-counts shaped as a two-sided geometric of spread scaled by `SPREAD`, learnt as
//! the frame is coded), so nothing is shipped but the scheme; `+prior` starts the counts from the
//! histograms of train scenes `0..N`. Schemes: what is coded (the code, its residual from the left
//! neighbour or from LOCO-I's median predictor), then the contexts (`ch` one model per channel,
//! `shared` one for all, `band` one per quarter of the channels, `act` five activity buckets,
//! `act7` seven, `dist` the prediction's distance from the zero point, `prev` the residual's
//! size at the same position in the channel before, `prev2` that summed with its left and upper
//! neighbours').
//!
//! `ALPHA=0.2 cargo run --release -p avery-probes --bin latent_entropy_probe -- [SCENES]`
use avery_model::{AveryModel, ModelConfig, QuantizedLatent};
use candle_core::Device;
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

static ALPHA: std::sync::LazyLock<f64> = std::sync::LazyLock::new(|| {
    std::env::var("ALPHA")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.5)
});
const SCHEMES: [&str; 11] = [
    "code/ch",
    "left/ch",
    "med/ch",
    "med/ch+act",
    "med/shared+act",
    "med/band+act",
    "med/shared+act7",
    "med/shared+act+dist",
    "med/shared+act7+dist",
    "med/shared+act+prev",
    "med/shared+act+prev2",
];

fn main() -> anyhow::Result<()> {
    let scenes: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(100);
    let cfg = ModelConfig::avery_tiny();
    let model = AveryModel::load(
        &cfg,
        &["model/weights/avery-tiny.safetensors".into()],
        &Device::Cpu,
    )?;
    let s = cfg.image.img_size as u32;
    println!(
        "tier levels zstd12 protocol codes_only_zstd12 header {}",
        SCHEMES.map(|n| format!("{n} {n}+prior")).join(" ")
    );
    for t in &cfg.tiers {
        let latents = |split: Split, base: u64| -> anyhow::Result<Vec<QuantizedLatent>> {
            (0..scenes)
                .map(|i| {
                    Ok(model.insight_head(
                        &Scene::generate(
                            scene_seed(split, base, i),
                            &SceneConfig {
                                width: s,
                                height: s,
                            },
                        )
                        .image,
                        &t.name,
                    )?)
                })
                .collect()
        };
        let (train, val) = (latents(Split::Train, 1)?, latents(Split::Val, 0)?);
        let levels = t.levels as usize;
        let (mut zstd_total, mut coded_total, mut codes_zstd) = (0usize, 0usize, 0usize);
        // Microseconds to code and to decode one frame: zstd at 12, then the protocol's coder.
        let mut times: [Vec<f64>; 4] = Default::default();
        let time = |f: &mut dyn FnMut() -> anyhow::Result<usize>,
                    into: &mut Vec<f64>|
         -> anyhow::Result<usize> {
            let started = std::time::Instant::now();
            let n = f()?;
            into.push(started.elapsed().as_secs_f64() * 1e6);
            Ok(n)
        };
        for q in &val {
            let raw = q.to_bytes();
            let z = zstd::bulk::compress(&raw, 12)?;
            time(
                &mut || Ok(zstd::bulk::compress(&raw, 12)?.len()),
                &mut times[0],
            )?;
            time(
                &mut || Ok(zstd::bulk::decompress(&z, raw.len())?.len()),
                &mut times[1],
            )?;
            let coded = avery_protocol::InsightPacket::compress_latent(&raw)?;
            time(
                &mut || Ok(avery_protocol::InsightPacket::compress_latent(&raw)?.len()),
                &mut times[2],
            )?;
            let packet = avery_protocol::InsightPacket {
                latent_coded: coded.clone(),
                ..insight_stub()
            };
            time(&mut || Ok(packet.latent_bytes()?.len()), &mut times[3])?;
            zstd_total += z.len();
            coded_total += coded.len();
            codes_zstd += zstd::bulk::compress(&position_major(q), 12)?.len();
        }
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let [a, b, c, d] = &mut times;
        eprintln!(
            "{}: median us to code / decode a frame: zstd-12 {:.0} / {:.0}, protocol {:.0} / {:.0}",
            t.name,
            median(a),
            median(b),
            median(c),
            median(d)
        );
        let header = 8 + 5 * val[0].channels;
        let mut row = vec![];
        for scheme in 0..SCHEMES.len() {
            let mut prior = Model::new(levels);
            for q in &train {
                code_length(q, levels, scheme, &mut prior, true);
            }
            let (mut plain, mut with_prior) = (0f64, 0f64);
            for q in &val {
                plain += code_length(q, levels, scheme, &mut Model::new(levels), true);
                with_prior += code_length(q, levels, scheme, &mut prior.scaled(64.0), true);
            }
            row.push(format!(
                "{:.0} {:.0}",
                plain / 8.0 / val.len() as f64,
                with_prior / 8.0 / val.len() as f64
            ));
        }
        let n = val.len() as f64;
        println!(
            "{} {levels} {:.0} {:.0} {:.0} {header} {}",
            t.name,
            zstd_total as f64 / n,
            coded_total as f64 / n,
            codes_zstd as f64 / n,
            row.join(" ")
        );
    }
    Ok(())
}

fn insight_stub() -> avery_protocol::InsightPacket {
    let features = avery_protocol::ContextFeatures {
        pooled: avery_protocol::Q8Rows::encode(&[1], &[0.0]).expect("one value"),
        tokens: avery_protocol::Q8Rows::encode(&[1, 1], &[0.0]).expect("one value"),
    };
    avery_protocol::InsightPacket {
        uav: "probe".into(),
        frame_id: 0,
        captured_at_ms: 0,
        intent_id: "probe".into(),
        prompt: String::new(),
        tier: String::new(),
        split_block: 1,
        latent_coded: vec![],
        features,
        preview_jpeg: None,
        edge_ms: 0.0,
        packet_id: 0,
        deadline_ms: None,
        position: None,
    }
}

fn position_major(q: &QuantizedLatent) -> Vec<u8> {
    let plane = q.height * q.width;
    (0..plane)
        .flat_map(|p| (0..q.channels).map(move |ch| q.codes[ch * plane + p]))
        .collect()
}

/// Adaptive counts per context.
#[derive(Clone)]
struct Model {
    levels: usize,
    counts: std::collections::HashMap<(usize, usize), Vec<f64>>,
}

impl Model {
    fn new(levels: usize) -> Self {
        Self {
            levels,
            counts: Default::default(),
        }
    }

    /// Bits to code `sym` in `ctx`, then learn it.
    fn code(&mut self, ctx: (usize, usize), sym: usize) -> f64 {
        let levels = self.levels;
        let c = self
            .counts
            .entry(ctx)
            .or_insert_with(|| laplace_start(levels, ctx.1));
        let total: f64 = c.iter().sum();
        let bits = -(c[sym] / total).log2();
        c[sym] += 1.0;
        bits
    }

    /// The same shape with each context's counts rescaled to `weight` pseudo-counts.
    fn scaled(&self, weight: f64) -> Self {
        let counts = self
            .counts
            .iter()
            .map(|(k, v)| {
                let total: f64 = v.iter().sum();
                (
                    *k,
                    v.iter()
                        .map(|x| (x / total * weight).max(*ALPHA / 4.0))
                        .collect(),
                )
            })
            .collect();
        Self {
            levels: self.levels,
            counts,
        }
    }
}

/// Bits to code every code of `q` (channel-major raster order per channel) under `scheme`.
fn code_length(
    q: &QuantizedLatent,
    levels: usize,
    scheme: usize,
    model: &mut Model,
    _learn: bool,
) -> f64 {
    let (h, w) = (q.height, q.width);
    let plane = h * w;
    let mut bits = 0.0;
    // Each position's residual magnitude in the channel before (folded mod levels), 0 before the first.
    let mut previous = vec![0usize; plane];
    for ch in 0..q.channels {
        let mut current = vec![0usize; plane];
        let codes = &q.codes[ch * plane..(ch + 1) * plane];
        let zp = q.zero_points[ch] as i32;
        let at = |y: isize, x: isize| -> i32 {
            if y < 0 || x < 0 || x >= w as isize {
                zp
            } else {
                codes[y as usize * w + x as usize] as i32
            }
        };
        for y in 0..h as isize {
            for x in 0..w as isize {
                let v = at(y, x);
                let (a, b, c) = (at(y, x - 1), at(y - 1, x), at(y - 1, x - 1));
                let med = if c >= a.max(b) {
                    a.min(b)
                } else if c <= a.min(b) {
                    a.max(b)
                } else {
                    a + b - c
                };
                let activity =
                    ((a - c).abs() + (b - c).abs() + (b - at(y - 1, x + 1)).abs()) as usize;
                let act = match activity {
                    0 => 0,
                    1..=2 => 1,
                    3..=5 => 2,
                    6..=10 => 3,
                    _ => 4,
                };
                let act7 = match activity {
                    0 => 0,
                    1 => 1,
                    2 => 2,
                    3..=4 => 3,
                    5..=7 => 4,
                    8..=12 => 5,
                    _ => 6,
                };
                let dist = match (med - zp).abs() {
                    0 => 0,
                    1..=2 => 1,
                    3..=5 => 2,
                    _ => 3,
                };
                let residual = |p: i32| (v - p).rem_euclid(levels as i32) as usize;
                let r = residual(med);
                let p = y as usize * w + x as usize;
                current[p] = r.min(levels - r);
                let prev = previous[p].min(3);
                let prev2 = match previous[p]
                    + if x > 0 { previous[p - 1] } else { 0 }
                    + if y > 0 { previous[p - w] } else { 0 }
                {
                    0 => 0,
                    1..=2 => 1,
                    3..=5 => 2,
                    _ => 3,
                };
                let band = (ch * 4 / q.channels).min(3);
                bits += match scheme {
                    0 => model.code((ch, 0), v as usize),
                    1 => model.code((ch, 0), residual(a)),
                    2 => model.code((ch, 0), residual(med)),
                    3 => model.code((ch, act), residual(med)),
                    4 => model.code((0, act), residual(med)),
                    5 => model.code((band, act), residual(med)),
                    6 => model.code((0, act7), residual(med)),
                    7 => model.code((dist, act), residual(med)),
                    8 => model.code((dist, act7), residual(med)),
                    9 => model.code((prev, act), residual(med)),
                    _ => model.code((prev2, act), residual(med)),
                };
            }
        }
        previous = current;
    }
    bits
}

/// Starting counts: `ALPHA` each, plus `WEIGHT` pseudo-counts shaped as a two-sided geometric
/// around residual 0 whose spread grows with the activity bucket.
fn laplace_start(levels: usize, act: usize) -> Vec<f64> {
    let weight: f64 = std::env::var("WEIGHT")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    let spread = [0.5, 0.9, 1.5, 2.5, 4.5, 6.0, 8.0][act.min(6)]
        * std::env::var("SPREAD")
            .ok()
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(1.0);
    let shape: Vec<f64> = (0..levels)
        .map(|k| {
            let r = if k < levels.div_ceil(2) {
                k as f64
            } else {
                k as f64 - levels as f64
            };
            (-r.abs() / spread).exp()
        })
        .collect();
    let total: f64 = shape.iter().sum();
    shape.iter().map(|x| *ALPHA + weight * x / total).collect()
}
