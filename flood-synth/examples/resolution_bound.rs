//! How much a mask predicted at a coarser grid can score at all: each val Insight target is
//! average-pooled to `S / f` per side, resized back bilinearly (as the mask decoder's logits
//! are) and thresholded at one half, then scored against the full-resolution target as the
//! evaluation scores masks (ignore pixels skipped, an empty prediction of an empty target
//! perfect). The decoder of avery-tiny draws at a quarter of the 16 px token grid's... at 64 px
//! for 128 px frames (`f = 2`); this says what that resolution alone costs each subject.
//!
//! `cargo run --release -p flood-synth --example resolution_bound -- [SCENES] [FACTOR...]`
use flood_synth::{scene_seed, Scene, SceneConfig, Split, SubjectKind};

/// `src: [n, n]` to `[m, m]`, bilinear with half-pixel centres (align_corners = false).
fn resize(src: &[f32], n: usize, m: usize) -> Vec<f32> {
    let scale = n as f32 / m as f32;
    let coord = |o: usize| {
        let x = ((o as f32 + 0.5) * scale - 0.5).max(0.0);
        let i = (x.floor() as usize).min(n - 1);
        (i, (i + 1).min(n - 1), x - i as f32)
    };
    let mut out = vec![0f32; m * m];
    for y in 0..m {
        let (y0, y1, fy) = coord(y);
        for x in 0..m {
            let (x0, x1, fx) = coord(x);
            let top = src[y0 * n + x0] * (1.0 - fx) + src[y0 * n + x1] * fx;
            let bottom = src[y1 * n + x0] * (1.0 - fx) + src[y1 * n + x1] * fx;
            out[y * m + x] = top * (1.0 - fy) + bottom * fy;
        }
    }
    out
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let scenes: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(300);
    let factors: Vec<usize> = args.iter().skip(2).filter_map(|s| s.parse().ok()).collect();
    let factors = if factors.is_empty() {
        vec![2, 4]
    } else {
        factors
    };
    let s = 128usize;
    for f in factors {
        let n = s / f;
        // Per subject: (samples, sum of IoU, intersection, union).
        let mut tally = vec![(0u64, 0f64, 0u64, 0u64); SubjectKind::COUNT];
        for index in 0..scenes {
            let scene = Scene::generate(
                scene_seed(Split::Val, 0, index),
                &SceneConfig {
                    width: s as u32,
                    height: s as u32,
                },
            );
            for r in scene.insight_requests() {
                let mut pooled = vec![0f32; n * n];
                for (i, &v) in r.target.iter().enumerate() {
                    pooled[(i / s / f) * n + (i % s) / f] += v as f32 / (f * f) as f32;
                }
                let back = resize(&pooled, n, s);
                let (mut inter, mut union) = (0u64, 0u64);
                for ((&ignore, &target), &b) in
                    r.ignore.iter().zip(&r.target).zip(&back).take(s * s)
                {
                    if ignore != 0 {
                        continue;
                    }
                    let (p, t) = (b > 0.5, target != 0);
                    inter += (p && t) as u64;
                    union += (p || t) as u64;
                }
                let iou = inter as f64 / (union as f64 + 1e-5) + if union == 0 { 1.0 } else { 0.0 };
                let t = &mut tally[r.query.subject.index()];
                *t = (t.0 + 1, t.1 + iou, t.2 + inter, t.3 + union);
            }
        }
        println!("masks drawn at {n}x{n} for {s}x{s} frames, val 0..{scenes}:");
        let (mut all_n, mut all_iou, mut all_i, mut all_u) = (0u64, 0f64, 0u64, 0u64);
        for (k, t) in SubjectKind::ALL.iter().zip(&tally) {
            if t.0 == 0 {
                continue;
            }
            let (g, c) = (t.1 / t.0 as f64, t.2 as f64 / (t.3 as f64 + 1e-10));
            println!(
                "  {:<36} {:>5} requests  gIoU {g:.4}  cIoU {c:.4}  Average {:.4}",
                k.name(),
                t.0,
                (g + c) / 2.0
            );
            (all_n, all_iou, all_i, all_u) = (all_n + t.0, all_iou + t.1, all_i + t.2, all_u + t.3);
        }
        let (g, c) = (
            all_iou / all_n as f64,
            all_i as f64 / (all_u as f64 + 1e-10),
        );
        println!(
            "  {:<36} {all_n:>5} requests  gIoU {g:.4}  cIoU {c:.4}  Average {:.4}",
            "all",
            (g + c) / 2.0
        );
    }
}
