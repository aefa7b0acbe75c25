//! Export of a split in the LISA ReasonSeg layout (the only module that does I/O).

use std::fs;
use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::error::Error;
use crate::questions::{ContextAnswer, InsightRequest};
use crate::scene::{Scene, SceneConfig};
use crate::split::{scene_seed, Split};

/// Version of the generator recorded in exports; bumped whenever the output for a seed changes.
pub const GENERATOR_VERSION: u32 = 1;

/// What an export wrote.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExportSummary {
    /// Scenes generated.
    pub scenes: usize,
    /// Image + JSON pairs written (one per insight request).
    pub insight_samples: usize,
    /// Lines of `context.jsonl`.
    pub context_questions: usize,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    fs::write(path, bytes).map_err(io_err(path))
}

fn round2(v: f32) -> f64 {
    (v as f64 * 100.0).round() / 100.0
}

fn shapes_json(scene: &Scene, req: &InsightRequest, group: usize) -> Vec<serde_json::Value> {
    let (w, h) = (scene.width as f32, scene.height as f32);
    let ambiguous = scene.ambiguous_instances(&req.query);
    let mut shapes = Vec::new();
    for inst in &scene.instances {
        let label = if ambiguous.contains(&inst.id) {
            "ignore"
        } else if req.query.matches(scene, inst) {
            "target"
        } else {
            continue;
        };
        if inst.polygon.len() < 3 {
            continue;
        }
        let points: Vec<[f64; 2]> = inst
            .polygon
            .iter()
            .map(|p| {
                [
                    round2((p[0] * w).clamp(0.0, w)),
                    round2((p[1] * h).clamp(0.0, h)),
                ]
            })
            .collect();
        shapes.push(json!({
            "label": label,
            "labels": [label],
            "shape_type": "polygon",
            "points": points,
            "group_id": group,
            "flags": {},
        }));
    }
    shapes
}

/// Writes `count` scenes of `split` (seeds [`scene_seed`]`(split, base_seed, i)`) in the
/// ReasonSeg layout into `dir` (created if missing). Fails on an invalid size or an I/O error.
///
/// For scene `s` and each of its insight requests `r` the export writes the image
/// `{s:06}_{r:02}.jpg` (JPEG quality 95; the same picture for every request of a scene) and
/// `{s:06}_{r:02}.json`:
///
/// ```json
/// {"text": ["highlight the boats", "..."], "is_sentence": true,
///  "shapes": [{"label": "target", "labels": ["target"], "shape_type": "polygon",
///              "points": [[x, y], ...], "group_id": 0, "flags": {}}],
///  "image_height": 128, "image_width": 128}
/// ```
///
/// `text` holds the request's prompt first, then up to two paraphrases. `shapes` has one
/// `"target"` polygon per matching, unambiguous instance and one `"ignore"` polygon per
/// ambiguous instance (`labels` repeats `label`; `group_id` is the request index). Points are in
/// continuous pixel coordinates (`x * width`, `y * height`; pixel `(i, j)` covers
/// `[i, i+1) x [j, j+1)`), inside `[0, width] x [0, height]`.
///
/// The polygons are the instance *outlines*: a roof's polygon also covers the people standing on
/// it. Readers that fill the polygons (LISA fills them largest first, so smaller shapes win where
/// they overlap) therefore get the occluders inside the target; the in-memory
/// [`InsightRequest::target`] has occlusion removed. LISA fills with OpenCV, which treats integer coordinates as pixel centres, so its
/// masks can differ from [`rasterize_polygon`](crate::rasterize_polygon) by up to half a pixel at
/// the boundary.
///
/// `context.jsonl` has one line per context question: `{"image", "question", "answer",
/// "answer_struct", "scene", "seed"}` (`answer` is [`ContextAnswer::render`], `answer_struct` the
/// [`ContextAnswer`]); `split.json` records `{"split", "count", "base_seed", "width", "height",
/// "generator_version"}`.
pub fn export_reasonseg(
    dir: &Path,
    split: Split,
    count: usize,
    base_seed: u64,
    config: &SceneConfig,
) -> Result<ExportSummary, Error> {
    config.validate()?;
    fs::create_dir_all(dir).map_err(io_err(dir))?;
    let context_path = dir.join("context.jsonl");
    let file = fs::File::create(&context_path).map_err(io_err(&context_path))?;
    let mut context = std::io::BufWriter::new(file);
    let mut summary = ExportSummary {
        scenes: 0,
        insight_samples: 0,
        context_questions: 0,
    };
    for index in 0..count {
        let seed = scene_seed(split, base_seed, index as u64);
        let scene = Scene::generate(seed, config);
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95)
            .encode_image(&scene.image)?;
        let requests = scene.insight_requests();
        let first_image = format!("{index:06}_00.jpg");
        if requests.is_empty() {
            write_file(&dir.join(&first_image), &jpeg)?;
        }
        for (r, req) in requests.iter().enumerate() {
            let stem = format!("{index:06}_{r:02}");
            write_file(&dir.join(format!("{stem}.jpg")), &jpeg)?;
            let mut text = vec![req.prompt.clone()];
            text.extend(scene.paraphrases(r, req, 2));
            let doc = json!({
                "text": text,
                "is_sentence": true,
                "shapes": shapes_json(&scene, req, r),
                "image_height": scene.height,
                "image_width": scene.width,
            });
            write_file(
                &dir.join(format!("{stem}.json")),
                &serde_json::to_vec_pretty(&doc)?,
            )?;
            summary.insight_samples += 1;
        }
        for q in scene.context_questions() {
            let line = json!({
                "image": first_image,
                "question": q.prompt,
                "answer": q.answer.render(),
                "answer_struct": &q.answer as &ContextAnswer,
                "scene": index,
                "seed": seed,
            });
            serde_json::to_writer(&mut context, &line)?;
            context.write_all(b"\n").map_err(io_err(&context_path))?;
            summary.context_questions += 1;
        }
        summary.scenes += 1;
    }
    context.flush().map_err(io_err(&context_path))?;
    let meta = json!({
        "split": split,
        "count": count,
        "base_seed": base_seed,
        "width": config.width,
        "height": config.height,
        "generator_version": GENERATOR_VERSION,
    });
    let meta_path = dir.join("split.json");
    write_file(&meta_path, &serde_json::to_vec_pretty(&meta)?)?;
    Ok(summary)
}
