//! Count questions: how often does the true count exceed the number of distinct 16 px cells
//! holding a matching centroid (what binary cell labels can express)?
use flood_synth::{scene_seed, QuestionKind, Scene, SceneConfig, Split};

fn main() {
    let (mut n, mut over, mut by_count) = (0usize, 0usize, [0usize; 9]);
    let mut over_by = [0usize; 9];
    for i in 0..300 {
        let s = Scene::generate(
            scene_seed(Split::Val, 0, i),
            &SceneConfig {
                width: 128,
                height: 128,
            },
        );
        for q in s.context_questions() {
            if q.answer.kind != QuestionKind::Count {
                continue;
            }
            let mut cells = std::collections::BTreeSet::new();
            let mut c = 0;
            for inst in &s.instances {
                if q.answer.query.matches(&s, inst) {
                    c += 1;
                    let [x, y] = inst.centroid();
                    cells.insert((((x * 8.0) as usize).min(7), ((y * 8.0) as usize).min(7)));
                }
            }
            let c = c.min(8);
            n += 1;
            by_count[c] += 1;
            if cells.len().min(8) < c {
                over += 1;
                over_by[c] += 1;
            }
        }
    }
    println!(
        "count questions {n}, true count > occupied cells in {over} ({:.1}%)",
        100.0 * over as f64 / n as f64
    );
    println!(
        "by true count: {:?}\ncollided:      {:?}",
        by_count, over_by
    );
}
