//! AdamW whose moments are named tensors, so a checkpoint can hold them and a resumed run
//! continues exactly (candle-nn's optimiser keeps its state private).

use std::collections::HashMap;

use candle_core::{DType, Tensor, Var};

/// AdamW over a named set of variables.
pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Steps taken (bias correction).
    pub t: u64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    weight_decay: f64,
}

impl AdamW {
    /// Zero moments for `vars`.
    pub fn new(vars: Vec<(String, Var)>, weight_decay: f64) -> candle_core::Result<Self> {
        let zeros = || {
            vars.iter()
                .map(|(_, v)| v.as_tensor().zeros_like())
                .collect::<candle_core::Result<Vec<_>>>()
        };
        // Two allocations: the fused step reads both moments at once.
        let (m, v) = (zeros()?, zeros()?);
        Ok(Self {
            vars,
            m,
            v,
            t: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
        })
    }

    /// One step at learning rate `lr`; returns the global gradient norm before clipping at `clip`.
    ///
    /// The variables are updated on every core, each in one pass ([`adamw_f32`]), with the same
    /// f32 roundings as [`Self::step_composed`]: a run gives the same weights to the last bit
    /// either way, so the speed-up is not a change of recipe.
    pub fn step(
        &mut self,
        grads: &candle_core::backprop::GradStore,
        lr: f64,
        clip: f64,
    ) -> candle_core::Result<f64> {
        let gs: Vec<Option<Tensor>> = self
            .vars
            .iter()
            .map(|(_, v)| grads.get(v.as_tensor()).cloned())
            .collect();
        let sizes: Vec<usize> = self.vars.iter().map(|(_, v)| v.elem_count()).collect();
        let ranges = crate::parallel::balanced_ranges(&sizes, crate::parallel::cores());
        // Each variable's squared norm as the composed step computes it, summed in the same order.
        let sq: Vec<Vec<f32>> = crate::parallel::map(ranges.len(), ranges.len(), |c| {
            gs[ranges[c].clone()]
                .iter()
                .flatten()
                .map(squared_sum)
                .collect()
        })?;
        let norm = sq
            .iter()
            .flatten()
            .fold(0f64, |acc, &x| acc + x as f64)
            .sqrt();
        let scale = if norm > clip { clip / norm } else { 1.0 };
        self.t += 1;
        let k = Coefficients::new(self, lr, scale);
        let (vars, m, v) = (&self.vars, &self.m, &self.v);
        let moments: Vec<Vec<Option<(Tensor, Tensor)>>> =
            crate::parallel::map(ranges.len(), ranges.len(), |c| {
                ranges[c]
                    .clone()
                    .map(|i| {
                        gs[i]
                            .as_ref()
                            .map(|g| update_one(&vars[i].1, g, &m[i], &v[i], &k))
                            .transpose()
                    })
                    .collect()
            })?;
        for (i, mv) in moments.into_iter().flatten().enumerate() {
            if let Some((m, v)) = mv {
                self.m[i] = m;
                self.v[i] = v;
            }
        }
        Ok(norm)
    }

    /// [`Self::step`] as candle ops, one variable after another: the reference the fused step
    /// is tested against, and what it falls back to for dtypes other than f32.
    pub fn step_composed(
        &mut self,
        grads: &candle_core::backprop::GradStore,
        lr: f64,
        clip: f64,
    ) -> candle_core::Result<f64> {
        let mut sq = 0f64;
        let gs: Vec<Option<Tensor>> = self
            .vars
            .iter()
            .map(|(_, v)| grads.get(v.as_tensor()).cloned())
            .collect();
        for g in gs.iter().flatten() {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
        let norm = sq.sqrt();
        let scale = if norm > clip { clip / norm } else { 1.0 };
        self.t += 1;
        let k = Coefficients::new(self, lr, scale);
        for (i, g) in gs.into_iter().enumerate() {
            let Some(g) = g else { continue };
            let (m, v) = composed_one(&self.vars[i].1, &g, &self.m[i], &self.v[i], &k)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(norm)
    }

    /// Moments as named tensors (`m.<var>`, `v.<var>`), for checkpoints.
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.insert(format!("m.{name}"), self.m[i].clone());
            out.insert(format!("v.{name}"), self.v[i].clone());
        }
        out
    }

