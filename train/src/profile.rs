//! Offline profiling for the LUT: per tier, accuracy on the validation slice, the bytes of the
//! Insight packets the protocol actually encodes, and edge / server compute times (medians).

use std::time::Instant;

use avery_lut::{Lut, TierRow};
use avery_model::{AveryModel, QuantizedLatent};
use avery_protocol::{encode, Message};
use flood_synth::{scene_seed, Scene, SceneConfig, Split};

use crate::eval::evaluate;

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn packet_err(e: avery_packets::Error) -> avery_model::Error {
    avery_model::Error::Config(e.to_string())
}

/// Profiles every tier of `model` on validation scenes `0..scenes` (base seed 0).
pub fn profile_lut(
    model: &AveryModel,
    scenes: usize,
    command: Option<String>,
    commit: Option<String>,
) -> avery_model::Result<Lut> {
    let report = evaluate(model, Split::Val, 0, scenes, true)?;
    let cfg = model.config();
    let s = cfg.image.img_size as u32;
    let mut tiers = Vec::new();
    let mut context_bytes = Vec::new();
    for (t, scores) in cfg.tiers.iter().zip(&report.tiers) {
        let (mut bytes, mut head_ms, mut tail_ms) = (Vec::new(), Vec::new(), Vec::new());
        for index in 0..scenes as u64 {
            let scene = Scene::generate(
                scene_seed(Split::Val, 0, index),
                &SceneConfig {
                    width: s,
                    height: s,
                },
            );
            let started = Instant::now();
            let features = model.context_features(&scene.image)?;
            let latent = model.insight_head(&scene.image, &t.name)?;
            let edge = started.elapsed().as_secs_f64() * 1e3;
            let packet = avery_packets::insight_packet(
                model,
                "profile",
                index,
                0,
                "profile",
                "highlight the people on the roofs",
                &t.name,
                &latent,
                &features,
                edge as f32,
            )
            .map_err(packet_err)?;
            let wire = encode(&Message::Insight(packet.clone()))
                .map_err(|e| avery_model::Error::Config(e.to_string()))?;
            bytes.push(wire.len() as f64);
            if tiers.is_empty() {
                let c = avery_packets::context_packet("profile", index, 0, None, &features, 0.0)
                    .map_err(packet_err)?;
                context_bytes.push(
                    encode(&Message::Context(c))
                        .map_err(|e| avery_model::Error::Config(e.to_string()))?
                        .len() as f64,
                );
            }
            // Server: decode the packet as a worker would, then finish the model for one prompt.
            let prompt = scene
                .insight_requests()
                .first()
                .map(|r| r.prompt.clone())
                .unwrap_or_else(|| "highlight the people".into());
            let started = Instant::now();
            let received = match avery_protocol::decode(&wire)
                .map_err(|e| avery_model::Error::Config(e.to_string()))?
            {
                Message::Insight(p) => p,
                _ => {
                    return Err(avery_model::Error::Config(
                        "profile packet decoded as another kind".into(),
                    ))
                }
            };
            let latent: QuantizedLatent =
                avery_packets::latent_from_packet(model, &received).map_err(packet_err)?;
            let feats =
                avery_packets::features_from_wire(model, &received.features, model.device())
                    .map_err(packet_err)?;
            let embedding = model.insight_tail(&latent, &t.name)?;
            model.segment(&prompt, &feats, &embedding)?;
            tail_ms.push(started.elapsed().as_secs_f64() * 1e3);
            head_ms.push(edge);
        }
        let mean = bytes.iter().sum::<f64>() / bytes.len().max(1) as f64;
        let max = bytes.iter().cloned().fold(0.0, f64::max);
        tiers.push(TierRow {
            name: t.name.clone(),
            ratio: t.ratio,
            giou: Some(scores.scores.giou),
            ciou: Some(scores.scores.ciou),
            avg_iou: scores.scores.avg_iou,
            payload_bytes_mean: mean,
            payload_bytes_max: max,
            head_ms: Some(median(head_ms)),
            tail_ms: Some(median(tail_ms)),
        });
    }
    let u = &report.uncompressed;
    Ok(Lut {
        model: cfg.name.clone(),
        source: format!(
            "measured by `avery lut profile` on flood-synth val scenes 0..{scenes} (base seed 0): {} Insight requests; uncompressed split Average IoU {:.4} (gIoU {:.4}, cIoU {:.4}); Context answer accuracy {:.4}; times are medians on the profiling machine's CPU",
            u.samples, u.avg_iou, u.giou, u.ciou, report.answer_accuracy
        ),
        command,
        commit,
        val_scenes: Some(scenes as u64),
        context_payload_bytes: Some(context_bytes.iter().sum::<f64>() / context_bytes.len().max(1) as f64),
        tiers,
    })
}

