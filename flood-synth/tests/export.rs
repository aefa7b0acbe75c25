//! ReasonSeg export: files, JSON fields, polygon bounds.

use flood_synth::{export_reasonseg, scene_seed, ContextAnswer, Scene, SceneConfig, Split};
use serde_json::Value;

#[test]
fn export_writes_reasonseg_layout() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("val");
    let config = SceneConfig::new(96, 80);
    let summary = export_reasonseg(&out, Split::Val, 4, 9, &config).unwrap();
    assert_eq!(summary.scenes, 4);

    let mut samples = 0;
    for s in 0..4u64 {
        let scene = Scene::generate(scene_seed(Split::Val, 9, s), &config);
        let requests = scene.insight_requests();
        for (r, req) in requests.iter().enumerate() {
            let stem = format!("{s:06}_{r:02}");
            let img = image::open(out.join(format!("{stem}.jpg"))).unwrap();
            assert_eq!((img.width(), img.height()), (96, 80));
            let doc: Value =
                serde_json::from_slice(&std::fs::read(out.join(format!("{stem}.json"))).unwrap())
                    .unwrap();
            assert_eq!(doc["is_sentence"], Value::Bool(true));
            assert_eq!(doc["image_width"], 96);
            assert_eq!(doc["image_height"], 80);
            let text = doc["text"].as_array().unwrap();
            assert_eq!(text[0].as_str().unwrap(), req.prompt);
            assert!(!text.is_empty() && text.len() <= 3);
            let shapes = doc["shapes"].as_array().unwrap();
            let matching = scene
                .instances
                .iter()
                .filter(|i| req.query.matches(&scene, i))
                .count();
            let ambiguous = scene.ambiguous_instances(&req.query).len();
            let targets = shapes.iter().filter(|s| s["label"] == "target").count();
            let ignores = shapes.iter().filter(|s| s["label"] == "ignore").count();
            assert_eq!(ignores, ambiguous);
            assert!(targets <= matching && targets + ignores >= matching);
            for sh in shapes {
                assert_eq!(sh["shape_type"], "polygon");
                assert_eq!(sh["group_id"], r);
                assert!(sh["flags"].as_object().unwrap().is_empty());
                assert_eq!(sh["labels"][0], sh["label"]);
                let pts = sh["points"].as_array().unwrap();
                assert!(pts.len() >= 3);
                for p in pts {
                    let (x, y) = (p[0].as_f64().unwrap(), p[1].as_f64().unwrap());
                    assert!(
                        (0.0..=96.0).contains(&x) && (0.0..=80.0).contains(&y),
                        "{x},{y}"
                    );
                }
            }
            samples += 1;
        }
    }
    assert_eq!(summary.insight_samples, samples);

    let ctx = std::fs::read_to_string(out.join("context.jsonl")).unwrap();
    let lines: Vec<&str> = ctx.lines().collect();
    assert_eq!(lines.len(), summary.context_questions);
    for line in lines {
        let v: Value = serde_json::from_str(line).unwrap();
        let image = v["image"].as_str().unwrap();
        assert!(out.join(image).exists());
        assert!(!v["question"].as_str().unwrap().is_empty());
        let a: ContextAnswer = serde_json::from_value(v["answer_struct"].clone()).unwrap();
        assert_eq!(a.render(), v["answer"].as_str().unwrap());
    }

    let meta: Value =
        serde_json::from_slice(&std::fs::read(out.join("split.json")).unwrap()).unwrap();
    assert_eq!(meta["split"], "val");
    assert_eq!(meta["count"], 4);
    assert_eq!(meta["base_seed"], 9);
    assert_eq!(meta["width"], 96);
    assert_eq!(meta["height"], 80);
    assert_eq!(meta["generator_version"], flood_synth::GENERATOR_VERSION);
    assert!(serde_json::to_value(summary).unwrap()["insight_samples"].is_number());
}

#[test]
fn export_rejects_bad_size() {
    let dir = tempfile::tempdir().unwrap();
    assert!(export_reasonseg(dir.path(), Split::Train, 1, 0, &SceneConfig::new(8, 8)).is_err());
}
