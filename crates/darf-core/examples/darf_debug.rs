//! Prints what each DARF step finds on one image: `cargo run --example darf_debug -- IMAGE [MODELS]`.

use darf_core::darf::DarfFilter;
use darf_core::{input, Config};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let image = args.next().ok_or("usage: darf_debug IMAGE [MODELS_DIR]")?;
    let models = args.next().unwrap_or_else(|| "models".into());
    let config = Config::default().with_models_dir(models);
    let mut depth_net = config.depth.preset.load(&config.depth_model_path(), &config.runtime)?;
    let frame = input::read_image(image.as_ref())?;
    let depth = depth_net.estimate(&frame)?;
    let mut darf = config.darf.clone();
    if let Ok(t) = std::env::var("EDGE") { darf.edge_threshold = t.parse()?; }
    if let Ok(t) = std::env::var("RANGE") { darf.near_range_m = t.parse()?; }
    let (roi, debug) = DarfFilter::new(darf).apply_debug(&depth);
    let count = |v: &[bool]| v.iter().filter(|&&b| b).count();
    let total = debug.near.len();
    println!("work {}×{}", debug.work_width, debug.work_height);
    println!("near {:.1}%  edges {:.1}%", 100.0 * count(&debug.near) as f32 / total as f32, 100.0 * count(&debug.edges) as f32 / total as f32);
    for c in &debug.components {
        println!("component {:?}", c);
    }
    println!("roi {:?} fraction {:.3}", roi.boxes, roi.fraction);
    Ok(())
}
