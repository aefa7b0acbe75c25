//! Where frames come from: flood-synth scenes, or a folder of PNG/JPEG files, in a loop.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use avery_model::{AveryModel, ContextFeatures};
use avery_protocol::InsightPacket;

use flood_synth::{scene_seed, Scene, SceneConfig, Split};
use image::RgbImage;

use crate::Error;

/// A frame source.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameSource {
    /// Scene `i` of a flood-synth split for frame `i` (seeded, so runs repeat).
    Synthetic {
        /// Split the scenes come from.
        split: Split,
        /// Base seed of the split.
        seed: u64,
        /// Scene index of the first frame (so drones of one fleet see different scenes).
        first: u64,
    },
    /// PNG/JPEG files of a folder, in name order, looped.
    Folder(PathBuf),
    /// A pool of frames rendered once, whose edge results are computed once and shared by the
    /// drones of one process (a fleet benchmark: 100 drones fit on 2 cores while each still runs
    /// its controller, packets, link and mesh for real).
    Pool(Arc<EdgePool>),
}

/// Frames rendered once and their edge results (Context features, each tier's Insight packet
/// with its latent entropy-coded), each computed on first use and then reused by every drone
/// that shares the pool.
pub struct EdgePool {
    frames: Vec<RgbImage>,
    context: Mutex<HashMap<usize, ContextFeatures>>,
    insight: Mutex<HashMap<(usize, String), InsightPacket>>,
}

impl std::fmt::Debug for EdgePool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EdgePool")
            .field("frames", &self.frames.len())
            .finish_non_exhaustive()
    }
}

/// Pools are equal only to themselves.
impl PartialEq for EdgePool {
    fn eq(&self, other: &Self) -> bool {
        std::ptr::eq(self, other)
    }
}

impl EdgePool {
    /// `n` (at least 1) flood-synth scenes of `split` from `seed`, `size`×`size`.
    pub fn synthetic(split: Split, seed: u64, n: usize, size: u32) -> Self {
        let config = SceneConfig {
            width: size,
            height: size,
        };
        Self {
            frames: (0..n.max(1) as u64)
                .map(|i| Scene::generate(scene_seed(split, seed, i), &config).image)
                .collect(),
            context: Mutex::default(),
            insight: Mutex::default(),
        }
    }

    /// Frames in the pool.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether the pool has no frame (never: it has at least one).
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    fn slot(&self, frame_id: u64) -> usize {
        (frame_id % self.frames.len() as u64) as usize
    }

    /// The Context features of frame `frame_id`, computed once.
    pub fn context_features(
        &self,
        model: &AveryModel,
        frame_id: u64,
    ) -> avery_model::Result<ContextFeatures> {
        let slot = self.slot(frame_id);
        cached(&self.context, slot, || {
            model.context_features(&self.frames[slot])
        })
    }

    /// Tier `tier`'s Insight packet of frame `frame_id` as the edge makes it (the latent
    /// entropy-coded, the features pooled for the tier; no drone, frame id, intent or times yet), computed
    /// once: coding it again for every drone was a quarter of the drones' CPU in a 100-drone
    /// bench.
    pub fn insight_packet(
        &self,
        model: &AveryModel,
        frame_id: u64,
        tier: &str,
    ) -> Result<InsightPacket, avery_packets::Error> {
        let slot = self.slot(frame_id);
        cached(&self.insight, (slot, tier.to_string()), || {
            let frame = &self.frames[slot];
            let features = model.context_features(frame)?;
            let latent = model.insight_head(frame, tier)?;
            avery_packets::insight_packet(model, "", 0, 0, "", "", tier, &latent, &features, 0.0)
        })
    }
}

/// `map[key]`, computed by `compute` the first time (outside the lock: drones sharing a pool
/// never wait on each other's model calls; two that race compute the same value).
fn cached<K: std::hash::Hash + Eq, V: Clone, E>(
    map: &Mutex<HashMap<K, V>>,
    key: K,
    compute: impl FnOnce() -> Result<V, E>,
) -> Result<V, E> {
    if let Some(v) = map.lock().expect("pool lock").get(&key) {
        return Ok(v.clone());
    }
    let v = compute()?;
    map.lock().expect("pool lock").insert(key, v.clone());
    Ok(v)
}

/// Produces frames at the model's input size.
pub struct Camera {
    source: FrameSource,
    files: Vec<PathBuf>,
    size: u32,
    next: u64,
}

impl Camera {
    /// A camera over `source` producing `size`×`size` frames.
    pub fn new(source: FrameSource, size: u32) -> Result<Self, Error> {
        let files = match &source {
            FrameSource::Folder(dir) => list_images(dir)?,
            FrameSource::Synthetic { .. } | FrameSource::Pool(_) => Vec::new(),
        };
        Ok(Self {
            source,
            files,
            size,
            next: 0,
        })
    }

    /// The next frame and its number (from 0).
    pub fn capture(&mut self) -> Result<(u64, RgbImage), Error> {
        let id = self.next;
        self.next += 1;
        let frame = match &self.source {
            FrameSource::Synthetic { split, seed, first } => {
                Scene::generate(
                    scene_seed(*split, *seed, first + id),
                    &SceneConfig {
                        width: self.size,
                        height: self.size,
                    },
                )
                .image
            }
            FrameSource::Pool(pool) => pool.frames[pool.slot(id)].clone(),
            FrameSource::Folder(_) => {
                let path = &self.files[(id % self.files.len() as u64) as usize];
                let img = image::open(path)
                    .map_err(|e| Error::Frame {
                        path: path.clone(),
                        message: e.to_string(),
                    })?
                    .to_rgb8();
                image::imageops::resize(
                    &img,
                    self.size,
                    self.size,
                    image::imageops::FilterType::Triangle,
                )
            }
        };
        Ok((id, frame))
    }
}

