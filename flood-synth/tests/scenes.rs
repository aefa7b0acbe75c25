//! Scene generation: determinism, masks, attributes, resolutions, splits, question statistics.

use flood_synth::{
    point_in_polygon, rasterize_polygon, scene_seed, Category, Instance, Quadrant, Query,
    QuestionKind, Scene, SceneConfig, Split, SubjectKind, NEAR_VEHICLE_DISTANCE,
    PARTIAL_SUBMERSION_THRESHOLD,
};

fn cfg(w: u32, h: u32) -> SceneConfig {
    SceneConfig::new(w, h)
}

#[test]
fn deterministic_and_seed_dependent() {
    for seed in [0u64, 1, 77, u64::MAX] {
        let a = Scene::generate(seed, &cfg(128, 128));
        let b = Scene::generate(seed, &cfg(128, 128));
        assert_eq!(a.image.as_raw(), b.image.as_raw());
        assert_eq!(a.instances, b.instances);
        assert_eq!(a.insight_requests(), b.insight_requests());
        assert_eq!(a.context_questions(), b.context_questions());
    }
    let a = Scene::generate(5, &cfg(64, 64));
    let b = Scene::generate(6, &cfg(64, 64));
    assert_ne!(a.image.as_raw(), b.image.as_raw());
    assert_ne!(a.instances, b.instances);
}

#[test]
fn sizes_are_validated_or_clamped() {
    assert!(Scene::try_generate(1, &cfg(16, 64)).is_err());
    assert!(Scene::try_generate(1, &cfg(64, 100_000)).is_err());
    let s = Scene::generate(1, &cfg(0, 10));
    assert_eq!(
        (s.width, s.height),
        (SceneConfig::MIN_SIDE, SceneConfig::MIN_SIDE)
    );
    assert_eq!(s.image.dimensions(), (s.width, s.height));
    assert_eq!(SceneConfig::default(), cfg(128, 128));
}

fn expected_mask(scene: &Scene, idx: usize) -> Vec<u8> {
    let mut m = rasterize_polygon(&scene.instances[idx].polygon, scene.width, scene.height);
    for later in &scene.instances[idx + 1..] {
        let o = rasterize_polygon(&later.polygon, scene.width, scene.height);
        for (a, b) in m.iter_mut().zip(o) {
            if b == 1 {
                *a = 0;
            }
        }
    }
    m
}

#[test]
fn masks_match_annotations() {
    for (seed, (w, h)) in (0u64..12).zip([(128, 128), (64, 48), (257, 193)].into_iter().cycle()) {
        let scene = Scene::generate(seed, &cfg(w, h));
        let n = (w * h) as usize;
        let mut cover = vec![0u8; n];
        let mut masks = Vec::new();
        for (k, inst) in scene.instances.iter().enumerate() {
            assert_eq!(inst.id as usize, k);
            let m = scene.instance_mask(inst.id).expect("mask");
            assert_eq!(m.len(), n);
            assert_eq!(m, expected_mask(&scene, k), "seed {seed} instance {k}");
            for (c, v) in cover.iter_mut().zip(&m) {
                *c += v;
            }
            masks.push(m);
        }
        assert!(cover.iter().all(|&c| c <= 1), "masks overlap");
        assert!(scene.instance_mask(9999).is_none());
        let ids = scene.instance_id_map();
        for (p, &id) in ids.iter().enumerate() {
            if id != u32::MAX {
                assert_eq!(masks[id as usize][p], 1);
            } else {
                assert_eq!(cover[p], 0);
            }
        }
        for req in scene.insight_requests() {
            let mut target = vec![0u8; n];
            for (inst, m) in scene.instances.iter().zip(&masks) {
                if req.query.matches(&scene, inst) {
                    for (t, v) in target.iter_mut().zip(m) {
                        *t |= v;
                    }
                }
            }
            assert_eq!(req.target, target, "seed {seed} {:?}", req.query);
            let amb = scene.ambiguous_instances(&req.query);
            let mut ignore = vec![0u8; n];
            for id in amb {
                for (t, v) in ignore.iter_mut().zip(&masks[id as usize]) {
                    *t |= v;
                }
            }
            assert_eq!(req.ignore, ignore);
        }
    }
}

