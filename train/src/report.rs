//! The paper's static characterization (Section 5.2), measured on our own model: the
//! raw-image-compression baseline at equal bytes, and the edge cost of Context against Insight.

use std::time::Instant;

use avery_model::metrics::SegmentationMeter;
use avery_model::{AveryModel, ContextFeatures, QuantizedLatent};
use candle_core::{DType, IndexOp, Tensor};
use flood_synth::{scene_seed, Scene, SceneConfig, Split};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::SegScores;

/// One row of the equal-bytes comparison.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EqualBytesRow {
    /// Tier whose budget this is.
    pub tier: String,
    /// Its compression ratio.
    pub ratio: f64,
    /// Budget: the tier's mean latent bytes on the wire (the `QP` layout range-coded, as sent).
    pub budget_bytes: f64,
    /// The tier's mean raw `QP` bytes before the range coder.
    pub latent_q8_bytes: f64,
    /// The tier's own masks.
    pub bottleneck: SegScores,
    /// The frame as a JPEG within the budget (of the sides and qualities that fit, the best PSNR;
    /// see [`jpeg_within`]), decoded on the server and run through the whole image encoder, with
    /// the packet's Context features as the tier has them: only the image encoder's input differs
    /// between the two, as in the paper's comparison of split@1 against raw image compression.
    pub raw_jpeg: SegScores,
    /// The same JPEG with the Context features computed from it too (the server has nothing but
    /// the JPEG): also the reasoner sees the degraded frame. Reports before this field compared
    /// against this, which favours the tiers (their packet carries the features besides).
    pub raw_jpeg_own_features: SegScores,
    /// Mean JPEG bytes actually used.
    pub jpeg_bytes_mean: f64,
    /// Mean JPEG quality used.
    pub jpeg_quality_mean: f64,
    /// Mean side of the JPEG (px) before upscaling back.
    pub jpeg_side_mean: f64,
    /// Frames where no JPEG fit the budget, so the baseline had [`jpeg_smallest`]'s, over it.
    pub jpeg_over_budget_frames: usize,
    /// The stronger baseline: a JPEG whose scan alone fits the budget ([`JpegCount::Scan`]), with
    /// the packet's Context features, as [`Self::raw_jpeg`].
    pub raw_jpeg_scan_only: SegScores,
    /// Mean counted bytes (scan + 5) of those JPEGs.
    pub jpeg_scan_bytes_mean: f64,
    /// Mean side (px) of those JPEGs.
    pub jpeg_scan_side_mean: f64,
    /// `bottleneck.avg_iou - raw_jpeg_scan_only.avg_iou`, in points.
    pub margin_scan_only_points: f64,
    /// `bottleneck.avg_iou / raw_jpeg_scan_only.avg_iou - 1`, in percent.
    pub margin_scan_only_percent: f64,
    /// `bottleneck.avg_iou - raw_jpeg.avg_iou`, in points of Average IoU.
    pub margin_points: f64,
    /// `bottleneck.avg_iou / raw_jpeg.avg_iou - 1`, in percent (how the paper states its +11.2%).
    pub margin_percent: f64,
}

/// Sides (px, of the longer edge) the JPEG baseline may downscale the frame to.
const JPEG_SIDES: [u32; 10] = [128, 112, 96, 80, 64, 56, 48, 32, 24, 16];

/// Peak signal-to-noise ratio of `b` against `a` (same size), in dB.
pub fn psnr(a: &RgbImage, b: &RgbImage) -> f64 {
    let n = a.as_raw().len().max(1) as f64;
    let se: f64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum();
    if se == 0.0 {
        return f64::INFINITY;
    }
    10.0 * (255.0f64 * 255.0 / (se / n)).log10()
}

/// Which of a JPEG's bytes count against a budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JpegCount {
    /// The whole file, headers and tables included.
    File,
    /// Only the entropy-coded scan, plus 5 bytes for the side and the quality: the headers and
    /// tables agreed out of band, as JPEG's abbreviated format allows. The stronger baseline at a
    /// few hundred bytes, where a file is mostly headers.
    Scan,
}

