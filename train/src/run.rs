//! One run in its folder: opened fresh or resumed from its checkpoint, each phase stepped
//! with checkpoints, and finished with the weights as shipped (f16), their evaluation and the
//! report.

use super::*;

/// Runs (or resumes) training in `dir`; writes `checkpoint.safetensors`, `optimizer.safetensors`,
/// `state.json` while it runs and `<model>.safetensors` (f16) plus `train-report.json` at the end.
pub fn train(
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    dir: &Path,
    progress: &dyn Progress,
) -> Result<TrainReport> {
    train_for(model_cfg, cfg, dir, progress, None)?.ok_or(Error::Stopped)
}

/// Like [`train`], but stops (checkpointed) after `max_steps` steps of this call; `None` when it
/// stopped before the end. Rerunning resumes exactly where it stopped.
pub fn train_for(
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    dir: &Path,
    progress: &dyn Progress,
    max_steps: Option<u64>,
) -> Result<Option<TrainReport>> {
    if model_cfg.decoder.refine_kernel > 0
        && cfg.from.is_none()
        && cfg.mask.as_ref().is_none_or(|m| m.lr <= 0.0)
    {
        return Err(Error::NoMaskPhase(model_cfg.decoder.refine_kernel));
    }
    cfg.check(model_cfg)?;
    let mut budget = max_steps.unwrap_or(u64::MAX);
    let started = Instant::now();
    io(dir, std::fs::create_dir_all(dir))?;
    let device = Device::Cpu;
    let vars = SeededVarMap::new(cfg.seed);
    let model = AveryModel::new(model_cfg, vars.builder(&device))?;
    // Creates the auxiliary heads' variables, which the checkpoint holds; each phase trains
    // through its own view of them.
    AuxHeads::new(model_cfg, vars.builder(&device))?;
    let run = Run {
        model_cfg,
        cfg,
        files: RunFiles::in_dir(dir),
        vars: &vars,
        model: &model,
        device: &device,
        progress,
    };
    let mut state = run.open()?;
    let all = phases(model_cfg, cfg);
    while state.phase < all.len() {
        if !run.phase(&all[state.phase], &mut state, &mut budget)? {
            return Ok(None);
        }
    }
    run.finish(&state, &all, started).map(Some)
}

/// The files of a run folder.
struct RunFiles {
    dir: PathBuf,
    state: PathBuf,
    checkpoint: PathBuf,
    optimizer: PathBuf,
}

impl RunFiles {
    fn in_dir(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
            state: dir.join("state.json"),
            checkpoint: dir.join("checkpoint.safetensors"),
            optimizer: dir.join("optimizer.safetensors"),
        }
    }

    /// Saves the weights, the optimizer (with the moving average, if any) and the run state.
    fn save(
        &self,
        vars: &SeededVarMap,
        opt: &AdamW,
        ema: Option<&Ema>,
        state: &RunState,
    ) -> Result<()> {
        // Write to temporary names and rename, so an interrupted write never corrupts a checkpoint.
        let tmp = |p: &Path| p.with_extension("tmp");
        vars.varmap().save(tmp(&self.checkpoint))?;
        let mut optim_state = opt.state();
        optim_state.extend(ema.map(Ema::state).unwrap_or_default());
        candle_core::safetensors::save(&optim_state, tmp(&self.optimizer))?;
        io(
            &self.state,
            std::fs::write(
                tmp(&self.state),
                serde_json::to_string(state).unwrap_or_default(),
            ),
        )?;
        for p in [&self.checkpoint, &self.optimizer, &self.state] {
            io(p, std::fs::rename(tmp(p), p))?;
        }
        Ok(())
    }
}

/// What every phase of one run shares.
struct Run<'a> {
    model_cfg: &'a ModelConfig,
    cfg: &'a TrainConfig,
    files: RunFiles,
    vars: &'a SeededVarMap,
    /// The model on the run's own variables (what PCA initialisation reads).
    model: &'a AveryModel,
    device: &'a Device,
    progress: &'a dyn Progress,
}

