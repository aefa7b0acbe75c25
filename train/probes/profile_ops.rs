//! Forward/backward cost of single ops at the encoder's sizes.
use candle_core::{Device, Tensor, Var, D};
use std::time::Instant;

fn t(
    name: &str,
    f: impl Fn(&Tensor) -> candle_core::Result<Tensor>,
    x: &Var,
) -> anyhow::Result<()> {
    let mut r = (0.0, 0.0);
    for _ in 0..3 {
        let s = Instant::now();
        let y = f(x.as_tensor())?;
        let a = s.elapsed().as_secs_f64() * 1e3;
        let s = Instant::now();
        y.sqr()?.mean_all()?.backward()?;
        r = (a, s.elapsed().as_secs_f64() * 1e3);
    }
    println!("{name:<24} fwd {:.2} ms bwd {:.2} ms", r.0, r.1);
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let x = Var::randn(0f32, 1f32, (8, 16, 16, 96), &dev)?;
    let w = Tensor::randn(0f32, 1f32, (384, 96), &dev)?;
    let gamma = Tensor::ones(96, candle_core::DType::F32, &dev)?;
    t(
        "matmul 2048x96x384",
        |x| x.reshape((2048, 96))?.matmul(&w.t()?),
        &x,
    )?;
    t(
        "matmul contiguous w",
        |x| x.reshape((2048, 96))?.matmul(&w.t()?.contiguous()?),
        &x,
    )?;
    t("gelu_erf", |x| x.gelu_erf(), &x)?;
    t("gelu tanh", |x| x.gelu(), &x)?;
    t(
        "layernorm composed",
        |x| {
            let m = x.mean_keepdim(D::Minus1)?;
            let c = x.broadcast_sub(&m)?;
            let v = c.sqr()?.mean_keepdim(D::Minus1)?;
            c.broadcast_div(&(v + 1e-6)?.sqrt()?)?.broadcast_mul(&gamma)
        },
        &x,
    )?;
    let a = Var::randn(0f32, 1f32, (32, 256, 256), &dev)?;
    t(
        "softmax 32x256x256",
        |x| candle_nn::ops::softmax(x, D::Minus1),
        &a,
    )?;
    t(
        "attn reshape5d + bcast",
        |x| {
            let r = Tensor::randn(0f32, 1f32, (32, 16, 16, 16), &dev)?;
            x.reshape((32, 16, 16, 16, 16))?
                .broadcast_add(&r.unsqueeze(4)?)?
                .broadcast_add(&r.unsqueeze(3)?)?
                .reshape((32, 256, 256))
        },
        &a,
    )?;
    t(
        "permute+contiguous",
        |x| x.permute((0, 3, 1, 2))?.contiguous(),
        &x,
    )?;
    Ok(())
}
