//! Scenes: generation entry point, instances, attributes and masks.

use serde::{Deserialize, Serialize};

use crate::error::Error;
use crate::geometry::{centroid, for_each_span};
use crate::layout::{self, Style};
use crate::ontology::{Category, Quadrant, RoofColour};
use crate::render;

/// Side of the square grid (over the normalized frame) on which area-based attributes
/// (submerged fraction, road access, flooding, ambiguity bands) are measured, so that they do
/// not depend on the output resolution.
pub const ANALYSIS_RESOLUTION: u32 = 256;

/// Attributes of an instance, computed from the geometry (see the crate docs and the constants
/// [`PARTIAL_SUBMERSION_THRESHOLD`](crate::PARTIAL_SUBMERSION_THRESHOLD) etc.). Fields that do
/// not apply to a category are `None` / `false` / `0.0`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Attributes {
    /// Buildings: roof colour.
    pub roof_colour: Option<RoofColour>,
    /// Buildings: at least [`FLOODED_THRESHOLD`](crate::FLOODED_THRESHOLD) of the footprint is
    /// inside flood water.
    pub flooded: bool,
    /// People: id of the building whose polygon contains the person's centroid.
    pub on_roof_of: Option<u32>,
    /// People: centroid in flood water and not on a roof. Boats and debris: centroid in water.
    pub in_water: bool,
    /// People: centroid on a road, not in water, not on a roof.
    pub on_road: bool,
    /// People: centroid within [`NEAR_VEHICLE_DISTANCE`](crate::NEAR_VEHICLE_DISTANCE) of a
    /// partially submerged vehicle's polygon.
    pub near_submerged_vehicle: bool,
    /// Vehicles: fraction of the footprint inside flood water.
    pub submerged_fraction: f32,
    /// Vehicles: at least [`ROAD_ACCESS_THRESHOLD`](crate::ROAD_ACCESS_THRESHOLD) of the
    /// footprint lies on road that is not under water.
    pub accessible_by_road: bool,
    /// Quadrant of the centroid.
    pub quadrant: Quadrant,
}

/// One instance of a scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Instance {
    /// Identifier; in generated scenes equal to the index in [`Scene::instances`].
    pub id: u32,
    /// What it is.
    pub category: Category,
    /// Outline in normalized `[0, 1]` coordinates (`x` right, `y` down), a closed ring (the last
    /// point is not repeated). Water and roads are clipped to the frame.
    pub polygon: Vec<[f32; 2]>,
    /// Attributes computed from the geometry.
    pub attributes: Attributes,
}

impl Instance {
    /// Area centroid of the polygon (normalized coordinates).
    pub fn centroid(&self) -> [f32; 2] {
        centroid(&self.polygon)
    }
}

/// Output size of a scene. The layout does not depend on it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct SceneConfig {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            width: 128,
            height: 128,
        }
    }
}

impl SceneConfig {
    /// Smallest supported side in pixels.
    pub const MIN_SIDE: u32 = 32;
    /// Largest supported side in pixels.
    pub const MAX_SIDE: u32 = 4096;

    /// A configuration of the given size (not validated).
    pub fn new(width: u32, height: u32) -> SceneConfig {
        SceneConfig { width, height }
    }

    /// Checks that both sides are within `MIN_SIDE..=MAX_SIDE`.
    pub fn validate(&self) -> Result<(), Error> {
        let ok = |s: u32| (Self::MIN_SIDE..=Self::MAX_SIDE).contains(&s);
        if ok(self.width) && ok(self.height) {
            Ok(())
        } else {
            Err(Error::InvalidSize {
                width: self.width,
                height: self.height,
                min: Self::MIN_SIDE,
                max: Self::MAX_SIDE,
            })
        }
    }

    fn clamped(&self) -> (u32, u32) {
        (
            self.width.clamp(Self::MIN_SIDE, Self::MAX_SIDE),
            self.height.clamp(Self::MIN_SIDE, Self::MAX_SIDE),
        )
    }
}

/// A generated flood scene: the image and its instances. Draw order equals the order of
/// `instances` (roads, water, buildings, vehicles, debris, boats, people): later instances
/// occlude earlier ones.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// The seed it was generated from (also seeds its questions).
    pub seed: u64,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// The rendered image.
    pub image: image::RgbImage,
    /// The instances, in draw order.
    pub instances: Vec<Instance>,
}