/// The bytes of `jpeg` that `count` counts; `None` if it is not a baseline JPEG with one scan.
pub fn jpeg_counted_bytes(jpeg: &[u8], count: JpegCount) -> Option<usize> {
    if count == JpegCount::File {
        return Some(jpeg.len());
    }
    // Markers after SOI: each `FF xx` with a big-endian length, up to SOS (`FF DA`), whose
    // header is followed by the scan and then EOI (`FF D9`).
    let mut at = 2;
    while at + 4 <= jpeg.len() {
        if jpeg[at] != 0xff {
            return None;
        }
        let length = u16::from_be_bytes([jpeg[at + 2], jpeg[at + 3]]) as usize;
        if jpeg[at + 1] == 0xda {
            let scan = jpeg.len().checked_sub(at + 2 + length + 2)?;
            return Some(scan + 5);
        }
        at += 2 + length;
    }
    None
}

/// The raw-image baseline's best JPEG of `frame` within `budget` bytes (as `count` counts them):
/// for every side in [`JPEG_SIDES`] (up to the frame's own) the highest quality that fits, and of
/// those the one whose decoded frame, scaled back to full size, has the highest PSNR (a
/// rate-distortion choice that never looks at the model). Returns the decoded frame at full size,
/// its counted bytes, quality and side; `None` when nothing fits.
pub fn jpeg_within(
    frame: &RgbImage,
    budget: usize,
    count: JpegCount,
) -> Option<(RgbImage, usize, u8, u32)> {
    let mut best: Option<(f64, (RgbImage, usize, u8, u32))> = None;
    for side in jpeg_sides(frame) {
        let small = downscaled(frame, side);
        for quality in JPEG_QUALITIES {
            let out = encode_jpeg(&small, quality)?;
            let bytes = jpeg_counted_bytes(&out, count)?;
            if bytes <= budget {
                let back = decoded_at_full_size(&out, frame)?;
                let score = psnr(frame, &back);
                if best.as_ref().is_none_or(|(b, _)| score > *b) {
                    best = Some((score, (back, bytes, quality, side)));
                }
                break;
            }
        }
    }
    best.map(|(_, b)| b)
}

/// The fewest bytes the baseline's JPEGs come to: the smallest side at the lowest quality. Where
/// no JPEG fits a tier's budget (a JPEG file's headers alone take several hundred bytes), the
/// baseline gets this one, over the budget: the comparison then favours the JPEG.
pub fn jpeg_smallest(frame: &RgbImage, count: JpegCount) -> Option<(RgbImage, usize, u8, u32)> {
    let side = *jpeg_sides(frame).last()?;
    let quality = *JPEG_QUALITIES.last()?;
    let out = encode_jpeg(&downscaled(frame, side), quality)?;
    Some((
        decoded_at_full_size(&out, frame)?,
        jpeg_counted_bytes(&out, count)?,
        quality,
        side,
    ))
}

/// Qualities the baseline tries, best first.
const JPEG_QUALITIES: [u8; 19] = [
    95, 90, 85, 80, 75, 70, 65, 60, 55, 50, 45, 40, 35, 30, 25, 20, 15, 10, 5,
];

fn jpeg_sides(frame: &RgbImage) -> Vec<u32> {
    let full = frame.width().max(frame.height());
    let mut sides: Vec<u32> = JPEG_SIDES
        .iter()
        .map(|&s| s.min(full))
        .filter(|&s| s >= 8)
        .collect();
    sides.dedup();
    sides
}

fn downscaled(frame: &RgbImage, side: u32) -> RgbImage {
    let (w, h) = frame.dimensions();
    let full = w.max(h);
    if side == full {
        frame.clone()
    } else {
        image::imageops::resize(
            frame,
            (side * w / full).max(1),
            (side * h / full).max(1),
            image::imageops::FilterType::Triangle,
        )
    }
}

fn encode_jpeg(small: &RgbImage, quality: u8) -> Option<Vec<u8>> {
    let mut out = Vec::new();
    small
        .write_with_encoder(image::codecs::jpeg::JpegEncoder::new_with_quality(
            &mut out, quality,
        ))
        .ok()?;
    Some(out)
}

/// What the server sees: the JPEG decoded and scaled back to the frame's size.
fn decoded_at_full_size(jpeg: &[u8], frame: &RgbImage) -> Option<RgbImage> {
    let decoded = image::load_from_memory(jpeg).ok()?.to_rgb8();
    Some(image::imageops::resize(
        &decoded,
        frame.width(),
        frame.height(),
        image::imageops::FilterType::Triangle,
    ))
}

