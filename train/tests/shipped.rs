//! The shipped weights give the numbers their model card and the LUT state: recomputed here on
//! the card's fixed validation slice, so no number in the repository can drift from the code.

use avery_lut::Lut;
use avery_model::{default_weights_path, AveryModel, ModelConfig};
use avery_train::{evaluate, EvalReport};
use candle_core::Device;
use flood_synth::{scene_seed, QuestionKind, Scene, SceneConfig, Split};

#[test]
fn shipped_weights_match_their_card_and_the_lut() {
    let card: serde_json::Value =
        serde_json::from_str(include_str!("../../model/weights/avery-tiny.card.json")).unwrap();
    let slice: EvalReport = serde_json::from_value(card["verify_slice"].clone()).unwrap();
    let cfg = ModelConfig::avery_tiny();
    let model = AveryModel::load(&cfg, &[default_weights_path(&cfg.name)], &Device::Cpu).unwrap();
    let now = evaluate(&model, Split::Val, slice.base_seed, slice.scenes, true).unwrap();
    let close = |a: f64, b: f64, what: &str| {
        assert!(
            (a - b).abs() <= 0.01,
            "{what}: card {a:.4}, recomputed {b:.4}"
        )
    };
    close(
        slice.uncompressed.avg_iou,
        now.uncompressed.avg_iou,
        "uncompressed Average IoU",
    );
    close(
        slice.answer_accuracy,
        now.answer_accuracy,
        "answer accuracy",
    );
    for (c, n) in slice.tiers.iter().zip(&now.tiers) {
        assert_eq!(c.name, n.name);
        close(c.scores.avg_iou, n.scores.avg_iou, &c.name);
    }
    // The LUT the agent loads is this model's, and its accuracies are the card's full evaluation.
    let lut = Lut::load(&Lut::default_path(&cfg.name)).unwrap();
    lut.check_model(&cfg.name).unwrap();
    let full: EvalReport = serde_json::from_value(card["eval"].clone()).unwrap();
    assert_eq!(Some(full.scenes as u64), lut.val_scenes);
    for (row, t) in lut.tiers.iter().zip(&full.tiers) {
        assert_eq!(row.name, t.name);
        close(row.avg_iou, t.scores.avg_iou, &format!("LUT {}", row.name));
    }
}

/// A sector summary is the four counts the model gives when asked about each of its subjects in
/// the sector it parsed, whatever the summary head itself would say.
#[test]
fn a_summary_is_the_four_counts_of_its_sector() {
    let cfg = ModelConfig::avery_tiny();
    let model = AveryModel::load(&cfg, &[default_weights_path(&cfg.name)], &Device::Cpu).unwrap();
    let side = cfg.image.img_size as u32;
    let (mut summaries, mut nonzero) = (0, 0);
    for index in 0..12 {
        let scene = Scene::generate(
            scene_seed(Split::Val, 0, index),
            &SceneConfig {
                width: side,
                height: side,
            },
        );
        let ctx = model.context_features(&scene.image).unwrap();
        for q in scene
            .context_questions()
            .iter()
            .filter(|q| q.answer.kind == QuestionKind::Summary)
        {
            let decoded = model.answer(&q.prompt, &ctx).unwrap().decoded.answer;
            assert_eq!(decoded.kind, QuestionKind::Summary, "{:?}", q.prompt);
            assert_eq!(
                decoded.query.region, q.answer.query.region,
                "{:?}",
                q.prompt
            );
            let prompts = avery_model::summary_count_prompts(decoded.query.region);
            for (slot, p) in decoded.summary.iter().zip(&prompts) {
                let count = model.answer(p, &ctx).unwrap().decoded.answer;
                assert_eq!(count.kind, QuestionKind::Count, "{p:?}");
                assert_eq!(*slot, count.count, "{p:?} in {:?}", q.prompt);
            }
            summaries += 1;
            nonzero += decoded.summary.iter().any(|&c| c > 0) as u32;
        }
    }
    assert!(
        summaries >= 5 && nonzero >= 2,
        "too few summaries to check: {summaries} ({nonzero} not all zero)"
    );
}