    /// Restores moments saved by [`Self::state`]; missing entries stay zero.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, t: u64) {
        for (i, (name, _)) in self.vars.iter().enumerate() {
            if let (Some(m), Some(v)) = (
                state.get(&format!("m.{name}")),
                state.get(&format!("v.{name}")),
            ) {
                self.m[i] = m.clone();
                self.v[i] = v.clone();
            }
        }
        self.t = t;
    }
}

/// A step's scalars, in f64 as the composed ops take them.
struct Coefficients {
    scale: f64,
    b1: f64,
    b2: f64,
    c1: f64,
    c2: f64,
    eps: f64,
    lr: f64,
    decay: f64,
}

impl Coefficients {
    fn new(opt: &AdamW, lr: f64, scale: f64) -> Self {
        let (b1, b2) = (opt.beta1, opt.beta2);
        let c1 = 1.0 - b1.powi(opt.t as i32);
        let c2 = 1.0 - b2.powi(opt.t as i32);
        Self {
            scale,
            b1,
            b2,
            c1,
            c2,
            eps: opt.eps,
            lr,
            decay: 1.0 - lr * opt.weight_decay,
        }
    }
}

/// One variable's update as candle ops; returns its new moments.
fn composed_one(
    var: &Var,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
    k: &Coefficients,
) -> candle_core::Result<(Tensor, Tensor)> {
    // Detach: gradients carry the step's graph, and moments that kept it would chain
    // every step's graph together (unbounded memory).
    let g = (g.detach() * k.scale)?;
    let m = ((m * k.b1)? + (&g * (1.0 - k.b1))?)?;
    let v = ((v * k.b2)? + (g.sqr()? * (1.0 - k.b2))?)?;
    let update = ((&m / k.c1)? / ((&v / k.c2)?.sqrt()? + k.eps)?)?;
    let decayed = (var.as_tensor() * k.decay)?;
    var.set(&(decayed - (update * k.lr)?)?)?;
    Ok((m.detach(), v.detach()))
}

/// One variable's update: f32 in one pass, or the composed ops for other dtypes.
fn update_one(
    var: &Var,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
    k: &Coefficients,
) -> candle_core::Result<(Tensor, Tensor)> {
    let f32s = [var.as_tensor(), g, m, v]
        .iter()
        .all(|t| t.dtype() == DType::F32);
    if !f32s {
        return composed_one(var, g, m, v, k);
    }
    let shape = var.shape().clone();
    let n = shape.elem_count();
    let updated = {
        // Read in place where contiguous (always, in training); the guards go before `set`.
        let (gs, gl) = g.storage_and_layout();
        let (ms, ml) = m.storage_and_layout();
        let (vs, vl) = v.storage_and_layout();
        let (ws, wl) = var.as_tensor().storage_and_layout();
        match (
            contiguous_f32(&ws, wl),
            contiguous_f32(&gs, gl),
            contiguous_f32(&ms, ml),
            contiguous_f32(&vs, vl),
        ) {
            (Some(w), Some(g), Some(m), Some(v))
                if [w.len(), g.len(), m.len(), v.len()] == [n; 4] =>
            {
                Some(adamw_f32(w, g, m, v, k))
            }
            _ => None,
        }
    };
    let (w, m1, v1) = match updated {
        Some(u) => u,
        None => {
            let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
            let (w, g, m, v) = (flat(var.as_tensor())?, flat(g)?, flat(m)?, flat(v)?);
            if [g.len(), m.len(), v.len()] != [w.len(); 3] {
                return Err(candle_core::Error::Msg(format!(
                    "AdamW: a gradient or moment does not match its variable's {shape:?}"
                )));
            }
            adamw_f32(&w, &g, &m, &v, k)
        }
    };
    let device = var.device();
    var.set(&Tensor::from_vec(w, &shape, device)?)?;
    Ok((
        Tensor::from_vec(m1, &shape, device)?,
        Tensor::from_vec(v1, &shape, device)?,
    ))
}

/// The f32 elements of a contiguous CPU tensor, borrowed.
fn contiguous_f32<'a>(
    storage: &'a candle_core::Storage,
    layout: &candle_core::Layout,
) -> Option<&'a [f32]> {
    let candle_core::Storage::Cpu(cpu) = storage else {
        return None;
    };
    let (start, end) = layout.contiguous_offsets()?;
    cpu.as_slice::<f32>().ok()?.get(start..end)
}