/// One frame's features repeated for `n` prompts (a batch of `n`).
pub fn repeat_features(ctx: &ContextFeatures, n: usize) -> candle_core::Result<ContextFeatures> {
    let rep = |t: &Tensor| -> candle_core::Result<Tensor> {
        let mut dims = t.dims().to_vec();
        dims[0] = n;
        t.broadcast_as(dims)?.contiguous()
    };
    Ok(ContextFeatures {
        pooled: rep(&ctx.pooled)?,
        tokens: rep(&ctx.tokens)?,
    })
}

/// Binary masks (`logits > 0`, flattened) of one frame's embedding for each `<SEG>` row.
pub fn frame_masks(
    model: &AveryModel,
    embedding: &Tensor,
    seg: &Tensor,
) -> avery_model::Result<Vec<Vec<u8>>> {
    let n = seg.dim(0)?;
    let mut dims = embedding.dims().to_vec();
    dims[0] = n;
    let (logits, _) = model.mask_logits(&embedding.broadcast_as(dims)?.contiguous()?, seg)?;
    let bin = logits.gt(0.0)?.to_dtype(DType::U8)?;
    (0..n)
        .map(|i| Ok(bin.i(i)?.flatten_all()?.to_vec1::<u8>()?))
        .collect()
}

fn err(e: impl std::fmt::Display) -> avery_model::Error {
    avery_model::Error::Config(e.to_string())
}