/// The card's recipe is a chain of `avery train` commands: a run from scratch, then runs each
/// starting (`--from`) from the weights the one before wrote. `scripts/retrain.sh`, the one
/// command a newcomer runs, runs exactly those, with every folder moved together.
#[test]
fn the_cards_recipe_is_a_chain_the_retrain_script_runs() {
    let card: serde_json::Value =
        serde_json::from_str(include_str!("../../model/weights/avery-tiny.card.json")).unwrap();
    let chain: Vec<&str> = card["command"].as_str().unwrap().split(" && ").collect();
    let flag = |command: &str, name: &str| {
        let words: Vec<&str> = command.split_whitespace().collect();
        words
            .iter()
            .position(|w| *w == name)
            .map(|i| words[i + 1].to_string())
    };
    for (i, command) in chain.iter().enumerate() {
        assert!(
            command.starts_with("cargo run --release --bin avery -- train "),
            "{command}"
        );
        let from = flag(command, "--from");
        if i == 0 {
            assert_eq!(from, None, "the first command starts from scratch");
        } else {
            let before = flag(chain[i - 1], "--out").unwrap();
            assert_eq!(
                from,
                Some(format!("{before}/avery-tiny.safetensors")),
                "command {} starts from another run's weights",
                i + 1
            );
        }
    }
    assert_eq!(
        card["train_config"]["from"].as_str().map(String::from),
        flag(chain.last().unwrap(), "--from")
    );
    if chain.len() > 1 {
        assert_eq!(
            card["from_runs"].as_array().map(Vec::len),
            Some(chain.len() - 1),
            "one `from_runs` entry per `--from` command"
        );
    }
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let moved = tempfile::tempdir().unwrap();
    let out = std::process::Command::new("bash")
        .arg(root.join("scripts/retrain.sh"))
        .arg("--print")
        .arg(moved.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let printed = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = printed.lines().collect();
    assert_eq!(lines.len(), chain.len());
    let dir = moved.path().display().to_string();
    for (line, command) in lines.iter().zip(&chain) {
        assert_eq!(*line, command.replace("/root/avery-runs", &dir));
    }
}

/// Run folders, reports and the card keep the configuration flat, as runs always saved it: the
/// card's (and every run it chains from) loads into the nested phases and saves back unchanged,
/// and so does a configuration of the first runs' fields alone.
#[test]
fn every_saved_configuration_loads_and_saves_back_unchanged() {
    use avery_train::TrainConfig;
    let card: serde_json::Value =
        serde_json::from_str(include_str!("../../model/weights/avery-tiny.card.json")).unwrap();
    let mut saved = vec![card["train_config"].clone()];
    saved.extend(card.get("base_train_config").cloned());
    for run in card["from_runs"].as_array().into_iter().flatten() {
        saved.extend(run.get("config").cloned());
    }
    let traces = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("traces");
    for entry in std::fs::read_dir(traces).unwrap() {
        let trace: serde_json::Value =
            serde_json::from_slice(&std::fs::read(entry.unwrap().path()).unwrap()).unwrap();
        saved.extend(trace.get("config").cloned());
    }
    assert!(saved.len() >= 2, "the card's and a trace's");
    for json in &saved {
        let cfg: TrainConfig = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(&serde_json::to_value(&cfg).unwrap(), json);
    }
    let shipped: TrainConfig = serde_json::from_value(saved[0].clone()).unwrap();
    let answers = shipped
        .answers
        .as_ref()
        .expect("the card's run has an answers phase");
    assert_eq!(
        (
            answers.steps,
            answers.cell_weight,
            answers.requests,
            answers.questions
        ),
        (6500, 20.0, Some(1), Some(12))
    );
    assert_eq!(shipped.mask.as_ref().map(|m| m.steps), Some(800));
    let paths = shipped
        .mask_paths
        .as_ref()
        .expect("an every-path mask phase");
    assert_eq!(
        (paths.steps, paths.requests, paths.weights.len()),
        (9500, None, 2)
    );
    assert_eq!((shipped.later_batch, shipped.ema), (Some(4), None));

    let first = serde_json::json!({
        "seed": 0, "batch": 8, "stage0_steps": 3000, "distill_steps": 300, "finetune_steps": 200,
        "lr": 0.001, "lr_bottleneck": 0.001, "weight_decay": 0.01, "warmup": 100,
        "train_scenes": 50000, "checkpoint_every": 250, "eval_scenes": 200
    });
    let old: TrainConfig = serde_json::from_value(first.clone()).unwrap();
    assert_eq!(
        (
            old.mask.is_none(),
            old.answers.is_none(),
            old.mask_paths.is_none()
        ),
        (true, true, true)
    );
    assert_eq!((old.per_scene, old.shards, old.later_batch), (1, 1, None));
    let mut resaved = serde_json::to_value(&old).unwrap();
    let added = resaved.as_object_mut().unwrap();
    assert_eq!(added.remove("per_scene"), Some(1.into()));
    assert_eq!(added.remove("shards"), Some(1.into()));
    assert_eq!(resaved, first, "nothing else is added");
}