/// Value of [`Scene::instance_id_map`] for pixels that no instance covers.
pub(crate) const NO_INSTANCE: u32 = u32::MAX;

impl Scene {
    /// Generates the scene of `seed` at the configured size. Deterministic: the same seed and
    /// configuration give identical bytes; the layout, instances, attributes and questions depend
    /// on the seed only. Sides outside `SceneConfig::MIN_SIDE..=MAX_SIDE` are clamped into
    /// range (use [`Scene::try_generate`] to get an error instead).
    pub fn generate(seed: u64, config: &SceneConfig) -> Scene {
        let (width, height) = config.clamped();
        let (protos, world) = layout::generate(seed);
        let mut instances: Vec<Instance> = protos
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let roof = match p.style {
                    Style::Building { colour, .. } => Some(colour),
                    _ => None,
                };
                let c = centroid(&p.polygon);
                Instance {
                    id: i as u32,
                    category: p.category,
                    polygon: p.polygon.clone(),
                    attributes: Attributes {
                        roof_colour: roof,
                        flooded: false,
                        on_roof_of: None,
                        in_water: false,
                        on_road: false,
                        near_submerged_vehicle: false,
                        submerged_fraction: 0.0,
                        accessible_by_road: false,
                        quadrant: Quadrant::of_point(c[0], c[1]),
                    },
                }
            })
            .collect();
        // The layout's world holds the same water, roads, buildings (in the same slots) and
        // vehicles as `Analysis::new(&instances)` would rebuild, so its measurements are the same.
        for inst in instances.iter_mut() {
            let m = world.metrics(inst.category, &inst.polygon);
            inst.attributes = m.attributes(inst.category, inst.attributes.roof_colour);
        }
        let labels = index_map(&instances, width, height);
        let image = render::render(seed, &protos, &labels, width, height);
        Scene {
            seed,
            width,
            height,
            image,
            instances,
        }
    }

    /// Like [`Scene::generate`], but rejects an out-of-range size.
    pub fn try_generate(seed: u64, config: &SceneConfig) -> Result<Scene, Error> {
        config.validate()?;
        Ok(Scene::generate(seed, config))
    }

    /// The instance with identifier `id`.
    pub fn instance(&self, id: u32) -> Option<&Instance> {
        self.instances
            .get(id as usize)
            .filter(|i| i.id == id)
            .or_else(|| self.instances.iter().find(|i| i.id == id))
    }

    /// Per pixel (`width * height`, row-major) the id of the visible instance (the last one in
    /// draw order whose polygon covers the pixel centre), `u32::MAX` where none.
    pub fn instance_id_map(&self) -> Vec<u32> {
        index_map(&self.instances, self.width, self.height)
            .into_iter()
            .map(|k| {
                if k == NO_INSTANCE {
                    k
                } else {
                    self.instances[k as usize].id
                }
            })
            .collect()
    }

    /// Mask (`width * height`, row-major, 0/1) of instance `id` at the scene's resolution: the
    /// rasterisation of its polygon (pixel-centre test) minus the pixels of instances drawn
    /// after it. Masks of different instances never overlap. `None` for an unknown id.
    pub fn instance_mask(&self, id: u32) -> Option<Vec<u8>> {
        let idx = self.instances.iter().position(|i| i.id == id)? as u32;
        let labels = index_map(&self.instances, self.width, self.height);
        Some(labels.into_iter().map(|k| (k == idx) as u8).collect())
    }

    pub(crate) fn index_map(&self) -> Vec<u32> {
        index_map(&self.instances, self.width, self.height)
    }
}

/// Per pixel the index (into `instances`) of the last instance covering its centre.
pub(crate) fn index_map(instances: &[Instance], width: u32, height: u32) -> Vec<u32> {
    let (w, h) = (width as usize, height as usize);
    let mut map = vec![NO_INSTANCE; w * h];
    for (k, inst) in instances.iter().enumerate() {
        for_each_span(&inst.polygon, w, h, |j, a, b| {
            map[j * w + a..j * w + b].fill(k as u32)
        });
    }
    map
}