/// For every tier: its masks against the raw frame JPEG-compressed to the same bytes as its
/// latent, on val scenes `0..scenes`. Both sides score the same requests with the same prompts.
pub fn equal_bytes_baseline(
    model: &AveryModel,
    scenes: usize,
) -> avery_model::Result<Vec<EqualBytesRow>> {
    let cfg = model.config();
    let s = cfg.image.img_size as u32;
    let k = cfg.split_block;
    struct Acc {
        tier: SegmentationMeter,
        jpeg: SegmentationMeter,
        jpeg_own: SegmentationMeter,
        jpeg_scan: SegmentationMeter,
        scan_bytes: f64,
        scan_side: f64,
        latent_bytes: f64,
        q8_bytes: f64,
        jpeg_bytes: f64,
        quality: f64,
        side: f64,
        over_budget: usize,
        n: f64,
    }
    let mut acc: Vec<Acc> = cfg
        .tiers
        .iter()
        .map(|_| Acc {
            tier: SegmentationMeter::new(),
            jpeg: SegmentationMeter::new(),
            jpeg_own: SegmentationMeter::new(),
            jpeg_scan: SegmentationMeter::new(),
            scan_bytes: 0.0,
            scan_side: 0.0,
            latent_bytes: 0.0,
            q8_bytes: 0.0,
            jpeg_bytes: 0.0,
            quality: 0.0,
            side: 0.0,
            over_budget: 0,
            n: 0.0,
        })
        .collect();
    for index in 0..scenes as u64 {
        let scene = Scene::generate(
            scene_seed(Split::Val, 0, index),
            &SceneConfig {
                width: s,
                height: s,
            },
        );
        let requests = scene.insight_requests();
        if requests.is_empty() {
            continue;
        }
        let prompts: Vec<&str> = requests.iter().map(|r| r.prompt.as_str()).collect();
        // The tiers' features travel in the packet (8-bit codes); the JPEG's are computed on the
        // server from the decoded frame.
        let features = model.context_features(&scene.image)?;
        let act = model
            .image_encoder()
            .head(&model.insight_pixels(&scene.image)?, k)?;
        for (t, a) in cfg.tiers.iter().zip(acc.iter_mut()) {
            let ctx =
                avery_packets::tier_features_as_sent(model, &features, &t.name).map_err(err)?;
            let out = model.reason(&prompts, &repeat_features(&ctx, prompts.len())?)?;
            let bottleneck = model.bottleneck(&t.name)?;
            let latent = bottleneck.quantize(&bottleneck.encode(&act)?)?;
            // The budget is what the protocol sends: the `QP` bytes range-coded (JPEG is
            // entropy-coded too).
            let bytes = avery_protocol::InsightPacket::compress_latent(&latent.to_bytes())
                .map_err(|e| err(e.to_string()))?
                .len();
            a.q8_bytes += latent.wire_len() as f64;
            let embedding = model.insight_tail(&latent, &t.name)?;
            for (r, m) in requests
                .iter()
                .zip(frame_masks(model, &embedding, &out.seg_embedding)?)
            {
                a.tier.push(&m, &r.target, Some(&r.ignore)).map_err(err)?;
            }
            // The raw frame in the same bytes through the whole image encoder, with the packet's
            // Context features (the tier's); then with the features computed from the JPEG too.
            let fitted = jpeg_within(&scene.image, bytes, JpegCount::File).or_else(|| {
                a.over_budget += 1;
                jpeg_smallest(&scene.image, JpegCount::File)
            });
            let (frame, jpeg_bytes, quality, side) =
                fitted.ok_or_else(|| err("the JPEG encoder failed on the frame"))?;
            let jact = model
                .image_encoder()
                .head(&model.insight_pixels(&frame)?, k)?;
            let jemb = model.image_encoder().tail(&jact, k)?;
            for (r, m) in requests
                .iter()
                .zip(frame_masks(model, &jemb, &out.seg_embedding)?)
            {
                a.jpeg.push(&m, &r.target, Some(&r.ignore)).map_err(err)?;
            }
            let jctx = model.context_features(&frame)?;
            let jout = model.reason(&prompts, &repeat_features(&jctx, prompts.len())?)?;
            for (r, m) in requests
                .iter()
                .zip(frame_masks(model, &jemb, &jout.seg_embedding)?)
            {
                a.jpeg_own
                    .push(&m, &r.target, Some(&r.ignore))
                    .map_err(err)?;
            }
            // The stronger baseline: only the JPEG's scan counts against the budget.
            let fitted = jpeg_within(&scene.image, bytes, JpegCount::Scan)
                .or_else(|| jpeg_smallest(&scene.image, JpegCount::Scan));
            let (frame, scan_bytes, _, scan_side) =
                fitted.ok_or_else(|| err("the JPEG encoder failed on the frame"))?;
            let jact = model
                .image_encoder()
                .head(&model.insight_pixels(&frame)?, k)?;
            let jemb = model.image_encoder().tail(&jact, k)?;
            for (r, m) in requests
                .iter()
                .zip(frame_masks(model, &jemb, &out.seg_embedding)?)
            {
                a.jpeg_scan
                    .push(&m, &r.target, Some(&r.ignore))
                    .map_err(err)?;
            }
            a.scan_bytes += scan_bytes as f64;
            a.scan_side += scan_side as f64;
            a.latent_bytes += bytes as f64;
            a.jpeg_bytes += jpeg_bytes as f64;
            a.quality += quality as f64;
            a.side += side as f64;
            a.n += 1.0;
        }
    }
    Ok(cfg
        .tiers
        .iter()
        .zip(acc)
        .map(|(t, a)| {
            let n = a.n.max(1.0);
            let (b, j, scan): (SegScores, SegScores, SegScores) =
                ((&a.tier).into(), (&a.jpeg).into(), (&a.jpeg_scan).into());
            EqualBytesRow {
                tier: t.name.clone(),
                ratio: t.ratio,
                budget_bytes: a.latent_bytes / n,
                latent_q8_bytes: a.q8_bytes / n,
                margin_points: (b.avg_iou - j.avg_iou) * 100.0,
                margin_percent: if j.avg_iou > 0.0 {
                    (b.avg_iou / j.avg_iou - 1.0) * 100.0
                } else {
                    f64::NAN
                },
                bottleneck: b,
                raw_jpeg: j,
                raw_jpeg_own_features: (&a.jpeg_own).into(),
                jpeg_bytes_mean: a.jpeg_bytes / n,
                jpeg_quality_mean: a.quality / n,
                jpeg_side_mean: a.side / n,
                jpeg_over_budget_frames: a.over_budget,
                margin_scan_only_points: (b.avg_iou - scan.avg_iou) * 100.0,
                margin_scan_only_percent: if scan.avg_iou > 0.0 {
                    (b.avg_iou / scan.avg_iou - 1.0) * 100.0
                } else {
                    f64::NAN
                },
                raw_jpeg_scan_only: scan,
                jpeg_scan_bytes_mean: a.scan_bytes / n,
                jpeg_scan_side_mean: a.scan_side / n,
            }
        })
        .collect())
}

