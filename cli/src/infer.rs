//! `avery infer`: the whole split pipeline on one image, in one process: the drone's packets,
//! through the wire format, answered by the worker's code (`avery_worker`), so it answers as the
//! mesh does.

use std::path::PathBuf;

use anyhow::{bail, Context};
use avery_model::{AveryModel, ModelConfig};
use avery_protocol::{keys, AnswerBody, Message};
use candle_core::Device;
use clap::{Args, ValueEnum};

/// Flags of `avery infer`.
#[derive(Args)]
pub struct InferArgs {
    /// Input frame (PNG or JPEG).
    #[arg(long)]
    image: PathBuf,
    /// The operator's prompt.
    #[arg(long)]
    prompt: String,
    /// Weights (safetensors); repeat to merge files (e.g. an official SAM file and a CLIP file).
    /// Default: the shipped built-in weights.
    #[arg(long)]
    weights: Vec<PathBuf>,
    /// Fill tensors the weights lack (e.g. the reasoner next to official SAM/CLIP files) with
    /// seeded random values instead of refusing; the filled parts are listed.
    #[arg(long)]
    allow_missing: bool,
    /// Run with seeded random weights instead (to check the plumbing; answers are meaningless).
    #[arg(long, conflicts_with_all = ["weights", "allow_missing"])]
    random_weights: bool,
    /// Model configuration.
    #[arg(long, default_value = "avery-tiny")]
    config: String,
    /// Insight tier (bottleneck) to run the split with.
    #[arg(long, default_value = "high_accuracy")]
    tier: String,
    /// Override the model's own Context/Insight reading of the prompt.
    #[arg(long)]
    intent: Option<Intent>,
    /// Where to write the mask overlay (Insight requests).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Intent level of a prompt.
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq)]
enum Intent {
    Context,
    Insight,
}

fn load_model(args: &InferArgs, device: &Device) -> anyhow::Result<AveryModel> {
    if args.random_weights {
        let config = ModelConfig::by_name(&args.config)
            .ok_or_else(|| avery_model::Error::UnknownConfig(args.config.clone()))?;
        tracing::warn!("running with seeded random weights: answers and masks are meaningless");
        return Ok(avery_model::weights::seeded_inference(0, device, |vb| {
            AveryModel::new(&config, vb)
        })?);
    }
    let (model, filled) =
        AveryModel::load_named(&args.config, &args.weights, args.allow_missing, device).map_err(
            |e| match e {
                avery_model::Error::NoWeights(_) => {
                    anyhow::anyhow!("{e}, or use --random-weights to check the pipeline")
                }
                e => e.into(),
            },
        )?;
    if !filled.is_empty() {
        let mut parts: Vec<&str> = filled
            .iter()
            .map(|n| n.split('.').next().unwrap_or(n))
            .collect();
        parts.dedup();
        tracing::warn!(tensors = filled.len(), parts = ?parts, "not in the weights: filled with seeded random values (untrained)");
    }
    Ok(model)
}

/// Runs `avery infer`.
pub fn run(args: InferArgs) -> anyhow::Result<()> {
    if args.prompt.trim().is_empty() {
        bail!("--prompt is empty: say what you want to know or see");
    }
    let frame = image::open(&args.image)
        .with_context(|| format!("reading {}", args.image.display()))?
        .to_rgb8();
    let device = Device::Cpu;
    let model = load_model(&args, &device)?;
    model.bottleneck(&args.tier)?;

    // Exactly what the mesh does: the drone's packets, through the wire format, answered by
    // the worker's own code on the features as they arrive.
    let features = model.context_features(&frame)?;
    let sent = avery_packets::features_as_sent(&model, &features)?;
    let decoded = model.answer(&args.prompt, &sent)?.decoded;
    let insight = match args.intent {
        Some(i) => i == Intent::Insight,
        None => decoded.wants_mask,
    };
    const ME: &str = "infer";
    if !insight {
        let packet = avery_packets::context_packet(
            ME,
            0,
            avery_mesh::now_ms(),
            Some((ME, &args.prompt)),
            &features,
            0.0,
        )?;
        let message = through_the_wire(Message::Context(packet))?;
        let answer =
            avery_worker::answer_message(&model, ME, &keys::context_work(ME, ME), message)?;
        let AnswerBody::Text(text) = answer.body else {
            bail!("the worker answered a Context question with a mask");
        };
        if args.json {
            println!(
                "{}",
                serde_json::json!({"intent": "context", "text": text, "insight_probability": decoded.insight_probability})
            );
        } else {
            println!("{text}");
        }
        return Ok(());
    }
    let out = args
        .out
        .as_ref()
        .context("this is an Insight request (a mask): pass --out FILE.png")?;
    let latent = model.insight_head(&frame, &args.tier)?;
    let packet = avery_packets::insight_packet(
        &model,
        ME,
        0,
        avery_mesh::now_ms(),
        ME,
        &args.prompt,
        &args.tier,
        &latent,
        &features,
        0.0,
    )?;
    // What the Insight packet carries for the latent: the `QP` layout, range-coded.
    let wire_bytes = packet.latent_coded.len();
    let Message::Insight(packet) = through_the_wire(Message::Insight(packet))? else {
        bail!("an Insight packet decoded as something else");
    };
    let (mask, text) = avery_worker::insight_mask(&model, &packet)?;
    let overlay = overlay(&frame, &mask);
    overlay
        .save(out)
        .with_context(|| format!("writing {}", out.display()))?;
    let pixels = mask.mask.iter().filter(|&&m| m != 0).count();
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "intent": "insight", "text": text, "tier": args.tier, "payload_bytes": wire_bytes,
                "mask_pixels": pixels, "mask_width": mask.width, "mask_height": mask.height,
                "predicted_iou": mask.predicted_iou, "out": out,
            })
        );
    } else {
        println!(
            "{} ({} mask pixels, tier {}, {} bytes on the link) -> {}",
            text,
            pixels,
            args.tier,
            wire_bytes,
            out.display()
        );
    }
    Ok(())
}

/// Encodes and decodes a message, as the link does.
fn through_the_wire(message: Message) -> anyhow::Result<Message> {
    Ok(avery_protocol::decode(&avery_protocol::encode(&message)?)?)
}

/// The frame at mask resolution with the mask tinted red.
fn overlay(frame: &image::RgbImage, mask: &avery_model::MaskPrediction) -> image::RgbImage {
    let mut img = image::imageops::resize(
        frame,
        mask.width as u32,
        mask.height as u32,
        image::imageops::FilterType::Triangle,
    );
    for (i, p) in img.pixels_mut().enumerate() {
        if mask.mask[i] != 0 {
            p.0 = [
                ((p.0[0] as u16 + 255 * 2) / 3) as u8,
                (p.0[1] as u16 / 3) as u8,
                (p.0[2] as u16 / 3) as u8,
            ];
        }
    }
    img
}
