//! What would post-processing the mask logits give? For the shipped weights (or WEIGHTS), the
//! uncompressed masks of val scenes `START..END` (base seed 0) scored as `avery eval` scores them,
//! under several rules applied to the logits a worker already has: another threshold than 0;
//! an empty mask when the thresholded mask has fewer than A pixels, when its largest logit is
//! below M, or when the decoder's IoU estimate is below P; connected components under C pixels
//! dropped. A rule is only worth adopting if it wins on a slice other than the card's (0..300).
//!
//! `cargo run --release -p avery-probes --bin mask_post_probe -- [START] [END] [WEIGHTS]`
use avery_model::metrics::{Overlap, SegmentationMeter};
use avery_model::{AveryModel, ContextFeatures, ModelConfig};
use candle_core::{DType, Device, IndexOp, Tensor};
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

struct Sample {
    logits: Vec<f32>,
    target: Vec<u8>,
    ignore: Vec<u8>,
    iou_pred: f32,
    instances: std::rc::Rc<Vec<u32>>,
}

fn repeat(t: &Tensor, n: usize) -> candle_core::Result<Tensor> {
    Tensor::cat(&vec![t; n], 0)
}

/// Drops 4-connected components of `mask` (side `s`) smaller than `min` pixels.
fn drop_small(mask: &mut [u8], s: usize, min: usize) {
    let mut seen = vec![false; mask.len()];
    let mut stack = Vec::new();
    let mut comp = Vec::new();
    for start in 0..mask.len() {
        if mask[start] == 0 || seen[start] {
            continue;
        }
        comp.clear();
        stack.push(start);
        seen[start] = true;
        while let Some(p) = stack.pop() {
            comp.push(p);
            let (y, x) = (p / s, p % s);
            let mut visit = |q: usize| {
                if mask[q] != 0 && !seen[q] {
                    seen[q] = true;
                    stack.push(q);
                }
            };
            if x > 0 {
                visit(p - 1);
            }
            if x + 1 < s {
                visit(p + 1);
            }
            if y > 0 {
                visit(p - s);
            }
            if y + 1 < s {
                visit(p + s);
            }
        }
        if comp.len() < min {
            for &p in &comp {
                mask[p] = 0;
            }
        }
    }
}

struct Rule {
    threshold: f32,
    min_area: usize,
    min_max_logit: f32,
    min_iou_pred: f32,
    min_component: usize,
}

