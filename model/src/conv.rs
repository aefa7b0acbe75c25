//! A 2-D convolution as im2col and one matrix product, with a hand-written col2im backward.
//!
//! candle's CPU `conv2d` differentiates a strided convolution through a transposed convolution
//! and a second convolution whose kernel is the output gradient, both slow at the Context stem's
//! sizes (and it takes the transposed conv's output padding from the height alone, so inputs
//! whose sides differ in parity fail). Here the forward gathers channels-last patches in one
//! pass and multiplies once with candle's gemm; the backward scatters the patch gradient back in
//! one pass. Channels last is the layout of the model's token maps, so the encoder's neck and the
//! bottlenecks convolve them without transposes. Parameter names and initialisation are
//! `candle_nn::conv2d`'s, so checkpoints written with candle's layer load unchanged. Off CPU f32
//! it falls back to candle's conv.

use candle_core::{CpuStorage, Layout, Shape, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::nn::{add_rows, contiguous_f32, fused_ok};

/// Kernel side, stride and zero padding of a square convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeometry {
    /// Side of the square kernel.
    pub kernel: usize,
    /// Step between output pixels, in input pixels.
    pub stride: usize,
    /// Zeros added on every side.
    pub padding: usize,
}

impl ConvGeometry {
    /// Output side for an input side, or `None` when the kernel does not fit.
    pub fn output_side(&self, input: usize) -> Option<usize> {
        let padded = input + 2 * self.padding;
        (self.stride > 0 && self.kernel > 0 && padded >= self.kernel)
            .then(|| (padded - self.kernel) / self.stride + 1)
    }
}

/// `[B, C_in, H, W] -> [B, C_out, H', W']`, as `candle_nn::Conv2d` with one group and no dilation.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    geometry: ConvGeometry,
}

impl Conv2d {
    /// `in_ch -> out_ch` with a `geometry.kernel`-sided kernel, loaded or initialised as
    /// `candle_nn::conv2d` (`bias`) or `candle_nn::conv2d_no_bias` would.
    pub fn new(
        in_ch: usize,
        out_ch: usize,
        geometry: ConvGeometry,
        bias: bool,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let bound = 1.0 / (in_ch as f64).sqrt();
        let bias = bias.then_some(Init::Uniform {
            lo: -bound,
            up: bound,
        });
        Self::with_init(
            in_ch,
            out_ch,
            geometry,
            bias,
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
            vb,
        )
    }

    /// [`Conv2d::new`] with the initialisation of a fresh kernel and bias given (`bias: None`: no bias).
    pub fn with_init(
        in_ch: usize,
        out_ch: usize,
        geometry: ConvGeometry,
        bias: Option<Init>,
        weight: Init,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        if geometry.kernel == 0 || geometry.stride == 0 {
            candle_core::bail!(
                "conv2d: kernel {} and stride {} must be positive",
                geometry.kernel,
                geometry.stride
            );
        }
        let k = geometry.kernel;
        let weight = vb.get_with_hints((out_ch, in_ch, k, k), "weight", weight)?;
        let bias = bias
            .map(|init| vb.get_with_hints(out_ch, "bias", init))
            .transpose()?;
        Ok(Self {
            weight,
            bias,
            geometry,
        })
    }

    /// The `[C_out, C_in, k, k]` kernel.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The `[C_out]` bias, if the layer has one.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// The same layer as candle's, for reference and for devices without the fused path.
    pub fn to_candle(&self) -> candle_nn::Conv2d {
        let g = self.geometry;
        let cfg = candle_nn::Conv2dConfig {
            padding: g.padding,
            stride: g.stride,
            ..Default::default()
        };
        candle_nn::Conv2d::new(self.weight.clone(), self.bias.clone(), cfg)
    }

