//! The loss of one batch in each phase.

use super::*;

pub(crate) fn mse(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    (a - b)?.sqr()?.mean_all()
}

/// The loss of one batch in one phase; `global` is the batch's number ([`sharded_step`]), by
/// which the every-path mask phase takes its paths in turn.
pub(crate) fn phase_loss(
    nets: Nets,
    phase: &Phase,
    batch: &Batch,
    train: &TrainConfig,
    global: u64,
) -> Result<Tensor> {
    let Nets {
        model,
        aux,
        teacher,
    } = nets;
    let kernel = train.mask_loss;
    let cfg = model.config();
    let k = cfg.split_block;
    let enc = model.image_encoder();
    let r = batch.requests;
    let act = || enc.head(&batch.pixels, k);
    match phase {
        Phase::Stage0 => {
            let act = act()?;
            let ctx = model.context_encoder().forward(&batch.context_pixels)?;
            let prompts: Vec<&str> = batch.prompts.iter().map(String::as_str).collect();
            let out = model.reason_grouped(&prompts, &ctx, &batch.prompt_scene)?;
            let full = enc.tail(&act, k)?;
            let frame = model.frame_features(&full)?;
            let dense = aux.insight_loss(&full, frame.as_ref(), &batch.dense, kernel)?;
            let cells = aux.context_loss(&ctx.tokens, &batch.cells, kernel)?;
            let seg = out.seg_embedding.narrow(0, 0, r)?;
            let (logits, iou_pred) =
                model.mask_logits_grouped(&full, frame.as_ref(), &seg, &batch.request_scene)?;
            let mask = kernel.loss(&logits, &batch.targets, &batch.valid)?;
            let iou = soft_iou(&logits, &batch.targets, &batch.valid)?.detach();
            let iou_loss = mse(&iou_pred, &iou)?;
            let answers = answer_loss(
                &model.reasoner().layout(),
                &out.answer_logits,
                &batch.answers,
            )?;
            Ok(((((mask + answers)? + iou_loss)? + dense)? + cells)?)
        }
        Phase::Mask => {
            let ctx = model.context_encoder().forward(&batch.context_pixels)?;
            let prompts: Vec<&str> = batch.prompts[..r].iter().map(String::as_str).collect();
            let seg = model
                .reason_grouped(&prompts, &ctx, &batch.request_scene)?
                .seg_embedding
                .detach();
            let full = enc.tail(&act()?.detach(), k)?;
            let frame = model.frame_features(&full)?;
            let (logits, iou_pred) =
                model.mask_logits_grouped(&full, frame.as_ref(), &seg, &batch.request_scene)?;
            let mask = kernel.loss(&logits, &batch.targets, &batch.valid)?;
            let iou = soft_iou(&logits, &batch.targets, &batch.valid)?.detach();
            Ok((mask + mse(&iou_pred, &iou)?)?)
        }
        Phase::MaskPaths => {
            let ctx = model.context_encoder().forward(&batch.context_pixels)?;
            let prompts: Vec<&str> = batch.prompts[..r].iter().map(String::as_str).collect();
            let seg = model
                .reason_grouped(&prompts, &ctx, &batch.request_scene)?
                .seg_embedding
                .detach();
            let act = act()?.detach();
            // Path 0 is the uncompressed split, path t + 1 tier t's latent as the server restores it.
            let weights = train.mask_paths.as_ref().map_or(&[][..], |p| &p.weights);
            let full = match mask_path(&path_schedule(cfg, weights), global) {
                None => enc.tail(&act, k)?,
                Some(t) => {
                    let name = &cfg.tiers[t].name;
                    let bn = model.bottleneck(name)?;
                    model.tier_tail(
                        &bn.decode(&bn.fake_quantize(&bn.encode(&act)?)?)?.detach(),
                        name,
                    )?
                }
            };
            let frame = model.frame_features(&full)?;
            let (logits, iou_pred) =
                model.mask_logits_grouped(&full, frame.as_ref(), &seg, &batch.request_scene)?;
            let mask = kernel.loss(&logits, &batch.targets, &batch.valid)?;
            let iou = soft_iou(&logits, &batch.targets, &batch.valid)?.detach();
            Ok((mask + mse(&iou_pred, &iou)?)?)
        }
        Phase::Distill(t) => {
            let bn = model.bottleneck(&cfg.tiers[*t].name)?;
            let act = act()?.detach();
            let teacher = enc.tail(&act, k)?.detach();
            let restored = bn.decode(&bn.fake_quantize(&bn.encode(&act)?)?)?;
            let student = model.tier_tail(&restored, &cfg.tiers[*t].name)?;
            Ok((mse(&restored, &act)? + mse(&student, &teacher)?)?)
        }
        Phase::Finetune(t) => {
            let bn = model.bottleneck(&cfg.tiers[*t].name)?;
            let ctx = model.context_encoder().forward(&batch.context_pixels)?;
            let prompts: Vec<&str> = batch.prompts[..r].iter().map(String::as_str).collect();
            let out = model.reason_grouped(&prompts, &ctx, &batch.request_scene)?;
            let latent = bn.fake_quantize(&bn.encode(&act()?.detach())?)?.detach();
            let full = model.tier_tail(&bn.decode(&latent)?, &cfg.tiers[*t].name)?;
            let frame = model.frame_features(&full)?;
            let dense = aux.insight_loss(&full, frame.as_ref(), &batch.dense, kernel)?;
            let (logits, _) = model.mask_logits_grouped(
                &full,
                frame.as_ref(),
                &out.seg_embedding.detach(),
                &batch.request_scene,
            )?;
            Ok((kernel.loss(&logits, &batch.targets, &batch.valid)? + dense)?)
        }
        Phase::Answers => {
            let teacher = teacher.ok_or_else(|| {
                candle_core::Error::Msg("the answers phase needs its starting weights".into())
            })?;
            let prompts: Vec<&str> = batch.prompts.iter().map(String::as_str).collect();
            let held = teacher
                .reason_grouped(
                    &prompts[..r],
                    &teacher.context_encoder().forward(&batch.context_pixels)?,
                    &batch.request_scene,
                )?
                .seg_embedding;
            let ctx = model.context_encoder().forward(&batch.context_pixels)?;
            let out = model.reason_grouped(&prompts, &ctx, &batch.prompt_scene)?;
            let answers = answer_loss(
                &model.reasoner().layout(),
                &out.answer_logits,
                &batch.answers,
            )?;
            let cells = aux.context_loss(&ctx.tokens, &batch.cells, kernel)?;
            let seg = mse(&out.seg_embedding.narrow(0, 0, r)?, &held.detach())?;
            let phase = train
                .answers
                .as_ref()
                .expect("the answers phase runs only when configured");
            // At weight 1 the graph is the one runs before the field had, bit for bit.
            let cells = if phase.cell_weight == 1.0 {
                cells
            } else {
                (cells * phase.cell_weight)?
            };
            Ok(((answers + cells)? + (seg * phase.seg_weight)?)?)
        }
    }
}

/// IoU of thresholded predictions per sample (the decoder's IoU head learns to predict it).
pub(crate) fn soft_iou(
    logits: &Tensor,
    targets: &Tensor,
    valid: &Tensor,
) -> candle_core::Result<Tensor> {
    let pred = (logits.gt(0.0)?.to_dtype(DType::F32)? * valid)?.flatten_from(1)?;
    let t = (targets * valid)?.flatten_from(1)?;
    let inter = (&pred * &t)?.sum(1)?;
    let union = ((&pred + &t)?.clamp(0.0, 1.0))?.sum(1)?;
    let empty = union.eq(0.0)?.to_dtype(DType::F32)?;
    (inter / (union + 1e-5)?)? + empty
}
