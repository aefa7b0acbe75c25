//! `avery bench worker-batch`: a worker's time per Insight packet when it finishes packets in
//! batches of 1, 2, 4, ... against one at a time, on the shipped model and real packets (one
//! frame of the val split each, High Accuracy), at the compute threads given. Batch sizes are
//! interleaved over the repeats so machine noise hits them alike; medians are printed.

use std::time::Instant;

use avery_protocol::{encode, keys, Message};
use flood_synth::{scene_seed, Scene, SceneConfig, Split};
use serde::Serialize;

#[derive(Serialize)]
struct Row {
    batch: usize,
    ms_per_packet: f64,
    /// One at a time's time per packet over this batch size's (above 1: batching gains).
    speedup: f64,
}

/// Runs the benchmark and prints it.
pub fn run(packets: usize, repeats: usize, threads: usize, json: bool) -> anyhow::Result<()> {
    anyhow::ensure!(
        packets >= 1 && repeats >= 1,
        "--packets and --repeats must be at least 1"
    );
    let threads = crate::mesh::compute_threads(Some(threads))?;
    let (model, _) =
        avery_model::AveryModel::load_named("avery-tiny", &[], false, &candle_core::Device::Cpu)?;
    let size = model.config().image.img_size as u32;
    let tier = model
        .config()
        .tiers
        .first()
        .map(|t| t.name.clone())
        .unwrap_or_default();
    let mut work = Vec::with_capacity(packets);
    for i in 0..packets as u64 {
        let frame = Scene::generate(
            scene_seed(Split::Val, 0, i),
            &SceneConfig {
                width: size,
                height: size,
            },
        )
        .image;
        let features = model.context_features(&frame)?;
        let latent = model.insight_head(&frame, &tier)?;
        let uav = format!("uav-{}", i + 1);
        let mut p = avery_packets::insight_packet(
            &model,
            &uav,
            i,
            1,
            "i-1",
            "Highlight the people on the red roof",
            &tier,
            &latent,
            &features,
            1.0,
        )?;
        p.packet_id = i;
        work.push((
            keys::insight_work(&uav, "w-1"),
            encode(&Message::Insight(p))?,
        ));
    }
    let items: Vec<(&str, &[u8])> = work
        .iter()
        .map(|(k, b)| (k.as_str(), b.as_slice()))
        .collect();
    let sizes: Vec<usize> = std::iter::successors(Some(1usize), |b| Some(b * 2))
        .take_while(|&b| b <= packets.min(avery_worker::MAX_BATCH))
        .collect();
    // A warm-up pass, then the batch sizes interleaved.
    for chunk in items.chunks(1) {
        avery_worker::answer_batch(&model, "w-1", chunk);
    }
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); sizes.len()];
    for _ in 0..repeats {
        for (s, &b) in sizes.iter().enumerate() {
            let t = Instant::now();
            for chunk in items.chunks(b) {
                for a in avery_worker::answer_batch(&model, "w-1", chunk) {
                    a?;
                }
            }
            times[s].push(t.elapsed().as_secs_f64() * 1e3 / packets as f64);
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let per: Vec<f64> = times.iter_mut().map(median).collect();
    let rows: Vec<Row> = sizes
        .iter()
        .zip(&per)
        .map(|(&batch, &ms)| Row {
            batch,
            ms_per_packet: ms,
            speedup: per[0] / ms,
        })
        .collect();
    if json {
        println!(
            "{}",
            serde_json::json!({"tier": tier, "packets": packets, "repeats": repeats, "compute_threads": threads, "rows": rows})
        );
    } else {
        println!(
            "{packets} {tier} packets, {repeats} repeats, {threads} compute thread(s); medians:"
        );
        for r in &rows {
            println!(
                "  batch {:>2}: {:6.2} ms a packet, {:.2}x one at a time",
                r.batch, r.ms_per_packet, r.speedup
            );
        }
    }
    Ok(())
}
