//! Dense labels: every query subject at every pixel (and every cell of a coarse grid) at once.
//!
//! A scene yields only a handful of Insight requests and Context questions; these labels give
//! the trainer supervision for all subjects in one pass (auxiliary heads on the encoders), so the
//! encoders learn to resolve small objects in far fewer steps.

use crate::ontology::{Category, Query, RoofColour, SubjectKind};
use crate::scene::{Scene, NO_INSTANCE};

/// Channels of [`Scene::dense_labels`]: every subject, buildings by roof colour, people on roofs
/// by roof colour, then water and road.
pub const DENSE_CHANNELS: usize = SubjectKind::COUNT + 2 * RoofColour::COUNT + 2;

/// The query behind each instance channel (water and road, the last two, have none).
pub fn dense_queries() -> Vec<Query> {
    let mut q: Vec<Query> = SubjectKind::ALL.iter().map(|&s| Query::new(s)).collect();
    for subject in [SubjectKind::Buildings, SubjectKind::PeopleOnRoofs] {
        for &c in &RoofColour::ALL {
            q.push(Query {
                roof_colour: Some(c),
                ..Query::new(subject)
            });
        }
    }
    q
}

impl Scene {
    /// `channels[i]` for each instance: which dense channels it belongs to.
    fn instance_channels(&self) -> Vec<[bool; DENSE_CHANNELS]> {
        let queries = dense_queries();
        self.instances
            .iter()
            .map(|inst| {
                let mut ch = [false; DENSE_CHANNELS];
                for (c, q) in queries.iter().enumerate() {
                    ch[c] = q.matches(self, inst);
                }
                ch[DENSE_CHANNELS - 2] = inst.category == Category::Water;
                ch[DENSE_CHANNELS - 1] = inst.category == Category::Road;
                ch
            })
            .collect()
    }

    /// `[DENSE_CHANNELS, height, width]` row-major 0/1: whether the visible instance at each
    /// pixel belongs to the channel (the same occlusion rule as the request targets).
    pub fn dense_labels(&self) -> Vec<u8> {
        let (w, h) = (self.width as usize, self.height as usize);
        let channels = self.instance_channels();
        let map = self.index_map();
        let mut out = vec![0u8; DENSE_CHANNELS * w * h];
        for (p, &k) in map.iter().enumerate() {
            if k == NO_INSTANCE {
                continue;
            }
            for (c, &on) in channels[k as usize].iter().enumerate() {
                if on {
                    out[c * w * h + p] = 1;
                }
            }
        }
        out
    }

    /// `[DENSE_CHANNELS, grid, grid]` row-major: for instance channels 1.0 where the centroid
    /// of a matching instance falls in the cell; for water and road the visible fraction of the
    /// cell. What a Context token at that cell should know.
    pub fn cell_labels(&self, grid: usize) -> Vec<f32> {
        let grid = grid.max(1);
        let cells = grid * grid;
        let channels = self.instance_channels();
        let mut out = vec![0f32; DENSE_CHANNELS * cells];
        for (inst, ch) in self.instances.iter().zip(&channels) {
            let [x, y] = inst.centroid();
            let cx = ((x * grid as f32) as usize).min(grid - 1);
            let cy = ((y * grid as f32) as usize).min(grid - 1);
            for (c, &on) in ch.iter().enumerate().take(DENSE_CHANNELS - 2) {
                if on {
                    out[c * cells + cy * grid + cx] = 1.0;
                }
            }
        }
        let (w, h) = (self.width as usize, self.height as usize);
        let map = self.index_map();
        let per_cell = (w * h) as f32 / cells as f32;
        for (p, &k) in map.iter().enumerate() {
            if k == NO_INSTANCE {
                continue;
            }
            let cell = (p / w * grid / h) * grid + (p % w) * grid / w;
            for c in [DENSE_CHANNELS - 2, DENSE_CHANNELS - 1] {
                if channels[k as usize][c] {
                    out[c * cells + cell] += 1.0 / per_cell;
                }
            }
        }
        for v in &mut out {
            *v = v.min(1.0);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::SceneConfig;

    #[test]
    fn dense_labels_agree_with_request_targets() {
        let cfg = SceneConfig::new(96, 96);
        for seed in 0..8 {
            let scene = Scene::generate(seed, &cfg);
            let dense = scene.dense_labels();
            let n = 96 * 96;
            assert_eq!(dense.len(), DENSE_CHANNELS * n);
            for r in scene.insight_requests() {
                if r.query.region.is_some() || r.ignore.iter().any(|&v| v != 0) {
                    continue;
                }
                let Some(c) = dense_queries().iter().position(|q| {
                    q.subject == r.query.subject && q.roof_colour == r.query.effective_colour()
                }) else {
                    continue;
                };
                assert_eq!(
                    &dense[c * n..(c + 1) * n],
                    r.target.as_slice(),
                    "seed {seed} {:?}",
                    r.query
                );
            }
            let cells = scene.cell_labels(8);
            assert_eq!(cells.len(), DENSE_CHANNELS * 64);
            assert!(cells.iter().all(|v| (0.0..=1.0).contains(v)));
            let people = SubjectKind::People.index();
            let n_people = scene
                .instances
                .iter()
                .filter(|i| i.category == Category::Person)
                .count();
            let marked = cells[people * 64..(people + 1) * 64]
                .iter()
                .filter(|&&v| v > 0.0)
                .count();
            assert!(marked <= n_people && (n_people == 0) == (marked == 0));
        }
    }
}
