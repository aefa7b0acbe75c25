//! Model outputs to protocol packets and back. The drone builds [`ContextPacket`]s and
//! [`InsightPacket`]s here; the server turns them back into tensors and checks them against its
//! model (tier known, shapes right) before any compute. Nothing else knows both sides.

use avery_model::{AveryModel, ContextFeatures, QuantizedLatent};
use avery_protocol::{ContextPacket, InsightPacket, Q8Rows};
use candle_core::{Device, Tensor};

/// Why a packet does not fit the model.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The wire layer refused it.
    #[error(transparent)]
    Protocol(#[from] avery_protocol::Error),
    /// The model refused it.
    #[error(transparent)]
    Model(#[from] avery_model::Error),
    /// A tensor op failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// Shapes or tier that this model does not have.
    #[error("packet does not fit the model: {0}")]
    Mismatch(String),
}

/// Model features to the wire (per-row 8-bit codes; [`features_as_sent`] is the round trip),
/// the patch tokens averaged in `pool x pool` blocks (1: all of them; see
/// `TierConfig::context_pool`).
pub fn features_to_wire(
    f: &ContextFeatures,
    pool: usize,
) -> Result<avery_protocol::ContextFeatures, Error> {
    let pooled = f.pooled.squeeze(0)?;
    let tokens = pool_tokens(&f.tokens.squeeze(0)?, pool)?;
    Ok(avery_protocol::ContextFeatures {
        pooled: Q8Rows::encode(
            pooled.dims(),
            &pooled.to_dtype(candle_core::DType::F32)?.to_vec1::<f32>()?,
        )?,
        tokens: Q8Rows::encode(
            tokens.dims(),
            &tokens
                .to_dtype(candle_core::DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?,
        )?,
    })
}

/// Side of the square patch grid behind `tokens` rows (the class token first), if square.
fn grid_side(tokens: usize) -> Option<usize> {
    let patches = tokens.checked_sub(1)?;
    let g = (patches as f64).sqrt().round() as usize;
    (g * g == patches && g > 0).then_some(g)
}

/// `[1 + g*g, d]` tokens to `[1 + (g/pool)^2, d]`: the class token, then each `pool x pool`
/// block of the patch grid averaged (row-major, as the grid was).
fn pool_tokens(tokens: &Tensor, pool: usize) -> Result<Tensor, Error> {
    if pool == 1 {
        return Ok(tokens.clone());
    }
    let (n, d) = tokens.dims2()?;
    let g = grid_side(n)
        .filter(|g| pool > 0 && g.is_multiple_of(pool))
        .ok_or_else(|| {
            Error::Mismatch(format!(
                "{n} tokens are no square grid that {pool}x{pool} blocks tile"
            ))
        })?;
    let c = g / pool;
    let blocks = tokens
        .narrow(0, 1, n - 1)?
        .reshape((c, pool, c, pool, d))?
        .mean(3)?
        .mean(1)?
        .reshape((c * c, d))?;
    Ok(Tensor::cat(&[&tokens.narrow(0, 0, 1)?, &blocks], 0)?)
}

/// `[1 + c*c, d]` pooled tokens back to the model's `[1 + g*g, d]`: each block's mean repeated
/// over its patches.
fn unpool_tokens(tokens: &Tensor, g: usize) -> Result<Tensor, Error> {
    let (n, d) = tokens.dims2()?;
    let c = grid_side(n).unwrap_or(0);
    if c == g {
        return Ok(tokens.clone());
    }
    let pool = g / c;
    let patches = tokens
        .narrow(0, 1, n - 1)?
        .reshape((c, 1, c, 1, d))?
        .broadcast_as((c, pool, c, pool, d))?
        .reshape((g * g, d))?;
    Ok(Tensor::cat(&[&tokens.narrow(0, 0, 1)?, &patches], 0)?)
}

/// Wire features back to a batch of one, checked against the model's shapes (a pooled patch
/// grid must tile the model's).
pub fn features_from_wire(
    model: &AveryModel,
    f: &avery_protocol::ContextFeatures,
    device: &Device,
) -> Result<ContextFeatures, Error> {
    let cfg = &model.config().context;
    let want_pooled = [cfg.projection_dim as u32];
    let g = grid_side(cfg.num_tokens()).unwrap_or(0);
    let tiles = |rows: u32| grid_side(rows as usize).is_some_and(|c| g.is_multiple_of(c));
    let fits = f.pooled.shape == want_pooled
        && matches!(f.tokens.shape[..], [rows, width] if width == cfg.embed_dim as u32 && tiles(rows));
    if !fits {
        return Err(Error::Mismatch(format!(
            "context features {:?}/{:?}, model expects {want_pooled:?}/[1 + c*c, {}] with c dividing {g}",
            f.pooled.shape, f.tokens.shape, cfg.embed_dim
        )));
    }
    let pooled = Tensor::from_vec(f.pooled.decode()?, (1, cfg.projection_dim), device)?;
    let rows = f.tokens.shape[0] as usize;
    let tokens = Tensor::from_vec(f.tokens.decode()?, (rows, cfg.embed_dim), device)?;
    let tokens = unpool_tokens(&tokens, g)?.unsqueeze(0)?;
    Ok(ContextFeatures { pooled, tokens })
}

/// A frame's features as the server gets them in a Context packet: to the wire and back, so
/// evaluation and profiling score exactly what a worker sees.
pub fn features_as_sent(model: &AveryModel, f: &ContextFeatures) -> Result<ContextFeatures, Error> {
    features_from_wire(model, &features_to_wire(f, 1)?, f.tokens.device())
}

/// How finely an Insight packet of `tier` carries the patch tokens (`TierConfig::context_pool`).
pub fn tier_pool(model: &AveryModel, tier: &str) -> Result<usize, Error> {
    model
        .config()
        .tiers
        .iter()
        .find(|t| t.name == tier)
        .map(|t| t.context_pool as usize)
        .ok_or_else(|| Error::Mismatch(format!("the model has no tier {tier:?}")))
}

/// A frame's features as the server gets them in an Insight packet of `tier`.
pub fn tier_features_as_sent(
    model: &AveryModel,
    f: &ContextFeatures,
    tier: &str,
) -> Result<ContextFeatures, Error> {
    features_from_wire(
        model,
        &features_to_wire(f, tier_pool(model, tier)?)?,
        f.tokens.device(),
    )
}

/// The Insight packet of one frame at one tier (drone side), with the features it carries.
#[allow(clippy::too_many_arguments)]
pub fn insight_packet(
    model: &AveryModel,
    uav: &str,
    frame_id: u64,
    captured_at_ms: u64,
    intent_id: &str,
    prompt: &str,
    tier: &str,
    latent: &QuantizedLatent,
    features: &ContextFeatures,
    edge_ms: f32,
) -> Result<InsightPacket, Error> {
    Ok(InsightPacket {
        uav: uav.to_string(),
        frame_id,
        captured_at_ms,
        intent_id: intent_id.to_string(),
        prompt: prompt.to_string(),
        tier: tier.to_string(),
        split_block: model.config().split_block as u16,
        latent_coded: InsightPacket::compress_latent(&latent.to_bytes())?,
        features: features_to_wire(features, tier_pool(model, tier)?)?,
        preview_jpeg: None,
        edge_ms,
        // The agent numbers its packets and sets the deadline when it addresses one.
        packet_id: 0,
        deadline_ms: None,
        // The agent stamps where the frame was taken.
        position: None,
    })
}

/// A Context packet (drone side); `question` is `(intent id, prompt)` when it carries one.
pub fn context_packet(
    uav: &str,
    frame_id: u64,
    captured_at_ms: u64,
    question: Option<(&str, &str)>,
    features: &ContextFeatures,
    edge_ms: f32,
) -> Result<ContextPacket, Error> {
    Ok(ContextPacket {
        uav: uav.to_string(),
        frame_id,
        captured_at_ms,
        intent_id: question.map(|(id, _)| id.to_string()),
        prompt: question.map(|(_, p)| p.to_string()),
        features: features_to_wire(features, 1)?,
        preview_jpeg: None,
        edge_ms,
        // The agent numbers its packets and sets the deadline when it addresses one.
        packet_id: 0,
        deadline_ms: None,
        // The agent stamps where the frame was taken.
        position: None,
    })
}

/// Server side: the latent of an Insight packet, checked against the model's tier and split.
pub fn latent_from_packet(model: &AveryModel, p: &InsightPacket) -> Result<QuantizedLatent, Error> {
    let bottleneck = model.bottleneck(&p.tier)?;
    if p.split_block as usize != model.config().split_block {
        return Err(Error::Mismatch(format!(
            "split at block {}, model splits at {}",
            p.split_block,
            model.config().split_block
        )));
    }
    let (g, _, _) = model.image_encoder().activation_shape();
    // A header claiming more than the tier's latent is refused before it is decoded.
    let c = bottleneck.channels();
    let latent = QuantizedLatent::from_bytes(&p.latent_bytes_within(
        avery_model::HEADER_BYTES + avery_model::PER_CHANNEL_BYTES * c + c * g * g,
    )?)?;
    if latent.channels != bottleneck.channels() || latent.height != g || latent.width != g {
        return Err(Error::Mismatch(format!(
            "latent {}x{}x{} for tier {}, expected {}x{g}x{g}",
            latent.channels,
            latent.height,
            latent.width,
            p.tier,
            bottleneck.channels()
        )));
    }
    Ok(latent)
}

#[cfg(test)]
mod tests {
    use super::*;
    use avery_model::{default_weights_path, ModelConfig};
    use flood_synth::{scene_seed, Scene, SceneConfig, Split};

    fn model() -> AveryModel {
        let cfg = ModelConfig::avery_tiny();
        AveryModel::load(&cfg, &[default_weights_path(&cfg.name)], &Device::Cpu).unwrap()
    }

    fn scene(model: &AveryModel) -> Scene {
        let s = model.config().image.img_size as u32;
        Scene::generate(
            scene_seed(Split::Val, 0, 1),
            &SceneConfig {
                width: s,
                height: s,
            },
        )
    }

    fn frame_features(model: &AveryModel) -> ContextFeatures {
        model.context_features(&scene(model).image).unwrap()
    }

    #[test]
    fn a_pooled_grid_comes_back_as_its_block_means() {
        let model = model();
        let f = frame_features(&model);
        let wire = features_to_wire(&f, 2).unwrap();
        // 8x8 patches in 2x2 blocks: the class token and 16 means.
        assert_eq!(wire.tokens.shape, [17, 64]);
        let back = features_from_wire(&model, &wire, &Device::Cpu).unwrap();
        assert_eq!(back.tokens.dims(), f.tokens.dims());
        let t = f.tokens.squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        let b = back.tokens.squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        // The class token is sent whole; patch (0, 1) and (1, 0) carry block (0, 0)'s mean.
        let step = |row: usize| wire.tokens.steps[row].abs() + 1e-6;
        for col in 0..64 {
            assert!((b[0][col] - t[0][col]).abs() <= step(0));
            let mean = (t[1][col] + t[2][col] + t[9][col] + t[10][col]) / 4.0;
            for patch in [1, 2, 9, 10] {
                assert!((b[patch][col] - mean).abs() <= step(1), "patch {patch}");
            }
        }
        // Whole-grid features are the Context packet's, unchanged in shape.
        assert_eq!(features_to_wire(&f, 1).unwrap().tokens.shape, [65, 64]);
        assert_eq!(features_to_wire(&f, 8).unwrap().tokens.shape, [2, 64]);
    }

    #[test]
    fn grids_that_do_not_tile_the_models_are_refused() {
        let model = model();
        let f = frame_features(&model);
        // A pool that does not divide the 8x8 grid is refused on the drone.
        assert!(matches!(features_to_wire(&f, 3), Err(Error::Mismatch(_))));
        assert!(matches!(features_to_wire(&f, 0), Err(Error::Mismatch(_))));
        // On the server: 3x3 patches do not tile 8x8, 3 rows are no grid, and a 16x16 grid is
        // finer than the model's.
        for rows in [10u32, 3, 257] {
            let mut wire = features_to_wire(&f, 1).unwrap();
            wire.tokens =
                Q8Rows::encode(&[rows as usize, 64], &vec![0.5; rows as usize * 64]).unwrap();
            assert!(
                matches!(
                    features_from_wire(&model, &wire, &Device::Cpu),
                    Err(Error::Mismatch(_))
                ),
                "{rows} rows"
            );
        }
    }

    #[test]
    fn each_tier_sends_its_configured_grid() {
        let model = model();
        let f = frame_features(&model);
        for t in &model.config().tiers {
            let latent = model.insight_head(&scene(&model).image, &t.name).unwrap();
            let p = insight_packet(&model, "u", 1, 0, "i", "p", &t.name, &latent, &f, 0.0).unwrap();
            let side = 8 / t.context_pool as u32;
            assert_eq!(p.features.tokens.shape, [1 + side * side, 64], "{}", t.name);
        }
    }
}
