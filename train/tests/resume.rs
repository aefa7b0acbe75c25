//! Training is seeded and resumable: a run stopped and resumed ends with the same weights as
//! one that ran straight through.

use avery_model::losses::MaskLossKernel;
use avery_model::ModelConfig;
use avery_train::{
    train, train_for, AnswersPhase, MaskPathsPhase, MaskPhase, NoProgress, TrainConfig,
};
use candle_core::Device;

/// avery-tiny without its decoder's refining convolution, which trains in a mask phase these
/// short runs leave out (the mask-phase test below adds it back).
fn plain_tiny() -> ModelConfig {
    let tiny = ModelConfig::avery_tiny();
    ModelConfig {
        decoder: avery_model::MaskDecoderConfig {
            refine_kernel: 0,
            ..tiny.decoder.clone()
        },
        ..tiny
    }
}

fn tiny_run() -> TrainConfig {
    TrainConfig {
        batch: 2,
        stage0_steps: 3,
        distill_steps: 1,
        finetune_steps: 1,
        warmup: 1,
        train_scenes: 16,
        checkpoint_every: 1,
        eval_scenes: 1,
        ..TrainConfig::default()
    }
}

#[test]
fn stopped_and_resumed_equals_uninterrupted() {
    stopped_and_resumed_equal_uninterrupted(tiny_run());
}

