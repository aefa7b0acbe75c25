//! Rendering of a layout into an RGB image: textured land and water, asphalt, roofs with dark
//! edges, cars, boats, debris, people, building shadows and a global photometric jitter. Every
//! object colours exactly the pixels of its mask.

use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::geometry::{for_each_span, point_in_polygon, Pt};
use crate::layout::{Proto, Style};
use crate::ontology::RoofColour;
use crate::scene::NO_INSTANCE;
use crate::split::stream_seed;

const PHOTO_STREAM: u64 = 0x0050_484f_544f;

fn roof_rgb(c: RoofColour) -> [f32; 3] {
    match c {
        RoofColour::Grey => [150.0, 150.0, 153.0],
        RoofColour::Red => [176.0, 44.0, 36.0],
        RoofColour::Blue => [44.0, 86.0, 178.0],
        RoofColour::Green => [52.0, 140.0, 62.0],
        RoofColour::White => [240.0, 240.0, 234.0],
    }
}

#[inline]
fn hash(x: i32, y: i32, s: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ s.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^= h >> 15;
    h
}

#[inline]
fn unit(h: u32) -> f32 {
    (h >> 8) as f32 / 16_777_216.0
}

/// Smooth value noise in `[0, 1]` at `freq` cells per unit.
fn value_noise(u: f32, v: f32, freq: f32, s: u32) -> f32 {
    let (x, y) = (u * freq, v * freq);
    let (ix, iy) = (x.floor(), y.floor());
    let (fx, fy) = (x - ix, y - iy);
    let (ix, iy) = (ix as i32, iy as i32);
    let sx = fx * fx * (3.0 - 2.0 * fx);
    let sy = fy * fy * (3.0 - 2.0 * fy);
    let a = unit(hash(ix, iy, s));
    let b = unit(hash(ix + 1, iy, s));
    let c = unit(hash(ix, iy + 1, s));
    let d = unit(hash(ix + 1, iy + 1, s));
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

fn scale(a: [f32; 3], k: f32) -> [f32; 3] {
    [a[0] * k, a[1] * k, a[2] * k]
}

fn rgb(c: [u8; 3]) -> [f32; 3] {
    [c[0] as f32, c[1] as f32, c[2] as f32]
}

struct Palette {
    noise_seed: u32,
    grass: [f32; 3],
    soil: [f32; 3],
    water: [f32; 3],
    asphalt: [f32; 3],
    ripple_dir: [f32; 2],
    ripple_freq: f32,
    brightness: f32,
    contrast: f32,
    gain: [f32; 3],
    grain: f32,
}

impl Palette {
    fn new(seed: u64) -> Palette {
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, PHOTO_STREAM));
        let mut u = |a: f32, b: f32| a + (b - a) * rng.random::<f32>();
        let grass = [u(58.0, 92.0), u(96.0, 128.0), u(40.0, 62.0)];
        let soil = [u(92.0, 110.0), u(80.0, 94.0), u(48.0, 60.0)];
        let muddy = [u(140.0, 158.0), u(114.0, 128.0), u(72.0, 86.0)];
        let bluish = [u(52.0, 68.0), u(88.0, 104.0), u(124.0, 146.0)];
        let t = if u(0.0, 1.0) < 0.5 {
            u(0.0, 0.3)
        } else {
            u(0.7, 1.0)
        };
        let water = mix(muddy, bluish, t);
        let asphalt = [u(70.0, 86.0); 3];
        let a = u(0.0, std::f32::consts::TAU);
        Palette {
            noise_seed: (seed ^ (seed >> 32)) as u32,
            grass,
            soil,
            water,
            asphalt,
            ripple_dir: [a.cos(), a.sin()],
            ripple_freq: u(22.0, 38.0),
            brightness: u(0.86, 1.14),
            contrast: u(0.86, 1.14),
            gain: [u(0.95, 1.05), u(0.95, 1.05), u(0.95, 1.05)],
            grain: u(2.0, 6.0),
        }
    }

    fn land(&self, u: f32, v: f32) -> [f32; 3] {
        let s = self.noise_seed;
        let fine = value_noise(u, v, 23.0, s ^ 0xa3);
        let n = 0.65 * value_noise(u, v, 4.5, s) + 0.35 * fine;
        let t = ((n - 0.42) / 0.3).clamp(0.0, 1.0);
        let base = mix(self.grass, self.soil, t * t * (3.0 - 2.0 * t));
        scale(base, 0.92 + 0.16 * fine)
    }

    fn water(&self, u: f32, v: f32) -> [f32; 3] {
        let s = self.noise_seed ^ 0x3c3c;
        let w = value_noise(u, v, 6.0, s);
        let phase = self.ripple_freq * (u * self.ripple_dir[0] + v * self.ripple_dir[1]);
        let ripple = (std::f32::consts::TAU * phase + 5.0 * w).sin();
        scale(self.water, 0.94 + 0.1 * w + 0.07 * ripple)
    }

    fn asphalt(&self, u: f32, v: f32) -> [f32; 3] {
        scale(
            self.asphalt,
            0.92 + 0.16 * value_noise(u, v, 40.0, self.noise_seed ^ 0x99),
        )
    }
}

fn raster_union<'a>(polys: impl Iterator<Item = &'a [Pt]>, w: usize, h: usize) -> Vec<bool> {
    let mut m = vec![false; w * h];
    for p in polys {
        for_each_span(p, w, h, |j, a, b| m[j * w + a..j * w + b].fill(true));
    }
    m
}