/// One tier of a LUT check: the Average IoU the LUT says and what the weights give now.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TierCheck {
    /// The tier.
    pub name: String,
    /// The LUT's Average IoU.
    pub lut: f64,
    /// Recomputed on the same scenes.
    pub recomputed: f64,
}

impl TierCheck {
    /// How far apart they are.
    pub fn diff(&self) -> f64 {
        (self.recomputed - self.lut).abs()
    }
}

/// A LUT checked against the weights it claims to describe.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LutCheck {
    /// Validation scenes recomputed.
    pub scenes: usize,
    /// Per tier, in the LUT's order.
    pub tiers: Vec<TierCheck>,
    /// The largest |difference| allowed.
    pub tolerance: f64,
}

impl LutCheck {
    /// The largest |difference|.
    pub fn worst(&self) -> f64 {
        self.tiers.iter().map(TierCheck::diff).fold(0.0, f64::max)
    }

    /// Every tier within the tolerance.
    pub fn agrees(&self) -> bool {
        self.worst() <= self.tolerance
    }
}

/// Recomputes each tier's Average IoU on the scenes the LUT was measured on (or `scenes`) and
/// compares: the LUT must be the weights' own.
pub fn verify_lut(
    model: &AveryModel,
    lut: &Lut,
    scenes: Option<usize>,
    tolerance: f64,
) -> crate::Result<LutCheck> {
    lut.check_model(&model.config().name)
        .map_err(|e| crate::Error::Recipe(e.to_string()))?;
    let n = scenes
        .or(lut.val_scenes.map(|n| n as usize))
        .ok_or_else(|| {
            crate::Error::Recipe(
                "the LUT does not say how many scenes it was measured on: pass --scenes".into(),
            )
        })?;
    let report = evaluate(model, Split::Val, 0, n, true)?;
    let tiers = lut
        .tiers
        .iter()
        .map(|t| {
            let got = report
                .tiers
                .iter()
                .find(|r| r.name == t.name)
                .ok_or_else(|| crate::Error::Recipe(format!("model has no tier {}", t.name)))?;
            Ok(TierCheck {
                name: t.name.clone(),
                lut: t.avg_iou,
                recomputed: got.scores.avg_iou,
            })
        })
        .collect::<crate::Result<Vec<_>>>()?;
    Ok(LutCheck {
        scenes: n,
        tiers,
        tolerance,
    })
}

#[cfg(test)]
mod check_tests {
    use super::*;

    #[test]
    fn a_check_agrees_only_within_its_tolerance() {
        let tier = |d: f64| TierCheck {
            name: "t".into(),
            lut: 0.5,
            recomputed: 0.5 + d,
        };
        let check = |tol| LutCheck {
            scenes: 1,
            tiers: vec![tier(0.004), tier(-0.009)],
            tolerance: tol,
        };
        assert!((check(0.01).worst() - 0.009).abs() < 1e-12);
        assert!(check(0.01).agrees());
        assert!(!check(0.005).agrees());
        assert!(LutCheck {
            scenes: 1,
            tiers: vec![],
            tolerance: 0.0
        }
        .agrees());
    }
}
