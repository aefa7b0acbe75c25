//! Model configurations: the built-in `avery-tiny` and the full-size SAM / CLIP shapes.
//!
//! Every size in the model comes from here; nothing else in the crate hard-codes a dimension.

use serde::{Deserialize, Serialize};

/// SAM-style ViT image encoder (the Insight stream's backbone).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageEncoderConfig {
    /// Square input side in pixels.
    pub img_size: usize,
    /// Patch side in pixels.
    pub patch_size: usize,
    /// Token width `C` (the channels of the activation sent at the split).
    pub embed_dim: usize,
    /// Number of transformer blocks.
    pub depth: usize,
    /// Attention heads per block.
    pub num_heads: usize,
    /// MLP hidden width as a multiple of `embed_dim`.
    pub mlp_ratio: usize,
    /// Channels of the image embedding after the neck.
    pub out_chans: usize,
    /// Window side of windowed-attention blocks (in tokens).
    pub window_size: usize,
    /// Blocks with global attention; the others are windowed.
    pub global_attn_indexes: Vec<usize>,
    /// Decomposed relative position embeddings in attention (SAM: yes).
    pub use_rel_pos: bool,
}

impl ImageEncoderConfig {
    /// Tokens per side: `img_size / patch_size`.
    pub fn grid(&self) -> usize {
        self.img_size / self.patch_size
    }

    /// SAM ViT-B (`sam_vit_b_01ec64`): 12 blocks of width 768 at 1024x1024.
    pub fn sam_vit_b() -> Self {
        Self::sam(768, 12, 12, vec![2, 5, 8, 11])
    }

    /// SAM ViT-L: 24 blocks of width 1024.
    pub fn sam_vit_l() -> Self {
        Self::sam(1024, 24, 16, vec![5, 11, 17, 23])
    }

    /// SAM ViT-H: 32 blocks of width 1280.
    pub fn sam_vit_h() -> Self {
        Self::sam(1280, 32, 16, vec![7, 15, 23, 31])
    }

    fn sam(embed_dim: usize, depth: usize, num_heads: usize, global: Vec<usize>) -> Self {
        Self {
            img_size: 1024,
            patch_size: 16,
            embed_dim,
            depth,
            num_heads,
            mlp_ratio: 4,
            out_chans: 256,
            window_size: 14,
            global_attn_indexes: global,
            use_rel_pos: true,
        }
    }

    /// The built-in encoder: 128x128 frames, 16x16 tokens of width 96, 4 blocks.
    pub fn avery_tiny() -> Self {
        Self {
            img_size: 128,
            patch_size: 8,
            embed_dim: 96,
            depth: 4,
            num_heads: 4,
            mlp_ratio: 4,
            out_chans: 64,
            window_size: 8,
            global_attn_indexes: vec![1, 3],
            use_rel_pos: true,
        }
    }
}

/// CLIP-style ViT context encoder (the Context stream).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ContextEncoderConfig {
    /// Square input side of the low-resolution view.
    pub image_size: usize,
    /// Patch side in pixels.
    pub patch_size: usize,
    /// Token width.
    pub embed_dim: usize,
    /// Transformer layers.
    pub num_layers: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// MLP hidden width.
    pub intermediate_size: usize,
    /// Width of the pooled embedding after `visual_projection`.
    pub projection_dim: usize,
    /// Output channels of 3x3 stride-2 convolutions run before the patch embedding, which then
    /// patchifies their map in `patch_size / 2^len` patches (empty: CLIP's plain patchify).
    /// Small objects survive a non-linear, overlapping stem better than one linear projection
    /// of a 16 px patch.
    #[serde(default)]
    pub stem_channels: Vec<usize>,
}

impl ContextEncoderConfig {
    /// Patch side of the patch embedding over the stem's output.
    /// 0 when the stem has more halvings than the patch side allows.
    pub fn stem_patch(&self) -> usize {
        let halvings = self.stem_channels.len() as u32;
        match self.patch_size.checked_shr(halvings) {
            Some(p) if p > 0 && p.checked_shl(halvings) == Some(self.patch_size) => p,
            _ => 0,
        }
    }

    /// Tokens including the class token.
    pub fn num_tokens(&self) -> usize {
        (self.image_size / self.patch_size).pow(2) + 1
    }

    /// OpenAI CLIP ViT-L/14 at 224x224 (LISA's vision tower).
    pub fn clip_vit_l14() -> Self {
        Self {
            image_size: 224,
            patch_size: 14,
            embed_dim: 1024,
            num_layers: 24,
            num_heads: 16,
            intermediate_size: 4096,
            projection_dim: 768,
            stem_channels: vec![],
        }
    }

