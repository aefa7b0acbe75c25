//! Where parameters come from: seeded initialisation for training, strict loading of
//! safetensors checkpoints (ours or the official SAM / CLIP files), and the tensor manifest a
//! configuration expects, derived from the model code itself so it can never drift.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::{FanInOut, NormalOrUniform};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{Error, Result};

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf29ce484222325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100000001b3)
    })
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller; u1 in (0, 1] so the log is finite.
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// Values for `init` from a generator seeded by `(seed, name)`, so every tensor's initial value
/// depends only on the seed and its own name, never on construction order.
pub fn seeded_values(init: Init, shape: &Shape, seed: u64, name: &str) -> Vec<f32> {
    let n = shape.elem_count();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ fnv1a(name.as_bytes()));
    let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| {
        (0..n)
            .map(|_| (lo + (up - lo) * rng.random::<f64>()) as f32)
            .collect()
    };
    match init {
        Init::Const(v) => vec![v as f32; n],
        Init::Uniform { lo, up } => uniform(&mut rng, lo, up),
        Init::Randn { mean, stdev } => (0..n)
            .map(|_| (mean + stdev * normal(&mut rng)) as f32)
            .collect(),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let fan = match fan {
                FanInOut::FanIn | FanInOut::FanOut => fan.for_shape(shape).max(1),
            };
            let std = non_linearity.gain() / (fan as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(&mut rng, -bound, bound)
                }
                NormalOrUniform::Normal => {
                    (0..n).map(|_| (std * normal(&mut rng)) as f32).collect()
                }
            }
        }
    }
}

/// A `VarMap` whose new variables are initialised deterministically from a seed.
#[derive(Clone)]
pub struct SeededVarMap {
    seed: u64,
    map: VarMap,
}

impl SeededVarMap {
    /// An empty map.
    pub fn new(seed: u64) -> Self {
        Self {
            seed,
            map: VarMap::new(),
        }
    }

    /// The underlying map (for optimisers and saving).
    pub fn varmap(&self) -> &VarMap {
        &self.map
    }

    /// A builder that creates missing variables in this map (for training: results track gradients).
    pub fn builder(&self, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), DType::F32, device.clone())
    }

    /// A builder over detached copies of the variables created so far. Inference must use
    /// this (or loaded weights): results computed from `Var`s keep the whole graph alive, which
    /// at SAM scale is gigabytes per forward pass.
    pub fn frozen(&self, device: &Device) -> Result<VarBuilder<'static>> {
        let data = self
            .map
            .data()
            .lock()
            .map_err(|_| Error::Config("var map lock poisoned".into()))?;
        let tensors = data
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect();
        Ok(VarBuilder::from_tensors(tensors, DType::F32, device))
    }

    /// A builder over the variables created so far in which only the names `trainable` accepts
    /// are `Var`s; every other weight is a detached view of the same storage. candle's backward
    /// pass computes a gradient for every variable in the graph, so a training phase that
    /// freezes most of the model builds it over this and skips the frozen weights' gradients
    /// (the values, and so the loss and the trainable gradients, are the same).
    pub fn partly_frozen(
        &self,
        device: &Device,
        trainable: impl Fn(&str) -> bool,
    ) -> Result<VarBuilder<'static>> {
        let data = self
            .map
            .data()
            .lock()
            .map_err(|_| Error::Config("var map lock poisoned".into()))?;
        let tensors = data
            .iter()
            .map(|(k, v)| {
                (
                    k.clone(),
                    if trainable(k) {
                        v.as_tensor().clone()
                    } else {
                        v.as_tensor().detach()
                    },
                )
            })
            .collect();
        Ok(VarBuilder::from_tensors(tensors, DType::F32, device))
    }
}

