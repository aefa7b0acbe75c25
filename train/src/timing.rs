//! Timers behind `avery bench train-step`, `train-phase` and `backprop`: a step's parts measured
//! interleaved on a noisy machine, and the vendored candle patches checked bit for bit while timed.

use super::*;

/// Seconds of one stage-0 forward + backward pass (no optimiser step) for each configuration in
/// `cfgs`, `repeats` times, interleaved so that a noisy machine slows every configuration alike.
/// One seeded model is shared by all; batch `r` of repeat `r` is the same for every configuration.
pub fn time_stage0_steps(
    model_cfg: &ModelConfig,
    cfgs: &[TrainConfig],
    repeats: usize,
) -> Result<Vec<Vec<f64>>> {
    let device = Device::Cpu;
    let vars = SeededVarMap::new(0);
    let model_cfg = &phase_config(model_cfg, &Phase::Stage0);
    let model = AveryModel::new(model_cfg, vars.builder(&device))?;
    let aux = AuxHeads::new(model_cfg, vars.builder(&device))?;
    let trainable = phase_vars(&vars, model_cfg, &Phase::Stage0);
    let nets = Nets {
        model: &model,
        aux: &aux,
        teacher: None,
    };
    let mut seconds = vec![Vec::with_capacity(repeats); cfgs.len()];
    // One untimed pass each: first-touch allocations and thread start-up.
    for cfg in cfgs {
        sharded_step(nets, &Phase::Stage0, &trainable, model_cfg, cfg, 0, &device)?;
    }
    for r in 0..repeats as u64 {
        for (cfg, out) in cfgs.iter().zip(seconds.iter_mut()) {
            let t = Instant::now();
            sharded_step(
                nets,
                &Phase::Stage0,
                &trainable,
                model_cfg,
                cfg,
                r + 1,
                &device,
            )?;
            out.push(t.elapsed().as_secs_f64());
        }
    }
    Ok(seconds)
}

/// Seconds of a sharded stage-0 step under `cfg` and of each of its shards' forward + backward
/// passes run alone on this thread, interleaved repeat by repeat so that the machine's drift
/// cancels in their ratio. The ratio says how much of the sharded step is its slowest shard's own
/// work and how much the shards lose to each other (shared caches and memory) and to averaging.
pub fn time_stage0_shards(
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    repeats: usize,
) -> Result<ShardTimes> {
    let device = Device::Cpu;
    let vars = SeededVarMap::new(0);
    let model_cfg = &phase_config(model_cfg, &Phase::Stage0);
    let model = AveryModel::new(model_cfg, vars.builder(&device))?;
    let aux = AuxHeads::new(model_cfg, vars.builder(&device))?;
    let trainable = phase_vars(&vars, model_cfg, &Phase::Stage0);
    let shards = shard_count(cfg, &Phase::Stage0);
    let nets = Nets {
        model: &model,
        aux: &aux,
        teacher: None,
    };
    let mut times = ShardTimes {
        sharded: Vec::with_capacity(repeats),
        alone: vec![Vec::with_capacity(repeats); shards],
    };
    sharded_step(nets, &Phase::Stage0, &trainable, model_cfg, cfg, 0, &device)?;
    for r in 0..repeats as u64 {
        let t = Instant::now();
        sharded_step(
            nets,
            &Phase::Stage0,
            &trainable,
            model_cfg,
            cfg,
            r + 1,
            &device,
        )?;
        times.sharded.push(t.elapsed().as_secs_f64());
        for (i, out) in times.alone.iter_mut().enumerate() {
            let t = Instant::now();
            shard_pass(nets, &Phase::Stage0, model_cfg, cfg, r + 1, i, &device)?;
            out.push(t.elapsed().as_secs_f64());
        }
    }
    Ok(times)
}

/// What [`time_stage0_shards`] measured, in seconds.
#[derive(Debug, Clone)]
pub struct ShardTimes {
    /// The sharded step, per repeat.
    pub sharded: Vec<f64>,
    /// Each shard alone, `[shard][repeat]`.
    pub alone: Vec<Vec<f64>>,
}

impl ShardTimes {
    /// Per repeat, the slowest shard alone over the sharded step.
    pub fn slowest_shares(&self) -> Vec<f64> {
        (0..self.sharded.len())
            .map(|r| self.alone.iter().map(|a| a[r]).fold(0.0, f64::max) / self.sharded[r])
            .collect()
    }
}