/// Stage 0's moving average is part of the checkpoint: a run stopped inside stage 0 resumes it.
#[test]
fn a_moving_average_resumes_with_the_run() {
    let cfg = TrainConfig {
        ema: Some(0.5),
        ..tiny_run()
    };
    stopped_and_resumed_equal_uninterrupted(cfg.clone());
    // The average replaced the last step's weights, which the run folder keeps beside it.
    let dir = tempfile::tempdir().unwrap();
    let model = plain_tiny();
    train(
        &model,
        &TrainConfig {
            distill_steps: 0,
            finetune_steps: 0,
            ..cfg
        },
        dir.path(),
        &NoProgress,
    )
    .unwrap();
    let last =
        candle_core::safetensors::load(dir.path().join("stage0-last.safetensors"), &Device::Cpu)
            .unwrap();
    let averaged =
        candle_core::safetensors::load(dir.path().join("checkpoint.safetensors"), &Device::Cpu)
            .unwrap();
    let name = "image_encoder.blocks.0.attn.qkv.weight";
    let (a, b) = (&last[name], &averaged[name]);
    let d = (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(d > 0.0, "the averaged weights equal the last step's");
}

/// The mask-loss kernel is part of the recipe: the default stays out of `state.json` (runs saved
/// before the field resume), a fused run resumes exactly and only as a fused run, and both kernels
/// train on the same loss (equal up to rounding after a few steps).
#[test]
fn the_mask_loss_kernel_is_part_of_the_recipe() {
    let saved = serde_json::to_value(TrainConfig::default()).unwrap();
    assert!(saved.get("mask_loss").is_none(), "{saved}");
    let fused = TrainConfig {
        mask_loss: MaskLossKernel::Fused,
        ..tiny_run()
    };
    stopped_and_resumed_equal_uninterrupted(fused.clone());
    let model = plain_tiny();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let stage0 = |cfg: &TrainConfig| TrainConfig {
        distill_steps: 0,
        finetune_steps: 0,
        ..cfg.clone()
    };
    let with_fused = train(&model, &stage0(&fused), a.path(), &NoProgress).unwrap();
    let composed = TrainConfig {
        mask_loss: MaskLossKernel::Composed,
        ..stage0(&fused)
    };
    assert!(matches!(
        train(&model, &composed, a.path(), &NoProgress),
        Err(avery_train::Error::Mismatch(_))
    ));
    let with_composed = train(&model, &composed, b.path(), &NoProgress).unwrap();
    let (f, c) = (
        with_fused.final_losses[0].1,
        with_composed.final_losses[0].1,
    );
    assert!(
        (f - c).abs() <= 1e-3 * c.abs(),
        "stage-0 loss {f} fused against {c} composed"
    );
}

/// `later_batch` is the batch of every phase after stage 0: stage 0 trains as the one-batch run
/// does, bit for bit, the later phases on their own batches; such a run resumes exactly, and the
/// one-batch default stays out of `state.json` (runs saved before the field resume).
#[test]
fn a_later_batch_leaves_stage_0_alone_and_trains_the_later_phases_on_it() {
    let saved = serde_json::to_value(TrainConfig::default()).unwrap();
    assert!(saved.get("later_batch").is_none(), "{saved}");
    let mut old = saved.clone();
    old.as_object_mut().unwrap().remove("later_batch");
    assert_eq!(
        serde_json::from_value::<TrainConfig>(old)
            .unwrap()
            .later_batch,
        None
    );
    let one_batch = tiny_run();
    let later = TrainConfig {
        later_batch: Some(1),
        ..one_batch.clone()
    };
    stopped_and_resumed_equal_uninterrupted(later.clone());
    let model = plain_tiny();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let with_later = train(&model, &later, a.path(), &NoProgress).unwrap();
    let without = train(&model, &one_batch, b.path(), &NoProgress).unwrap();
    assert_eq!(
        with_later.final_losses[0], without.final_losses[0],
        "stage 0 must not see the later batch"
    );
    let later_phases = |r: &avery_train::TrainReport| r.final_losses[1..].to_vec();
    assert_ne!(
        later_phases(&with_later),
        later_phases(&without),
        "the later phases must train on their own batch"
    );
    // A run folder of one recipe is not the other's.
    assert!(matches!(
        train(&model, &one_batch, a.path(), &NoProgress),
        Err(avery_train::Error::Mismatch(_))
    ));
}

/// The every-path mask phase and the answers phase can draw their own numbers of requests and
/// questions per scene: only those phases see them, a stopped run resumes to the same weights,
/// and a recipe without them saves none of the fields.
#[test]
fn the_later_phases_draw_their_own_prompts_and_leave_the_others_alone() {
    let saved = serde_json::to_value(TrainConfig::default()).unwrap();
    for field in ["mask_paths_requests", "answer_requests", "answer_questions"] {
        assert!(saved.get(field).is_none(), "{field}: {saved}");
    }
    let base = TrainConfig {
        answers: Some(AnswersPhase::new(2, 1e-3, 10.0)),
        mask_paths: Some(MaskPathsPhase::new(2, 1e-3)),
        ..tiny_run()
    };
    let drawn = TrainConfig {
        answers: Some(AnswersPhase {
            requests: Some(1),
            questions: Some(9),
            ..AnswersPhase::new(2, 1e-3, 10.0)
        }),
        mask_paths: Some(MaskPathsPhase {
            requests: Some(9),
            ..MaskPathsPhase::new(2, 1e-3)
        }),
        ..base.clone()
    };
    // 3 stage-0 steps, 6 of stage 1, 2 answers steps: the stops fall in the answers and the every-path phase.
    stopped_at_and_resumed_equal_uninterrupted(drawn.clone(), &[10, 2]);
    let model = plain_tiny();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let with = train(&model, &drawn, a.path(), &NoProgress).unwrap();
    let without = train(&model, &base, b.path(), &NoProgress).unwrap();
    for ((name, x), (_, y)) in with.final_losses.iter().zip(&without.final_losses) {
        if name == "answers" || name == "mask-paths" {
            assert_ne!(x, y, "{name} must train on its own draw");
        } else {
            assert_eq!(x, y, "{name} must not see the later phases' draws");
        }
    }
    assert!(matches!(
        train(&model, &base, a.path(), &NoProgress),
        Err(avery_train::Error::Mismatch(_))
    ));
}

/// More requests or questions than a scene lists come from the scene itself; up to its own
/// number the batch is the one [`train_batch`] draws.
#[test]
fn a_batch_draws_more_prompts_from_each_scene_when_asked() {
    let cfg = plain_tiny();
    let dev = Device::Cpu;
    let prompts = |b: &avery_train::Batch| (b.requests, b.prompts.clone());
    let plain = avery_train::train_batch(&cfg, 3, 100, 7, 4, 6, &dev).unwrap();
    assert_eq!(
        prompts(&avery_train::train_batch_drawing(&cfg, 3, 100, 7, 4, 6, 6, &dev).unwrap()),
        prompts(&plain)
    );
    assert!(plain.requests <= 4 * avery_train::SCENE_PROMPTS);
    let more = avery_train::train_batch_drawing(&cfg, 3, 100, 7, 4, 12, 10, &dev).unwrap();
    assert!(
        more.requests > 4 * avery_train::SCENE_PROMPTS && more.requests <= 48,
        "{} requests",
        more.requests
    );
    let questions = more.prompts.len() - more.requests;
    assert!(
        questions > plain.prompts.len() - plain.requests && questions <= 40,
        "{questions} questions"
    );
    assert_eq!(more.targets.dims()[0], more.requests);
    let fewer = avery_train::train_batch_drawing(&cfg, 3, 100, 7, 4, 1, 6, &dev).unwrap();
    assert_eq!(fewer.requests, 4);
    assert_eq!(
        fewer.prompts.len() - fewer.requests,
        plain.prompts.len() - plain.requests,
        "the questions are drawn as before"
    );
}

/// The mask phase comes right after stage 0 and resumes exactly; it moves the decoder (its
/// refining convolution too, which stage 0 leaves at zero) and the shared encoder tail, and
/// nothing the drone runs or the Context answers depend on. A decoder with the convolution
/// needs the phase.
#[test]
fn the_mask_phase_resumes_and_moves_only_the_decoder_and_the_shared_tail() {
    let cfg = TrainConfig {
        distill_steps: 0,
        finetune_steps: 0,
        mask: Some(MaskPhase { steps: 2, lr: 1e-3 }),
        ..tiny_run()
    };
    let plain = plain_tiny();
    let model = ModelConfig {
        decoder: avery_model::MaskDecoderConfig {
            refine_kernel: 3,
            ..plain.decoder.clone()
        },
        ..plain.clone()
    };
    // The second stop falls inside the mask phase.
    stopped_at_and_resumed_equal_uninterrupted_with(&model, cfg.clone(), &[2, 2]);
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let with = train(&model, &cfg, a.path(), &NoProgress).unwrap();
    assert_eq!(
        with.final_losses
            .iter()
            .map(|l| l.0.as_str())
            .take(2)
            .collect::<Vec<_>>(),
        ["stage0", "mask"]
    );
    let without_phase = TrainConfig {
        mask: None,
        ..cfg.clone()
    };
    assert!(matches!(
        train(&model, &without_phase, b.path(), &NoProgress),
        Err(avery_train::Error::NoMaskPhase(3))
    ));
    let without = train(&plain, &without_phase, b.path(), &NoProgress).unwrap();
    // Stage 0 never sees the convolution: its losses are those of a decoder without it.
    assert_eq!(with.final_losses[0], without.final_losses[0]);
    let wa = candle_core::safetensors::load(&with.weights, &Device::Cpu).unwrap();
    let wb = candle_core::safetensors::load(&without.weights, &Device::Cpu).unwrap();
    let max_abs = |t: &candle_core::Tensor| {
        t.to_dtype(candle_core::DType::F32)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let mut moved = vec![];
    for (name, ta) in &wa {
        let Some(tb) = wb.get(name) else {
            assert!(
                name.starts_with("mask_decoder.output_refine."),
                "{name} is new"
            );
            assert!(max_abs(ta) > 0.0, "{name} did not train");
            continue;
        };
        if max_abs(
            &(ta.to_dtype(candle_core::DType::F32).unwrap()
                - tb.to_dtype(candle_core::DType::F32).unwrap())
            .unwrap(),
        ) > 0.0
        {
            assert!(
                avery_train::mask_phase_trains(&model, name),
                "{name} moved in the mask phase"
            );
            moved.push(name.clone());
        }
    }
    for expected in [
        "mask_decoder.output_hypernetworks_mlps.0.layers.0.weight",
        "image_encoder.blocks.2.attn.qkv.weight",
        "image_encoder.neck.0.weight",
    ] {
        assert!(
            moved.iter().any(|n| n == expected),
            "{expected} did not move: {moved:?}"
        );
    }
    for frozen in [
        "image_encoder.blocks.0.",
        "image_encoder.blocks.1.",
        "vision_model.",
        "reasoner.",
    ] {
        assert!(
            !avery_train::mask_phase_trains(&model, &format!("{frozen}x")),
            "{frozen} trains in the mask phase"
        );
    }
    let saved = serde_json::to_value(TrainConfig::default()).unwrap();
    assert!(
        saved.get("mask_steps").is_none() && saved.get("mask_lr").is_none(),
        "runs saved before the phase must still resume: {saved}"
    );
}

fn stopped_and_resumed_equal_uninterrupted(cfg: TrainConfig) {
    stopped_at_and_resumed_equal_uninterrupted(cfg, &[2, 2]);
}

/// The answers phase comes last and resumes exactly (its `<SEG>` targets are the run folder's
/// `answers-start.safetensors`); it moves the Context path and nothing the masks are drawn by.
#[test]
fn the_answers_phase_resumes_and_moves_only_the_context_path() {
    let cfg = TrainConfig {
        answers: Some(AnswersPhase::new(3, 1e-3, 10.0)),
        ..tiny_run()
    };
    // 3 stage-0 steps and 6 of stage 1, so the second stop falls inside the answers phase.
    stopped_at_and_resumed_equal_uninterrupted(cfg.clone(), &[2, 8]);
    let model = plain_tiny();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let with = train(&model, &cfg, a.path(), &NoProgress).unwrap();
    let without = train(
        &model,
        &TrainConfig {
            answers: None,
            ..cfg
        },
        b.path(),
        &NoProgress,
    )
    .unwrap();
    assert_eq!(
        with.final_losses.last().map(|l| l.0.as_str()),
        Some("answers")
    );
    let wa = candle_core::safetensors::load(&with.weights, &Device::Cpu).unwrap();
    let wb = candle_core::safetensors::load(&without.weights, &Device::Cpu).unwrap();
    let differ = |name: &str| {
        let d = (wa[name].to_dtype(candle_core::DType::F32).unwrap()
            - wb[name].to_dtype(candle_core::DType::F32).unwrap())
        .unwrap();
        d.abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            > 0.0
    };
    for name in wa.keys() {
        let context_path = ["vision_model.", "visual_projection.", "text.", "reasoner."]
            .iter()
            .any(|p| name.starts_with(p));
        if !context_path {
            assert!(!differ(name), "{name} moved in the answers phase");
        }
    }
    assert!(differ("reasoner.answer_head.weight") && differ("vision_model.pre_layrnorm.weight"));
    let saved = serde_json::to_value(TrainConfig::default()).unwrap();
    assert!(
        saved.get("answer_steps").is_none(),
        "runs saved before the phase must still resume: {saved}"
    );
}

/// The every-path mask phase comes last, resumes exactly, and moves only the decoder and the
/// shared tail. A run folder of the recipe without it, finished or stopped, resumes as a run of
/// the recipe with it, and ends on the same weights as a run of it from the start; any other
/// change to the recipe is still refused.
#[test]
fn the_every_path_mask_phase_extends_a_run_and_moves_only_the_decoder_and_the_shared_tail() {
    let model = plain_tiny();
    let base = tiny_run();
    let cfg = TrainConfig {
        mask_paths: Some(MaskPathsPhase::new(4, 1e-3)),
        ..base.clone()
    };
    // 3 stage-0 steps and 6 of stage 1, so the second stop falls inside the new phase.
    stopped_at_and_resumed_equal_uninterrupted(cfg.clone(), &[2, 8]);
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let straight = train(&model, &cfg, a.path(), &NoProgress).unwrap();
    assert_eq!(
        straight.final_losses.last().map(|l| l.0.as_str()),
        Some("mask-paths")
    );
    let before = train(&model, &base, b.path(), &NoProgress).unwrap();
    let load = |r: &avery_train::TrainReport| {
        candle_core::safetensors::load(&r.weights, &Device::Cpu).unwrap()
    };
    // Read now: the extended run writes its weights over these.
    let wb = load(&before);
    // Another change besides the appended phase is not an extension.
    let changed = TrainConfig {
        lr: base.lr * 2.0,
        ..cfg.clone()
    };
    assert!(matches!(
        train(&model, &changed, b.path(), &NoProgress),
        Err(avery_train::Error::Mismatch(_))
    ));
    let extended = train(&model, &cfg, b.path(), &NoProgress).unwrap();
    // Stopped inside stage 1, then resumed with the phase appended.
    assert!(train_for(&model, &base, c.path(), &NoProgress, Some(5))
        .unwrap()
        .is_none());
    let from_stopped = train(&model, &cfg, c.path(), &NoProgress).unwrap();
    let (ws, we, wc) = (load(&straight), load(&extended), load(&from_stopped));
    let gap = |x: &candle_core::Tensor, y: &candle_core::Tensor| {
        let d = (x.to_dtype(candle_core::DType::F32).unwrap()
            - y.to_dtype(candle_core::DType::F32).unwrap())
        .unwrap();
        d.abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let mut moved = vec![];
    for (name, t) in &ws {
        assert_eq!(
            gap(t, &we[name]),
            0.0,
            "{name}: the extended run differs from the straight one"
        );
        assert_eq!(
            gap(t, &wc[name]),
            0.0,
            "{name}: the run resumed from a stop differs from the straight one"
        );
        if gap(t, &wb[name]) > 0.0 {
            assert!(
                avery_train::mask_phase_trains(&model, name),
                "{name} moved in the every-path mask phase"
            );
            moved.push(name.clone());
        }
    }
    for expected in [
        "mask_decoder.output_hypernetworks_mlps.0.layers.0.weight",
        "image_encoder.blocks.2.attn.qkv.weight",
    ] {
        assert!(
            moved.iter().any(|n| n == expected),
            "{expected} did not move: {moved:?}"
        );
    }
    assert_eq!(straight.eval, extended.eval);
    assert_eq!(straight.final_losses, extended.final_losses);
    let saved = serde_json::to_value(TrainConfig::default()).unwrap();
    assert!(
        saved.get("mask_paths_steps").is_none() && saved.get("mask_paths_lr").is_none(),
        "runs saved before the phase must still resume: {saved}"
    );
}

fn stopped_at_and_resumed_equal_uninterrupted(cfg: TrainConfig, stops: &[u64]) {
    stopped_at_and_resumed_equal_uninterrupted_with(&plain_tiny(), cfg, stops);
}

fn stopped_at_and_resumed_equal_uninterrupted_with(
    model: &ModelConfig,
    cfg: TrainConfig,
    stops: &[u64],
) {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let straight = train(model, &cfg, a.path(), &NoProgress).unwrap();
    // Stop (by default twice: once inside stage 0, once inside stage 1) and resume.
    for &steps in stops {
        assert!(train_for(model, &cfg, b.path(), &NoProgress, Some(steps))
            .unwrap()
            .is_none());
    }
    let resumed = train_for(model, &cfg, b.path(), &NoProgress, None)
        .unwrap()
        .expect("finishes");
    let wa = candle_core::safetensors::load(&straight.weights, &Device::Cpu).unwrap();
    let wb = candle_core::safetensors::load(&resumed.weights, &Device::Cpu).unwrap();
    assert_eq!(wa.len(), wb.len());
    for (name, ta) in &wa {
        let tb = &wb[name];
        let d = (ta.to_dtype(candle_core::DType::F32).unwrap()
            - tb.to_dtype(candle_core::DType::F32).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
        assert!(d <= 1e-6, "{name} differs by {d}");
    }
    assert_eq!(straight.eval, resumed.eval);
    // Another configuration cannot resume this run.
    let other = TrainConfig { seed: 1, ..cfg };
    assert!(matches!(
        train(model, &other, b.path(), &NoProgress),
        Err(avery_train::Error::Mismatch(_))
    ));
}

/// A run from a finished model's weights trains the every-path mask phase only, on weighted
/// paths: everything else stays the base's, a stopped run resumes exactly, and a base that does
/// not fit the model is refused before any step, with no run state written.
#[test]
fn a_run_from_a_finished_model_trains_only_the_every_path_mask_phase() {
    let model = plain_tiny();
    let based = tempfile::tempdir().unwrap();
    let base = train(&model, &tiny_run(), based.path(), &NoProgress).unwrap();
    let weights = vec![
        ("high_throughput".to_string(), 3),
        ("uncompressed".to_string(), 0),
    ];
    let cfg = TrainConfig {
        mask_paths: Some(MaskPathsPhase {
            weights,
            ..MaskPathsPhase::new(5, 1e-3)
        }),
        from: Some(base.weights.clone()),
        ..tiny_run()
    };
    stopped_at_and_resumed_equal_uninterrupted_with(&model, cfg.clone(), &[2]);
    let dir = tempfile::tempdir().unwrap();
    let tuned = train(&model, &cfg, dir.path(), &NoProgress).unwrap();
    assert_eq!(
        tuned
            .final_losses
            .iter()
            .map(|l| l.0.as_str())
            .collect::<Vec<_>>(),
        ["mask-paths"]
    );
    let load = |p: &std::path::Path| candle_core::safetensors::load(p, &Device::Cpu).unwrap();
    let (wb, wt) = (load(&base.weights), load(&tuned.weights));
    assert_eq!(wb.len(), wt.len());
    let mut moved = 0;
    for (name, t) in &wt {
        let d = (t.to_dtype(candle_core::DType::F32).unwrap()
            - wb[name].to_dtype(candle_core::DType::F32).unwrap())
        .unwrap();
        let gap = d
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        if gap > 0.0 {
            assert!(
                avery_train::mask_phase_trains(&model, name),
                "{name} moved in a run from a finished model"
            );
            moved += 1;
        }
    }
    assert!(moved > 0, "nothing trained");
    // Another base on resume is another recipe.
    let other = TrainConfig {
        from: Some(based.path().join("elsewhere.safetensors")),
        ..cfg.clone()
    };
    assert!(matches!(
        train(&model, &other, dir.path(), &NoProgress),
        Err(avery_train::Error::Mismatch(_))
    ));
    // A base without one of the model's tensors.
    let mut partial = load(&base.weights);
    partial
        .remove("mask_decoder.iou_token.weight")
        .expect("the decoder has an IoU token");
    let partial_path = based.path().join("partial.safetensors");
    candle_core::safetensors::save(&partial, &partial_path).unwrap();
    let fresh = tempfile::tempdir().unwrap();
    let refused = train(
        &model,
        &TrainConfig {
            from: Some(partial_path),
            ..cfg
        },
        fresh.path(),
        &NoProgress,
    );
    match refused {
        Err(avery_train::Error::Base { what, .. }) => assert!(
            what.contains("mask_decoder.iou_token.weight is missing"),
            "{what}"
        ),
        other => panic!(
            "a base without a tensor was not refused: {:?}",
            other.map(|r| r.weights)
        ),
    }
    assert!(
        !fresh.path().join("state.json").exists(),
        "a refused run wrote its state"
    );
}

/// A run from a finished model can train the answers phase, then the every-path mask phase, and
/// nothing before them: it resumes exactly (its `<SEG>` targets are the base's, kept in the run
/// folder), the answers phase moves only the Context path, and the mask phase after it only the
/// decoder and the shared tail.
#[test]
fn a_run_from_a_finished_model_trains_the_answers_phase_then_the_every_path_mask_phase() {
    let model = plain_tiny();
    let based = tempfile::tempdir().unwrap();
    let base = train(&model, &tiny_run(), based.path(), &NoProgress).unwrap();
    let answers = TrainConfig {
        answers: Some(AnswersPhase {
            cell_weight: 20.0,
            ..AnswersPhase::new(3, 1e-3, 10.0)
        }),
        from: Some(base.weights.clone()),
        ..tiny_run()
    };
    let both = TrainConfig {
        mask_paths: Some(MaskPathsPhase::new(2, 1e-3)),
        ..answers.clone()
    };
    // One stop inside the answers phase, one inside the mask phase.
    stopped_at_and_resumed_equal_uninterrupted_with(&model, both.clone(), &[2, 2]);
    let load = |p: &std::path::Path| candle_core::safetensors::load(p, &Device::Cpu).unwrap();
    let moved = |a: &std::collections::HashMap<String, candle_core::Tensor>,
                 b: &std::collections::HashMap<String, candle_core::Tensor>| {
        assert_eq!(a.len(), b.len());
        let mut names: Vec<String> = a
            .iter()
            .filter(|(name, t)| {
                let d = (t.to_dtype(candle_core::DType::F32).unwrap()
                    - b[*name].to_dtype(candle_core::DType::F32).unwrap())
                .unwrap();
                d.abs()
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .max(0)
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    > 0.0
            })
            .map(|(name, _)| name.clone())
            .collect();
        names.sort();
        names
    };
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let answered = train(&model, &answers, a.path(), &NoProgress).unwrap();
    assert_eq!(
        answered
            .final_losses
            .iter()
            .map(|l| l.0.as_str())
            .collect::<Vec<_>>(),
        ["answers"]
    );
    let (wb, wa) = (load(&base.weights), load(&answered.weights));
    let by_answers = moved(&wa, &wb);
    assert!(
        by_answers
            .iter()
            .any(|n| n == "reasoner.answer_head.weight"),
        "the answers phase trained nothing: {by_answers:?}"
    );
    for name in &by_answers {
        assert!(
            avery_train::ANSWER_PATH.iter().any(|p| name.starts_with(p)),
            "{name} moved in the answers phase"
        );
    }
    let tuned = train(&model, &both, b.path(), &NoProgress).unwrap();
    assert_eq!(
        tuned
            .final_losses
            .iter()
            .map(|l| l.0.as_str())
            .collect::<Vec<_>>(),
        ["answers", "mask-paths"]
    );
    // The answers phase of both runs is the same; what differs after it is the mask phase's.
    let wt = load(&tuned.weights);
    let by_masks = moved(&wt, &wa);
    assert!(!by_masks.is_empty(), "the mask phase trained nothing");
    for name in &by_masks {
        assert!(
            avery_train::mask_phase_trains(&model, name),
            "{name} moved in the every-path mask phase"
        );
    }
    // A run from a finished model with neither phase has nothing to do.
    let idle = TrainConfig {
        answers: None,
        ..answers
    };
    assert!(matches!(
        train(
            &model,
            &idle,
            tempfile::tempdir().unwrap().path(),
            &NoProgress
        ),
        Err(avery_train::Error::Recipe(_))
    ));
}
