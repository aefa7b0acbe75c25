//! Can the image embedding draw the masks? Scores the auxiliary dense head of a training
//! checkpoint (never shipped) on val scenes: per subject, the head's 64² logits upsampled to the
//! frame and thresholded at 0 against the subject's pixels, as gIoU / cIoU / Average IoU (an empty
//! prediction of an empty subject scores 1, as LISA's metric). Set against the card's per-subject
//! table (the decoder, prompted), it separates what the embedding lacks from what the prompt path loses.
//!
//! `cargo run --release -p avery-probes --bin dense_probe -- RUN_DIR [SCENES] [noprefix]`
use avery_model::metrics::SegmentationMeter;
use avery_model::{AveryModel, ModelConfig};
use avery_train::AuxHeads;
use flood_synth::{scene_seed, Scene, SceneConfig, Split, SubjectKind};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(
        args.get(1)
            .ok_or_else(|| anyhow::anyhow!("usage: RUN_DIR [SCENES] [noprefix]"))?,
    );
    let scenes: u64 = args
        .iter()
        .skip(2)
        .find_map(|s| s.parse().ok())
        .unwrap_or(100);
    let dev = candle_core::Device::Cpu;
    let mut cfg = ModelConfig::avery_tiny();
    cfg.reasoner.vision_prefix = !args.iter().any(|a| a == "noprefix");
    let tensors =
        avery_model::weights::read_checkpoints(&[dir.join("checkpoint.safetensors")], &dev)?;
    let vb = avery_model::weights::builder_from(tensors, &dev);
    let model = AveryModel::new(&cfg, vb.clone())?;
    let aux = AuxHeads::new(&cfg, vb)?;
    let s = cfg.image.img_size;
    let mut meters: Vec<SegmentationMeter> = (0..SubjectKind::COUNT)
        .map(|_| SegmentationMeter::new())
        .collect();
    for index in 0..scenes {
        let scene = Scene::generate(
            scene_seed(Split::Val, 0, index),
            &SceneConfig {
                width: s as u32,
                height: s as u32,
            },
        );
        let pixels = model.insight_pixels(&scene.image)?;
        let enc = model.image_encoder();
        let embedding = enc.tail(&enc.head(&pixels, cfg.split_block)?, cfg.split_block)?;
        let frame = model.frame_features(&embedding)?;
        let logits = aux.insight_logits(&embedding, frame.as_ref())?;
        let logits = avery_model::resize_bilinear(&logits, s, s)?.squeeze(0)?;
        let labels = scene.dense_labels();
        for (c, meter) in meters.iter_mut().enumerate() {
            let said: Vec<u8> = logits
                .get(c)?
                .flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .map(|&l| (l > 0.0) as u8)
                .collect();
            meter.push(&said, &labels[c * s * s..(c + 1) * s * s], None)?;
        }
    }
    println!(
        "{:<36} {:>6} {:>6} {:>8}",
        "subject", "gIoU", "cIoU", "Avg IoU"
    );
    for (m, subject) in meters.iter().zip(SubjectKind::ALL.iter()) {
        println!(
            "{:<36} {:>6.3} {:>6.3} {:>8.3}",
            subject.name(),
            m.giou(),
            m.ciou(),
            m.average_iou()
        );
    }
    Ok(())
}
