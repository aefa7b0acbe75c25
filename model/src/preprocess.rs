//! Frames to normalised input tensors for the two encoders (in memory; no file I/O here).

use candle_core::{Device, Tensor};
use image::{imageops::FilterType, RgbImage};

/// SAM's pixel mean and std on the 0..255 scale.
const SAM_MEAN: [f32; 3] = [123.675, 116.28, 103.53];
const SAM_STD: [f32; 3] = [58.395, 57.12, 57.375];
/// CLIP's pixel mean and std on the 0..1 scale.
const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
const CLIP_STD: [f32; 3] = [0.268_629_5, 0.261_302_6, 0.275_777_1];

fn to_tensor(
    img: &RgbImage,
    size: usize,
    mean: [f32; 3],
    std: [f32; 3],
    scale: f32,
    device: &Device,
) -> candle_core::Result<Tensor> {
    let resized;
    let img = if img.width() as usize == size && img.height() as usize == size {
        img
    } else {
        resized = image::imageops::resize(img, size as u32, size as u32, FilterType::Triangle);
        &resized
    };
    let plane = size * size;
    let mut data = vec![0f32; 3 * plane];
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            data[c * plane + i] = (p.0[c] as f32 * scale - mean[c]) / std[c];
        }
    }
    Tensor::from_vec(data, (1, 3, size, size), device)
}

/// `[1, 3, size, size]` input of the Insight encoder (resized to a square, SAM-normalised).
pub fn sam_pixels(img: &RgbImage, size: usize, device: &Device) -> candle_core::Result<Tensor> {
    to_tensor(img, size, SAM_MEAN, SAM_STD, 1.0, device)
}

/// `[1, 3, size, size]` low-resolution view for the Context encoder (CLIP-normalised).
pub fn clip_pixels(img: &RgbImage, size: usize, device: &Device) -> candle_core::Result<Tensor> {
    to_tensor(img, size, CLIP_MEAN, CLIP_STD, 1.0 / 255.0, device)
}
