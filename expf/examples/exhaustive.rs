//! Checks `exp_in_place` against libm's `expf` on all 2^32 inputs (about a minute in release).
use std::time::Instant;

fn main() {
    println!("lanes in use: {}", avery_expf::simd_matches_libm());
    let start = Instant::now();
    let mut mismatches = 0u64;
    let chunk = 1u64 << 20;
    let (mut lanes, mut reference) = (vec![0f32; chunk as usize], vec![0f32; chunk as usize]);
    for base in (0..1u64 << 32).step_by(chunk as usize) {
        for (i, (a, b)) in lanes.iter_mut().zip(reference.iter_mut()).enumerate() {
            *a = f32::from_bits((base + i as u64) as u32);
            *b = *a;
        }
        avery_expf::exp_in_place(&mut lanes);
        avery_expf::scalar_exp_in_place(&mut reference);
        for (i, (a, b)) in lanes.iter().zip(&reference).enumerate() {
            if a.to_bits() != b.to_bits() {
                if mismatches < 10 {
                    println!(
                        "mismatch at {:#010x}: lanes {a:e}, libm {b:e}",
                        base + i as u64
                    );
                }
                mismatches += 1;
            }
        }
    }
    println!(
        "{mismatches} mismatches over 2^32 inputs in {:.1} s",
        start.elapsed().as_secs_f64()
    );
    std::process::exit(i32::from(mismatches > 0));
}
