//! Times scene generation and question drawing.
//!
//! `cargo run -p flood-synth --release --example bench -- [COUNT] [WIDTH] [HEIGHT]`

use std::time::Instant;

use flood_synth::{Scene, SceneConfig};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let count: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1000);
    let width: u32 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(128);
    let height: u32 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(width);
    let config = SceneConfig::new(width, height);
    let t = Instant::now();
    let scenes: Vec<Scene> = (0..count).map(|s| Scene::generate(s, &config)).collect();
    let gen = t.elapsed().as_secs_f64() / count as f64;
    let t = Instant::now();
    let mut n = 0;
    for s in &scenes {
        n += s.insight_requests().len();
    }
    let ins = t.elapsed().as_secs_f64() / count as f64;
    let t = Instant::now();
    for s in &scenes {
        n += s.context_questions().len();
    }
    let ctx = t.elapsed().as_secs_f64() / count as f64;
    println!(
        "{width}x{height}: generate {:.3} ms, insight_requests {:.3} ms, context_questions {:.3} ms per scene ({n} questions)",
        gen * 1e3,
        ins * 1e3,
        ctx * 1e3
    );
}