/// Builds `T` with seeded random weights that do not track gradients (benchmarks, plumbing
/// checks): once to create the variables, once over their frozen copies.
pub fn seeded_inference<T>(
    seed: u64,
    device: &Device,
    build: impl Fn(VarBuilder<'static>) -> Result<T>,
) -> Result<T> {
    let vars = SeededVarMap::new(seed);
    build(vars.builder(device))?;
    build(vars.frozen(device)?)
}

impl SimpleBackend for SeededVarMap {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let data = self.map.data();
        let mut data = data
            .lock()
            .map_err(|_| candle_core::Error::Msg("var map lock poisoned".into()))?;
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!(
                    "variable {name} exists with shape {:?}, asked for {s:?}",
                    v.shape()
                );
            }
            return Ok(v.as_tensor().clone());
        }
        let values = seeded_values(h, &s, self.seed, name);
        let var = Var::from_tensor(&Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let data = self
            .map
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("var map lock poisoned".into()))?;
        data.get(name)
            .map(|v| v.as_tensor().clone())
            .ok_or_else(|| candle_core::Error::CannotFindTensor {
                path: name.to_string(),
            })
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.map
            .data()
            .lock()
            .map(|d| d.contains_key(name))
            .unwrap_or(false)
    }
}

/// Records the name and shape of every tensor a model asks for, handing out zero-cost
/// broadcast zeros (nothing is allocated, so even ViT-H's manifest is cheap).
#[derive(Clone, Default)]
struct Recorder {
    seen: Arc<Mutex<BTreeMap<String, Vec<usize>>>>,
}

impl SimpleBackend for Recorder {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Ok(mut seen) = self.seen.lock() {
            seen.insert(name.to_string(), s.dims().to_vec());
        }
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }
    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        Err(candle_core::Error::CannotFindTensor {
            path: name.to_string(),
        })
    }
    fn contains_tensor(&self, _name: &str) -> bool {
        // Say "present" so candle-transformers' CLIP reads `class_embedding` instead of inventing one.
        true
    }
}

/// Every `(name, shape)` that `build` asks its `VarBuilder` for.
pub fn manifest<T>(
    build: impl FnOnce(VarBuilder<'static>) -> Result<T>,
) -> Result<BTreeMap<String, Vec<usize>>> {
    let recorder = Recorder::default();
    let vb = VarBuilder::from_backend(Box::new(recorder.clone()), DType::F32, Device::Cpu);
    build(vb)?;
    let seen = recorder
        .seen
        .lock()
        .map_err(|_| Error::Config("manifest lock poisoned".into()))?;
    Ok(seen.clone())
}

/// Tensors of one or more safetensors files, merged (e.g. an official SAM file and a CLIP file).
pub fn read_checkpoints(paths: &[PathBuf], device: &Device) -> Result<HashMap<String, Tensor>> {
    let mut all = HashMap::new();
    for path in paths {
        let tensors = candle_core::safetensors::load(path, device).map_err(|e| match e {
            candle_core::Error::Io(source) => Error::Io {
                path: path.clone(),
                source,
            },
            other => Error::Config(format!("{}: {other}", path.display())),
        })?;
        for (name, t) in tensors {
            if all.insert(name.clone(), t).is_some() {
                return Err(Error::Config(format!(
                    "tensor {name} appears in more than one checkpoint"
                )));
            }
        }
    }
    Ok(all)
}

/// Checks that `tensors` has every name of `expected` with the right shape; reports all
/// problems at once. Extra tensors (e.g. CLIP's text tower) are fine.
pub fn check_against(
    expected: &BTreeMap<String, Vec<usize>>,
    tensors: &HashMap<String, Tensor>,
) -> Result<()> {
    let mut problems = Vec::new();
    for (name, shape) in expected {
        match tensors.get(name) {
            None => problems.push(format!("missing {name} {shape:?}")),
            Some(t) if t.dims() != shape.as_slice() => {
                problems.push(format!("{name}: shape {:?}, expected {shape:?}", t.dims()))
            }
            Some(_) => {}
        }
    }
    if problems.is_empty() {
        return Ok(());
    }
    let n = problems.len();
    problems.truncate(12);
    Err(Error::Config(format!(
        "checkpoint does not match the configuration ({n} problems): {}",
        problems.join("; ")
    )))
}

/// Loaded tensors first; anything missing gets seeded random values (plain tensors) and its
/// name recorded. For running official SAM + CLIP checkpoints with parts that have no public
/// weights (reasoner, text encoder, bottlenecks).
#[derive(Clone)]
struct Fallback {
    tensors: Arc<HashMap<String, Tensor>>,
    seed: u64,
    missing: Arc<Mutex<Vec<String>>>,
}

impl SimpleBackend for Fallback {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Some(t) = self.tensors.get(name) {
            if t.shape() != &s {
                candle_core::bail!(
                    "{name}: shape {:?} in the checkpoint, expected {s:?}",
                    t.dims()
                );
            }
            return t.to_dtype(dtype)?.to_device(dev);
        }
        if let Ok(mut m) = self.missing.lock() {
            m.push(name.to_string());
        }
        Tensor::from_vec(seeded_values(h, &s, self.seed, name), s, dev)?.to_dtype(dtype)
    }
    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.tensors
            .get(name)
            .ok_or_else(|| candle_core::Error::CannotFindTensor {
                path: name.to_string(),
            })?
            .to_dtype(dtype)?
            .to_device(dev)
    }
    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// Builds `T` from loaded tensors, filling whatever they lack with seeded random values.