/// Seconds of one forward + backward pass (no optimiser step) of phase `phase` (an index into the
/// run's phases: 0 stage 0, then distillation and fine-tuning of each tier), built over the
/// run's variables (`[0]`) and over the phase's view with its frozen weights detached (`[1]`),
/// `repeats` times, interleaved. Also checks that both give the same loss and gradients.
pub fn time_phase_views(
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    phase: usize,
    repeats: usize,
) -> Result<[Vec<f64>; 2]> {
    let device = Device::Cpu;
    let vars = SeededVarMap::new(0);
    AveryModel::new(model_cfg, vars.builder(&device))?;
    let aux = AuxHeads::new(model_cfg, vars.builder(&device))?;
    let all = phases(model_cfg, cfg);
    let which = all.get(phase).ok_or(Error::NoPhase {
        phase,
        phases: all.len(),
    })?;
    let trainable = phase_vars(&vars, model_cfg, which);
    let model = AveryModel::new(&phase_config(model_cfg, which), vars.builder(&device))?;
    let (view, view_aux) = phase_view(&vars, model_cfg, which, &trainable, &device)?;
    // No step is taken, so a view of the same weights can stand in for the answers phase's copy.
    let teacher = if *which == Phase::Answers {
        Some(AveryModel::new(model_cfg, vars.frozen(&device)?)?)
    } else {
        None
    };
    let (full_nets, view_nets) = (
        Nets {
            model: &model,
            aux: &aux,
            teacher: teacher.as_ref(),
        },
        Nets {
            model: &view,
            aux: &view_aux,
            teacher: teacher.as_ref(),
        },
    );
    let mut seconds = [Vec::with_capacity(repeats), Vec::with_capacity(repeats)];
    for r in 0..=repeats as u64 {
        let t = Instant::now();
        let (a, ga) = sharded_step(full_nets, which, &trainable, model_cfg, cfg, r, &device)?;
        let ta = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let (b, gb) = sharded_step(view_nets, which, &trainable, model_cfg, cfg, r, &device)?;
        let tb = t.elapsed().as_secs_f64();
        if a != b {
            return Err(Error::ViewMismatch {
                phase,
                what: format!("loss {b} against {a}"),
            });
        }
        for (name, var) in &trainable {
            let (x, y) = (ga.get(var.as_tensor()), gb.get(var.as_tensor()));
            let same = match (x, y) {
                (Some(x), Some(y)) => (x - y)?.abs()?.max_all()?.to_scalar::<f32>()? == 0.0,
                (None, None) => true,
                _ => false,
            };
            if !same {
                return Err(Error::ViewMismatch {
                    phase,
                    what: format!("the gradient of {name}"),
                });
            }
        }
        // The first pass of each is untimed: first-touch allocations and thread start-up.
        if r > 0 {
            seconds[0].push(ta);
            seconds[1].push(tb);
        }
    }
    Ok(seconds)
}

/// The vendored candle-core's changes to upstream (third_party/candle-core/AVERY-PATCH.md), each
/// of which a switch turns back to upstream's behaviour at run time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CandlePatch {
    /// A node's first gradient contribution is stored as it is, not added to zeros.
    GradientSeeding,
    /// A sum over non-trailing dimensions walks its source in runs, not dividing per element.
    ReduceSum,
    /// Not candle's: libm's `expf` eight lanes at a time in the model's fused ops (`avery-expf`,
    /// the same bits), against one call per element.
    ExpLanes,
}

impl CandlePatch {
    /// Every patch.
    pub const ALL: [CandlePatch; 3] = [
        CandlePatch::GradientSeeding,
        CandlePatch::ReduceSum,
        CandlePatch::ExpLanes,
    ];

    /// Switches upstream's behaviour on (`true`) or the patch's (`false`).
    fn set_upstream(self, on: bool) {
        match self {
            CandlePatch::GradientSeeding => candle_core::backprop::set_zero_seeded_gradients(on),
            CandlePatch::ReduceSum => candle_core::cpu_backend::set_indexed_reduce_sum(on),
            CandlePatch::ExpLanes => avery_expf::set_lanes_wanted(!on),
        }
    }