    /// `[B, C_in, H, W] -> [B, C_out, H', W']`; the result is a channels-last tensor permuted to
    /// channels-first, so a following channel-wise op reads it without a copy.
    pub fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        if !fused_ok(xs) || !fused_ok(&self.weight) {
            return candle_core::Module::forward(&self.to_candle(), xs);
        }
        self.forward_channels_last(&xs.permute((0, 2, 3, 1))?)?
            .permute((0, 3, 1, 2))
    }

    /// `[B, H, W, C_in] -> [B, H', W', C_out]` (contiguous), the layout the model's token maps
    /// already have: no transposes around the product.
    pub fn forward_channels_last(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        if !fused_ok(xs) || !fused_ok(&self.weight) {
            let y = candle_core::Module::forward(&self.to_candle(), &xs.permute((0, 3, 1, 2))?)?;
            return y.permute((0, 2, 3, 1))?.contiguous();
        }
        let (b, h, w, c) = xs.dims4()?;
        let (out, in_ch, k, _) = self.weight.dims4()?;
        if c != in_ch {
            candle_core::bail!("conv2d: input has {c} channels, the kernel expects {in_ch}");
        }
        let g = self.geometry;
        let (Some(oh), Some(ow)) = (g.output_side(h), g.output_side(w)) else {
            candle_core::bail!(
                "conv2d: a {k}x{k} kernel with padding {} does not fit a {h}x{w} input",
                g.padding
            );
        };
        // One row per output pixel, columns in (dy, dx, c) order, so each kernel tap copies one
        // pixel's channels. A pointwise conv needs no gather: its rows are the pixels.
        let cols = if g
            == (ConvGeometry {
                kernel: 1,
                stride: 1,
                padding: 0,
            }) {
            xs.reshape((b * h * w, c))?
        } else {
            xs.contiguous()?
                .apply_op1(Im2Col { geometry: g })?
                .reshape((b * oh * ow, k * k * c))?
        };
        let kernel = self
            .weight
            .permute((0, 2, 3, 1))?
            .reshape((out, k * k * c))?;
        let mut y = cols.matmul(&kernel.t()?)?;
        if let Some(bias) = &self.bias {
            y = add_rows(&y, bias)?;
        }
        y.reshape((b, oh, ow, out))
    }
}

/// `[B, H, W, C]` -> `[B, H', W', k k C]` patches, zero outside the input.
struct Im2Col {
    geometry: ConvGeometry,
}

/// The input pixel that output pixel `o` reads at kernel offset `d`, if inside `0..side`.
fn source(o: usize, d: usize, g: ConvGeometry, side: usize) -> Option<usize> {
    (o * g.stride + d)
        .checked_sub(g.padding)
        .filter(|&i| i < side)
}

/// Calls `f(patch, tap, pixel)` for every kernel tap that lands inside the input: `patch` is the
/// output pixel (a row of the patch matrix), `tap` is `dy * k + dx`, `pixel` the input pixel
/// `(b * H + y) * W + x` it reads. Im2col and its adjoint walk the same taps.
fn for_each_tap(
    g: ConvGeometry,
    batch: usize,
    (h, w): (usize, usize),
    (oh, ow): (usize, usize),
    mut f: impl FnMut(usize, usize, usize),
) {
    let k = g.kernel;
    for patch in 0..batch * oh * ow {
        let (b, oy, ox) = (patch / (oh * ow), patch / ow % oh, patch % ow);
        for dy in 0..k {
            let Some(iy) = source(oy, dy, g, h) else {
                continue;
            };
            for dx in 0..k {
                let Some(ix) = source(ox, dx, g, w) else {
                    continue;
                };
                f(patch, dy * k + dx, (b * h + iy) * w + ix);
            }
        }
    }
}