/// Edge (drone) compute per packet, medians of interleaved repeats.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EdgeCost {
    /// Context packet: the Context encoder.
    pub context_ms: f64,
    /// Insight packet at each tier: the Context encoder (its features ride along), the image
    /// encoder's head up to the split, the bottleneck and quantization.
    pub insight_ms: Vec<(String, f64)>,
    /// `insight_ms[first] / context_ms` (the paper: Context is 6.4x cheaper on the drone).
    pub insight_over_context: f64,
    /// Repeats per side.
    pub repeats: usize,
}

/// Times the drone's work for a Context packet and for an Insight packet of each tier.
pub fn edge_cost(model: &AveryModel, repeats: usize) -> avery_model::Result<EdgeCost> {
    let s = model.config().image.img_size as u32;
    let frames: Vec<RgbImage> = (0..repeats.max(1) as u64)
        .map(|i| {
            Scene::generate(
                scene_seed(Split::Val, 0, i),
                &SceneConfig {
                    width: s,
                    height: s,
                },
            )
            .image
        })
        .collect();
    let tiers: Vec<String> = model
        .config()
        .tiers
        .iter()
        .map(|t| t.name.clone())
        .collect();
    let (mut ctx, mut ins): (Vec<f64>, Vec<Vec<f64>>) = (Vec::new(), vec![Vec::new(); tiers.len()]);
    // One warm-up, then interleave so machine noise hits every side alike.
    model.context_features(&frames[0])?;
    model.insight_head(&frames[0], &tiers[0])?;
    for f in &frames {
        let t = Instant::now();
        model.context_features(f)?;
        ctx.push(t.elapsed().as_secs_f64() * 1e3);
        for (tier, v) in tiers.iter().zip(ins.iter_mut()) {
            let t = Instant::now();
            model.context_features(f)?;
            model.insight_head(f, tier)?;
            v.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let context_ms = median(&mut ctx);
    let insight_ms: Vec<(String, f64)> =
        tiers.into_iter().zip(ins.iter_mut().map(median)).collect();
    Ok(EdgeCost {
        context_ms,
        insight_over_context: insight_ms[0].1 / context_ms.max(1e-9),
        insight_ms,
        repeats: frames.len(),
    })
}

/// One split point of the sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitRow {
    /// Encoder blocks run on the drone.
    pub k: usize,
    /// Median drone time: the head up to block `k`, the bottleneck and quantization.
    pub edge_ms: f64,
    /// That time over the whole encoder's.
    pub edge_fraction: f64,
    /// Masks through a bottleneck trained (distillation only) at block `k`.
    pub scores: SegScores,
    /// Mean latent bytes.
    pub latent_bytes_mean: f64,
    /// Mean distillation loss over the last 20 steps.
    pub final_loss: f64,
}

/// The paper's split-point sweep: for every `k` in `1..=depth`, a fresh bottleneck at `ratio`
/// is distilled at block `k` for `steps` steps (MSE to the activation and to the unsplit
/// embedding, quantizer in the loop; the rest of the model frozen), then scored on val scenes
/// `0..scenes`, with the drone's compute measured (all splits and the whole encoder timed
/// interleaved, medians). Every split gets the same recipe.
pub fn split_sweep(
    model: &AveryModel,
    ratio: f64,
    steps: u64,
    scenes: usize,
    seed: u64,
    mut progress: impl FnMut(usize, u64),
) -> avery_model::Result<Vec<SplitRow>> {
    use avery_model::{fake_quantize, Bottleneck};
    let cfg = model.config();
    let dev = model.device().clone();
    let enc = model.image_encoder();
    let s = cfg.image.img_size as u32;
    let frames: Vec<RgbImage> = (0..scenes as u64)
        .map(|i| {
            Scene::generate(
                scene_seed(Split::Val, 0, i),
                &SceneConfig {
                    width: s,
                    height: s,
                },
            )
            .image
        })
        .collect();
    let mut trained = Vec::new();
    for k in 1..=cfg.image.depth {
        let vars =
            avery_model::weights::SeededVarMap::new(seed ^ (k as u64).wrapping_mul(0x9e37_79b9));
        let bn = Bottleneck::new(
            ratio,
            cfg.image.embed_dim,
            vars.builder(&dev).pp(format!("sweep{k}")),
        )?;
        // The training recipe: start from the PCA projection of this split's activation.
        crate::pca_init(
            model,
            vars.varmap(),
            &format!("sweep{k}."),
            k,
            bn.channels(),
            seed,
        )
        .map_err(|e| avery_model::Error::Config(e.to_string()))?;
        let all: Vec<(String, candle_core::Var)> = vars
            .varmap()
            .data()
            .lock()
            .expect("var map")
            .iter()
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect();
        let mut opt = crate::AdamW::new(all, 0.0)?;
        let mut losses = Vec::new();
        for step in 0..steps {
            let batch = crate::train_batch(cfg, seed, 50_000, step, 4, 1, &dev)?;
            let act = enc.head(&batch.pixels, k)?.detach();
            let teacher = enc.tail(&act, k)?.detach();
            let restored = bn.decode(&fake_quantize(&bn.encode(&act)?)?)?;
            let student = enc.tail(&restored, k)?;
            let loss = ((&restored - &act)?.sqr()?.mean_all()?
                + (&student - &teacher)?.sqr()?.mean_all()?)?;
            losses.push(loss.to_scalar::<f32>()? as f64);
            let grads = loss.backward()?;
            opt.step(
                &grads,
                crate::learning_rate(step, steps, (steps / 10).max(1), 1e-3),
                1.0,
            )?;
            progress(k, step + 1);
        }
        trained.push((k, bn, losses, vars));
    }
    // Drone time: every split and the whole encoder timed interleaved on the same frames, so
    // machine noise hits them alike; medians.
    let pixels: Vec<Tensor> = frames
        .iter()
        .map(|f| model.insight_pixels(f))
        .collect::<avery_model::Result<_>>()?;
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); trained.len() + 1];
    enc.head(&pixels[0], cfg.image.depth)?;
    for px in &pixels {
        for (i, (k, bn, _, _)) in trained.iter().enumerate() {
            let st = Instant::now();
            QuantizedLatent::quantize(&bn.encode(&enc.head(px, *k)?)?)?;
            times[i].push(st.elapsed().as_secs_f64() * 1e3);
        }
        let st = Instant::now();
        enc.head(px, cfg.image.depth)?;
        times[trained.len()].push(st.elapsed().as_secs_f64() * 1e3);
    }
    let medians: Vec<f64> = times
        .iter_mut()
        .map(|v| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        })
        .collect();
    let full_ms = medians[trained.len()];
    let mut rows = Vec::new();
    for (i, (k, bn, losses, _vars)) in trained.into_iter().enumerate() {
        let mut meter = SegmentationMeter::new();
        let mut bytes = 0f64;
        for (index, frame) in frames.iter().enumerate() {
            let scene = Scene::generate(
                scene_seed(Split::Val, 0, index as u64),
                &SceneConfig {
                    width: s,
                    height: s,
                },
            );
            let latent = QuantizedLatent::quantize(&bn.encode(&enc.head(&pixels[index], k)?)?)?;
            bytes += latent.wire_len() as f64;
            let requests = scene.insight_requests();
            if requests.is_empty() {
                continue;
            }
            let embedding = enc.tail(&bn.decode(&latent.dequantize(&dev)?)?, k)?;
            let prompts: Vec<&str> = requests.iter().map(|r| r.prompt.as_str()).collect();
            let ctx = model.context_features(frame)?;
            let out = model.reason(&prompts, &repeat_features(&ctx, prompts.len())?)?;
            for (r, m) in requests
                .iter()
                .zip(frame_masks(model, &embedding, &out.seg_embedding)?)
            {
                meter.push(&m, &r.target, Some(&r.ignore)).map_err(err)?;
            }
        }
        let tail = &losses[losses.len().saturating_sub(20)..];
        let edge_ms = medians[i];
        rows.push(SplitRow {
            k,
            edge_ms,
            edge_fraction: edge_ms / full_ms.max(1e-9),
            scores: (&meter).into(),
            latent_bytes_mean: bytes / frames.len().max(1) as f64,
            final_loss: tail.iter().sum::<f64>() / tail.len().max(1) as f64,
        });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jpeg_within_respects_the_budget_and_keeps_the_size() {
        let frame = Scene::generate(
            scene_seed(Split::Val, 0, 0),
            &SceneConfig {
                width: 128,
                height: 128,
            },
        )
        .image;
        let mut last = f64::INFINITY;
        let mut sides = vec![];
        for budget in [20_000, 6000, 2500, 1200, 900] {
            let (img, bytes, quality, side) =
                jpeg_within(&frame, budget, JpegCount::File).expect("some JPEG fits");
            assert!(bytes <= budget, "{bytes} > {budget}");
            assert_eq!(img.dimensions(), (128, 128));
            let quality_db = psnr(&frame, &img);
            assert!(
                quality_db <= last + 1e-9,
                "a smaller budget gave a better frame: {quality_db} dB after {last} dB"
            );
            assert!((5..=95).contains(&quality) && side <= 128);
            last = quality_db;
            sides.push(side);
        }
        assert_eq!(sides[0], 128, "a generous budget keeps the full frame");
        assert!(
            sides.last() < Some(&128),
            "a tight budget downscales: {sides:?}"
        );
        assert!(
            jpeg_within(&frame, 10, JpegCount::File).is_none(),
            "nothing fits in 10 bytes"
        );
        let (img, bytes, quality, side) =
            jpeg_smallest(&frame, JpegCount::File).expect("the smallest JPEG");
        assert_eq!((img.dimensions(), quality, side), ((128, 128), 5, 16));
        let fits = |budget, count| jpeg_within(&frame, budget, count).is_some();
        assert!(
            !fits(bytes - 1, JpegCount::File) && fits(bytes, JpegCount::File),
            "{bytes} B is the fewest any JPEG takes"
        );
        // Counting the scan alone: the same JPEG is far fewer bytes, and the search finds a larger
        // or better one in the same budget.
        let (_, scan, _, _) = jpeg_smallest(&frame, JpegCount::Scan).expect("the smallest JPEG");
        assert!(
            scan + 300 < bytes,
            "its scan, {scan} B, is not most of its {bytes} B"
        );
        let (file_img, ..) = jpeg_within(&frame, 1200, JpegCount::File).expect("fits");
        let (scan_img, scan_bytes, _, _) =
            jpeg_within(&frame, 1200, JpegCount::Scan).expect("fits");
        assert!(scan_bytes <= 1200 && psnr(&frame, &scan_img) > psnr(&frame, &file_img));
        assert_eq!(jpeg_counted_bytes(b"not a jpeg", JpegCount::Scan), None);
    }
}

