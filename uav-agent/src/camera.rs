//! Where frames come from: flood-synth scenes, or a folder of PNG/JPEG files, in a loop.

use std::path::{Path, PathBuf};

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
            FrameSource::Synthetic { .. } => Vec::new(),
        };
        Ok(Self { source, files, size, next: 0 })
    }

    /// The next frame and its number (from 0).
    pub fn capture(&mut self) -> Result<(u64, RgbImage), Error> {
        let id = self.next;
        self.next += 1;
        let frame = match &self.source {
            FrameSource::Synthetic { split, seed, first } => {
                Scene::generate(scene_seed(*split, *seed, first + id), &SceneConfig { width: self.size, height: self.size }).image
            }
            FrameSource::Folder(_) => {
                let path = &self.files[(id % self.files.len() as u64) as usize];
                let img = image::open(path).map_err(|e| Error::Frame { path: path.clone(), message: e.to_string() })?.to_rgb8();
                image::imageops::resize(&img, self.size, self.size, image::imageops::FilterType::Triangle)
            }
        };
        Ok((id, frame))
    }
}

fn list_images(dir: &Path) -> Result<Vec<PathBuf>, Error> {
    let read = std::fs::read_dir(dir).map_err(|e| Error::Frame { path: dir.to_path_buf(), message: e.to_string() })?;
    let mut files: Vec<PathBuf> = read
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let ext = p.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
            matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg"))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::Frame { path: dir.to_path_buf(), message: "no .png, .jpg or .jpeg files in this folder".into() });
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
