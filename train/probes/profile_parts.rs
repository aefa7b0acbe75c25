//! Times each part of one training shard (batch 4, 6 requests and questions per scene, one
//! thread, the fused mask loss), forward and backward: where a step of
//! each phase spends its time. `cargo run --release -p avery-probes --bin profile_parts [REPEATS]`.
use std::time::{Duration, Instant};

use avery_model::losses::MaskLossKernel;
use avery_model::weights::SeededVarMap;
use avery_model::{AveryModel, ModelConfig};
use candle_core::{Device, Tensor};

fn median(mut v: Vec<Duration>) -> f64 {
    v.sort();
    v[v.len() / 2].as_secs_f64() * 1e3
}

fn main() -> anyhow::Result<()> {
    let repeats: usize = std::env::args().nth(1).map_or(Ok(7), |s| s.parse())?;
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let vars = SeededVarMap::new(0);
    let model = AveryModel::new(&cfg, vars.builder(&dev))?;
    let k = cfg.split_block;
    let enc = model.image_encoder();
    let kernel = MaskLossKernel::Fused;
    let names = [
        "data",
        "ctx fwd",
        "ctx bwd",
        "reason fwd",
        "reason bwd",
        "head fwd",
        "tail fwd",
        "tail bwd",
        "tier fwd",
        "tier bwd",
        "decoder fwd",
        "decoder bwd",
    ];
    let mut t: Vec<Vec<Duration>> = vec![vec![]; names.len()];
    for rep in 0..=repeats as u64 {
        let clock = Instant::now();
        let batch = avery_train::train_batch(&cfg, 1, 100_000, rep, 4, 6, &dev)?;
        let data = clock.elapsed();
        let r = batch.requests;
        let prompts: Vec<&str> = batch.prompts.iter().map(String::as_str).collect();

        let clock = Instant::now();
        let ctx = model.context_encoder().forward(&batch.context_pixels)?;
        let ctx_fwd = clock.elapsed();
        let clock = Instant::now();
        ctx.tokens.sqr()?.mean_all()?.backward()?;
        let ctx_bwd = clock.elapsed();

        let clock = Instant::now();
        let out = model.reason_grouped(&prompts, &ctx, &batch.prompt_scene)?;
        let reason_fwd = clock.elapsed();
        let clock = Instant::now();
        out.answer_logits.sqr()?.mean_all()?.backward()?;
        let reason_bwd = clock.elapsed();

        let clock = Instant::now();
        let act = enc.head(&batch.pixels, k)?.detach();
        let head_fwd = clock.elapsed();
        let clock = Instant::now();
        let full = enc.tail(&act, k)?;
        let tail_fwd = clock.elapsed();
        let clock = Instant::now();
        full.sqr()?.mean_all()?.backward()?;
        let tail_bwd = clock.elapsed();

        let tier = &cfg.tiers[2].name;
        let bn = model.bottleneck(tier)?;
        let clock = Instant::now();
        let restored = bn.decode(&bn.fake_quantize(&bn.encode(&act)?)?)?.detach();
        let own = model.tier_tail(&restored, tier)?;
        let tier_fwd = clock.elapsed();
        let clock = Instant::now();
        own.sqr()?.mean_all()?.backward()?;
        let tier_bwd = clock.elapsed();

        let emb = full.detach();
        let seg: Tensor = out.seg_embedding.narrow(0, 0, r)?.detach();
        let clock = Instant::now();
        let frame = model.frame_features(&emb)?;
        let (logits, _) =
            model.mask_logits_grouped(&emb, frame.as_ref(), &seg, &batch.request_scene)?;
        let loss = kernel.loss(&logits, &batch.targets, &batch.valid)?;
        let dec_fwd = clock.elapsed();
        let clock = Instant::now();
        loss.backward()?;
        let dec_bwd = clock.elapsed();
        if rep == 0 {
            println!("requests {r}, prompts {}", prompts.len());
            continue;
        }
        for (i, d) in [
            data, ctx_fwd, ctx_bwd, reason_fwd, reason_bwd, head_fwd, tail_fwd, tail_bwd, tier_fwd,
            tier_bwd, dec_fwd, dec_bwd,
        ]
        .into_iter()
        .enumerate()
        {
            t[i].push(d);
        }
    }
    for (name, d) in names.iter().zip(t) {
        println!("{name:>12}: {:7.1} ms", median(d));
    }
    Ok(())
}
