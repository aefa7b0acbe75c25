//! The data the model learns from and is scored on: flood-synth is deterministic (same seed,
//! same bytes, in memory and on disk), its masks match its annotations, and the model's input
//! tensors built from a scene are reproducible.

use avery_model::{clip_pixels, sam_pixels};
use candle_core::Device;
use flood_synth::{export_reasonseg, rasterize_polygon, scene_seed, Scene, SceneConfig, Split};

fn cfg() -> SceneConfig {
    SceneConfig {
        width: 128,
        height: 128,
    }
}

#[test]
fn same_seed_same_bytes() {
    for index in 0..5 {
        let seed = scene_seed(Split::Train, 0, index);
        let a = Scene::generate(seed, &cfg());
        let b = Scene::generate(seed, &cfg());
        assert_eq!(a.image.as_raw(), b.image.as_raw());
        assert_eq!(a.instances.len(), b.instances.len());
        for (x, y) in a.instances.iter().zip(&b.instances) {
            assert_eq!(
                (x.id, x.category, &x.polygon),
                (y.id, y.category, &y.polygon)
            );
        }
        let (ra, rb) = (a.insight_requests(), b.insight_requests());
        assert_eq!(ra.len(), rb.len());
        for (x, y) in ra.iter().zip(&rb) {
            assert_eq!(
                (&x.prompt, &x.target, &x.ignore),
                (&y.prompt, &y.target, &y.ignore)
            );
        }
        let (ca, cb): (Vec<_>, Vec<_>) = (a.context_questions(), b.context_questions());
        assert_eq!(
            ca.iter()
                .map(|q| (&q.prompt, &q.answer))
                .collect::<Vec<_>>(),
            cb.iter()
                .map(|q| (&q.prompt, &q.answer))
                .collect::<Vec<_>>()
        );
        // The model's inputs are the same tensors too.
        let dev = Device::Cpu;
        let (pa, pb) = (
            sam_pixels(&a.image, 128, &dev).unwrap(),
            sam_pixels(&b.image, 128, &dev).unwrap(),
        );
        assert_eq!(
            pa.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            pb.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        let (qa, qb) = (
            clip_pixels(&a.image, 64, &dev).unwrap(),
            clip_pixels(&b.image, 64, &dev).unwrap(),
        );
        assert_eq!(
            qa.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            qb.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
    }
    let other = Scene::generate(scene_seed(Split::Train, 0, 1), &cfg());
    assert_ne!(
        Scene::generate(scene_seed(Split::Train, 0, 0), &cfg())
            .image
            .as_raw(),
        other.image.as_raw()
    );
}

#[test]
fn exported_split_is_byte_identical_across_runs() {
    let (d1, d2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    export_reasonseg(d1.path(), Split::Val, 4, 3, &cfg()).unwrap();
    export_reasonseg(d2.path(), Split::Val, 4, 3, &cfg()).unwrap();
    let mut names: Vec<_> = std::fs::read_dir(d1.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    names.sort();
    assert!(names.len() > 4);
    for n in names {
        let a = std::fs::read(d1.path().join(&n)).unwrap();
        let b = std::fs::read(d2.path().join(&n)).unwrap();
        assert_eq!(a, b, "{n:?} differs between two runs with the same seed");
    }
}

#[test]
fn masks_match_annotations() {
    for index in 0..20 {
        let scene = Scene::generate(scene_seed(Split::Val, 0, index), &cfg());
        let (w, h) = (scene.width, scene.height);
        // Each instance mask is its polygon minus what is drawn over it.
        let mut covered_later = vec![0u8; (w * h) as usize];
        for inst in scene.instances.iter().rev() {
            let raster = rasterize_polygon(&inst.polygon, w, h);
            let want: Vec<u8> = raster
                .iter()
                .zip(&covered_later)
                .map(|(&r, &c)| r & (1 - c))
                .collect();
            assert_eq!(
                scene.instance_mask(inst.id).unwrap(),
                want,
                "scene {index}, instance {}",
                inst.id
            );
            for (c, r) in covered_later.iter_mut().zip(raster) {
                *c |= r;
            }
        }
        // A request's target is the union of the matching instances, outside ignore pixels.
        for req in scene.insight_requests() {
            let mut union = vec![0u8; (w * h) as usize];
            for inst in scene
                .instances
                .iter()
                .filter(|i| req.query.matches(&scene, i))
            {
                for (u, m) in union.iter_mut().zip(scene.instance_mask(inst.id).unwrap()) {
                    *u |= m;
                }
            }
            assert_eq!(
                (req.ignore.len(), req.target.len()),
                (union.len(), union.len())
            );
            for (i, ((&ignore, &target), &u)) in
                req.ignore.iter().zip(&req.target).zip(&union).enumerate()
            {
                if ignore == 0 {
                    assert_eq!(target, u, "scene {index} {:?} pixel {i}", req.prompt);
                }
            }
        }
    }
}