/// Rounds to `places` decimals, for CSV cells (the JSON report keeps every digit).
fn rounded(x: f64, places: i32) -> f64 {
    let k = 10f64.powi(places);
    (x * k).round() / k
}

/// One row of `equal-bytes.csv`: the columns are these fields, in this order.
#[derive(Debug, Serialize)]
struct EqualBytesCsv<'a> {
    tier: &'a str,
    ratio: f64,
    budget_bytes: f64,
    bottleneck_avg_iou: f64,
    bottleneck_giou: f64,
    bottleneck_ciou: f64,
    jpeg_avg_iou: f64,
    jpeg_giou: f64,
    jpeg_ciou: f64,
    jpeg_bytes_mean: f64,
    jpeg_quality_mean: f64,
    jpeg_side_mean: f64,
    margin_points: f64,
    margin_percent: f64,
    latent_q8_bytes: f64,
    jpeg_own_features_avg_iou: f64,
    jpeg_over_budget_frames: usize,
    jpeg_scan_only_avg_iou: f64,
    jpeg_scan_bytes_mean: f64,
    jpeg_scan_side_mean: f64,
    margin_scan_only_points: f64,
    margin_scan_only_percent: f64,
}

impl<'a> From<&'a EqualBytesRow> for EqualBytesCsv<'a> {
    fn from(r: &'a EqualBytesRow) -> Self {
        Self {
            tier: &r.tier,
            ratio: r.ratio,
            budget_bytes: rounded(r.budget_bytes, 1),
            bottleneck_avg_iou: rounded(r.bottleneck.avg_iou, 4),
            bottleneck_giou: rounded(r.bottleneck.giou, 4),
            bottleneck_ciou: rounded(r.bottleneck.ciou, 4),
            jpeg_avg_iou: rounded(r.raw_jpeg.avg_iou, 4),
            jpeg_giou: rounded(r.raw_jpeg.giou, 4),
            jpeg_ciou: rounded(r.raw_jpeg.ciou, 4),
            jpeg_bytes_mean: rounded(r.jpeg_bytes_mean, 1),
            jpeg_quality_mean: rounded(r.jpeg_quality_mean, 1),
            jpeg_side_mean: rounded(r.jpeg_side_mean, 1),
            margin_points: rounded(r.margin_points, 2),
            margin_percent: rounded(r.margin_percent, 1),
            latent_q8_bytes: rounded(r.latent_q8_bytes, 1),
            jpeg_own_features_avg_iou: rounded(r.raw_jpeg_own_features.avg_iou, 4),
            jpeg_over_budget_frames: r.jpeg_over_budget_frames,
            jpeg_scan_only_avg_iou: rounded(r.raw_jpeg_scan_only.avg_iou, 4),
            jpeg_scan_bytes_mean: rounded(r.jpeg_scan_bytes_mean, 1),
            jpeg_scan_side_mean: rounded(r.jpeg_scan_side_mean, 1),
            margin_scan_only_points: rounded(r.margin_scan_only_points, 2),
            margin_scan_only_percent: rounded(r.margin_scan_only_percent, 1),
        }
    }
}

