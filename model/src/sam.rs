//! SAM-style ViT image encoder that can be cut after any block.
//!
//! Tensor names mirror the official `segment_anything` checkpoints (`patch_embed.proj`,
//! `pos_embed`, `blocks.{i}.{norm1,attn.qkv,attn.proj,attn.rel_pos_h,attn.rel_pos_w,norm2,
//! mlp.lin1,mlp.lin2}`, `neck.{0..3}`), relative to the `VarBuilder` given (the full model puts
//! them under `image_encoder.`). Activations between blocks are `[B, H, W, C]` as in SAM.

use candle_core::{DType, Module, Tensor};
use candle_nn::VarBuilder;

use crate::config::ImageEncoderConfig;
use crate::conv::{Conv2d, ConvGeometry};
use crate::nn::{self, LayerNorm, LayerNorm2d, MlpBlock};
use crate::{Error, Result};

#[derive(Debug, Clone)]
struct Attention {
    qkv: candle_nn::Linear,
    proj: candle_nn::Linear,
    num_heads: usize,
    scale: f64,
    rel_pos: Option<(Tensor, Tensor)>,
}

impl Attention {
    fn new(
        dim: usize,
        num_heads: usize,
        use_rel_pos: bool,
        input_size: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let head_dim = dim / num_heads;
        let rel_pos = if use_rel_pos {
            let init = candle_nn::Init::Const(0.0);
            let h = vb.get_with_hints((2 * input_size - 1, head_dim), "rel_pos_h", init)?;
            let w = vb.get_with_hints((2 * input_size - 1, head_dim), "rel_pos_w", init)?;
            Some((h, w))
        } else {
            None
        };
        Ok(Self {
            qkv: nn::linear(dim, dim * 3, true, vb.pp("qkv"))?,
            proj: nn::linear(dim, dim, true, vb.pp("proj"))?,
            num_heads,
            scale: 1.0 / (head_dim as f64).sqrt(),
            rel_pos,
        })
    }

    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let (b, h, w, c) = xs.dims4()?;
        let hd = c / self.num_heads;
        let qkv = nn::apply_linear(&self.qkv, &xs.reshape((b, h * w, c))?)?
            .reshape((b, h * w, 3, self.num_heads, hd))?
            .permute((2, 0, 3, 1, 4))?
            .reshape((3, b * self.num_heads, h * w, hd))?;
        let q = qkv.get(0)?.contiguous()?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let mut attn = (&q * self.scale)?.matmul(&k.t()?)?;
        if let Some((rel_h, rel_w)) = &self.rel_pos {
            attn = add_decomposed_rel_pos(&attn, &q, rel_h, rel_w, (h, w))?;
        }
        let attn = nn::softmax_last(&attn)?;
        let out = attn
            .matmul(&v)?
            .reshape((b, self.num_heads, h, w, hd))?
            .permute((0, 2, 3, 1, 4))?
            .reshape((b, h * w, c))?;
        nn::apply_linear(&self.proj, &out)?.reshape((b, h, w, c))
    }
}

/// Relative positional embeddings for every (query, key) offset along one axis, interpolated
/// linearly when the checkpoint was trained at another resolution (as SAM does).
fn get_rel_pos(q_size: usize, k_size: usize, rel_pos: &Tensor) -> candle_core::Result<Tensor> {
    let max_rel_dist = 2 * q_size.max(k_size) - 1;
    let len = rel_pos.dim(0)?;
    let resized = if len != max_rel_dist {
        let m = nn::interpolation_matrix(len, max_rel_dist, rel_pos.device())?
            .to_dtype(rel_pos.dtype())?;
        m.matmul(rel_pos)?
    } else {
        rel_pos.clone()
    };
    let q_scale = (k_size as f64 / q_size as f64).max(1.0);
    let k_scale = (q_size as f64 / k_size as f64).max(1.0);
    let mut idx = Vec::with_capacity(q_size * k_size);
    for qi in 0..q_size {
        for ki in 0..k_size {
            let rel = qi as f64 * q_scale - ki as f64 * k_scale + (k_size as f64 - 1.0) * k_scale;
            idx.push(rel as u32);
        }
    }
    let idx = Tensor::from_vec(idx, q_size * k_size, rel_pos.device())?;
    resized.index_select(&idx, 0)?.reshape((q_size, k_size, ()))
}

