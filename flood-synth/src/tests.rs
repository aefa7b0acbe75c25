//! Internal consistency tests: attributes versus re-analysis, and the strict / exact / lenient
//! predicate ordering behind ignore masks.

use crate::analysis::{Analysis, Mode};
use crate::{Quadrant, Query, RoofColour, Scene, SceneConfig, SubjectKind};

fn all_queries() -> Vec<Query> {
    let mut out = Vec::new();
    for subject in SubjectKind::ALL {
        let colours: Vec<Option<RoofColour>> = if subject.takes_roof_colour() {
            std::iter::once(None)
                .chain(RoofColour::ALL.map(Some))
                .collect()
        } else {
            vec![None]
        };
        for roof_colour in colours {
            for region in std::iter::once(None).chain(Quadrant::ALL.map(Some)) {
                out.push(Query {
                    subject,
                    roof_colour,
                    region,
                });
            }
        }
    }
    out
}

#[test]
fn attributes_equal_reanalysis() {
    for seed in 0..60 {
        let scene = Scene::generate(seed, &SceneConfig::new(32, 32));
        let analysis = Analysis::new(&scene.instances);
        for (inst, m) in scene.instances.iter().zip(&analysis.metrics) {
            assert_eq!(
                m.attributes(inst.category, inst.attributes.roof_colour),
                inst.attributes,
                "seed {seed} instance {}",
                inst.id
            );
        }
    }
}

#[test]
fn predicate_modes_are_ordered_and_exact_matches_query() {
    let queries = all_queries();
    let mut ambiguous = 0;
    for seed in 0..60 {
        let scene = Scene::generate(seed, &SceneConfig::new(32, 32));
        let analysis = Analysis::new(&scene.instances);
        for q in &queries {
            for (k, inst) in scene.instances.iter().enumerate() {
                let s = analysis.eval(&scene.instances, q, k, Mode::Strict);
                let e = analysis.eval(&scene.instances, q, k, Mode::Exact);
                let l = analysis.eval(&scene.instances, q, k, Mode::Lenient);
                assert_eq!(e, q.matches(&scene, inst), "seed {seed} {q:?} #{k}");
                assert!(!s || e, "strict without exact: seed {seed} {q:?} #{k}");
                assert!(!e || l, "exact without lenient: seed {seed} {q:?} #{k}");
                ambiguous += (s != l) as usize;
            }
        }
    }
    assert!(ambiguous > 0, "no ambiguous instance at all in 60 scenes");
}