/// One row of `split-sweep.csv`.
#[derive(Debug, Serialize)]
struct SplitCsv {
    k: usize,
    edge_ms: f64,
    edge_fraction: f64,
    avg_iou: f64,
    giou: f64,
    ciou: f64,
    latent_bytes_mean: f64,
    final_distill_loss: f64,
}

impl From<&SplitRow> for SplitCsv {
    fn from(r: &SplitRow) -> Self {
        Self {
            k: r.k,
            edge_ms: rounded(r.edge_ms, 3),
            edge_fraction: rounded(r.edge_fraction, 4),
            avg_iou: rounded(r.scores.avg_iou, 4),
            giou: rounded(r.scores.giou, 4),
            ciou: rounded(r.scores.ciou, 4),
            latent_bytes_mean: rounded(r.latent_bytes_mean, 1),
            final_distill_loss: rounded(r.final_loss, 5),
        }
    }
}

/// One row of `edge-cost.csv`.
#[derive(Debug, Serialize)]
struct EdgeCsv {
    packet: String,
    edge_ms_median: f64,
}

fn csv_of<T: Serialize>(
    rows: impl IntoIterator<Item = T>,
) -> std::result::Result<String, csv::Error> {
    let mut w = csv::Writer::from_writer(Vec::new());
    for row in rows {
        w.serialize(row)?;
    }
    let bytes = w.into_inner().map_err(|e| e.into_error())?;
    Ok(String::from_utf8(bytes).expect("CSV of UTF-8 fields is UTF-8"))
}

