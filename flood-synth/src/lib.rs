//! flood-synth: deterministic synthetic top-down flood scenes for training and scoring a small
//! LISA-style model.
//!
//! A [`Scene`] is generated from a seed at any resolution ([`Scene::generate`]). Its layout (water,
//! roads, buildings, vehicles, debris, boats, people) lives in normalized coordinates and does not
//! depend on the output size; the image is a rasterisation of it, and every object is an
//! [`Instance`] with a polygon and [`Attributes`] computed from the geometry at a fixed internal
//! analysis resolution ([`ANALYSIS_RESOLUTION`]). From the instances the scene writes two kinds of
//! questions:
//!
//! * [`InsightRequest`]s (ReasonSeg style): a prompt and the target mask (union of the matching
//!   instances' masks), plus an `ignore` mask of ambiguous instances;
//! * [`ContextQuestion`]s: a prompt and a structured [`ContextAnswer`] (presence, count, where,
//!   which roof, sector summary) that renders to the sentence an operator reads.
//!
//! [`export_reasonseg`] writes a split in the LISA ReasonSeg layout; [`scene_seed`] gives the
//! disjoint per-split seeds and [`vocabulary`] every word the generator can write.
//!
//! # Determinism
//! Everything is drawn from `ChaCha8Rng` streams derived from the scene seed (layout, photometry,
//! insight requests, context questions are separate streams); no global RNG, no hash-map order.
//! The same seed and configuration give identical bytes on one platform and toolchain
//! (`sin`/`cos` come from the platform's libm, so bit-identity across platforms is not
//! promised). The layout, instances, attributes, prompts and answers depend on the seed only;
//! the output size changes only the pixels.
//!
//! # Coordinates
//! Normalized coordinates are `[x, y]` in `[0, 1]`, `x` to the right, `y` down (north is up).
//! Pixel `(i, j)` of a `w x h` image has its centre at `((i + 0.5) / w, (j + 0.5) / h)`; it belongs
//! to a polygon when its centre is inside (even-odd rule, half-open crossings), see
//! [`rasterize_polygon`]. A non-square output stretches the same normalized layout.

mod analysis;
mod dense;
mod error;
mod export;
mod geometry;
mod layout;
mod ontology;
mod questions;
mod render;
mod scene;
mod split;
mod text;

pub use dense::{dense_queries, DENSE_CHANNELS};
pub use error::Error;
pub use export::{export_reasonseg, ExportSummary, GENERATOR_VERSION};
pub use geometry::{point_in_polygon, rasterize_polygon};
pub use ontology::{
    Category, Quadrant, Query, QuestionKind, RoofColour, SubjectKind, FLOODED_THRESHOLD, MAX_COUNT,
    NEAR_VEHICLE_DISTANCE, PARTIAL_SUBMERSION_THRESHOLD, ROAD_ACCESS_THRESHOLD, SUMMARY_SUBJECTS,
};
pub use questions::{ContextAnswer, ContextQuestion, InsightRequest};
pub use scene::{Attributes, Instance, Scene, SceneConfig, ANALYSIS_RESOLUTION};
pub use split::{scene_seed, Split};
pub use text::{tokenize, vocabulary};

#[cfg(test)]
mod tests;
