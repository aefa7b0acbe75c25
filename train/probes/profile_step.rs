//! Times the parts of one stage-0 training step (forward + backward), to find where the time goes.
use std::time::Instant;

use avery_model::losses::mask_loss;
use avery_model::weights::SeededVarMap;
use avery_model::{AveryModel, ModelConfig};
use candle_core::Device;

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let cfg = ModelConfig::avery_tiny();
    let vars = SeededVarMap::new(0);
    let model = AveryModel::new(&cfg, vars.builder(&dev))?;
    let batch = avery_train::train_batch(&cfg, 0, 1000, 0, 4, 3, &dev)?;
    let enc = model.image_encoder();
    for _ in 0..3 {
        let t = Instant::now();
        let act = enc.head(&batch.pixels, 1)?;
        let emb = enc.tail(&act, 1)?;
        let t_fwd_enc = t.elapsed();
        let l = emb.sqr()?.mean_all()?;
        let t2 = Instant::now();
        l.backward()?;
        let t_bwd_enc = t2.elapsed();
        let t = Instant::now();
        let ctx = model.context_encoder().forward(&batch.context_pixels)?;
        let t_ctx = t.elapsed();
        let prompts: Vec<&str> = batch.prompts.iter().map(String::as_str).collect();
        let out = model.reason_grouped(&prompts, &ctx, &batch.prompt_scene)?;
        let t_fwd_reason = t.elapsed();
        let t2 = Instant::now();
        out.answer_logits.sqr()?.mean_all()?.backward()?;
        let t_bwd_reason = t2.elapsed();
        let emb = emb.detach().index_select(&batch.request_scene, 0)?;
        let t = Instant::now();
        let (logits, _) = model.mask_logits(
            &emb,
            &out.seg_embedding
                .narrow(0, 0, batch.targets.dim(0)?)?
                .detach(),
        )?;
        let lm = mask_loss(&logits, &batch.targets, &batch.valid)?;
        let t_fwd_dec = t.elapsed();
        let t2 = Instant::now();
        lm.backward()?;
        let t_bwd_dec = t2.elapsed();
        println!("prompts {} ctx fwd {t_ctx:?}", prompts.len());
        println!(
            "encoder fwd {t_fwd_enc:?} bwd {t_bwd_enc:?} | ctx+reason fwd {t_fwd_reason:?} bwd {t_bwd_reason:?} | decoder fwd {t_fwd_dec:?} bwd {t_bwd_dec:?}"
        );
    }
    Ok(())
}