    /// The built-in context encoder: the 128x128 frame in 16x16 patches (64 tokens, as a 64 px
    /// view in 8 px patches would give, but small objects keep their pixels), width 64.
    pub fn avery_tiny() -> Self {
        Self {
            image_size: 128,
            patch_size: 16,
            embed_dim: 64,
            num_layers: 3,
            num_heads: 4,
            intermediate_size: 256,
            projection_dim: 64,
            stem_channels: vec![16, 32, 64],
        }
    }
}

/// Which implementation runs the context encoder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContextBackend {
    /// This crate's trainable layers (the built-in model).
    Own,
    /// candle-transformers' `ClipVisionTransformer` (full-size checkpoints, inference only).
    CandleTransformers,
}

/// Prompt tokenizer and text encoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TextConfig {
    /// Longest prompt in tokens (longer prompts are cut, with a warning).
    pub max_len: usize,
    /// Token width.
    pub dim: usize,
    /// Transformer layers.
    pub num_layers: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Buckets for words outside the vocabulary (hashed).
    pub oov_buckets: usize,
}

/// The fusion transformer that plays the multimodal LLM's role.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReasonerConfig {
    /// Token width.
    pub dim: usize,
    /// Transformer layers.
    pub num_layers: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Vision tokens attend only to each other, as the image tokens before the prompt in a
    /// causal LLM (LISA's) do, so a frame's vision states are computed once for all of its
    /// prompts instead of once per prompt. Configurations written before the field mix both ways.
    #[serde(default)]
    pub vision_prefix: bool,
}

/// SAM-style mask decoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MaskDecoderConfig {
    /// Two-way transformer depth.
    pub depth: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// MLP hidden width in the two-way transformer.
    pub mlp_dim: usize,
    /// Mask tokens (SAM: 4 = 1 + 3 multimask; LISA uses the first).
    pub num_mask_tokens: usize,
    /// Channels after the first and second upscaling (SAM: width/4 and width/8). Masks are a
    /// combination of the second's channels, so a narrow decoder needs more than width/8.
    #[serde(default)]
    pub upscale_channels: Option<(usize, usize)>,
    /// Channels of prompt-independent mask features made once per frame from the image
    /// embedding, each token drawing its own 4x4 block of output pixels (as HQ-SAM adds
    /// high-resolution features to SAM's): the hypernetwork weights them next to the upscaled
    /// channels, so every prompt of a frame shares them. 0: SAM's decoder.
    #[serde(default)]
    pub frame_channels: usize,
    /// The frame features are one map per subject (trained as such by the dense loss) and a
    /// prompt picks among them: a softmax over the hypernetwork's frame weights, scaled by a
    /// learned gate that starts at 0, so training begins from SAM's decoder. False: the weights
    /// are free, as in HQ-SAM.
    #[serde(default)]
    pub frame_select: bool,
    /// Side of a residual convolution over the upscaled channels at the mask's resolution
    /// (odd; 0: none, SAM's decoder). SAM's upscaling draws each output pixel from one token
    /// alone, so an object across a token border is drawn by two tokens that never see each
    /// other's pixels; the convolution lets neighbouring pixels agree. Its kernel starts at zero,
    /// so a decoder gains it without changing what it draws.
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub refine_kernel: usize,
}

fn is_zero_usize(x: &usize) -> bool {
    *x == 0
}

impl MaskDecoderConfig {
    /// Channels after each upscaling step for a decoder of width `dim`.
    pub fn upscale(&self, dim: usize) -> (usize, usize) {
        self.upscale_channels.unwrap_or((dim / 4, dim / 8))
    }
}

/// Bottleneck tiers: one learned bottleneck per compression ratio, at one split block.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TierConfig {
    /// Operator-facing tier name (e.g. `high_accuracy`).
    pub name: String,
    /// Compression ratio `r`: the bottleneck keeps `round(r * C)` channels.
    pub ratio: f64,
    /// Quantization levels per channel on the wire (2..=256; codes stay one byte each and
    /// zstd's entropy stage turns fewer levels into fewer bytes). Configurations written before
    /// the field use 256.
    #[serde(default = "full_levels")]
    pub levels: u16,
    /// How the quantizer picks each channel's step. Configurations written before the field
    /// use [`QuantStep::PerChannel`].
    #[serde(default)]
    pub step: QuantStep,
    /// The CLIP features an Insight packet of this tier carries: patch tokens averaged in
    /// `context_pool x context_pool` blocks of the encoder's grid (the class token and the
    /// pooled embedding always travel whole; the server repeats each block back). 1 sends the
    /// whole grid; the side must divide the grid's. Configurations written before the field
    /// use 1.
    #[serde(default = "whole_grid")]
    pub context_pool: u16,
}

