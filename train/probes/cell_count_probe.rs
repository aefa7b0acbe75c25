//! Could the Context tokens count by detection? On a training checkpoint, answers each val count
//! and summary question by counting the cells where the auxiliary Context head (never shipped)
//! says a matching centroid lies (logit > 0), inside the question's region, with the question's
//! subject taken from the ground truth. Against the model's own counting answers on the same
//! questions, this bounds what a counter that reads per-cell detections could reach.
//!
//! `cargo run --release -p avery-probes --bin cell_count_probe -- RUN_DIR [SCENES]`
use avery_model::{AveryModel, ModelConfig};
use avery_train::AuxHeads;
use candle_core::{Device, Module};
use flood_synth::{
    dense_queries, scene_seed, Quadrant, Query, QuestionKind, Scene, SceneConfig, Split, MAX_COUNT,
    SUMMARY_SUBJECTS,
};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(
        args.get(1)
            .ok_or_else(|| anyhow::anyhow!("usage: RUN_DIR [SCENES]"))?,
    );
    let scenes: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(300);
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let tensors =
        avery_model::weights::read_checkpoints(&[dir.join("checkpoint.safetensors")], &dev)?;
    let vb = avery_model::weights::builder_from(tensors, &dev);
    let model = AveryModel::new(&cfg, vb.clone())?;
    let aux = AuxHeads::new(&cfg, vb)?;
    let grid = cfg.context.image_size / cfg.context.patch_size;
    let cells = grid * grid;
    let channels = dense_queries();
    let channel_of = |q: &Query| {
        channels
            .iter()
            .position(|c| c.subject == q.subject && c.roof_colour == q.effective_colour())
    };
    // (questions, right by cells, right by the model) for count, then summary.
    let mut tally = [[0usize; 3]; 2];
    let mut by_truth = [[0usize; 2]; MAX_COUNT + 1];
    for index in 0..scenes {
        let s = cfg.image.img_size as u32;
        let scene = Scene::generate(
            scene_seed(Split::Val, 0, index),
            &SceneConfig {
                width: s,
                height: s,
            },
        );
        let ctx = avery_packets::features_as_sent(&model, &model.context_features(&scene.image)?)?;
        let patch = ctx
            .tokens
            .narrow(1, 1, cells)?
            .contiguous()?
            .reshape((cells, ()))?;
        let logits: Vec<Vec<f32>> = aux.context_head().forward(&patch)?.to_vec2()?;
        let count = |q: &Query| -> Option<u8> {
            let c = channel_of(q)?;
            let n = (0..cells)
                .filter(|&cell| logits[cell][c] > 0.0)
                .filter(|&cell| {
                    let (x, y) = ((cell % grid) as f32 + 0.5, (cell / grid) as f32 + 0.5);
                    q.region
                        .is_none_or(|r| Quadrant::of_point(x / grid as f32, y / grid as f32) == r)
                })
                .count();
            Some(n.min(MAX_COUNT) as u8)
        };
        for q in scene.context_questions() {
            let truth = &q.answer;
            if !matches!(truth.kind, QuestionKind::Count | QuestionKind::Summary) {
                continue;
            }
            let a = model.answer(&q.prompt, &ctx)?.decoded.answer;
            match truth.kind {
                QuestionKind::Count => {
                    let by_cells = count(&truth.query) == Some(truth.count);
                    tally[0][0] += 1;
                    tally[0][1] += by_cells as usize;
                    tally[0][2] += (a.count == truth.count) as usize;
                    by_truth[truth.count as usize][0] += 1;
                    by_truth[truth.count as usize][1] += by_cells as usize;
                }
                QuestionKind::Summary => {
                    let by_cells =
                        SUMMARY_SUBJECTS
                            .iter()
                            .zip(truth.summary)
                            .all(|(&subject, n)| {
                                count(&Query {
                                    subject,
                                    roof_colour: None,
                                    region: truth.query.region,
                                }) == Some(n)
                            });
                    tally[1][0] += 1;
                    tally[1][1] += by_cells as usize;
                    tally[1][2] += (a.summary == truth.summary) as usize;
                }
                _ => {}
            }
        }
    }
    for (name, t) in ["count", "summary"].iter().zip(&tally) {
        println!(
            "{name}: {} questions, by cells {:.3}, the model {:.3}",
            t[0],
            t[1] as f64 / t[0].max(1) as f64,
            t[2] as f64 / t[0].max(1) as f64
        );
    }
    for (n, t) in by_truth.iter().enumerate().filter(|(_, t)| t[0] > 0) {
        println!(
            "  true count {n}: {} questions, by cells {:.3}",
            t[0],
            t[1] as f64 / t[0] as f64
        );
    }
    Ok(())
}