impl candle_core::CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "avery-im2col"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout)?;
        let &[b, h, w, c] = layout.dims() else {
            candle_core::bail!("im2col: expected [B, H, W, C], got {:?}", layout.dims())
        };
        let g = self.geometry;
        let k = g.kernel;
        let (Some(oh), Some(ow)) = (g.output_side(h), g.output_side(w)) else {
            candle_core::bail!("im2col: kernel does not fit {h}x{w}")
        };
        let row = k * k * c;
        let mut cols = vec![0f32; b * oh * ow * row];
        for_each_tap(g, b, (h, w), (oh, ow), |patch, tap, pixel| {
            cols[patch * row + tap * c..][..c].copy_from_slice(&x[pixel * c..][..c]);
        });
        Ok((CpuStorage::F32(cols), Shape::from((b, oh, ow, row))))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let (_, h, w, c) = arg.dims4()?;
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&Col2Im {
            geometry: self.geometry,
            channels: c,
            height: h,
            width: w,
        })?))
    }
}

/// The adjoint of [`Im2Col`]: each patch gradient added back onto the pixels it was read from.
struct Col2Im {
    geometry: ConvGeometry,
    channels: usize,
    height: usize,
    width: usize,
}

impl candle_core::CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "avery-col2im"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let cols = contiguous_f32(storage, layout)?;
        let &[b, oh, ow, row] = layout.dims() else {
            candle_core::bail!(
                "col2im: expected [B, H', W', k k C], got {:?}",
                layout.dims()
            )
        };
        let (g, c, h, w) = (self.geometry, self.channels, self.height, self.width);
        let k = g.kernel;
        if row != k * k * c {
            candle_core::bail!("col2im: rows of {row} for {c} channels and a {k}x{k} kernel");
        }
        let mut x = vec![0f32; b * h * w * c];
        for_each_tap(g, b, (h, w), (oh, ow), |patch, tap, pixel| {
            for (d, s) in x[pixel * c..][..c]
                .iter_mut()
                .zip(&cols[patch * row + tap * c..][..c])
            {
                *d += s;
            }
        });
        Ok((CpuStorage::F32(x), Shape::from((b, h, w, c))))
    }
}

/// `[B, H', W', k k]` per-tap values of a stride-1 convolution's output pixels, each added onto
/// the input pixel that tap reads: `[B, H, W, 1]`. With the kernel's taps reversed, that is the
/// sum over taps of each pixel's neighbours (see `MaskDecoder`'s refinement), one pass each way.
pub(crate) fn scatter_taps(
    per_tap: &Tensor,
    geometry: ConvGeometry,
    height: usize,
    width: usize,
) -> candle_core::Result<Tensor> {
    per_tap.contiguous()?.apply_op1(TapScatter(Col2Im {
        geometry,
        channels: 1,
        height,
        width,
    }))
}

/// [`Col2Im`] of one channel, differentiable: its adjoint is [`Im2Col`].
struct TapScatter(Col2Im);

