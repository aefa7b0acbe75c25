//! How many quantization levels does each tier need? On the shipped weights, quantizes every
//! tier's latent to L levels per channel (min-max, as the drone does), sends it as the protocol
//! would (the `QP` layout, coded by the protocol; zstd before version 4) and scores the masks; then the raw frame as a JPEG in the same bytes
//! through the unsplit model. Inference only: whatever levels the bottlenecks were trained with.
//!
//! `cargo run --release -p avery-probes --bin levels_probe -- [SCENES] [L,L,...]`
use avery_model::metrics::SegmentationMeter;
use avery_model::{AveryModel, ModelConfig, QuantizedLatent};
use avery_train::{
    frame_masks as masks, jpeg_within, repeat_features as repeat, JpegCount, SegScores,
};
use candle_core::Device;
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let scenes: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    let levels: Vec<u16> = args
        .get(2)
        .map(|s| s.split(',').filter_map(|x| x.parse().ok()).collect())
        .unwrap_or_else(|| vec![256, 64, 32, 16]);
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let model = AveryModel::load(&cfg, &["model/weights/avery-tiny.safetensors".into()], &dev)?;
    let k = cfg.split_block;
    let s = cfg.image.img_size as u32;
    // (tier, levels) -> (meter, bytes, n); and the JPEG at the same bytes.
    type Row = (
        String,
        u16,
        SegmentationMeter,
        SegmentationMeter,
        f64,
        f64,
        f64,
        usize,
    );
    let mut rows: Vec<Row> = vec![];
    for t in &cfg.tiers {
        for &l in &levels {
            rows.push((
                t.name.clone(),
                l,
                SegmentationMeter::new(),
                SegmentationMeter::new(),
                0.0,
                0.0,
                0.0,
                0,
            ));
        }
    }
    let mut unsplit = SegmentationMeter::new();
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
        let ctx = avery_packets::features_as_sent(&model, &model.context_features(&scene.image)?)?;
        let out = model.reason(&prompts, &repeat(&ctx, prompts.len())?)?;
        let act = model
            .image_encoder()
            .head(&model.insight_pixels(&scene.image)?, k)?;
        let emb = model.image_encoder().tail(&act, k)?;
        for (r, m) in requests
            .iter()
            .zip(masks(&model, &emb, &out.seg_embedding)?)
        {
            unsplit.push(&m, &r.target, Some(&r.ignore))?;
        }
        let mut jpeg_cache: std::collections::HashMap<usize, Vec<Vec<u8>>> = Default::default();
        for row in rows.iter_mut() {
            let latent = model.bottleneck(&row.0)?.encode(&act)?;
            let q = QuantizedLatent::quantize_levels(&latent, row.1)?;
            let bytes = avery_protocol::InsightPacket::compress_latent(&q.to_bytes())?.len();
            let embedding = model.insight_tail(&q, &row.0)?;
            for (r, m) in requests
                .iter()
                .zip(masks(&model, &embedding, &out.seg_embedding)?)
            {
                row.2.push(&m, &r.target, Some(&r.ignore))?;
            }
            let Some((frame, jb, _, _)) = jpeg_within(&scene.image, bytes, JpegCount::File) else {
                // Nothing fits: the raw baseline sends no frame at all.
                for r in &requests {
                    row.3
                        .push(&vec![0u8; r.target.len()], &r.target, Some(&r.ignore))?;
                }
                row.4 += bytes as f64;
                row.6 += 1.0;
                row.7 += 1;
                continue;
            };
            let key = jb;
            if let std::collections::hash_map::Entry::Vacant(e) = jpeg_cache.entry(key) {
                let jctx = model.context_features(&frame)?;
                let jout = model.reason(&prompts, &repeat(&jctx, prompts.len())?)?;
                let jact = model
                    .image_encoder()
                    .head(&model.insight_pixels(&frame)?, k)?;
                let jemb = model.image_encoder().tail(&jact, k)?;
                e.insert(masks(&model, &jemb, &jout.seg_embedding)?);
            }
            for (r, m) in requests.iter().zip(&jpeg_cache[&key]) {
                row.3.push(m, &r.target, Some(&r.ignore))?;
            }
            row.4 += bytes as f64;
            row.5 += jb as f64;
            row.6 += 1.0;
        }
    }
    let u: SegScores = (&unsplit).into();
    println!("unsplit avg_iou {:.4} (val 0..{scenes})", u.avg_iou);
    println!("tier levels bytes avg_iou loss jpeg_bytes jpeg_avg_iou margin% no_jpeg_fits");
    for (name, l, m, j, b, jb, n, none) in &rows {
        let (m, j): (SegScores, SegScores) = (m.into(), j.into());
        println!(
            "{name} {l} {:.0} {:.4} {:.2} {:.0} {:.4} {:+.1} {none}",
            b / n,
            m.avg_iou,
            (u.avg_iou - m.avg_iou) * 100.0,
            jb / (n - *none as f64).max(1.0),
            j.avg_iou,
            (m.avg_iou / j.avg_iou - 1.0) * 100.0
        );
    }
    Ok(())
}
