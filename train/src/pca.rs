//! PCA initialisation of a bottleneck: it starts as the best linear projection of the split
//! activation onto its kept channels, so distillation refines a good code instead of searching
//! from random weights (on avery-tiny the distillation loss starts ~100x lower).

use avery_model::AveryModel;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

/// Batches of activations the statistics come from (8 scenes each: 8192 tokens for avery-tiny).
const PCA_BATCHES: u64 = 4;
/// Batch numbers far from any training step, so the statistics use scenes of their own.
const PCA_BATCH_BASE: u64 = 9_000_000;

/// Eigen-decomposition of a symmetric `n x n` matrix (cyclic Jacobi): eigenvalues in decreasing
/// order and the matching eigenvectors as columns of a row-major `n x n` matrix.
pub fn eigen_symmetric(mut a: Vec<f64>, n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut v = vec![0f64; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    let scale: f64 = a.iter().map(|x| x * x).sum::<f64>().max(f64::MIN_POSITIVE);
    for _sweep in 0..50 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).map(move |j| (i, j)))
            .filter(|(i, j)| i != j)
            .map(|(i, j)| a[i * n + j].powi(2))
            .sum();
        if off <= 1e-24 * scale {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq == 0.0 {
                    continue;
                }
                let theta = (a[q * n + q] - a[p * n + p]) / (2.0 * apq);
                let t = if theta == 0.0 {
                    1.0
                } else {
                    theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt())
                };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (akp, akq) = (a[k * n + p], a[k * n + q]);
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (a[p * n + k], a[q * n + k]);
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
                for k in 0..n {
                    let (vkp, vkq) = (v[k * n + p], v[k * n + q]);
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| a[j * n + j].total_cmp(&a[i * n + i]));
    let values = order.iter().map(|&i| a[i * n + i]).collect();
    let mut vectors = vec![0f64; n * n];
    for (col, &i) in order.iter().enumerate() {
        for r in 0..n {
            vectors[r * n + col] = v[r * n + i];
        }
    }
    (values, vectors)
}

/// `[out, in, kernel, kernel]` weights whose centre tap is the `[out, in]` row-major `matrix`
/// and whose other taps are zero: the convolution starts as that per-position projection.
fn centre_tap(
    matrix: &[f32],
    out: usize,
    inp: usize,
    kernel: usize,
    dev: &Device,
) -> candle_core::Result<Tensor> {
    let taps = kernel * kernel;
    let mut w = vec![0f32; out * inp * taps];
    for (i, &m) in matrix.iter().enumerate().take(out * inp) {
        w[i * taps + taps / 2] = m;
    }
    Tensor::from_vec(w, (out, inp, kernel, kernel), dev)
}

/// Kernel side of the convolution weight `name` (`[out, in, k, k]`).
fn kernel_of(vars: &VarMap, name: &str) -> candle_core::Result<usize> {
    let data = vars.data().lock().expect("var map lock");
    let var = data
        .get(name)
        .ok_or_else(|| candle_core::Error::Msg(format!("no variable {name}")))?;
    var.as_tensor().dim(3)
}

fn set(vars: &VarMap, name: &str, t: Tensor) -> candle_core::Result<()> {
    let data = vars.data().lock().expect("var map lock");
    let var = data
        .get(name)
        .ok_or_else(|| candle_core::Error::Msg(format!("no variable {name}")))?;
    var.set(&t.to_dtype(DType::F32)?.reshape(var.shape())?)
}

