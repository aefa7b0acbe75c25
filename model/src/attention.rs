//! Multi-head attention and the pre-norm transformer layer shared by the CLIP-style context
//! encoder, the text encoder and the reasoner. Tensor names follow Hugging Face CLIP
//! (`self_attn.{q,k,v,out}_proj`, `layer_norm1`, `mlp.fc1`, `mlp.fc2`, `layer_norm2`), which are
//! also SAM's mask-decoder attention names.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;

use crate::nn::{self, LayerNorm};

/// Attention with separate q/k/v/out projections and an optional inner width (SAM's
/// `downsample_rate`).
#[derive(Debug, Clone)]
pub struct Attention {
    q_proj: candle_nn::Linear,
    k_proj: candle_nn::Linear,
    v_proj: candle_nn::Linear,
    out_proj: candle_nn::Linear,
    num_heads: usize,
    internal_dim: usize,
}

impl Attention {
    /// `embed_dim -> internal_dim` projections split over `num_heads`.
    pub fn new(
        embed_dim: usize,
        internal_dim: usize,
        num_heads: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            q_proj: nn::linear(embed_dim, internal_dim, true, vb.pp("q_proj"))?,
            k_proj: nn::linear(embed_dim, internal_dim, true, vb.pp("k_proj"))?,
            v_proj: nn::linear(embed_dim, internal_dim, true, vb.pp("v_proj"))?,
            out_proj: nn::linear(internal_dim, embed_dim, true, vb.pp("out_proj"))?,
            num_heads,
            internal_dim,
        })
    }

    fn heads(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let (b, l, _) = xs.dims3()?;
        xs.reshape((b, l, self.num_heads, self.internal_dim / self.num_heads))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// `q: [B, Lq, D]`, `k, v: [B, Lk, D]`; `bias` is added to the `[B, heads, Lq, Lk]` scores.
    pub fn forward(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        bias: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let q = self.heads(&nn::apply_linear(&self.q_proj, q)?)?;
        let k = self.heads(&nn::apply_linear(&self.k_proj, k)?)?;
        let v = self.heads(&nn::apply_linear(&self.v_proj, v)?)?;
        self.attend(&q, &k, &v, bias)
    }

    /// Projected keys and values of `xs: [B, L, D]`, split in heads (`[B, heads, L, D / heads]`
    /// each): computed once for a prefix that many query rows share.
    pub fn keys_values(&self, xs: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        Ok((
            self.heads(&nn::apply_linear(&self.k_proj, xs)?)?,
            self.heads(&nn::apply_linear(&self.v_proj, xs)?)?,
        ))
    }

    /// Self-attention of `xs: [B, L, D]` over itself and a prefix whose keys and values
    /// ([`Attention::keys_values`], one row per row of `xs`) come after its own; `bias` covers
    /// the `L + prefix` keys.
    pub fn forward_with_prefix(
        &self,
        xs: &Tensor,
        prefix: (&Tensor, &Tensor),
        bias: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let q = self.heads(&nn::apply_linear(&self.q_proj, xs)?)?;
        let (k, v) = self.keys_values(xs)?;
        let k = Tensor::cat(&[&k, prefix.0], 2)?;
        let v = Tensor::cat(&[&v, prefix.1], 2)?;
        self.attend(&q, &k, &v, bias)
    }

    /// Attention over queries, keys and values already in heads; `[B, Lq, internal_dim]` projected out.
    fn attend(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        bias: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let (b, _, lq, _) = q.dims4()?;
        let scale = 1.0 / ((self.internal_dim / self.num_heads) as f64).sqrt();
        let mut scores = (q * scale)?.matmul(&k.t()?)?;
        if let Some(bias) = bias {
            scores = scores.broadcast_add(bias)?;
        }
        let out = nn::softmax_last(&scores)?
            .matmul(v)?
            .transpose(1, 2)?
            .reshape((b, lq, self.internal_dim))?;
        nn::apply_linear(&self.out_proj, &out)
    }
}

/// Activation inside a transformer MLP.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// CLIP's `x * sigmoid(1.702 x)`.
    QuickGelu,
    /// Exact (erf) GELU.
    Gelu,
}

/// Pre-norm transformer encoder layer (CLIP layout).
#[derive(Debug, Clone)]
pub struct EncoderLayer {
    layer_norm1: LayerNorm,
    self_attn: Attention,
    layer_norm2: LayerNorm,
    fc1: candle_nn::Linear,
    fc2: candle_nn::Linear,
    activation: Activation,
}

impl EncoderLayer {
    /// A layer of width `dim` with an MLP of width `hidden`.
    pub fn new(
        dim: usize,
        num_heads: usize,
        hidden: usize,
        activation: Activation,
        eps: f64,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        Ok(Self {
            layer_norm1: LayerNorm::new(dim, eps, vb.pp("layer_norm1"))?,
            self_attn: Attention::new(dim, dim, num_heads, vb.pp("self_attn"))?,
            layer_norm2: LayerNorm::new(dim, eps, vb.pp("layer_norm2"))?,
            fc1: nn::linear(dim, hidden, true, vb.pp("mlp").pp("fc1"))?,
            fc2: nn::linear(hidden, dim, true, vb.pp("mlp").pp("fc2"))?,
            activation,
        })
    }

    /// `xs: [B, L, D]`; `bias` masks keys (see [`nn::key_padding_bias`]).
    pub fn forward(&self, xs: &Tensor, bias: Option<&Tensor>) -> candle_core::Result<Tensor> {
        let h = self.layer_norm1.forward(xs)?;
        let xs = (xs + self.self_attn.forward(&h, &h, &h, bias)?)?;
        self.feed_forward(&xs)
    }

    /// The layer over rows that share prefixes, as a causal LLM's prompt sees the image tokens
    /// before it while they never see the prompt: `prefixes: [S, P, D]` attend to themselves only;
    /// row `i` of `xs: [B, L, D]` attends to itself and to prefix `prefix_of[i]` (`[B]` u32), whose
    /// keys and values are projected once per prefix, not once per row. `bias` masks the `L + P`
    /// keys of `xs`. Returns `(xs, prefixes)` after the layer.
    pub fn forward_prefixed(
        &self,
        xs: &Tensor,
        bias: Option<&Tensor>,
        prefixes: &Tensor,
        prefix_of: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let hp = self.layer_norm1.forward(prefixes)?;
        let (k, v) = self.self_attn.keys_values(&hp)?;
        let q = self
            .self_attn
            .heads(&nn::apply_linear(&self.self_attn.q_proj, &hp)?)?;
        let prefixes = (prefixes + self.self_attn.attend(&q, &k, &v, None)?)?;
        let shared = (k.index_select(prefix_of, 0)?, v.index_select(prefix_of, 0)?);
        let h = self.layer_norm1.forward(xs)?;
        let xs = (xs
            + self
                .self_attn
                .forward_with_prefix(&h, (&shared.0, &shared.1), bias)?)?;
        Ok((self.feed_forward(&xs)?, self.feed_forward(&prefixes)?))
    }

    fn feed_forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let h = nn::apply_linear(&self.fc1, &self.layer_norm2.forward(xs)?)?;
        let h = match self.activation {
            Activation::QuickGelu => nn::quick_gelu(&h)?,
            Activation::Gelu => nn::gelu(&h)?,
        };
        xs + nn::apply_linear(&self.fc2, &h)?
    }
}