fn raster256(poly: &[[f32; 2]]) -> Vec<u8> {
    rasterize_polygon(poly, 256, 256)
}

fn union256<'a>(polys: impl Iterator<Item = &'a Instance>) -> Vec<u8> {
    let mut m = vec![0u8; 256 * 256];
    for i in polys {
        for (a, b) in m.iter_mut().zip(raster256(&i.polygon)) {
            *a |= b;
        }
    }
    m
}

fn seg_dist(p: [f32; 2], a: [f32; 2], b: [f32; 2]) -> f32 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    ((a[0] + t * dx - p[0]).powi(2) + (a[1] + t * dy - p[1]).powi(2)).sqrt()
}

fn dist_to_poly(poly: &[[f32; 2]], p: [f32; 2]) -> f32 {
    if point_in_polygon(poly, p) {
        return 0.0;
    }
    (0..poly.len())
        .map(|i| seg_dist(p, poly[i], poly[(i + 1) % poly.len()]))
        .fold(f32::INFINITY, f32::min)
}

#[test]
fn attributes_agree_with_geometry() {
    let mut seen = [0usize; 6];
    for seed in 0..80u64 {
        let scene = Scene::generate(seed, &cfg(32, 32));
        let of = |c: Category| scene.instances.iter().filter(move |i| i.category == c);
        let water = union256(of(Category::Water));
        let road = union256(of(Category::Road));
        let in_water = |p: [f32; 2]| of(Category::Water).any(|w| point_in_polygon(&w.polygon, p));
        let on_road = |p: [f32; 2]| of(Category::Road).any(|w| point_in_polygon(&w.polygon, p));
        let mut roof_colours: Vec<_> = of(Category::Building)
            .map(|b| b.attributes.roof_colour)
            .collect();
        let nb = roof_colours.len();
        roof_colours.sort();
        roof_colours.dedup();
        assert_eq!(
            roof_colours.len(),
            nb,
            "roof colours of a scene are distinct"
        );
        for inst in &scene.instances {
            let a = &inst.attributes;
            let c = inst.centroid();
            assert_eq!(a.quadrant, Quadrant::of_point(c[0], c[1]));
            assert!(inst
                .polygon
                .iter()
                .all(|p| (0.0..=1.0).contains(&p[0]) && (0.0..=1.0).contains(&p[1])));
            match inst.category {
                Category::Person => {
                    if let Some(b) = a.on_roof_of {
                        let b = scene.instance(b).expect("roof building");
                        assert_eq!(b.category, Category::Building);
                        assert!(point_in_polygon(&b.polygon, c));
                        assert!(!a.in_water && !a.on_road);
                        seen[0] += 1;
                    }
                    if a.in_water {
                        assert!(in_water(c));
                        seen[1] += 1;
                    }
                    if a.on_road {
                        assert!(on_road(c) && !in_water(c));
                        seen[2] += 1;
                    }
                    let d = of(Category::Vehicle)
                        .filter(|v| v.attributes.submerged_fraction >= PARTIAL_SUBMERSION_THRESHOLD)
                        .map(|v| dist_to_poly(&v.polygon, c))
                        .fold(f32::INFINITY, f32::min);
                    assert_eq!(
                        a.near_submerged_vehicle,
                        d <= NEAR_VEHICLE_DISTANCE,
                        "seed {seed}"
                    );
                    seen[3] += a.near_submerged_vehicle as usize;
                }
                Category::Vehicle => {
                    let m = raster256(&inst.polygon);
                    let cells = m.iter().filter(|&&v| v == 1).count() as f32;
                    let wet = m
                        .iter()
                        .zip(&water)
                        .filter(|(&v, &w)| v == 1 && w == 1)
                        .count() as f32;
                    let dry_road = m
                        .iter()
                        .zip(&water)
                        .zip(&road)
                        .filter(|((&v, &w), &r)| v == 1 && w == 0 && r == 1)
                        .count() as f32;
                    assert!((a.submerged_fraction - wet / cells).abs() < 1e-6);
                    assert_eq!(a.accessible_by_road, dry_road / cells >= 0.05);
                    if (0.2..0.8).contains(&a.submerged_fraction) {
                        seen[4] += 1;
                    }
                }
                Category::Building => {
                    let m = raster256(&inst.polygon);
                    let cells = m.iter().filter(|&&v| v == 1).count() as f32;
                    let wet = m
                        .iter()
                        .zip(&water)
                        .filter(|(&v, &w)| v == 1 && w == 1)
                        .count() as f32;
                    assert_eq!(a.flooded, wet / cells >= 0.05);
                    assert!(a.roof_colour.is_some());
                    seen[5] += a.flooded as usize;
                }
                Category::Boat | Category::Debris => assert!(a.in_water && in_water(c)),
                Category::Water | Category::Road => {}
            }
        }
    }
    assert!(
        seen.iter().all(|&n| n > 5),
        "every attribute occurs: {seen:?}"
    );
}