impl Run<'_> {
    /// The saved run state (the checkpoint loaded into the variables), or a fresh one (from the
    /// base model's weights when the recipe says so). A folder of another recipe is refused,
    /// unless this recipe only appends phases to its own.
    fn open(&self) -> Result<RunState> {
        let (cfg, model_cfg, files) = (self.cfg, self.model_cfg, &self.files);
        if !files.state.exists() {
            if let Some(base) = &cfg.from {
                let set = load_base(self.vars, base, self.device)?;
                tracing::info!(base = %base.display(), tensors = set, "starting from a finished model's weights");
            }
            return Ok(RunState {
                config: cfg.clone(),
                model: model_cfg.clone(),
                phase: 0,
                step: 0,
                optimizer_t: 0,
                losses: vec![],
            });
        }
        let text = io(&files.state, std::fs::read_to_string(&files.state))?;
        let mut state: RunState =
            serde_json::from_str(&text).map_err(|_| Error::Mismatch(files.state.clone()))?;
        if (&state.config != cfg && !cfg.extends(&state.config)) || &state.model != model_cfg {
            return Err(Error::Mismatch(files.state.clone()));
        }
        if &state.config != cfg {
            tracing::info!(
                phase = state.phase,
                "the recipe appends phases to the saved run's: resuming it as this recipe's run"
            );
            state.config = cfg.clone();
        }
        let mut varmap = self.vars.varmap().clone();
        varmap.load(&files.checkpoint)?;
        tracing::info!(phase = state.phase, step = state.step, "resuming");
        Ok(state)
    }

    /// Runs `phase` from `state`'s step to its end, checkpointing; `false` when `budget` ran out
    /// first (checkpointed where it stopped).
    fn phase(&self, phase: &Phase, state: &mut RunState, budget: &mut u64) -> Result<bool> {
        let (cfg, model_cfg) = (self.cfg, self.model_cfg);
        let name = phase.name(model_cfg);
        let (total, peak) = cfg.steps_and_lr(model_cfg, phase);
        let trainable = phase_vars(self.vars, model_cfg, phase);
        let (mut opt, mut ema) = self.optimizer(phase, &trainable, state)?;
        if let (Phase::Distill(t), 0) = (phase, state.step) {
            self.start_bottleneck(*t)?;
        }
        let (phase_model, phase_aux) =
            phase_view(self.vars, model_cfg, phase, &trainable, self.device)?;
        let teacher = match phase {
            Phase::Answers => Some(answers_start(
                self.vars,
                model_cfg,
                &self.files.dir,
                state.step == 0,
                self.device,
            )?),
            _ => None,
        };
        let nets = Nets {
            model: &phase_model,
            aux: &phase_aux,
            teacher: teacher.as_ref(),
        };
        self.progress.phase(&name, state.step, total);
        let warmup = cfg.warmup.min(total / 10).max(1);
        while state.step < total {
            if *budget == 0 {
                state.optimizer_t = opt.t;
                self.files.save(self.vars, &opt, ema.as_ref(), state)?;
                self.progress.finish_phase();
                return Ok(false);
            }
            *budget -= 1;
            let global = state.phase as u64 * 1_000_000 + state.step;
            let (value, grads) =
                sharded_step(nets, phase, &trainable, model_cfg, cfg, global, self.device)?;
            if !value.is_finite() {
                return Err(Error::Diverged {
                    phase: name,
                    step: state.step,
                    loss: value,
                });
            }
            opt.step(&grads, learning_rate(state.step, total, warmup, peak), 1.0)?;
            state.step += 1;
            if let Some(ema) = ema.as_mut() {
                ema.update(state.step)?;
            }
            state.losses.push((name.clone(), state.step, value));
            self.progress.step(value);
            if state.step.is_multiple_of(cfg.checkpoint_every) || state.step == total {
                state.optimizer_t = opt.t;
                self.files.save(self.vars, &opt, ema.as_ref(), state)?;
            }
        }
        self.progress.finish_phase();
        if let Some(ema) = &ema {
            // Keep the last step's weights beside the average that replaces them, so the two
            // can be compared on the same run (the average is what later phases build on).
            let last = self.files.dir.join("stage0-last.safetensors");
            self.vars.varmap().save(last.with_extension("tmp"))?;
            io(&last, std::fs::rename(last.with_extension("tmp"), &last))?;
            ema.apply()?;
            tracing::info!(
                decay = ema.decay(),
                "stage 0 ends on its weights' moving average"
            );
        }
        state.phase += 1;
        state.step = 0;
        state.optimizer_t = 0;
        self.files.save(self.vars, &opt, None, state)?;
        Ok(true)
    }

    /// The phase's optimizer and stage 0's moving average, restored from the checkpoint when the
    /// phase resumes.
    fn optimizer(
        &self,
        phase: &Phase,
        trainable: &[(String, Var)],
        state: &RunState,
    ) -> Result<(AdamW, Option<Ema>)> {
        let mut opt = AdamW::new(trainable.to_vec(), self.cfg.weight_decay)?;
        let mut ema = match phase {
            Phase::Stage0 => self
                .cfg
                .ema
                .map(|decay| Ema::new(trainable.to_vec(), decay))
                .transpose()?,
            _ => None,
        };
        if state.step > 0 && self.files.optimizer.exists() {
            let saved = candle_core::safetensors::load(&self.files.optimizer, self.device)?;
            opt.load_state(&saved, state.optimizer_t);
            if let Some(ema) = ema.as_mut() {
                ema.load_state(&saved);
            }
        }
        Ok((opt, ema))
    }

    /// A fresh bottleneck of tier `t` starts as the PCA projection, its own tail block as the
    /// shared one (not on resume: the checkpoint has both).
    fn start_bottleneck(&self, t: usize) -> Result<()> {
        let model_cfg = self.model_cfg;
        let tier = &model_cfg.tiers[t];
        let prefix = format!("{}.", bottleneck_prefix(model_cfg.split_block, tier.ratio));
        let kept = avery_model::kept_channels(tier.ratio, model_cfg.image.embed_dim);
        let variance = pca_init(
            self.model,
            self.vars.varmap(),
            &prefix,
            model_cfg.split_block,
            kept,
            self.cfg.seed,
        )?;
        let copied = copy_tail_block(self.vars.varmap(), &prefix, model_cfg.split_block)?;
        tracing::info!(tier = %tier.name, kept, variance, copied, "bottleneck initialised from PCA, its tail block from the shared one");
        Ok(())
    }

    /// Saves the weights as shipped (f16, no auxiliary heads), scores them, and writes the report.
    fn finish(&self, state: &RunState, all: &[Phase], started: Instant) -> Result<TrainReport> {
        let (cfg, model_cfg) = (self.cfg, self.model_cfg);
        let weights_path = self
            .files
            .dir
            .join(format!("{}.safetensors", model_cfg.name));
        weights::save_where(self.vars.varmap(), &weights_path, DType::F16, |name| {
            !name.starts_with(AUX_PREFIX)
        })?;
        // Score the weights exactly as shipped (f16), not the f32 training copy.
        let shipped =
            AveryModel::load(model_cfg, std::slice::from_ref(&weights_path), self.device)?;
        let eval = evaluate(&shipped, flood_synth::Split::Val, 0, cfg.eval_scenes, true)?;
        let final_losses = all
            .iter()
            .map(|p| {
                let n = p.name(model_cfg);
                let tail: Vec<f32> = state
                    .losses
                    .iter()
                    .filter(|(k, _, _)| *k == n)
                    .rev()
                    .take(50)
                    .map(|l| l.2)
                    .collect();
                (n, tail.iter().sum::<f32>() / tail.len().max(1) as f32)
            })
            .collect();
        let report = TrainReport {
            config: cfg.clone(),
            weights: weights_path,
            eval,
            seconds: started.elapsed().as_secs_f64(),
            final_losses,
            cpu: cpu_description(),
        };
        let report_path = self.files.dir.join("train-report.json");
        io(
            &report_path,
            std::fs::write(
                &report_path,
                serde_json::to_string_pretty(&report).unwrap_or_default(),
            ),
        )?;
        Ok(report)
    }
}

