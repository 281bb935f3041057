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
    if let Ok(t) = std::env::var("GROUND") { darf.exclude_ground = true; darf.ground_min_slope = t.parse()?; }
    if let Ok(t) = std::env::var("BOX_COST") { darf.box_cost_px = t.parse()?; }
    let filter = DarfFilter::new(darf);
    let t = std::time::Instant::now();
    for _ in 0..20 { let _ = filter.apply(&depth); }
    println!("apply: {:.2} ms", t.elapsed().as_secs_f64() * 1e3 / 20.0);
    let t = std::time::Instant::now();
    for _ in 0..20 { let _ = depth.nearness(); }
    println!("nearness: {:.2} ms", t.elapsed().as_secs_f64() * 1e3 / 20.0);
    let (roi, debug) = filter.apply_debug(&depth);
    let count = |v: &[bool]| v.iter().filter(|&&b| b).count();
    let total = debug.near.len();
    println!("work {}×{}", debug.work_width, debug.work_height);
    println!("near {:.1}%  edges {:.1}%", 100.0 * count(&debug.near) as f32 / total as f32, 100.0 * count(&debug.edges) as f32 / total as f32);
    for c in &debug.components {
        println!("component {:?}", c);
    }
    println!("roi {:?} fraction {:.3}", roi.boxes, roi.fraction);
    if let Ok(out) = std::env::var("SAVE") {
        // Near pixels white, edges red, labelled component boxes green.
        let (w, h) = (debug.work_width as u32, debug.work_height as u32);
        let mut img = image::RgbImage::new(w, h);
        for (i, p) in img.pixels_mut().enumerate() {
            let v = (debug.smoothed[i] * 120.0) as u8;
            *p = if debug.edges[i] { image::Rgb([255, 0, 0]) } else if debug.near[i] { image::Rgb([255, 255, 255]) } else { image::Rgb([v, v, v]) };
        }
        img.save(out)?;
    }
    Ok(())
}