fn add_decomposed_rel_pos(
    attn: &Tensor,
    q: &Tensor,
    rel_pos_h: &Tensor,
    rel_pos_w: &Tensor,
    (h, w): (usize, usize),
) -> candle_core::Result<Tensor> {
    let r_h = get_rel_pos(h, h, rel_pos_h)?; // [h, k_h, c]
    let r_w = get_rel_pos(w, w, rel_pos_w)?; // [w, k_w, c]
    let (b, _, dim) = q.dims3()?;
    let r_q = q.reshape((b, h, w, dim))?;
    // einsum("bhwc,hkc->bhwk"), batched over the row index h.
    let rel_h = r_q
        .permute((1, 0, 2, 3))?
        .contiguous()?
        .reshape((h, b * w, dim))?
        .matmul(&r_h.transpose(1, 2)?.contiguous()?)?
        .reshape((h, b, w, h))?
        .permute((1, 0, 2, 3))?
        .contiguous()?;
    // einsum("bhwc,wkc->bhwk"), batched over the column index w.
    let rel_w = r_q
        .permute((2, 0, 1, 3))?
        .contiguous()?
        .reshape((w, b * h, dim))?
        .matmul(&r_w.transpose(1, 2)?.contiguous()?)?
        .reshape((w, b, h, w))?
        .permute((1, 2, 0, 3))?
        .contiguous()?;
    // attn[b, q, (kh, kw)] += rel_h[b, q, kh] + rel_w[b, q, kw], written as matmuls with 0/1
    // expansion matrices: exact, and its backward is a matmul rather than a broadcast reduction.
    let (eh, ew) = expansion_matrices(h, w, q.device())?;
    let bias = (rel_h.reshape((b, h * w, h))?.broadcast_matmul(&eh)?
        + rel_w.reshape((b, h * w, w))?.broadcast_matmul(&ew)?)?;
    attn + bias
}

/// `E_h [h, h*w]` with `E_h[i, i*w + j] = 1` and `E_w [w, h*w]` with `E_w[j, i*w + j] = 1`.
fn expansion_matrices(
    h: usize,
    w: usize,
    device: &candle_core::Device,
) -> candle_core::Result<(Tensor, Tensor)> {
    let mut eh = vec![0f32; h * h * w];
    let mut ew = vec![0f32; w * h * w];
    for i in 0..h {
        for j in 0..w {
            eh[i * h * w + i * w + j] = 1.0;
            ew[j * h * w + i * w + j] = 1.0;
        }
    }
    Ok((
        Tensor::from_vec(eh, (h, h * w), device)?,
        Tensor::from_vec(ew, (w, h * w), device)?,
    ))
}

#[derive(Debug, Clone)]
struct Block {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    mlp: MlpBlock,
    window_size: usize,
}

impl Block {
    fn new(cfg: &ImageEncoderConfig, index: usize, vb: VarBuilder) -> Result<Self> {
        let window_size = if cfg.global_attn_indexes.contains(&index) {
            0
        } else {
            cfg.window_size
        };
        let attn_size = if window_size == 0 {
            cfg.grid()
        } else {
            window_size
        };
        Ok(Self {
            norm1: LayerNorm::new(cfg.embed_dim, 1e-6, vb.pp("norm1"))?,
            attn: Attention::new(
                cfg.embed_dim,
                cfg.num_heads,
                cfg.use_rel_pos,
                attn_size,
                vb.pp("attn"),
            )?,
            norm2: LayerNorm::new(cfg.embed_dim, 1e-6, vb.pp("norm2"))?,
            mlp: MlpBlock::new(cfg.embed_dim, cfg.embed_dim * cfg.mlp_ratio, vb.pp("mlp"))?,
            window_size,
        })
    }

    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let shortcut = xs;
        let normed = self.norm1.forward(xs)?;
        let attended = if self.window_size > 0 {
            let hw = (normed.dim(1)?, normed.dim(2)?);
            let (windows, padded) = window_partition(&normed, self.window_size)?;
            let out = self.attn.forward(&windows)?;
            window_unpartition(&out, self.window_size, padded, hw)?
        } else {
            self.attn.forward(&normed)?
        };
        let xs = (attended + shortcut)?;
        &xs + self.mlp.forward(&self.norm2.forward(&xs)?)?
    }
}