    fn upstream(self) -> bool {
        match self {
            CandlePatch::GradientSeeding => candle_core::backprop::zero_seeded_gradients(),
            CandlePatch::ReduceSum => candle_core::cpu_backend::indexed_reduce_sum(),
            CandlePatch::ExpLanes => !avery_expf::lanes_wanted(),
        }
    }
}

/// Restores the patches' switches when dropped, so an error cannot leave one switched.
struct PatchGuard(Vec<(CandlePatch, bool)>);

impl Drop for PatchGuard {
    fn drop(&mut self) {
        for &(patch, upstream) in &self.0 {
            patch.set_upstream(upstream);
        }
    }
}

/// Untimed steps per side before [`time_candle_patches`] times any (fewer when fewer are timed).
const WARMUP_STEPS: u64 = 3;

/// Seconds of one step of phase `phase` (the view `avery train` uses, sharded as `cfg` says) with
/// `patches` switched to upstream candle's behaviour (`[0]`) and patched (`[1]`), interleaved
/// repeat by repeat, the side that runs first alternating. Every repeat also checks that both give the same loss and, bit for bit, the
/// same gradient for every trained variable (a zero's sign aside), so the patches can only change
/// the time.
pub fn time_candle_patches(
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    phase: usize,
    repeats: usize,
    patches: &[CandlePatch],
) -> Result<[Vec<f64>; 2]> {
    let device = Device::Cpu;
    let vars = SeededVarMap::new(0);
    // Building the model creates its seeded variables, which the phase's view then reads.
    AveryModel::new(model_cfg, vars.builder(&device))?;
    AuxHeads::new(model_cfg, vars.builder(&device))?;
    let all = phases(model_cfg, cfg);
    let which = all.get(phase).ok_or(Error::NoPhase {
        phase,
        phases: all.len(),
    })?;
    let trainable = phase_vars(&vars, model_cfg, which);
    let (view, view_aux) = phase_view(&vars, model_cfg, which, &trainable, &device)?;
    let teacher = if *which == Phase::Answers {
        Some(AveryModel::new(model_cfg, vars.frozen(&device)?)?)
    } else {
        None
    };
    let nets = Nets {
        model: &view,
        aux: &view_aux,
        teacher: teacher.as_ref(),
    };
    let _restore = PatchGuard(patches.iter().map(|&p| (p, p.upstream())).collect());
    let mut seconds = [Vec::with_capacity(repeats), Vec::with_capacity(repeats)];
    // Untimed passes first: first-touch allocations, thread start-up and the allocator's
    // thresholds settling, as they have in a running `avery train`.
    let warmup = WARMUP_STEPS.min(repeats as u64);
    for r in 0..warmup + repeats as u64 {
        let mut runs = [None, None];
        // Sides alternate which runs first (ABBA), so a machine speeding up or slowing down
        // within a repeat, or the second step finding warmer caches, favours neither.
        let order = if r % 2 == 0 { [0, 1] } else { [1, 0] };
        for side in order {
            for patch in patches {
                patch.set_upstream(side == 0);
            }
            let t = Instant::now();
            let out = sharded_step(nets, which, &trainable, model_cfg, cfg, r, &device)?;
            if r >= warmup {
                seconds[side].push(t.elapsed().as_secs_f64());
            }
            runs[side] = Some(out);
        }
        let [Some((a, ga)), Some((b, gb))] = &runs else {
            return Err(Error::PatchMismatch {
                phase,
                what: "a side did not run".into(),
            });
        };
        if a != b {
            return Err(Error::PatchMismatch {
                phase,
                what: format!("loss {b} against {a}"),
            });
        }
        for (name, var) in &trainable {
            let bits = |g: Option<&Tensor>| -> Result<Option<Vec<u32>>> {
                // -0.0 and 0.0 compare equal: `0 + g` and `g` may differ only there.
                Ok(match g {
                    Some(g) => Some(
                        g.flatten_all()?
                            .to_vec1::<f32>()?
                            .iter()
                            .map(|x| if *x == 0.0 { 0 } else { x.to_bits() })
                            .collect(),
                    ),
                    None => None,
                })
            };
            if bits(ga.get(var.as_tensor()))? != bits(gb.get(var.as_tensor()))? {
                return Err(Error::PatchMismatch {
                    phase,
                    what: format!("the gradient of {name}"),
                });
            }
        }
    }
    Ok(seconds)
}
