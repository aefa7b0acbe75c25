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

/// Model features to the wire (per-row 8-bit codes; [`features_as_sent`] is the round trip).
pub fn features_to_wire(f: &ContextFeatures) -> Result<avery_protocol::ContextFeatures, Error> {
    let pooled = f.pooled.squeeze(0)?;
    let tokens = f.tokens.squeeze(0)?;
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

/// Wire features back to a batch of one, checked against the model's shapes.
pub fn features_from_wire(
    model: &AveryModel,
    f: &avery_protocol::ContextFeatures,
    device: &Device,
) -> Result<ContextFeatures, Error> {
    let cfg = &model.config().context;
    let want_pooled = [cfg.projection_dim as u32];
    let want_tokens = [cfg.num_tokens() as u32, cfg.embed_dim as u32];
    if f.pooled.shape != want_pooled || f.tokens.shape != want_tokens {
        return Err(Error::Mismatch(format!(
            "context features {:?}/{:?}, model expects {want_pooled:?}/{want_tokens:?}",
            f.pooled.shape, f.tokens.shape
        )));
    }
    let pooled = Tensor::from_vec(f.pooled.decode()?, (1, cfg.projection_dim), device)?;
    let tokens = Tensor::from_vec(
        f.tokens.decode()?,
        (1, cfg.num_tokens(), cfg.embed_dim),
        device,
    )?;
    Ok(ContextFeatures { pooled, tokens })
}

/// A frame's features as the server gets them: to the wire and back, so evaluation and
/// profiling score exactly what a worker sees.
pub fn features_as_sent(model: &AveryModel, f: &ContextFeatures) -> Result<ContextFeatures, Error> {
    features_from_wire(model, &features_to_wire(f)?, f.tokens.device())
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
        features: features_to_wire(features)?,
        preview_jpeg: None,
        edge_ms,
        // The agent numbers its packets and sets the deadline when it addresses one.
        packet_id: 0,
        deadline_ms: None,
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
        features: features_to_wire(features)?,
        preview_jpeg: None,
        edge_ms,
        // The agent numbers its packets and sets the deadline when it addresses one.
        packet_id: 0,
        deadline_ms: None,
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
