//! Does the Context encoder see the objects? Scores the auxiliary Context head of a training
//! checkpoint (it is never shipped) on val scenes: per subject channel, precision and recall of
//! "a matching centroid in this cell" at logit > 0, against the share of positive cells.
//!
//! `cargo run --release -p avery-probes --bin cells_probe -- RUN_DIR [nostem] [SCENES]`
use avery_model::{AveryModel, ModelConfig};
use avery_train::AuxHeads;
use candle_core::{Device, Module};
use flood_synth::{scene_seed, Scene, SceneConfig, Split, SubjectKind};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(
        args.get(1)
            .ok_or_else(|| anyhow::anyhow!("usage: RUN_DIR [nostem] [SCENES]"))?,
    );
    let scenes: u64 = args
        .iter()
        .skip(2)
        .find_map(|s| s.parse().ok())
        .unwrap_or(100);
    let dev = Device::Cpu;
    let mut cfg = ModelConfig::avery_tiny();
    if args.iter().any(|a| a == "nostem") {
        cfg.context.stem_channels.clear();
    }
    let tensors =
        avery_model::weights::read_checkpoints(&[dir.join("checkpoint.safetensors")], &dev)?;
    let vb = avery_model::weights::builder_from(tensors, &dev);
    let model = AveryModel::new(&cfg, vb.clone())?;
    let aux = AuxHeads::new(&cfg, vb)?;
    let grid = cfg.context.image_size / cfg.context.patch_size;
    let channels = SubjectKind::COUNT;
    let (mut tp, mut fp, mut fnn, mut pos, mut total) = (
        vec![0u64; channels],
        vec![0u64; channels],
        vec![0u64; channels],
        vec![0u64; channels],
        0u64,
    );
    for index in 0..scenes {
        let s = cfg.image.img_size as u32;
        let scene = Scene::generate(
            scene_seed(Split::Val, 0, index),
            &SceneConfig {
                width: s,
                height: s,
            },
        );
        let ctx = model.context_features(&scene.image)?;
        let cells = grid * grid;
        let patch = ctx
            .tokens
            .narrow(1, 1, cells)?
            .contiguous()?
            .reshape((cells, ()))?;
        let logits: Vec<Vec<f32>> = aux.context_head().forward(&patch)?.to_vec2()?;
        let labels = scene.cell_labels(grid);
        for cell in 0..cells {
            total += 1;
            for c in 0..channels {
                let truth = labels[c * cells + cell] > 0.5;
                let said = logits[cell][c] > 0.0;
                pos[c] += truth as u64;
                tp[c] += (truth && said) as u64;
                fp[c] += (!truth && said) as u64;
                fnn[c] += (truth && !said) as u64;
            }
        }
    }
    println!(
        "{:<36} {:>8} {:>9} {:>7}",
        "subject", "positive", "precision", "recall"
    );
    for (c, s) in SubjectKind::ALL.iter().enumerate() {
        let p = tp[c] as f64 / (tp[c] + fp[c]).max(1) as f64;
        let r = tp[c] as f64 / (tp[c] + fnn[c]).max(1) as f64;
        println!(
            "{:<36} {:>8.3} {:>9.3} {:>7.3}",
            s.name(),
            pos[c] as f64 / total as f64,
            p,
            r
        );
    }
    Ok(())
}
