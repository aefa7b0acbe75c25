//! Do the shipped Context tokens already hold what counting needs? Fits a linear per-cell
//! detector (the auxiliary Context head's shape: one logit per dense channel per cell) on the
//! shipped weights' frozen Context tokens, as the wire carries them, over TRAIN train scenes, then
//! answers val count, summary, where and presence questions from its detections: the number of
//! cells with a matching centroid inside the question's region (logit > 0), the subject taken from
//! the ground truth (the reasoner parses every question right). Prints those answers' accuracy
//! beside the model's own on the same questions.
//!
//! `cargo run --release -p avery-probes --bin cell_head_fit -- [TRAIN] [VAL] [STEPS]`
use avery_model::losses::bce_with_logits;
use avery_model::{AveryModel, ModelConfig};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Optimizer, ParamsAdamW};
use flood_synth::{
    dense_queries, scene_seed, Quadrant, Query, QuestionKind, Scene, SceneConfig, Split,
    DENSE_CHANNELS, MAX_COUNT, SUMMARY_SUBJECTS,
};

fn tokens(model: &AveryModel, scene: &Scene, cells: usize) -> anyhow::Result<Vec<f32>> {
    let ctx = avery_packets::features_as_sent(model, &model.context_features(&scene.image)?)?;
    Ok(ctx
        .tokens
        .narrow(1, 1, cells)?
        .contiguous()?
        .flatten_all()?
        .to_vec1()?)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |i: usize, d: usize| args.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (train, val, steps) = (arg(1, 2000), arg(2, 300) as u64, arg(3, 400));
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let model = AveryModel::load(
        &cfg,
        &[avery_model::default_weights_path("avery-tiny")],
        &dev,
    )?;
    let grid = cfg.context.image_size / cfg.context.patch_size;
    let (cells, d) = (grid * grid, cfg.context.embed_dim);
    let s = cfg.image.img_size as u32;
    let scene = |split: Split, i: u64| {
        Scene::generate(
            scene_seed(split, 0, i),
            &SceneConfig {
                width: s,
                height: s,
            },
        )
    };

    let t0 = std::time::Instant::now();
    let rows = (0..train)
        .map(|i| -> anyhow::Result<(Vec<f32>, Vec<f32>)> {
            // Far past the scenes stage 0 drew, so the probe's data is new to the model too.
            let sc = scene(Split::Train, 1_000_000 + i as u64);
            let labels = sc.cell_labels(grid);
            let mut y = vec![0f32; cells * DENSE_CHANNELS];
            for c in 0..DENSE_CHANNELS {
                for cell in 0..cells {
                    y[cell * DENSE_CHANNELS + c] = labels[c * cells + cell];
                }
            }
            Ok((tokens(&model, &sc, cells)?, y))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let (x, y): (Vec<Vec<f32>>, Vec<Vec<f32>>) = rows.into_iter().unzip();
    let n = train * cells;
    let x = Tensor::from_vec(x.concat(), (n, d), &dev)?;
    let y = Tensor::from_vec(y.concat(), (n, DENSE_CHANNELS), &dev)?;
    println!(
        "features of {train} train scenes in {:.1} s",
        t0.elapsed().as_secs_f64()
    );

    let w = Var::from_tensor(&Tensor::zeros((d, DENSE_CHANNELS), DType::F32, &dev)?)?;
    let b = Var::from_tensor(&Tensor::zeros(DENSE_CHANNELS, DType::F32, &dev)?)?;
    let mut opt = candle_nn::AdamW::new(
        vec![w.clone(), b.clone()],
        ParamsAdamW {
            lr: 0.02,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let logits_of = |x: &Tensor| x.matmul(w.as_tensor())?.broadcast_add(b.as_tensor());
    for step in 0..steps {
        let loss = bce_with_logits(&logits_of(&x)?, &y)?.mean_all()?;
        opt.backward_step(&loss)?;
        if step % 100 == 0 || step + 1 == steps {
            println!("step {step}: loss {:.5}", loss.to_scalar::<f32>()?);
        }
    }

    let channels = dense_queries();
    let channel_of = |q: &Query| {
        channels
            .iter()
            .position(|c| c.subject == q.subject && c.roof_colour == q.effective_colour())
    };
    // Per kind: (questions, right by cells, right by the model).
    let mut tally = [[0usize; 3]; QuestionKind::COUNT];
    let mut by_truth = vec![[0usize; 3]; MAX_COUNT + 1];
    for index in 0..val {
        let sc = scene(Split::Val, index);
        let ctx = avery_packets::features_as_sent(&model, &model.context_features(&sc.image)?)?;
        let patch = ctx
            .tokens
            .narrow(1, 1, cells)?
            .contiguous()?
            .reshape((cells, d))?;
        let logits: Vec<Vec<f32>> = logits_of(&patch)?.to_vec2()?;
        let in_region = |cell: usize, r: Option<Quadrant>| {
            let (cx, cy) = ((cell % grid) as f32 + 0.5, (cell / grid) as f32 + 0.5);
            r.is_none_or(|r| Quadrant::of_point(cx / grid as f32, cy / grid as f32) == r)
        };
        let hits = |q: &Query, r: Option<Quadrant>| -> Vec<usize> {
            channel_of(q).map_or(vec![], |c| {
                (0..cells)
                    .filter(|&cell| logits[cell][c] > 0.0 && in_region(cell, r))
                    .collect()
            })
        };
        let count = |q: &Query| hits(q, q.region).len().min(MAX_COUNT) as u8;
        for q in sc.context_questions() {
            let truth = &q.answer;
            let a = model.answer(&q.prompt, &ctx)?.decoded.answer;
            let by_cells = match truth.kind {
                QuestionKind::Presence => (count(&truth.query) > 0) == (truth.count > 0),
                QuestionKind::Count => count(&truth.query) == truth.count,
                QuestionKind::Summary => {
                    SUMMARY_SUBJECTS
                        .iter()
                        .zip(truth.summary)
                        .all(|(&subject, n)| {
                            count(&Query {
                                subject,
                                roof_colour: None,
                                region: truth.query.region,
                            }) == n
                        })
                }
                QuestionKind::Where => {
                    let mut quads = [false; 4];
                    for cell in hits(&truth.query, None) {
                        let (cx, cy) = ((cell % grid) as f32 + 0.5, (cell / grid) as f32 + 0.5);
                        quads[Quadrant::of_point(cx / grid as f32, cy / grid as f32).index()] =
                            true;
                    }
                    quads == truth.quadrants
                }
                QuestionKind::WhichRoof => truth.key_matches(&a),
            };
            let t = &mut tally[truth.kind.index()];
            t[0] += 1;
            t[1] += by_cells as usize;
            t[2] += truth.key_matches(&a) as usize;
            if truth.kind == QuestionKind::Count {
                let bt = &mut by_truth[truth.count as usize];
                bt[0] += 1;
                bt[1] += by_cells as usize;
                bt[2] += (a.count == truth.count) as usize;
            }
        }
    }
    let (mut all, mut cells_right, mut model_right) = (0, 0, 0);
    for (kind, t) in QuestionKind::ALL.iter().zip(&tally) {
        println!(
            "{}: {} questions, by cells {:.3}, the model {:.3}",
            kind.name(),
            t[0],
            t[1] as f64 / t[0].max(1) as f64,
            t[2] as f64 / t[0].max(1) as f64
        );
        all += t[0];
        cells_right += t[1];
        model_right += t[2];
    }
    println!(
        "all: {all} questions, by cells (which-roof by the model) {:.4}, the model {:.4}",
        cells_right as f64 / all as f64,
        model_right as f64 / all as f64
    );
    for (n, t) in by_truth.iter().enumerate().filter(|(_, t)| t[0] > 0) {
        println!(
            "  true count {n}: {} questions, by cells {:.3}, the model {:.3}",
            t[0],
            t[1] as f64 / t[0] as f64,
            t[2] as f64 / t[0] as f64
        );
    }
    Ok(())
}