fn list_images(dir: &Path) -> Result<Vec<PathBuf>, Error> {
    let read = std::fs::read_dir(dir).map_err(|e| Error::Frame {
        path: dir.to_path_buf(),
        message: e.to_string(),
    })?;
    let mut files: Vec<PathBuf> = read
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let ext = p
                .extension()
                .and_then(|e| e.to_str())
                .map(str::to_ascii_lowercase);
            matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg"))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::Frame {
            path: dir.to_path_buf(),
            message: "no .png, .jpg or .jpeg files in this folder".into(),
        });
    }
    Ok(files)
}

/// A JPEG of `frame` at `px`×`px` that fits in `limit` bytes (quality lowered until it does).
pub fn preview_jpeg(frame: &RgbImage, px: u32, limit: usize) -> Option<Vec<u8>> {
    let small = image::imageops::resize(frame, px, px, image::imageops::FilterType::Triangle);
    for quality in [70u8, 50, 35, 20] {
        let mut out = Vec::new();
        let encoder = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality);
        if small.write_with_encoder(encoder).is_ok() && out.len() <= limit {
            return Some(out);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_is_read_in_name_order_looped_and_resized() {
        let dir = tempfile::tempdir().unwrap();
        for (name, shade) in [("b.png", 200u8), ("a.jpg", 10)] {
            image::RgbImage::from_pixel(40, 30, image::Rgb([shade; 3]))
                .save(dir.path().join(name))
                .unwrap();
        }
        std::fs::write(dir.path().join("notes.txt"), "not a frame").unwrap();
        let mut cam = Camera::new(FrameSource::Folder(dir.path().to_path_buf()), 16).unwrap();
        let shades: Vec<(u64, u8)> = (0..3)
            .map(|_| {
                cam.capture()
                    .map(|(i, f)| (i, f.get_pixel(8, 8).0[0]))
                    .unwrap()
            })
            .collect();
        assert_eq!(
            shades.iter().map(|s| s.0).collect::<Vec<_>>(),
            vec![0, 1, 2]
        );
        assert!(
            shades[0].1 < 50 && shades[1].1 > 150 && shades[2].1 < 50,
            "{shades:?}"
        );
        assert_eq!(cam.capture().unwrap().1.dimensions(), (16, 16));
    }

    #[test]
    fn an_empty_or_missing_folder_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let e = Camera::new(FrameSource::Folder(dir.path().to_path_buf()), 16)
            .err()
            .unwrap();
        assert!(e.to_string().contains("no .png"), "{e}");
        assert!(Camera::new(FrameSource::Folder(dir.path().join("nope")), 16).is_err());
    }

    #[test]
    fn previews_fit_the_limit() {
        let frame = Scene::generate(
            1,
            &SceneConfig {
                width: 128,
                height: 128,
            },
        )
        .image;
        let p = preview_jpeg(&frame, 64, 8 << 10).unwrap();
        assert!(p.len() <= 8 << 10 && image::load_from_memory(&p).unwrap().width() == 64);
        assert!(preview_jpeg(&frame, 64, 10).is_none());
    }
}

#[cfg(test)]
mod pool_tests {
    use super::*;

    #[test]
    fn a_pool_cycles_its_frames_and_computes_each_edge_result_once() {
        let model = AveryModel::new(
            &avery_model::ModelConfig::avery_tiny(),
            avery_model::weights::SeededVarMap::new(0).builder(&candle_core::Device::Cpu),
        )
        .unwrap();
        let size = model.config().image.img_size as u32;
        let pool = Arc::new(EdgePool::synthetic(Split::Val, 0, 2, size));
        assert_eq!(pool.len(), 2);
        let mut camera = Camera::new(FrameSource::Pool(pool.clone()), size).unwrap();
        let frames: Vec<RgbImage> = (0..4).map(|_| camera.capture().unwrap().1).collect();
        assert_eq!(frames[0], frames[2]);
        assert_ne!(frames[0], frames[1]);
        let direct = model.context_features(&frames[1]).unwrap();
        let pooled = pool.context_features(&model, 3).unwrap();
        let again = pool.context_features(&model, 1).unwrap();
        let bits = |f: &ContextFeatures| f.tokens.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(
            bits(&pooled),
            bits(&direct),
            "frame 3 is the pool's frame 1"
        );
        assert_eq!(bits(&again), bits(&direct));
        assert_eq!(pool.context.lock().unwrap().len(), 1, "computed once");
        let tier = &model.config().tiers[0].name;
        let direct = avery_packets::insight_packet(
            &model,
            "",
            0,
            0,
            "",
            "",
            tier,
            &model.insight_head(&frames[0], tier).unwrap(),
            &model.context_features(&frames[0]).unwrap(),
            0.0,
        )
        .unwrap();
        assert_eq!(pool.insight_packet(&model, 2, tier).unwrap(), direct);
        assert_eq!(pool.insight_packet(&model, 0, tier).unwrap(), direct);
        assert_eq!(pool.insight.lock().unwrap().len(), 1, "coded once");
    }
}