/// Returns the names that were filled (empty when the checkpoint was complete).
pub fn build_with_fallback<T>(
    tensors: HashMap<String, Tensor>,
    seed: u64,
    device: &Device,
    build: impl FnOnce(VarBuilder<'static>) -> Result<T>,
) -> Result<(T, Vec<String>)> {
    let backend = Fallback {
        tensors: Arc::new(tensors),
        seed,
        missing: Arc::default(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend.clone()), DType::F32, device.clone());
    let built = build(vb)?;
    let mut missing = backend
        .missing
        .lock()
        .map_err(|_| Error::Config("lock poisoned".into()))?
        .clone();
    missing.sort();
    Ok((built, missing))
}

/// A strict `VarBuilder` over loaded tensors (converted to f32).
pub fn builder_from(tensors: HashMap<String, Tensor>, device: &Device) -> VarBuilder<'static> {
    VarBuilder::from_tensors(tensors, DType::F32, device)
}

/// Writes variables to a safetensors file, in `dtype` (f16 halves the file; f32 keeps it exact).
pub fn save(vars: &VarMap, path: &Path, dtype: DType) -> Result<()> {
    save_where(vars, path, dtype, |_| true)
}

/// Like [`save`], but only the variables whose name passes `keep` (training-only heads stay out).
pub fn save_where(
    vars: &VarMap,
    path: &Path,
    dtype: DType,
    keep: impl Fn(&str) -> bool,
) -> Result<()> {
    let data = vars
        .data()
        .lock()
        .map_err(|_| Error::Config("var map lock poisoned".into()))?;
    let mut tensors = HashMap::with_capacity(data.len());
    for (name, var) in data.iter().filter(|(name, _)| keep(name)) {
        tensors.insert(name.clone(), var.as_tensor().to_dtype(dtype)?);
    }
    candle_core::safetensors::save(&tensors, path).map_err(|e| match e {
        candle_core::Error::Io(source) => Error::Io {
            path: path.to_path_buf(),
            source,
        },
        other => Error::Candle(other),
    })
}

/// Writes a checkpoint with exactly the names and shapes of `expected` and seeded random values
/// (normal, std 0.02; norm gains around 1): what tests and benchmarks use in place of official weights.
pub fn write_random_checkpoint(
    expected: &BTreeMap<String, Vec<usize>>,
    path: &Path,
    seed: u64,
    dtype: DType,
) -> Result<()> {
    let mut tensors = HashMap::with_capacity(expected.len());
    for (name, shape) in expected {
        let s = Shape::from(shape.clone());
        // Norm gains near 1 keep activations at a realistic scale through deep stacks.
        let is_norm_gain = name.ends_with(".weight")
            && (name.contains("norm") || name.contains("neck.1") || name.contains("neck.3"));
        let mean = if is_norm_gain { 1.0 } else { 0.0 };
        let values = seeded_values(Init::Randn { mean, stdev: 0.02 }, &s, seed, name);
        tensors.insert(
            name.clone(),
            Tensor::from_vec(values, s, &Device::Cpu)?.to_dtype(dtype)?,
        );
    }
    candle_core::safetensors::save(&tensors, path).map_err(|e| match e {
        candle_core::Error::Io(source) => Error::Io {
            path: path.to_path_buf(),
            source,
        },
        other => Error::Candle(other),
    })
}
