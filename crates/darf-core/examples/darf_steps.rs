//! Times each DARF step on one image: `cargo run --release --example darf_steps -- IMAGE [MODELS]`.

use std::time::Instant;

use darf_core::darf::{edges, regions, smooth, DarfConfig, Roi};
use darf_core::preprocess::resample_plane;
use darf_core::{input, Config};

fn time<T>(label: &str, f: impl Fn() -> T) -> T {
    let runs = 20;
    let start = Instant::now();
    for _ in 1..runs {
        std::hint::black_box(f());
    }
    let out = f();
    println!("{label:>12}: {:.3} ms", start.elapsed().as_secs_f64() * 1e3 / runs as f64);
    out
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let image = args.next().ok_or("usage: darf_steps IMAGE [MODELS_DIR]")?;
    let config = Config::default().with_models_dir(args.next().unwrap_or_else(|| "models".into()));
    let mut net = config.depth.preset.load(&config.depth_model_path(), &config.runtime)?;
    let depth = net.estimate(&input::read_image(image.as_ref())?)?;
    let cfg = DarfConfig::default();
    let (fw, fh) = (depth.width as usize, depth.height as usize);
    let (ww, wh) = ((fw as f32 * cfg.work_scale) as usize, (fh as f32 * cfg.work_scale) as usize);
    let n = time("nearness", || depth.nearness());
    let work = time("resample", || resample_plane(&n, fw, (0.0, 0.0, fw as f32, fh as f32), ww, wh));
    let s = time("bilateral", || smooth::bilateral(&work, ww, cfg.smooth_radius, cfg.smooth_sigma_space, cfg.smooth_sigma_range));
    let e = time("edges", || edges::sobel_edges(&s, ww, 0.08, cfg.edge_floor));
    let near: Vec<bool> = s.iter().map(|&v| v > 0.3).collect();
    let c = time("components", || regions::components(&near, &e, ww, wh, 38));
    let boxes: Vec<_> = c.iter().map(|c| darf_core::BBox::new(c.x0 as f32 * 2.0, c.y0 as f32 * 2.0, c.x1 as f32 * 2.0, c.y1 as f32 * 2.0)).collect();
    time("mask", || Roi::from_boxes(boxes.clone(), depth.width, depth.height));
    Ok(())
}
