//! AdamW whose moments are named tensors, so a checkpoint can hold them and a resumed run
//! continues exactly (candle-nn's optimiser keeps its state private).

use std::collections::HashMap;

use candle_core::{Tensor, Var};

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
        let m = vars.iter().map(|(_, v)| v.as_tensor().zeros_like()).collect::<candle_core::Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Self { vars, m, v, t: 0, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay })
    }

    /// One step at learning rate `lr`; returns the global gradient norm before clipping at `clip`.
    pub fn step(&mut self, grads: &candle_core::backprop::GradStore, lr: f64, clip: f64) -> candle_core::Result<f64> {
        let mut sq = 0f64;
        let gs: Vec<Option<Tensor>> = self.vars.iter().map(|(_, v)| grads.get(v.as_tensor()).cloned()).collect();
        for g in gs.iter().flatten() {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
        let norm = sq.sqrt();
        let scale = if norm > clip { clip / norm } else { 1.0 };
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for (i, g) in gs.into_iter().enumerate() {
            let Some(g) = g else { continue };
            // Detach: gradients carry the step's graph, and moments that kept it would chain
            // every step's graph together (unbounded memory).
            let g = (g.detach() * scale)?;
            let m = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?;
            let v = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let var = &self.vars[i].1;
            let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + self.eps)?)?;
            let decayed = (var.as_tensor() * (1.0 - lr * self.weight_decay))?;
            var.set(&(decayed - (update * lr)?)?)?;
            self.m[i] = m.detach();
            self.v[i] = v.detach();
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
            if let (Some(m), Some(v)) = (state.get(&format!("m.{name}")), state.get(&format!("v.{name}"))) {
                self.m[i] = m.clone();
                self.v[i] = v.clone();
            }
        }
        self.t = t;
    }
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
    /// Starts the average at the variables' current values.
    pub fn new(vars: Vec<(String, Var)>, decay: f64) -> candle_core::Result<Self> {
        let avg = vars.iter().map(|(_, v)| v.as_tensor().detach().copy()).collect::<candle_core::Result<Vec<_>>>()?;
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
        self.vars.iter().zip(&self.avg).map(|((name, _), avg)| (format!("ema.{name}"), avg.clone())).collect()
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
            var.set(&Tensor::new(&value, &Device::Cpu).unwrap()).unwrap();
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
}
