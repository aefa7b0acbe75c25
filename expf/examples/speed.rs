//! Times `exp_in_place` against libm's scalar loop on 4096-element slices of values in
//! [-20, 5] (softmax and GELU inputs), medians of interleaved repeats less the refills' time,
//! and prints the ratio.
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let values: Vec<f32> = (0..4096)
        .map(|i| -20.0 + 25.0 * ((i * 2654435761u64 as usize) % 4096) as f32 / 4096.0)
        .collect();
    let (mut lanes, mut scalar, mut copies) = (vec![], vec![], vec![]);
    let mut buf = values.clone();
    for _ in 0..200 {
        buf.copy_from_slice(&values);
        let t = Instant::now();
        for _ in 0..50 {
            avery_expf::exp_in_place(&mut buf);
            buf.copy_from_slice(&values);
        }
        lanes.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        for _ in 0..50 {
            avery_expf::scalar_exp_in_place(&mut buf);
            buf.copy_from_slice(&values);
        }
        scalar.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        for _ in 0..50 {
            buf.copy_from_slice(&values);
            std::hint::black_box(&mut buf);
        }
        copies.push(t.elapsed().as_secs_f64());
    }
    // Each timed loop also refills the buffer; the copies' own time is taken off both.
    let copy = median(copies);
    let (l, s) = (median(lanes) - copy, median(scalar) - copy);
    println!(
        "lanes in use: {}; per element: lanes {:.2} ns, libm {:.2} ns; {:.1}x",
        avery_expf::simd_matches_libm(),
        l / 50.0 / 4096.0 * 1e9,
        s / 50.0 / 4096.0 * 1e9,
        s / l
    );
}
