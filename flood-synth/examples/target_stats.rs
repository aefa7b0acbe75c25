//! Per subject: how many requests, how often empty, and how large the targets are (128 px).
use std::collections::BTreeMap;

use flood_synth::{scene_seed, Scene, SceneConfig, Split};

fn main() {
    let mut stats: BTreeMap<String, (usize, usize, f64)> = BTreeMap::new();
    for i in 0..300 {
        let s = Scene::generate(
            scene_seed(Split::Val, 0, i),
            &SceneConfig {
                width: 128,
                height: 128,
            },
        );
        for r in s.insight_requests() {
            let px = r.target.iter().filter(|&&v| v != 0).count();
            let e = stats.entry(format!("{:?}", r.query.subject)).or_default();
            e.0 += 1;
            e.1 += (px == 0) as usize;
            e.2 += px as f64;
        }
    }
    for (k, (n, empty, px)) in stats {
        println!(
            "{k:24} n={n:4} empty={:.2} mean_px(nonempty)={:.0}",
            empty as f64 / n as f64,
            px / (n - empty).max(1) as f64
        );
    }
}