/// A variable's squared gradient norm, as candle's ops compute it in the composed step.
fn squared_sum(g: &Tensor) -> candle_core::Result<f32> {
    g.sqr()?.sum_all()?.to_scalar::<f32>()
}

/// [`composed_one`] on f32 slices, rounding exactly as its ops do: each `tensor * f64`,
/// `tensor / f64` and `tensor + f64` is candle's affine map `x * a + b` with `a` and `b`
/// rounded to f32 (a division by `c` multiplies by `1 / c`), and Rust does not fuse a multiply
/// and an add into one rounding.
fn adamw_f32(
    w: &[f32],
    g: &[f32],
    m: &[f32],
    v: &[f32],
    k: &Coefficients,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let affine = |x: f32, a: f64, b: f64| x * a as f32 + b as f32;
    let (mut w1, mut m1, mut v1) = (
        Vec::with_capacity(w.len()),
        Vec::with_capacity(w.len()),
        Vec::with_capacity(w.len()),
    );
    for i in 0..w.len() {
        let g = affine(g[i], k.scale, 0.0);
        let mi = affine(m[i], k.b1, 0.0) + affine(g, 1.0 - k.b1, 0.0);
        let vi = affine(v[i], k.b2, 0.0) + affine(g * g, 1.0 - k.b2, 0.0);
        let update =
            affine(mi, 1.0 / k.c1, 0.0) / affine(affine(vi, 1.0 / k.c2, 0.0).sqrt(), 1.0, k.eps);
        w1.push(affine(w[i], k.decay, 0.0) - affine(update, k.lr, 0.0));
        m1.push(mi);
        v1.push(vi);
    }
    (w1, m1, v1)
}

/// Linear warm-up then cosine decay to 5% of `peak`.
pub fn learning_rate(step: u64, total: u64, warmup: u64, peak: f64) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let p = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    peak * (0.05 + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * p.min(1.0)).cos()))
}

/// An exponential moving average of a set of variables (Polyak averaging). Small, noisy batches
/// leave the last step's weights scattered around where training is heading; their average over
/// the last few hundred steps is a steadier estimate of it, and a run's result then depends less
/// on where its final steps happened to land.
pub struct Ema {
    vars: Vec<(String, Var)>,
    avg: Vec<Tensor>,
    decay: f64,
}

impl Ema {
    /// The decay it averages with.
    pub fn decay(&self) -> f64 {
        self.decay
    }