fn full_levels() -> u16 {
    256
}

fn whole_grid() -> u16 {
    1
}

/// How a tier's quantizer spaces each channel's codes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QuantStep {
    /// Every channel spans all `levels` codes between its own minimum and maximum.
    #[default]
    PerChannel,
    /// One step for every channel of a frame: the widest channel spans `levels` codes and a
    /// narrower one fewer, so the low-variance channels cost few bits (the equal-distortion
    /// allocation that reverse water-filling gives Gaussian channels).
    Shared,
}

/// A whole model: every part and the split it runs with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Configuration name, e.g. `avery-tiny`.
    pub name: String,
    /// Insight encoder.
    pub image: ImageEncoderConfig,
    /// Context encoder.
    pub context: ContextEncoderConfig,
    /// Which implementation runs the context encoder.
    pub context_backend: ContextBackend,
    /// Prompt side.
    pub text: TextConfig,
    /// Reasoner.
    pub reasoner: ReasonerConfig,
    /// Mask decoder.
    pub decoder: MaskDecoderConfig,
    /// Block after which the drone splits the Insight encoder (the paper: 1).
    pub split_block: usize,
    /// Insight tiers, best fidelity first.
    pub tiers: Vec<TierConfig>,
    /// Tail blocks (from `split_block` on) each tier owns a copy of, trained with its bottleneck;
    /// they cost the drone nothing. Configurations written before this field own one.
    #[serde(default = "one")]
    pub tier_tail_blocks: usize,
    /// Kernel of each bottleneck's first encoder convolution (odd; 1: per position, as before
    /// the field existed).
    #[serde(default = "one")]
    pub bottleneck_encoder_kernel: usize,
}

fn one() -> usize {
    1
}

/// The paper's three tiers: r = 0.25, 0.10, 0.05.
pub fn paper_tiers() -> Vec<TierConfig> {
    [
        ("high_accuracy", 0.25),
        ("balanced", 0.10),
        ("high_throughput", 0.05),
    ]
    .into_iter()
    .map(|(name, ratio)| TierConfig {
        name: name.to_string(),
        ratio,
        levels: 256,
        step: QuantStep::PerChannel,
        context_pool: 1,
    })
    .collect()
}

impl ModelConfig {
    /// The built-in model, small enough to train on two CPU cores.
    pub fn avery_tiny() -> Self {
        Self {
            name: "avery-tiny".into(),
            image: ImageEncoderConfig::avery_tiny(),
            context: ContextEncoderConfig::avery_tiny(),
            context_backend: ContextBackend::Own,
            text: TextConfig {
                max_len: 32,
                dim: 64,
                num_layers: 2,
                num_heads: 4,
                oov_buckets: 64,
            },
            reasoner: ReasonerConfig {
                dim: 96,
                num_layers: 3,
                num_heads: 4,
                vision_prefix: true,
            },
            decoder: MaskDecoderConfig {
                depth: 2,
                num_heads: 4,
                mlp_dim: 256,
                num_mask_tokens: 1,
                upscale_channels: Some((32, 16)),
                frame_channels: 0,
                frame_select: false,
                // Lets pixels across a token border agree: 1.9 points uncompressed with a mask
                // phase (train/EXPERIMENTS.md, "A refining convolution").
                refine_kernel: 3,
            },
            split_block: 1,
            // More channels at fewer levels, each tier at the fewest levels within about a point
            // of its best (train/EXPERIMENTS.md, "Levels per tier" and "Levels at the knee"),
            // one step for all of a frame's channels ("One step for every channel"). The CLIP
            // tokens cost the reasoner under 0.3 points averaged 4x4 but are most of a packet
            // ("What an Insight packet carries"): the lower tiers send them pooled, so the tiers
            // trade bytes as the paper's do.
            tiers: paper_tiers()
                .into_iter()
                .zip([(24, 1), (24, 2), (64, 4)])
                .map(|(t, (levels, context_pool))| TierConfig {
                    levels,
                    step: QuantStep::Shared,
                    context_pool,
                    ..t
                })
                .collect(),
            tier_tail_blocks: 1,
            bottleneck_encoder_kernel: 1,
        }
    }