#[test]
fn any_resolution_same_layout() {
    for seed in 100..110u64 {
        let scenes: Vec<Scene> = [(64, 48), (128, 128), (257, 193), (32, 32)]
            .iter()
            .map(|&(w, h)| Scene::generate(seed, &cfg(w, h)))
            .collect();
        for s in &scenes[1..] {
            assert_eq!(s.instances, scenes[0].instances);
            assert_eq!(s.context_questions(), scenes[0].context_questions());
            let a: Vec<_> = s
                .insight_requests()
                .into_iter()
                .map(|r| (r.prompt, r.query))
                .collect();
            let b: Vec<_> = scenes[0]
                .insight_requests()
                .into_iter()
                .map(|r| (r.prompt, r.query))
                .collect();
            assert_eq!(a, b);
        }
        for s in &scenes {
            assert_eq!(s.image.dimensions(), (s.width, s.height));
            for r in s.insight_requests() {
                assert_eq!(r.target.len(), (s.width * s.height) as usize);
                assert_eq!(r.ignore.len(), r.target.len());
            }
        }
    }
}

#[test]
fn splits_are_disjoint() {
    let mut seeds: Vec<u64> = Split::ALL
        .iter()
        .flat_map(|&s| (0..1000).map(move |i| scene_seed(s, 42, i)))
        .collect();
    seeds.sort();
    seeds.dedup();
    assert_eq!(seeds.len(), 3000);
    assert_eq!(scene_seed(Split::Val, 7, 3), scene_seed(Split::Val, 7, 3));
    assert_ne!(scene_seed(Split::Val, 7, 3), scene_seed(Split::Val, 8, 3));
    for s in Split::ALL {
        assert_eq!(s.to_string().parse::<Split>().unwrap(), s);
        assert_eq!(serde_json::to_string(&s).unwrap(), format!("\"{s}\""));
    }
    assert!("validation".parse::<Split>().is_err());
}