    /// Starts the average at the variables' current values.
    pub fn new(vars: Vec<(String, Var)>, decay: f64) -> candle_core::Result<Self> {
        let avg = vars
            .iter()
            .map(|(_, v)| v.as_tensor().detach().copy())
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { vars, avg, decay })
    }

    /// Folds in the variables' values after update `t` (1-based). The decay ramps up as
    /// `(1 + t) / (10 + t)` so the first steps, far from the end, do not linger in the average.
    pub fn update(&mut self, t: u64) -> candle_core::Result<()> {
        let d = self.decay.min((1 + t) as f64 / (10 + t) as f64);
        for (avg, (_, var)) in self.avg.iter_mut().zip(&self.vars) {
            *avg = ((&*avg * d)? + (var.as_tensor().detach() * (1.0 - d))?)?;
        }
        Ok(())
    }

    /// The average as named tensors (`ema.<var>`), for checkpoints.
    pub fn state(&self) -> HashMap<String, Tensor> {
        self.vars
            .iter()
            .zip(&self.avg)
            .map(|((name, _), avg)| (format!("ema.{name}"), avg.clone()))
            .collect()
    }

    /// Restores an average saved by [`Self::state`]; entries it lacks stay as they are.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>) {
        for (avg, (name, _)) in self.avg.iter_mut().zip(&self.vars) {
            if let Some(saved) = state.get(&format!("ema.{name}")) {
                *avg = saved.clone();
            }
        }
    }

    /// Sets every variable to its average.
    pub fn apply(&self) -> candle_core::Result<()> {
        for (avg, (_, var)) in self.avg.iter().zip(&self.vars) {
            var.set(avg)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn the_average_follows_the_ramped_decay_and_applies_in_place() {
        let var = Var::new(&[0f32, 2.0], &Device::Cpu).unwrap();
        let mut ema = Ema::new(vec![("w".into(), var.clone())], 0.5).unwrap();
        let mut expected = [0f32, 2.0];
        for (t, value) in [(1u64, [4f32, 4.0]), (2, [8.0, 0.0]), (3, [0.0, 8.0])] {
            var.set(&Tensor::new(&value, &Device::Cpu).unwrap())
                .unwrap();
            ema.update(t).unwrap();
            // (1 + t) / (10 + t) stays below 0.5 until t = 8, so these steps use the ramp.
            let d = (1 + t) as f32 / (10 + t) as f32;
            for (e, v) in expected.iter_mut().zip(value) {
                *e = d * *e + (1.0 - d) * v;
            }
        }
        let saved = ema.state();
        let mut restored = Ema::new(vec![("w".into(), var.clone())], 0.5).unwrap();
        restored.load_state(&saved);
        restored.apply().unwrap();
        let got = var.as_tensor().to_vec1::<f32>().unwrap();
        for (g, e) in got.iter().zip(expected) {
            assert!((g - e).abs() < 1e-6, "{got:?} against {expected:?}");
        }
    }

    /// The fused, parallel step must give the composed ops' weights and moments to the last bit
    /// (a speed-up, not a change of recipe), with and without clipping and weight decay, and
    /// leave a variable without a gradient as it is.
    #[test]
    fn the_fused_step_equals_the_composed_step_bit_for_bit() {
        let dev = Device::Cpu;
        let shapes: [&[usize]; 5] = [&[7, 5], &[1], &[64, 33], &[3, 2, 4], &[300]];
        let make = |seed: u64| -> Vec<(String, Var)> {
            shapes
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let t = Tensor::randn(0f32, 1.0, *s, &dev).unwrap();
                    let t = (t * (1.0 + seed as f64 + i as f64)).unwrap();
                    (format!("w{i}"), Var::from_tensor(&t).unwrap())
                })
                .collect()
        };
        for (clip, decay) in [(1.0, 0.01), (1e6, 0.0), (0.05, 0.1)] {
            let vars = make(1);
            let twins: Vec<(String, Var)> = vars
                .iter()
                .map(|(n, v)| {
                    (
                        n.clone(),
                        Var::from_tensor(&v.as_tensor().copy().unwrap()).unwrap(),
                    )
                })
                .collect();
            let mut fused = AdamW::new(vars.clone(), decay).unwrap();
            let mut composed = AdamW::new(twins.clone(), decay).unwrap();
            for step in 0..4 {
                // GradStore has no public constructor: d/dv sum(v * g) is exactly g.
                let (mut la, mut lb) = (
                    Tensor::zeros((), DType::F32, &dev).unwrap(),
                    Tensor::zeros((), DType::F32, &dev).unwrap(),
                );
                for (i, ((_, v), (_, w))) in vars.iter().zip(&twins).enumerate() {
                    if i == 1 && step % 2 == 0 {
                        continue; // no gradient this step
                    }
                    let g = Tensor::randn(0f32, 0.3 * (1 + i) as f32, v.shape(), &dev).unwrap();
                    la = (la + (v.as_tensor() * &g).unwrap().sum_all().unwrap()).unwrap();
                    lb = (lb + (w.as_tensor() * &g).unwrap().sum_all().unwrap()).unwrap();
                }
                let (a, b) = (la.backward().unwrap(), lb.backward().unwrap());
                assert!(a.get(vars[1].1.as_tensor()).is_none() == (step % 2 == 0));
                let lr = 1e-3 * (1 + step) as f64;
                let na = fused.step(&a, lr, clip).unwrap();
                let nb = composed.step_composed(&b, lr, clip).unwrap();
                assert_eq!(na.to_bits(), nb.to_bits(), "norm at step {step}");
                for ((name, v), (_, w)) in vars.iter().zip(&twins) {
                    let (x, y) = (
                        v.as_tensor()
                            .flatten_all()
                            .unwrap()
                            .to_vec1::<f32>()
                            .unwrap(),
                        w.as_tensor()
                            .flatten_all()
                            .unwrap()
                            .to_vec1::<f32>()
                            .unwrap(),
                    );
                    assert!(
                        x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()),
                        "{name} at step {step}, clip {clip}"
                    );
                }
                for (key, x) in fused.state() {
                    let y = &composed.state()[&key];
                    let (x, y) = (
                        x.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                        y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    );
                    assert!(
                        x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()),
                        "{key} at step {step}"
                    );
                }
            }
        }
    }
}