    /// LISA-7B's vision side: SAM ViT-H image encoder and CLIP ViT-L/14 (reasoner untrained).
    pub fn lisa_vit_h() -> Self {
        Self::full("sam-vit-h+clip-vit-l14", ImageEncoderConfig::sam_vit_h())
    }

    /// SAM ViT-B image encoder and CLIP ViT-L/14 (reasoner untrained).
    pub fn sam_vit_b() -> Self {
        Self::full("sam-vit-b+clip-vit-l14", ImageEncoderConfig::sam_vit_b())
    }

    fn full(name: &str, image: ImageEncoderConfig) -> Self {
        Self {
            name: name.into(),
            image,
            context: ContextEncoderConfig::clip_vit_l14(),
            context_backend: ContextBackend::CandleTransformers,
            text: TextConfig {
                max_len: 64,
                dim: 256,
                num_layers: 2,
                num_heads: 8,
                oov_buckets: 256,
            },
            reasoner: ReasonerConfig {
                dim: 256,
                num_layers: 4,
                num_heads: 8,
                vision_prefix: true,
            },
            decoder: MaskDecoderConfig {
                depth: 2,
                num_heads: 8,
                mlp_dim: 2048,
                num_mask_tokens: 4,
                upscale_channels: None,
                frame_channels: 0,
                frame_select: false,
                refine_kernel: 0,
            },
            split_block: 1,
            tiers: paper_tiers(),
            tier_tail_blocks: 1,
            bottleneck_encoder_kernel: 1,
        }
    }

    /// Looks a preset up by name (`avery-tiny`, `sam-vit-b`, `sam-vit-h`).
    pub fn by_name(name: &str) -> Option<Self> {
        match name {
            "avery-tiny" => Some(Self::avery_tiny()),
            "sam-vit-b" | "sam-vit-b+clip-vit-l14" => Some(Self::sam_vit_b()),
            "sam-vit-h" | "lisa-vit-h" | "sam-vit-h+clip-vit-l14" => Some(Self::lisa_vit_h()),
            _ => None,
        }
    }

    /// Checks the invariants the layers rely on.
    pub fn validate(&self) -> crate::Result<()> {
        let err = |m: String| Err(crate::Error::Config(m));
        let im = &self.image;
        if im.patch_size == 0 || im.window_size == 0 || !im.img_size.is_multiple_of(im.patch_size) {
            return err(format!(
                "img_size {} must be a multiple of a non-zero patch_size {} (window_size {} > 0)",
                im.img_size, im.patch_size, im.window_size
            ));
        }
        if !im.embed_dim.is_multiple_of(im.num_heads) {
            return err(format!(
                "embed_dim {} not divisible by {} heads",
                im.embed_dim, im.num_heads
            ));
        }
        if im.global_attn_indexes.iter().any(|&i| i >= im.depth) {
            return err(format!(
                "global_attn_indexes {:?} beyond depth {}",
                im.global_attn_indexes, im.depth
            ));
        }
        if self.split_block > im.depth {
            return err(format!(
                "split_block {} > depth {}",
                self.split_block, im.depth
            ));
        }
        let cx = &self.context;
        if !cx.image_size.is_multiple_of(cx.patch_size)
            || !cx.embed_dim.is_multiple_of(cx.num_heads)
        {
            return err("context encoder sizes are inconsistent".into());
        }
        if cx.stem_patch() == 0 {
            return err(format!("context patch_size {} is not a multiple of 2^{} (one halving per stem convolution)", cx.patch_size, cx.stem_channels.len()));
        }
        if !self.reasoner.dim.is_multiple_of(self.reasoner.num_heads)
            || !self.text.dim.is_multiple_of(self.text.num_heads)
        {
            return err("reasoner/text width not divisible by heads".into());
        }
        if !im.out_chans.is_multiple_of(self.decoder.num_heads) || !im.out_chans.is_multiple_of(8) {
            return err("decoder width must divide by heads and by 8".into());
        }
        if self.decoder.refine_kernel.is_multiple_of(2) && self.decoder.refine_kernel != 0 {
            return err(format!(
                "decoder refine_kernel {} is not odd",
                self.decoder.refine_kernel
            ));
        }
        if self.bottleneck_encoder_kernel.is_multiple_of(2) {
            return err(format!(
                "bottleneck_encoder_kernel {} is not odd",
                self.bottleneck_encoder_kernel
            ));
        }
        for t in &self.tiers {
            if !(t.ratio > 0.0 && t.ratio <= 1.0) {
                return err(format!(
                    "tier {} has ratio {} outside (0, 1]",
                    t.name, t.ratio
                ));
            }
        }
        Ok(())
    }
}
