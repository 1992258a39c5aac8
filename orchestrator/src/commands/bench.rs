//! `gam bench ...`: benchmark figures, printed.

use std::time::Instant;

use anyhow::Result;
use gam_sim::world::{World, WorldConfig};

#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    /// Frames to render.
    #[arg(long, default_value_t = 100)]
    pub frames: usize,
}

/// Median, 90th percentile and minimum of samples (milliseconds).
fn summary(mut ms: Vec<f64>) -> (f64, f64, f64) {
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.9), ms[0])
}

#[allow(clippy::print_stdout)]
pub fn render(args: RenderArgs) -> Result<()> {
    anyhow::ensure!(args.frames > 0, "--frames must be at least 1");
    let mut world = World::new(WorldConfig::panda()?);
    let scene = gam_sim::scenes::sort_into_bowls();
    world.reset(&scene, 0).map_err(|e| anyhow::anyhow!("{e}"))?;
    let _ = world.render_now(); // warm the mesh cache
    let mut ms = Vec::with_capacity(args.frames);
    for _ in 0..args.frames {
        let t = Instant::now();
        let frame = world.render_now();
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(&frame);
    }
    let (p50, p90, min) = summary(ms);
    let c = world.camera().intrinsics;
    println!(
        "render {}x{} rgb+depth+instance, robot + table + {} objects, {} frames on one thread: median {p50:.2} ms, p90 {p90:.2} ms, min {min:.2} ms (target <= 10 ms)",
        c.width_px,
        c.height_px,
        scene.objects.len(),
        args.frames
    );
    Ok(())
}