#[test]
fn scene_and_question_statistics() {
    let n = 200u64;
    let (mut requests, mut nonempty, mut yes, mut presence) = (0usize, 0usize, 0usize, 0usize);
    let mut kinds = [0usize; QuestionKind::COUNT];
    let mut subjects = [0usize; SubjectKind::COUNT];
    let mut water_cover = 0f64;
    for seed in 0..n {
        let scene = Scene::generate(seed, &cfg(32, 32));
        let count = |c: Category| scene.instances.iter().filter(|i| i.category == c).count();
        assert!((1..=2).contains(&count(Category::Road)));
        assert!((1..=2).contains(&count(Category::Water)));
        assert!(count(Category::Building) <= 5);
        assert!(count(Category::Vehicle) <= 5);
        assert!(count(Category::Person) <= 6);
        assert!(count(Category::Boat) <= 2);
        assert!(count(Category::Debris) <= 4);
        let water = union256(
            scene
                .instances
                .iter()
                .filter(|i| i.category == Category::Water),
        );
        water_cover += water.iter().map(|&v| v as f64).sum::<f64>() / (256.0 * 256.0);
        let reqs = scene.insight_requests();
        assert!((1..=6).contains(&reqs.len()));
        for r in &reqs {
            requests += 1;
            nonempty += scene.instances.iter().any(|i| r.query.matches(&scene, i)) as usize;
            subjects[r.query.subject.index()] += 1;
            assert!(!r.prompt.is_empty());
        }
        let qs = scene.context_questions();
        assert!((1..=6).contains(&qs.len()));
        for q in &qs {
            kinds[q.answer.kind.index()] += 1;
            if q.answer.kind == QuestionKind::Presence {
                presence += 1;
                yes += (q.answer.count > 0) as usize;
            }
            assert_eq!(&scene.answer(q.answer.kind, q.answer.query), &q.answer);
        }
    }
    let frac = nonempty as f64 / requests as f64;
    assert!(
        (0.75..=0.95).contains(&frac),
        "non-empty insight targets {frac}"
    );
    let yes_frac = yes as f64 / presence as f64;
    assert!((0.35..=0.65).contains(&yes_frac), "presence yes {yes_frac}");
    let total: usize = kinds.iter().sum();
    assert!(kinds.iter().all(|&k| k * 10 > total), "kinds {kinds:?}");
    assert!(subjects.iter().all(|&k| k > 0), "subjects {subjects:?}");
    let wc = water_cover / n as f64;
    assert!((0.2..=0.5).contains(&wc), "mean water cover {wc}");
}

#[test]
fn query_serde_round_trip() {
    let q = Query {
        subject: SubjectKind::PeopleOnRoofs,
        roof_colour: Some(flood_synth::RoofColour::Grey),
        region: Some(Quadrant::NorthEast),
    };
    let s = serde_json::to_string(&q).unwrap();
    assert_eq!(
        s,
        r#"{"subject":"people-on-roofs","roof_colour":"grey","region":"north-east"}"#
    );
    assert_eq!(serde_json::from_str::<Query>(&s).unwrap(), q);
    for k in SubjectKind::ALL {
        assert_eq!(
            serde_json::to_string(&k).unwrap(),
            format!("\"{}\"", k.name())
        );
        assert_eq!(SubjectKind::from_index(k.index()), Some(k));
    }
    assert_eq!(SubjectKind::from_index(SubjectKind::COUNT), None);
    assert_eq!(Quadrant::of_point(0.49, 0.5), Quadrant::SouthWest);
    assert_eq!(Quadrant::of_point(0.5, 0.1), Quadrant::NorthEast);
}

#[test]
fn more_requests_extend_the_scenes_own() {
    let mut extended = 0;
    for seed in 0..40u64 {
        let scene = Scene::generate(seed, &cfg(128, 128));
        let own = scene.insight_requests();
        assert!(
            (3..=6).contains(&own.len()),
            "seed {seed}: {} requests",
            own.len()
        );
        assert_eq!(
            scene.insight_requests_at_least(2),
            own,
            "seed {seed}: a smaller minimum changes nothing"
        );
        let more = scene.insight_requests_at_least(12);
        assert_eq!(
            &more[..own.len()],
            &own[..],
            "seed {seed}: the scene's own requests come first"
        );
        assert!(more.len() <= 12);
        let mut queries: Vec<_> = more.iter().map(|r| format!("{:?}", r.query)).collect();
        queries.sort();
        queries.dedup();
        assert_eq!(
            queries.len(),
            more.len(),
            "seed {seed}: every query is asked once"
        );
        for r in &more {
            assert_eq!(
                r,
                &scene.insight_request(r.prompt.clone(), r.query),
                "seed {seed}: the masks are the query's"
            );
        }
        extended += (more.len() == 12) as usize;
    }
    assert!(
        extended >= 36,
        "only {extended} of 40 scenes had 12 queries to ask"
    );
}