fn score(
    samples: &[Sample],
    s: usize,
    rule: &Rule,
) -> anyhow::Result<(SegmentationMeter, usize, usize)> {
    let mut meter = SegmentationMeter::new();
    let (mut empty_targets, mut empty_right) = (0, 0);
    for x in samples {
        let mut mask: Vec<u8> = x
            .logits
            .iter()
            .map(|&l| (l > rule.threshold) as u8)
            .collect();
        if rule.min_component > 1 {
            drop_small(&mut mask, s, rule.min_component);
        }
        let area: usize = mask.iter().map(|&m| m as usize).sum();
        let max = x.logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        if area < rule.min_area || max < rule.min_max_logit || x.iou_pred < rule.min_iou_pred {
            mask.iter_mut().for_each(|m| *m = 0);
        }
        let o = Overlap::of(&mask, &x.target, Some(&x.ignore))?;
        let target_empty = x
            .target
            .iter()
            .zip(&x.ignore)
            .all(|(&t, &i)| t == 0 || i != 0);
        if target_empty {
            empty_targets += 1;
            empty_right += (o.union == 0) as usize;
        }
        meter.push_overlap(o);
    }
    Ok((meter, empty_targets, empty_right))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let start: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1000);
    let end: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1300);
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let path = std::path::PathBuf::from(
        args.get(3)
            .map_or("model/weights/avery-tiny.safetensors", String::as_str),
    );
    let (model, _) = AveryModel::load_partial(&cfg, std::slice::from_ref(&path), &dev, 0)?;
    let s = cfg.image.img_size;
    let k = cfg.split_block;
    let mut samples = Vec::new();
    for index in start..end {
        let scene = Scene::generate(
            scene_seed(Split::Val, 0, index),
            &SceneConfig {
                width: s as u32,
                height: s as u32,
            },
        );
        let requests = scene.insight_requests();
        if requests.is_empty() {
            continue;
        }
        let ctx = avery_packets::features_as_sent(&model, &model.context_features(&scene.image)?)?;
        let n = requests.len();
        let ctx = ContextFeatures {
            pooled: repeat(&ctx.pooled, n)?,
            tokens: repeat(&ctx.tokens, n)?,
        };
        let prompts: Vec<&str> = requests.iter().map(|r| r.prompt.as_str()).collect();
        let seg = model.reason(&prompts, &ctx)?.seg_embedding;
        let enc = model.image_encoder();
        let embedding = enc.tail(&enc.head(&model.insight_pixels(&scene.image)?, k)?, k)?;
        let (logits, iou) = model.mask_logits(&repeat(&embedding, n)?, &seg)?;
        let iou = iou.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let instances = std::rc::Rc::new(scene.instance_id_map());
        for (i, r) in requests.iter().enumerate() {
            samples.push(Sample {
                logits: logits.i(i)?.flatten_all()?.to_vec1::<f32>()?,
                target: r.target.clone(),
                ignore: r.ignore.clone(),
                iou_pred: iou[i],
                instances: instances.clone(),
            });
        }
    }
    let base = Rule {
        threshold: 0.0,
        min_area: 0,
        min_max_logit: f32::NEG_INFINITY,
        min_iou_pred: f32::NEG_INFINITY,
        min_component: 0,
    };
    let mut rules: Vec<(String, Rule)> = vec![("logit > 0 (as shipped)".into(), Rule { ..base })];
    for t in [-1.5f32, -1.0, -0.5, -0.25, 0.25, 0.5, 1.0] {
        rules.push((
            format!("logit > {t}"),
            Rule {
                threshold: t,
                ..base
            },
        ));
    }
    for a in [2usize, 4, 8, 12, 16, 24] {
        rules.push((
            format!("empty under {a} px"),
            Rule {
                min_area: a,
                ..base
            },
        ));
    }
    for m in [0.5f32, 1.0, 2.0, 3.0] {
        rules.push((
            format!("empty if max logit < {m}"),
            Rule {
                min_max_logit: m,
                ..base
            },
        ));
    }
    for p in [0.1f32, 0.2, 0.3, 0.4] {
        rules.push((
            format!("empty if IoU estimate < {p}"),
            Rule {
                min_iou_pred: p,
                ..base
            },
        ));
    }
    for c in [2usize, 3, 4, 6, 8] {
        rules.push((
            format!("components under {c} px dropped"),
            Rule {
                min_component: c,
                ..base
            },
        ));
    }
    println!("val scenes {start}..{end}: {} requests", samples.len());
    // Where the shipped rule loses: per-request IoU of non-empty targets, and the pixels it gets wrong.
    let edges = [0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 1.01];
    let mut bins = vec![0usize; edges.len() - 1];
    let (mut fp, mut fn_, mut tp, mut lost) = (0u64, 0u64, 0u64, vec![0f64; edges.len() - 1]);
    for x in &samples {
        let mask: Vec<u8> = x.logits.iter().map(|&l| (l > 0.0) as u8).collect();
        let o = Overlap::of(&mask, &x.target, Some(&x.ignore))?;
        let t: u64 = x
            .target
            .iter()
            .zip(&x.ignore)
            .map(|(&t, &i)| (t != 0 && i == 0) as u64)
            .sum();
        if t == 0 {
            continue;
        }
        let p: u64 = mask
            .iter()
            .zip(&x.ignore)
            .map(|(&m, &i)| (m != 0 && i == 0) as u64)
            .sum();
        tp += o.intersection;
        fp += p - o.intersection;
        fn_ += t - o.intersection;
        let iou = o.iou();
        let b = edges
            .windows(2)
            .position(|w| iou >= w[0] && iou < w[1])
            .unwrap_or(0);
        bins[b] += 1;
        lost[b] += 1.0 - iou;
    }
    println!("non-empty targets: pixels right {tp}, false positive {fp}, missed {fn_}");
    // The wrong pixels by cause: a whole instance missed or taken (the prompt path chose wrong),
    // or the edges of an instance it chose right (drawing).
    let (mut missed_whole, mut missed_edge, mut taken_whole, mut spill_instance, mut spill_ground) =
        (0u64, 0u64, 0u64, 0u64, 0u64);
    for x in &samples {
        let mask: Vec<u8> = x.logits.iter().map(|&l| (l > 0.0) as u8).collect();
        let mut per: std::collections::HashMap<u32, (u64, u64, u64)> =
            std::collections::HashMap::new(); // (pixels, target, predicted)
        for (i, &m) in mask.iter().enumerate() {
            if x.ignore[i] != 0 {
                continue;
            }
            let e = per.entry(x.instances[i]).or_default();
            e.0 += 1;
            e.1 += (x.target[i] != 0) as u64;
            e.2 += (m != 0) as u64;
        }
        for (&id, &(n, t, p)) in &per {
            let chosen = 2 * p >= n;
            if t * 2 >= n && id != u32::MAX {
                // A target instance: its unpredicted pixels.
                let miss = t.saturating_sub(p.min(t));
                if chosen {
                    missed_edge += miss
                } else {
                    missed_whole += miss
                }
            } else if id == u32::MAX {
                spill_ground += p;
            } else if chosen {
                taken_whole += p;
            } else {
                spill_instance += p;
            }
        }
    }
    println!("missed pixels: {missed_whole} of instances missed, {missed_edge} of instances found");
    println!("false positives: {taken_whole} on instances wrongly taken, {spill_instance} spilled onto other instances, {spill_ground} onto the ground");
    for (i, w) in edges.windows(2).enumerate() {
        println!(
            "  IoU in [{:.1}, {:.1}): {:>5} requests, {:>7.1} IoU lost",
            w[0],
            w[1].min(1.0),
            bins[i],
            lost[i]
        );
    }
    println!(
        "{:<34} {:>7} {:>7} {:>8} {:>14}",
        "rule", "gIoU", "cIoU", "Avg IoU", "empty right"
    );
    for (name, rule) in &rules {
        let (m, e, right) = score(&samples, s, rule)?;
        println!(
            "{:<34} {:>7.4} {:>7.4} {:>8.4} {:>9}/{:<4}",
            name,
            m.giou(),
            m.ciou(),
            m.average_iou(),
            right,
            e
        );
    }
    Ok(())
}
