//! One batch's loss and gradients as the mean of shards run in parallel (see `parallel.rs`).

use super::*;

pub(crate) fn shard_count(cfg: &TrainConfig, phase: &Phase) -> usize {
    cfg.shards.clamp(1, cfg.batch_of(phase).max(1))
}

/// Loss and gradients of shard `i` of batch `global` (see [`sharded_step`]).
pub(crate) fn shard_pass(
    nets: Nets,
    phase: &Phase,
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    global: u64,
    i: usize,
    device: &Device,
) -> Result<(f32, candle_core::backprop::GradStore)> {
    let shards = shard_count(cfg, phase);
    let size = (cfg.batch_of(phase) / shards).max(1);
    let step = if shards == 1 {
        global
    } else {
        global * shards as u64 + i as u64
    };
    let batch = train_batch_drawing(
        model_cfg,
        cfg.seed,
        cfg.train_scenes,
        step,
        size,
        cfg.requests_of(phase),
        cfg.questions_of(phase),
        device,
    )?;
    let loss = phase_loss(nets, phase, &batch, cfg, global)?;
    Ok((loss.to_scalar::<f32>()?, loss.backward()?))
}

/// Loss and gradients of batch `global`, as the mean over `cfg.shards` shards of `batch / shards`
/// scenes each, run in parallel. Shard `i` of batch `g` is batch `g * shards + i` of the smaller
/// size, so the shards cover the scenes one unsharded batch would (the train split is walked in
/// order). Each shard runs on its own thread (see [`parallel`]).
pub(crate) fn sharded_step(
    nets: Nets,
    phase: &Phase,
    trainable: &[(String, Var)],
    model_cfg: &ModelConfig,
    cfg: &TrainConfig,
    global: u64,
    device: &Device,
) -> Result<(f32, candle_core::backprop::GradStore)> {
    let shards = shard_count(cfg, phase);
    let shard = |i: usize| shard_pass(nets, phase, model_cfg, cfg, global, i, device);
    let mut results = parallel::map(shards, shards, shard)?.into_iter();
    let (mut value, mut grads) = results.next().expect("at least one shard");
    if shards == 1 {
        return Ok((value, grads));
    }
    let others: Vec<_> = results.collect();
    let scale = 1.0 / shards as f64;
    // The mean of the shards' gradients, the variables split across the cores by size.
    let sizes: Vec<usize> = trainable.iter().map(|(_, v)| v.elem_count()).collect();
    let ranges = parallel::balanced_ranges(&sizes, parallel::cores());
    let first = &grads;
    let means: Vec<Vec<Option<Tensor>>> = parallel::map(ranges.len(), ranges.len(), |c| {
        trainable[ranges[c].clone()]
            .iter()
            .map(|(_, var)| {
                let var = var.as_tensor();
                let mut sum = first.get(var).cloned();
                for (_, g) in &others {
                    if let Some(g) = g.get(var) {
                        sum = Some(match sum {
                            Some(s) => (s + g)?,
                            None => g.clone(),
                        });
                    }
                }
                sum.map(|s| s * scale).transpose()
            })
            .collect::<candle_core::Result<Vec<_>>>()
    })?;
    for ((_, var), mean) in trainable.iter().zip(means.into_iter().flatten()) {
        if let Some(mean) = mean {
            grads.insert(var.as_tensor(), mean);
        }
    }
    for (v, _) in &others {
        value += v;
    }
    Ok((value / shards as f32, grads))
}
