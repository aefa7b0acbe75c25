//! The split LISA-style vision-language model of AVERY mesh, in candle.
//!
//! Drone side: [`ImageEncoder::head`] to the split block, a tier's [`Bottleneck`] encoder and
//! 8-bit [`QuantizedLatent`] codes (Insight stream), and the [`ContextEncoder`] (Context stream).
//! Server side: the bottleneck decoder, [`ImageEncoder::tail`], the prompt side, the
//! [`Reasoner`] and the [`MaskDecoder`]. [`metrics`] scores masks and answers as LISA does.
//! No file or network I/O happens here except reading and writing weights files in [`weights`].

mod attention;
mod bottleneck;
mod clip;
mod config;
mod conv;
mod decoder;
mod error;
pub mod losses;
pub mod metrics;
mod model;
mod nn;
mod preprocess;
mod reasoner;
mod sam;
mod text;
pub mod weights;

pub use bottleneck::{
    bottleneck_prefix, fake_quantize, fake_quantize_levels, fake_quantize_with, kept_channels,
    Bottleneck, QuantizedLatent, HEADER_BYTES, PER_CHANNEL_BYTES,
};
pub use clip::{ContextEncoder, ContextFeatures};
pub use config::{
    paper_tiers, ContextBackend, ContextEncoderConfig, ImageEncoderConfig, MaskDecoderConfig,
    ModelConfig, QuantStep, ReasonerConfig, TextConfig, TierConfig,
};
pub use conv::{Conv2d, ConvGeometry};
pub use decoder::{refine_masks, refine_masks_by_convolution, MaskDecoder, PixelUpscale};
pub use error::{Error, Result};
pub use model::{
    describe_mask, summary_count_prompts, AveryModel, InsightItem, MaskPrediction, TextAnswer,
};
pub use nn::{add_rows, gelu, gelu_recomputing, layer_norm, resize_bilinear};
pub use preprocess::{clip_pixels, sam_pixels};
pub use reasoner::{
    decode_answer, decode_answers, head_log_softmax, AnswerLayout, AnswerRanges, Decoded, Reasoner,
    ReasonerOutput,
};
pub use sam::{tier_block_name, ImageEncoder, TierTail};
pub use text::{TextEncoder, TokenBatch, Tokenizer};

/// Where the shipped weights of a configuration live (`model/weights/<name>.safetensors`).
pub fn default_weights_path(config_name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("weights")
        .join(format!("{config_name}.safetensors"))
}