/// `equal-bytes.csv`: a header from the row's fields, then one row per tier.
pub fn equal_bytes_csv(rows: &[EqualBytesRow]) -> std::result::Result<String, csv::Error> {
    csv_of(rows.iter().map(EqualBytesCsv::from))
}

/// `split-sweep.csv`: one row per split point.
pub fn split_sweep_csv(rows: &[SplitRow]) -> std::result::Result<String, csv::Error> {
    csv_of(rows.iter().map(SplitCsv::from))
}

/// `edge-cost.csv`: the Context packet, then each tier's Insight packet.
pub fn edge_cost_csv(edge: &EdgeCost) -> std::result::Result<String, csv::Error> {
    let context = EdgeCsv {
        packet: "context".into(),
        edge_ms_median: rounded(edge.context_ms, 3),
    };
    let insight = edge.insight_ms.iter().map(|(t, ms)| EdgeCsv {
        packet: format!("insight-{t}"),
        edge_ms_median: rounded(*ms, 3),
    });
    csv_of(std::iter::once(context).chain(insight))
}

#[cfg(test)]
mod csv_tests {
    use super::*;

    #[test]
    fn the_header_comes_from_the_fields_and_every_row_has_every_column() {
        let edge = EdgeCost {
            context_ms: 1.23456,
            insight_ms: vec![("balanced".into(), 2.5)],
            insight_over_context: 2.0,
            repeats: 1,
        };
        let text = edge_cost_csv(&edge).unwrap();
        assert_eq!(
            text,
            "packet,edge_ms_median\ncontext,1.235\ninsight-balanced,2.5\n"
        );
    }
}