/// Renders `protos` given the label map (index of the visible proto per pixel).
pub(crate) fn render(
    seed: u64,
    protos: &[Proto],
    labels: &[u32],
    width: u32,
    height: u32,
) -> RgbImage {
    let (w, h) = (width as usize, height as usize);
    let pal = Palette::new(seed);
    let water_raw = raster_union(
        protos
            .iter()
            .filter(|p| matches!(p.style, Style::Water))
            .map(|p| p.polygon.as_slice()),
        w,
        h,
    );
    let road_raw = raster_union(
        protos
            .iter()
            .filter(|p| matches!(p.style, Style::Road))
            .map(|p| p.polygon.as_slice()),
        w,
        h,
    );
    let shadows: Vec<Vec<Pt>> = protos
        .iter()
        .filter_map(|p| match &p.style {
            Style::Building { .. } => Some(
                p.polygon
                    .iter()
                    .map(|q| [q[0] + 0.014, q[1] + 0.018])
                    .collect(),
            ),
            Style::Boat { .. } | Style::Vehicle { .. } => Some(
                p.polygon
                    .iter()
                    .map(|q| [q[0] + 0.005, q[1] + 0.006])
                    .collect(),
            ),
            _ => None,
        })
        .collect();
    let shadow = raster_union(shadows.iter().map(|p| p.as_slice()), w, h);
    let swimmers: Vec<(Pt, f32)> = protos
        .iter()
        .filter_map(|p| match p.style {
            Style::Person { centre, radius, .. }
                if water_raw_at(&water_raw, centre, w, h)
                    && !protos.iter().any(|b| {
                        matches!(b.style, Style::Building { .. })
                            && point_in_polygon(&b.polygon, centre)
                    }) =>
            {
                Some((centre, radius))
            }
            _ => None,
        })
        .collect();

    let mut img = RgbImage::new(width, height);
    let (wf, hf) = (w as f32, h as f32);
    for (j, row) in img.rows_mut().enumerate() {
        let v = (j as f32 + 0.5) / hf;
        for (i, px) in row.enumerate() {
            let u = (i as f32 + 0.5) / wf;
            let k = j * w + i;
            let label = labels[k];
            let style = if label == NO_INSTANCE {
                None
            } else {
                protos.get(label as usize).map(|p| &p.style)
            };
            let p = [u, v];
            let mut col = match style {
                None => pal.land(u, v),
                Some(Style::Road) => pal.asphalt(u, v),
                Some(Style::Water) => {
                    let mut c = pal.water(u, v);
                    if road_raw[k] {
                        c = mix(c, pal.asphalt, 0.14);
                    }
                    for &(centre, r) in &swimmers {
                        let d = ((u - centre[0]).powi(2) + (v - centre[1]).powi(2)).sqrt();
                        if d < 1.7 * r {
                            c = scale(c, 1.18);
                        }
                    }
                    c
                }
                Some(Style::Building { colour, frame }) => {
                    let base = roof_rgb(*colour);
                    let n = 0.96 + 0.08 * value_noise(u, v, 70.0, pal.noise_seed ^ 0x1234);
                    if frame.edge_distance(p) < 0.012 {
                        scale(base, 0.6 * n)
                    } else {
                        let l = frame.to_local(p);
                        let ridge = if frame.half[0] >= frame.half[1] {
                            l[1]
                        } else {
                            l[0]
                        };
                        scale(base, if ridge >= 0.0 { 1.04 * n } else { 0.9 * n })
                    }
                }
                Some(Style::Vehicle { rgb: c, frame }) => {
                    let l = frame.to_local(p);
                    let [a, b] = frame.half;
                    let mut c = if l[0] > 0.15 * a && l[0] < 0.5 * a && l[1].abs() < 0.8 * b {
                        [38.0, 46.0, 56.0]
                    } else if frame.edge_distance(p) < 0.005 {
                        scale(rgb(*c), 0.7)
                    } else {
                        rgb(*c)
                    };
                    if water_raw[k] {
                        c = mix(c, pal.water(u, v), 0.6);
                    }
                    c
                }
                Some(Style::Debris { rgb: c }) => scale(
                    rgb(*c),
                    0.8 + 0.4 * value_noise(u, v, 90.0, pal.noise_seed ^ 0x4242),
                ),
                Some(Style::Boat {
                    rgb: c,
                    deck,
                    frame,
                }) => {
                    let l = frame.to_local(p);
                    let [a, b] = frame.half;
                    if l[1].abs() < 0.45 * b && l[0] > -0.7 * a && l[0] < 0.4 * a {
                        rgb(*deck)
                    } else {
                        rgb(*c)
                    }
                }
                Some(Style::Person {
                    cloth,
                    skin,
                    centre,
                    radius,
                }) => {
                    let d = ((u - centre[0]).powi(2) + (v - centre[1]).powi(2)).sqrt();
                    if d < 0.45 * radius {
                        rgb(*skin)
                    } else {
                        rgb(*cloth)
                    }
                }
            };
            if shadow[k] && matches!(style, None | Some(Style::Road) | Some(Style::Water)) {
                col = scale(col, 0.66);
            }
            let grain =
                (unit(hash(i as i32, j as i32, pal.noise_seed ^ 0xfeed)) - 0.5) * 2.0 * pal.grain;
            for ((out, c), gain) in px.0.iter_mut().zip(col).zip(pal.gain) {
                let x = ((c - 128.0) * pal.contrast + 128.0) * pal.brightness * gain + grain;
                *out = (x.clamp(0.0, 255.0) + 0.5) as u8;
            }
        }
    }
    img
}

fn water_raw_at(water: &[bool], p: Pt, w: usize, h: usize) -> bool {
    let i = ((p[0] * w as f32) as usize).min(w - 1);
    let j = ((p[1] * h as f32) as usize).min(h - 1);
    water[j * w + i]
}