/// Sets the bottleneck whose variables are `{prefix}encoder.{0,2}.*` and `{prefix}decoder.{0,2}.*`
/// in `vars` (keeping `kept` channels of the activation after block `k`) to the PCA projection
/// and back. Its GELUs are made near-linear by shifting their inputs well above zero
/// (`gelu(x + b) ~ x + b`), and the shifts cancel in the next layer. Returns the fraction of the
/// activation's variance the kept components hold.
pub fn pca_init(
    model: &AveryModel,
    vars: &VarMap,
    prefix: &str,
    k: usize,
    kept: usize,
    seed: u64,
) -> crate::Result<f64> {
    let cfg = model.config();
    let dev = model.device();
    let enc = model.image_encoder();
    let c = cfg.image.embed_dim;
    let mut rows: Vec<f32> = Vec::new();
    for i in 0..PCA_BATCHES {
        let batch = crate::train_batch(cfg, seed, 50_000, PCA_BATCH_BASE + i, 8, 1, dev)?;
        rows.extend(
            enc.head(&batch.pixels, k)?
                .detach()
                .flatten_all()?
                .to_vec1::<f32>()?,
        );
    }
    let n = (rows.len() / c).max(1);
    let mut mean = vec![0f64; c];
    for r in rows.chunks(c) {
        for (m, &x) in mean.iter_mut().zip(r) {
            *m += x as f64 / n as f64;
        }
    }
    let mut cov = vec![0f64; c * c];
    let mut max_dev = 0f64;
    let mut centred = vec![0f64; c];
    for r in rows.chunks(c) {
        for i in 0..c {
            centred[i] = r[i] as f64 - mean[i];
            max_dev = max_dev.max(centred[i].abs());
        }
        for i in 0..c {
            for j in i..c {
                cov[i * c + j] += centred[i] * centred[j] / n as f64;
            }
        }
    }
    for i in 0..c {
        for j in 0..i {
            cov[i * c + j] = cov[j * c + i];
        }
    }
    let (values, vectors) = eigen_symmetric(cov, c);
    let total: f64 = values.iter().map(|v| v.max(0.0)).sum();
    let kept_variance = if total > 0.0 {
        values[..kept].iter().map(|v| v.max(0.0)).sum::<f64>() / total
    } else {
        0.0
    };
    let shift = (max_dev + 4.0) as f32;
    let basis: Vec<f32> = (0..c)
        .flat_map(|r| (0..kept).map(move |col| (r, col)))
        .map(|(r, col)| vectors[r * c + col] as f32)
        .collect();
    let v = Tensor::from_vec(basis.clone(), (c, kept), dev)?; // [C, k]
    let mu = Tensor::from_vec(mean.iter().map(|&m| m as f32).collect::<Vec<_>>(), c, dev)?;
    // Encoder: h = gelu(x + shift) ~ x + shift (the centre tap of a wider kernel);
    // z = V^T (h - shift - mu).
    let identity: Vec<f32> = (0..c * c)
        .map(|i| if i / c == i % c { 1.0 } else { 0.0 })
        .collect();
    let first = format!("{prefix}encoder.0.weight");
    set(
        vars,
        &first,
        centre_tap(&identity, c, c, kernel_of(vars, &first)?, dev)?,
    )?;
    set(
        vars,
        &format!("{prefix}encoder.0.bias"),
        Tensor::full(shift, c, dev)?,
    )?;
    set(
        vars,
        &format!("{prefix}encoder.2.weight"),
        v.t()?.contiguous()?,
    )?;
    let shifted_mean = (mu.clone() + shift as f64)?.unsqueeze(1)?;
    set(
        vars,
        &format!("{prefix}encoder.2.bias"),
        v.t()?.matmul(&shifted_mean)?.squeeze(1)?.neg()?,
    )?;
    // Decoder: the 3x3 convolution's centre tap is V, then gelu(V z + mu + shift) - shift.
    set(
        vars,
        &format!("{prefix}decoder.0.weight"),
        centre_tap(&basis, c, kept, 3, dev)?,
    )?;
    set(
        vars,
        &format!("{prefix}decoder.0.bias"),
        (mu + shift as f64)?,
    )?;
    set(
        vars,
        &format!("{prefix}decoder.2.weight"),
        Tensor::eye(c, DType::F32, dev)?,
    )?;
    set(
        vars,
        &format!("{prefix}decoder.2.bias"),
        Tensor::full(-shift, c, dev)?,
    )?;
    Ok(kept_variance)
}

#[cfg(test)]
mod tests {
    use super::{eigen_symmetric, pca_init};
    use avery_model::weights::SeededVarMap;
    use avery_model::{bottleneck_prefix, AveryModel, ModelConfig};
    use candle_core::{Device, Tensor};

    #[test]
    fn a_wider_encoder_kernel_starts_as_the_same_pca_projection() {
        let dev = Device::Cpu;
        let side = ModelConfig::avery_tiny().image.img_size;
        let pixels = Tensor::randn(0f32, 1.0, (1, 3, side, side), &dev).unwrap();
        let restored = |kernel: usize| {
            let cfg = ModelConfig {
                bottleneck_encoder_kernel: kernel,
                ..ModelConfig::avery_tiny()
            };
            let vars = SeededVarMap::new(3);
            let model = AveryModel::new(&cfg, vars.builder(&dev)).unwrap();
            let tier = &cfg.tiers[1];
            let prefix = format!("{}.", bottleneck_prefix(cfg.split_block, tier.ratio));
            let kept = avery_model::kept_channels(tier.ratio, cfg.image.embed_dim);
            pca_init(&model, vars.varmap(), &prefix, cfg.split_block, kept, 0).unwrap();
            let act = model
                .image_encoder()
                .head(&pixels, cfg.split_block)
                .unwrap();
            let bn = model.bottleneck(&tier.name).unwrap();
            (bn.decode(&bn.encode(&act).unwrap()).unwrap(), act)
        };
        let (one, act) = restored(1);
        let (three, _) = restored(3);
        let gap = (&one - &three)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            gap < 1e-3,
            "3x3 and 1x1 encoders differ by {gap} after PCA init"
        );
        // ...and both are a real projection, not the identity.
        let err = (&one - &act)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(err > 1e-3, "a 10% bottleneck reconstructs exactly");
    }

    #[test]
    fn jacobi_recovers_a_known_spectrum() {
        // A = Q diag(5, 2, 1) Q^T for a rotation Q.
        let (c, s) = (0.6f64, 0.8f64);
        let q = [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0];
        let d = [1.0, 5.0, 2.0];
        let mut a = vec![0f64; 9];
        for i in 0..3 {
            for j in 0..3 {
                a[i * 3 + j] = (0..3).map(|k| q[i * 3 + k] * d[k] * q[j * 3 + k]).sum();
            }
        }
        let (values, vectors) = eigen_symmetric(a.clone(), 3);
        for (got, want) in values.iter().zip([5.0, 2.0, 1.0]) {
            assert!((got - want).abs() < 1e-9, "{values:?}");
        }
        // A v = lambda v for every column.
        for col in 0..3 {
            for r in 0..3 {
                let av: f64 = (0..3).map(|k| a[r * 3 + k] * vectors[k * 3 + col]).sum();
                assert!((av - values[col] * vectors[r * 3 + col]).abs() < 1e-9);
            }
        }
    }
}