fn window_partition(xs: &Tensor, ws: usize) -> candle_core::Result<(Tensor, (usize, usize))> {
    let (b, h, w, c) = xs.dims4()?;
    let pad_h = (ws - h % ws) % ws;
    let pad_w = (ws - w % ws) % ws;
    let mut xs = xs.clone();
    if pad_h > 0 {
        xs = xs.pad_with_zeros(1, 0, pad_h)?;
    }
    if pad_w > 0 {
        xs = xs.pad_with_zeros(2, 0, pad_w)?;
    }
    let (hp, wp) = (h + pad_h, w + pad_w);
    let windows = xs
        .reshape((b, hp / ws, ws, wp / ws, ws, c))?
        .transpose(2, 3)?
        .contiguous()?
        .reshape((b * (hp / ws) * (wp / ws), ws, ws, c))?;
    Ok((windows, (hp, wp)))
}

fn window_unpartition(
    windows: &Tensor,
    ws: usize,
    (hp, wp): (usize, usize),
    (h, w): (usize, usize),
) -> candle_core::Result<Tensor> {
    let c = windows.dim(3)?;
    let b = windows.dim(0)? / ((hp / ws) * (wp / ws));
    let mut xs = windows
        .reshape((b, hp / ws, wp / ws, ws, ws, c))?
        .transpose(2, 3)?
        .contiguous()?
        .reshape((b, hp, wp, c))?;
    if hp > h {
        xs = xs.narrow(1, 0, h)?;
    }
    if wp > w {
        xs = xs.narrow(2, 0, w)?;
    }
    xs.contiguous()
}

/// A tier's own copies of the first tail blocks: the server runs them in place of the shared
/// blocks `k..k + n` on activations restored from that tier's bottleneck, so each tier's tail can
/// adapt to what its bottleneck loses (the shared blocks after them stay shared).
#[derive(Debug, Clone, Default)]
pub struct TierTail(Vec<Block>);

