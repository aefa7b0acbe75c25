//! Operator prompts to tokens: a word-level tokenizer over a frozen vocabulary (words outside it
//! hash into a few buckets, so unseen words still get stable ids) and a small transformer encoder.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::attention::{Activation, EncoderLayer};
use crate::config::TextConfig;
use crate::nn::{self, LayerNorm};

/// The frozen vocabulary shipped with the weights: row `i + FIRST_WORD` of the embedding table
/// is line `i` of this file. Append only; never reorder.
const VOCAB: &str = include_str!("../assets/vocab.txt");

/// Id of padding.
pub const PAD: u32 = 0;
/// Id that starts every prompt (its hidden state is unused but keeps empty prompts non-empty).
pub const BOS: u32 = 1;
const FIRST_WORD: u32 = 2;

/// A tokenized batch: ids and a 0/1 mask, both `[B, L]`.
#[derive(Debug, Clone)]
pub struct TokenBatch {
    /// Token ids (`u32`).
    pub ids: Tensor,
    /// 1 for real tokens, 0 for padding (`f32`).
    pub mask: Tensor,
}

/// Word-level tokenizer with hashed out-of-vocabulary buckets.
#[derive(Debug, Clone)]
pub struct Tokenizer {
    words: std::collections::BTreeMap<String, u32>,
    oov_buckets: u32,
    max_len: usize,
}

impl Tokenizer {
    /// The shipped vocabulary with `cfg.oov_buckets` buckets.
    pub fn new(cfg: &TextConfig) -> Self {
        let words = VOCAB
            .lines()
            .map(str::trim)
            .filter(|w| !w.is_empty() && !w.starts_with('#'))
            .enumerate()
            .map(|(i, w)| (w.to_string(), FIRST_WORD + i as u32))
            .collect();
        Self {
            words,
            oov_buckets: cfg.oov_buckets as u32,
            max_len: cfg.max_len,
        }
    }

    /// Rows of the embedding table: specials, words, buckets.
    pub fn vocab_size(&self) -> usize {
        FIRST_WORD as usize + self.words.len() + self.oov_buckets as usize
    }

    /// Whether `word` (lowercase) has its own id.
    pub fn knows(&self, word: &str) -> bool {
        self.words.contains_key(word)
    }

    /// Lowercase words of a prompt: runs of letters and digits.
    pub fn words(prompt: &str) -> impl Iterator<Item = String> + '_ {
        prompt
            .split(|c: char| !c.is_alphanumeric())
            .filter(|w| !w.is_empty())
            .map(|w| w.to_lowercase())
    }

    /// Ids of one prompt, `BOS` first, cut to `max_len`.
    pub fn encode(&self, prompt: &str) -> Vec<u32> {
        let first_bucket = FIRST_WORD + self.words.len() as u32;
        let mut ids = vec![BOS];
        for w in Self::words(prompt) {
            if ids.len() == self.max_len {
                tracing::warn!(
                    max_len = self.max_len,
                    "prompt cut to the text encoder's length"
                );
                break;
            }
            let id = match self.words.get(&w) {
                Some(&id) => id,
                None => {
                    first_bucket + (fnv1a(w.as_bytes()) % self.oov_buckets.max(1) as u64) as u32
                }
            };
            ids.push(id);
        }
        ids
    }

    /// A padded batch of prompts.
    pub fn batch(&self, prompts: &[&str], device: &Device) -> candle_core::Result<TokenBatch> {
        let encoded: Vec<Vec<u32>> = prompts.iter().map(|p| self.encode(p)).collect();
        let len = encoded.iter().map(Vec::len).max().unwrap_or(1);
        let mut ids = Vec::with_capacity(encoded.len() * len);
        let mut mask = Vec::with_capacity(encoded.len() * len);
        for e in &encoded {
            for i in 0..len {
                ids.push(e.get(i).copied().unwrap_or(PAD));
                mask.push(if i < e.len() { 1f32 } else { 0f32 });
            }
        }
        let b = encoded.len();
        Ok(TokenBatch {
            ids: Tensor::from_vec(ids, (b, len), device)?,
            mask: Tensor::from_vec(mask, (b, len), device)?,
        })
    }
}

/// 64-bit FNV-1a: a fixed hash, so bucket ids never change between builds.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf29ce484222325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100000001b3)
    })
}

/// Transformer over prompt tokens.
#[derive(Debug, Clone)]
pub struct TextEncoder {
    token_embedding: candle_nn::Embedding,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    final_layer_norm: LayerNorm,
}

impl TextEncoder {
    /// Builds the encoder for a vocabulary of `vocab_size` rows.
    pub fn new(cfg: &TextConfig, vocab_size: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let table = vb.pp("token_embedding").get_with_hints(
            (vocab_size, cfg.dim),
            "weight",
            nn::EMBED_INIT,
        )?;
        let position_embedding = vb.pp("position_embedding").get_with_hints(
            (cfg.max_len, cfg.dim),
            "weight",
            nn::EMBED_INIT,
        )?;
        let layers = (0..cfg.num_layers)
            .map(|i| {
                EncoderLayer::new(
                    cfg.dim,
                    cfg.num_heads,
                    cfg.dim * 4,
                    Activation::Gelu,
                    1e-5,
                    vb.pp("encoder").pp("layers").pp(i),
                )
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            token_embedding: candle_nn::Embedding::new(table, cfg.dim),
            position_embedding,
            layers,
            final_layer_norm: LayerNorm::new(cfg.dim, 1e-5, vb.pp("final_layer_norm"))?,
        })
    }

    /// `[B, L, dim]` hidden states of a token batch.
    pub fn forward(&self, batch: &TokenBatch) -> candle_core::Result<Tensor> {
        use candle_core::Module;
        let (_, l) = batch.ids.dims2()?;
        let xs = self.token_embedding.forward(&batch.ids)?;
        let mut xs = nn::add_rows(&xs, &self.position_embedding.narrow(0, 0, l)?)?;
        let bias = nn::key_padding_bias(&batch.mask)?.to_dtype(DType::F32)?;
        for layer in &self.layers {
            xs = layer.forward(&xs, Some(&bias))?;
        }
        self.final_layer_norm.forward(&xs)
    }
}
