//! Writes a few scenes as PNGs (image, instance overlay) and prints their questions.
//!
//! `cargo run -p flood-synth --release --example preview -- OUT_DIR [COUNT] [WIDTH] [HEIGHT]`

use flood_synth::{Category, Scene, SceneConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(args.get(1).map_or("preview", String::as_str));
    let count: u64 = args.get(2).map_or(Ok(6), |s| s.parse())?;
    let width: u32 = args.get(3).map_or(Ok(256), |s| s.parse())?;
    let height: u32 = args.get(4).map_or(Ok(width), |s| s.parse())?;
    std::fs::create_dir_all(&dir)?;
    for seed in 0..count {
        let scene = Scene::generate(seed, &SceneConfig::new(width, height));
        scene.image.save(dir.join(format!("{seed:03}.png")))?;
        let ids = scene.instance_id_map();
        let mut overlay = scene.image.clone();
        for (k, px) in overlay.pixels_mut().enumerate() {
            if let Some(inst) = ids.get(k).and_then(|&id| scene.instance(id)) {
                let c = match inst.category {
                    Category::Water => [0, 0, 255],
                    Category::Road => [90, 90, 90],
                    Category::Building => [255, 255, 0],
                    Category::Vehicle => [255, 0, 0],
                    Category::Person => [0, 255, 0],
                    Category::Boat => [255, 0, 255],
                    Category::Debris => [0, 255, 255],
                };
                for (v, c) in px.0.iter_mut().zip(c) {
                    *v = ((*v as u16 + c as u16) / 2) as u8;
                }
            }
        }
        overlay.save(dir.join(format!("{seed:03}_overlay.png")))?;
        println!("scene {seed}:");
        for inst in &scene.instances {
            println!("  #{} {:?} {:?}", inst.id, inst.category, inst.attributes);
        }
        for r in scene.insight_requests() {
            let t: usize = r.target.iter().map(|&v| v as usize).sum();
            let i: usize = r.ignore.iter().map(|&v| v as usize).sum();
            println!("  insight: {:?} (target {t} px, ignore {i} px)", r.prompt);
        }
        for q in scene.context_questions() {
            println!("  context: {:?} -> {:?}", q.prompt, q.answer.render());
        }
    }
    Ok(())
}