impl TierTail {
    /// Blocks this tier owns (0: it runs the shared tail).
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether the tier runs the shared tail unchanged.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

/// Name, relative to a tier's `decoder`, of its copy of tail block `k + j`: `block`, `block1`, ...
/// (the first keeps the name it had when tiers owned one block, so those weights still load).
pub fn tier_block_name(j: usize) -> String {
    if j == 0 {
        "block".into()
    } else {
        format!("block{j}")
    }
}

/// The Insight encoder. `head(x, k)` runs on the drone, `tail(a, k)` on the server.
#[derive(Debug, Clone)]
pub struct ImageEncoder {
    cfg: ImageEncoderConfig,
    patch_embed: nn::PatchEmbed,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    neck_conv1: Conv2d,
    neck_ln1: LayerNorm2d,
    neck_conv2: Conv2d,
    neck_ln2: LayerNorm2d,
}

impl ImageEncoder {
    /// Builds the encoder from `vb` (official SAM names relative to it).
    pub fn new(cfg: &ImageEncoderConfig, vb: VarBuilder) -> Result<Self> {
        let patch_embed = nn::PatchEmbed::new(
            3,
            cfg.embed_dim,
            cfg.patch_size,
            true,
            vb.pp("patch_embed").pp("proj"),
        )?;
        let g = cfg.grid();
        let pos_embed = vb.get_with_hints((1, g, g, cfg.embed_dim), "pos_embed", nn::EMBED_INIT)?;
        let blocks = (0..cfg.depth)
            .map(|i| Block::new(cfg, i, vb.pp("blocks").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let neck = vb.pp("neck");
        let pointwise = ConvGeometry {
            kernel: 1,
            stride: 1,
            padding: 0,
        };
        let same3x3 = ConvGeometry {
            kernel: 3,
            stride: 1,
            padding: 1,
        };
        Ok(Self {
            cfg: cfg.clone(),
            patch_embed,
            pos_embed,
            blocks,
            neck_conv1: Conv2d::new(cfg.embed_dim, cfg.out_chans, pointwise, false, neck.pp("0"))?,
            neck_ln1: LayerNorm2d::new(cfg.out_chans, 1e-6, neck.pp("1"))?,
            neck_conv2: Conv2d::new(cfg.out_chans, cfg.out_chans, same3x3, false, neck.pp("2"))?,
            neck_ln2: LayerNorm2d::new(cfg.out_chans, 1e-6, neck.pp("3"))?,
        })
    }

    /// The configuration this encoder was built with.
    pub fn config(&self) -> &ImageEncoderConfig {
        &self.cfg
    }

    /// Shape `[H, W, C]` of the activation after any block (the same for every `k`).
    pub fn activation_shape(&self) -> (usize, usize, usize) {
        (self.cfg.grid(), self.cfg.grid(), self.cfg.embed_dim)
    }

    fn check_pixels(&self, pixels: &Tensor) -> Result<()> {
        let s = self.cfg.img_size;
        match pixels.dims() {
            [_, 3, h, w] if *h == s && *w == s => Ok(()),
            d => Err(Error::BadShape {
                what: "encoder input",
                expected: format!("[B, 3, {s}, {s}]"),
                got: format!("{d:?}"),
            }),
        }
    }

    fn check_activation(&self, act: &Tensor) -> Result<()> {
        let (h, w, c) = self.activation_shape();
        match act.dims() {
            [_, ah, aw, ac] if (*ah, *aw, *ac) == (h, w, c) => Ok(()),
            d => Err(Error::BadShape {
                what: "split activation",
                expected: format!("[B, {h}, {w}, {c}]"),
                got: format!("{d:?}"),
            }),
        }
    }

    fn check_k(&self, k: usize) -> Result<()> {
        if k > self.cfg.depth {
            return Err(Error::SplitOutOfRange {
                k,
                depth: self.cfg.depth,
            });
        }
        Ok(())
    }

    fn embed(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        nn::add_rows(&self.patch_embed.forward(pixels)?, &self.pos_embed)
    }

    fn neck(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let xs = self
            .neck_ln1
            .forward_channels_last(&self.neck_conv1.forward_channels_last(xs)?)?;
        let xs = self
            .neck_ln2
            .forward_channels_last(&self.neck_conv2.forward_channels_last(&xs)?)?;
        xs.permute((0, 3, 1, 2))?.contiguous()
    }

    /// Drone side: patch embedding, position embedding and blocks `0..k`.
    /// Returns the `[B, H, W, C]` activation sent at split `k`.
    pub fn head(&self, pixels: &Tensor, k: usize) -> Result<Tensor> {
        self.check_pixels(pixels)?;
        self.check_k(k)?;
        let mut xs = self.embed(pixels)?;
        for block in &self.blocks[..k] {
            xs = block.forward(&xs)?;
        }
        Ok(xs)
    }

    /// Runs blocks `from..to` on an activation (for sweeps that reuse a prefix).
    pub fn blocks(&self, act: &Tensor, from: usize, to: usize) -> Result<Tensor> {
        self.check_activation(act)?;
        self.check_k(to)?;
        let mut xs = act.clone();
        for block in &self.blocks[from.min(to)..to] {
            xs = block.forward(&xs)?;
        }
        Ok(xs)
    }

    /// Server side: blocks `k..depth` and the neck. Returns the `[B, out_chans, H, W]` image embedding.
    pub fn tail(&self, act: &Tensor, k: usize) -> Result<Tensor> {
        self.check_activation(act)?;
        self.check_k(k)?;
        let mut xs = act.clone();
        for block in &self.blocks[k..] {
            xs = block.forward(&xs)?;
        }
        Ok(self.neck(&xs)?)
    }

    /// A [`TierTail`] for split `k` of up to `n` blocks (fewer when the encoder ends first), each
    /// under `vb.pp(tier_block_name(j))` with block `k + j`'s names relative to it.
    pub fn tier_tail(&self, k: usize, n: usize, vb: VarBuilder) -> Result<TierTail> {
        self.check_k(k)?;
        let n = n.min(self.cfg.depth - k);
        let blocks = (0..n)
            .map(|j| Block::new(&self.cfg, k + j, vb.pp(tier_block_name(j))))
            .collect::<Result<Vec<_>>>()?;
        Ok(TierTail(blocks))
    }

    /// Like [`Self::tail`], with the tier's own blocks in place of the first shared ones.
    pub fn tail_through(&self, own: &TierTail, act: &Tensor, k: usize) -> Result<Tensor> {
        self.check_activation(act)?;
        self.check_k(k)?;
        let mut xs = act.clone();
        for block in own
            .0
            .iter()
            .chain(&self.blocks[(k + own.len()).min(self.cfg.depth)..])
        {
            xs = block.forward(&xs)?;
        }
        Ok(self.neck(&xs)?)
    }

    /// The unsplit encoder, written as its own loop so split tests compare two code paths.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        self.check_pixels(pixels)?;
        let mut xs = self.embed(pixels)?;
        for block in &self.blocks {
            xs = block.forward(&xs)?;
        }
        Ok(self.neck(&xs)?)
    }

    /// Elements of the split activation for a batch of one, in f32 (what the drone would send raw).
    pub fn raw_activation_bytes(&self) -> usize {
        let (h, w, c) = self.activation_shape();
        h * w * c * DType::F32.size_in_bytes()
    }
}