/// Sets every model variable from `path`, a finished model's weights (the auxiliary heads keep
/// their seeded values: a shipped model has none; the every-path mask phase reads none, and the
/// answers phase trains the Context one it reads from its seeded start).
/// Each must be there with its shape; returns how many were set.
fn load_base(vars: &SeededVarMap, path: &Path, device: &Device) -> Result<usize> {
    let tensors = weights::read_checkpoints(&[path.to_path_buf()], device)?;
    let data = vars.varmap().data().lock().expect("var map lock");
    let mut wrong = vec![];
    let mut set = 0;
    for (name, var) in data.iter().filter(|(n, _)| !n.starts_with(AUX_PREFIX)) {
        match tensors.get(name) {
            Some(t) if t.dims() == var.dims() => {
                var.set(&t.to_dtype(DType::F32)?)?;
                set += 1;
            }
            Some(t) => wrong.push(format!(
                "{name} is {:?}, the model's {:?}",
                t.dims(),
                var.dims()
            )),
            None => wrong.push(format!("{name} is missing")),
        }
    }
    if !wrong.is_empty() {
        wrong.sort();
        let more = if wrong.len() > 5 {
            format!(" (and {} more)", wrong.len() - 5)
        } else {
            String::new()
        };
        return Err(Error::Base {
            path: path.to_path_buf(),
            what: format!("{}{more}", wrong[..wrong.len().min(5)].join("; ")),
        });
    }
    Ok(set)
}

/// The frozen weights the answers phase starts from (its `<SEG>` targets), kept in the run folder
/// as `answers-start.safetensors` so a resumed phase holds the same ones: written when the phase
/// starts, read when it resumes.
fn answers_start(
    vars: &SeededVarMap,
    model_cfg: &ModelConfig,
    dir: &Path,
    starting: bool,
    device: &Device,
) -> Result<AveryModel> {
    let path = dir.join("answers-start.safetensors");
    if starting {
        let tmp = path.with_extension("tmp");
        weights::save_where(vars.varmap(), &tmp, DType::F32, |name| {
            !name.starts_with(AUX_PREFIX)
        })?;
        io(&path, std::fs::rename(&tmp, &path))?;
    }
    Ok(AveryModel::load(
        model_cfg,
        std::slice::from_ref(&path),
        device,
    )?)
}