impl candle_core::CustomOp1 for TapScatter {
    fn name(&self) -> &'static str {
        "avery-tap-scatter"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        self.0.cpu_fwd(storage, layout)
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&Im2Col {
            geometry: self.0.geometry,
        })?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Module, Var};

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    #[test]
    fn im2col_conv_equals_candles_conv_forward_and_backward() {
        let dev = Device::Cpu;
        // The stem's stride-2 3x3 on even and odd sides, the neck's stride-1 3x3, a 1x1 and a 5x5.
        // Height and width share a parity: candle's backward takes the transposed conv's output
        // padding from the height alone, so it fails on a 9x8 input (ours does not, below).
        let cases = [
            (3, 2, 1, 10, 8, true),
            (3, 2, 1, 9, 7, true),
            (3, 1, 1, 6, 5, false),
            (1, 1, 0, 5, 4, true),
            (5, 2, 2, 11, 9, false),
        ];
        for (kernel, stride, padding, h, w, bias) in cases {
            let geometry = ConvGeometry {
                kernel,
                stride,
                padding,
            };
            let varmap = candle_nn::VarMap::new();
            let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
            let conv = Conv2d::new(3, 4, geometry, bias, vb.pp("c")).unwrap();
            let x = Var::randn(0f32, 1f32, (2, 3, h, w), &dev).unwrap();
            let ours = conv.forward(x.as_tensor()).unwrap();
            let reference = conv.to_candle().forward(x.as_tensor()).unwrap();
            assert_eq!(ours.dims(), reference.dims(), "{geometry:?}");
            assert!(max_diff(&ours, &reference) < 1e-5, "{geometry:?}");
            let probe = Tensor::randn(0f32, 1f32, ours.dims(), &dev).unwrap();
            let g1 = (ours * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let g2 = (reference * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let mut params: Vec<Tensor> = varmap
                .all_vars()
                .iter()
                .map(|v| v.as_tensor().clone())
                .collect();
            params.push(x.as_tensor().clone());
            for p in &params {
                assert!(
                    max_diff(g1.get(p).unwrap(), g2.get(p).unwrap()) < 1e-4,
                    "{geometry:?} {:?}",
                    p.dims()
                );
            }
        }
    }

    #[test]
    fn a_stride_2_conv_differentiates_inputs_whose_sides_differ_in_parity() {
        let dev = Device::Cpu;
        let vb = VarBuilder::from_varmap(&candle_nn::VarMap::new(), DType::F32, &dev);
        let conv = Conv2d::new(
            2,
            3,
            ConvGeometry {
                kernel: 3,
                stride: 2,
                padding: 1,
            },
            true,
            vb,
        )
        .unwrap();
        let x = Var::randn(0f32, 1f32, (1, 2, 9, 8), &dev).unwrap();
        let y = conv.forward(x.as_tensor()).unwrap();
        assert!(max_diff(&y, &conv.to_candle().forward(x.as_tensor()).unwrap()) < 1e-5);
        let grads = y.sum_all().unwrap().backward().unwrap();
        assert_eq!(grads.get(x.as_tensor()).unwrap().dims(), &[1, 2, 9, 8]);
    }

    #[test]
    fn the_channels_last_path_is_the_same_convolution() {
        let dev = Device::Cpu;
        let vb = VarBuilder::from_varmap(&candle_nn::VarMap::new(), DType::F32, &dev);
        let conv = Conv2d::new(
            5,
            6,
            ConvGeometry {
                kernel: 3,
                stride: 2,
                padding: 1,
            },
            true,
            vb,
        )
        .unwrap();
        let x = Tensor::randn(0f32, 1f32, (2, 5, 8, 8), &dev).unwrap();
        let last = conv
            .forward_channels_last(&x.permute((0, 2, 3, 1)).unwrap())
            .unwrap();
        let want = conv
            .to_candle()
            .forward(&x)
            .unwrap()
            .permute((0, 2, 3, 1))
            .unwrap();
        assert!(last.is_contiguous());
        assert!(max_diff(&last, &want) < 1e-5);
    }

    #[test]
    fn checkpoints_of_candles_conv_load_under_the_same_names() {
        let dev = Device::Cpu;
        let varmap = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        candle_nn::conv2d(3, 8, 3, Default::default(), vb.pp("stem")).unwrap();
        let geometry = ConvGeometry {
            kernel: 3,
            stride: 2,
            padding: 1,
        };
        let ours = Conv2d::new(3, 8, geometry, true, vb.pp("stem")).unwrap();
        assert_eq!(
            varmap.all_vars().len(),
            2,
            "the same two tensors, not new ones"
        );
        assert_eq!(ours.weight().dims(), &[8, 3, 3, 3]);
    }

    #[test]
    fn a_kernel_larger_than_the_padded_input_is_an_error() {
        let dev = Device::Cpu;
        let vb = VarBuilder::from_varmap(&candle_nn::VarMap::new(), DType::F32, &dev);
        let conv = Conv2d::new(
            1,
            1,
            ConvGeometry {
                kernel: 5,
                stride: 1,
                padding: 0,
            },
            false,
            vb,
        )
        .unwrap();
        let err = conv
            .forward(&Tensor::zeros((1, 1, 3, 3), DType::F32, &dev).unwrap())
            .unwrap_err();
        assert!(err.to_string().contains("does not fit"), "{err}");
    }
}
