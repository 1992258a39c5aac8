//! `gam planner probe`: ask a pointing model one question about image files and show what
//! it answered, what was read from it, and where the points are.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use gam_core::planner_wire::{QueryForm, TargetQuery};
use gam_core::Rgb8Image;
use gam_orchestrator::report::html::{mark, Mark};
use gam_planners::molmo2::{Exchange, Molmo2Planner, PromptImage};

/// A marker that stays visible on a full-size frame.
const PROBE_MARK: Mark = Mark { arm_px: 9, gap_px: 2, ring_radii_px: &[6.0, 7.0] };

#[derive(Debug, clap::Args)]
pub struct ProbeArgs {
    /// The planner: `molmo2=URL` or `molmo2=FILE.toml`.
    #[arg(long)]
    pub planner: String,
    /// The current image (PNG or JPEG).
    #[arg(long, value_name = "FILE")]
    pub image: PathBuf,
    /// Earlier images, oldest first (repeat the flag); sent before the current one.
    #[arg(long, value_name = "FILE")]
    pub context: Vec<PathBuf>,
    /// What to point at ("the red block").
    #[arg(long)]
    pub query: String,
    /// The query form, which picks the prompt template: object, covering_cup,
    /// start_position, any_remaining, free_spot.
    #[arg(long, default_value = "object")]
    pub form: String,
    /// The task instruction, for templates that use `{instruction}`.
    #[arg(long, default_value = "")]
    pub instruction: String,
    /// Where to write the current image with the points drawn (default:
    /// `<image>.points.png` beside the image).
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
}

fn load_rgb(path: &Path) -> Result<Rgb8Image> {
    let img = image::open(path).with_context(|| format!("reading the image {}", path.display()))?.to_rgb8();
    let (w, h) = img.dimensions();
    Ok(Rgb8Image::from_raw(w, h, img.into_raw())?)
}

#[allow(clippy::print_stdout)]
fn print_exchange(e: &Exchange) {
    println!("endpoint: {}  model: {}", e.endpoint, e.model);
    for img in &e.images {
        println!(
            "image {}: {} ({}x{}, sent {}x{} {} {} bytes)",
            img.index,
            img.label,
            img.width_px,
            img.height_px,
            img.sent_width_px,
            img.sent_height_px,
            img.mime,
            img.bytes
        );
    }
    println!("prompt:\n{}", e.prompt);
    for a in &e.attempts {
        let status = a.status.map_or("-".to_owned(), |s| s.to_string());
        println!(
            "attempt {}: status {status}, {:.1} ms{}",
            a.attempt,
            a.latency_ms,
            a.error.as_ref().map_or(String::new(), |e| format!(", {e}"))
        );
    }
    println!("raw answer:\n{}", e.answer.as_deref().unwrap_or("(none)"));
    if let Some(parsed) = &e.parsed {
        println!("format: {}", parsed.format.map_or("(no pointing tag)", |f| f.name()));
        for p in &parsed.points {
            println!(
                "point: image {} object {} at ({:.1}, {:.1}) px{}",
                p.image,
                p.object_id,
                p.point.x_px,
                p.point.y_px,
                if p.label.is_empty() { String::new() } else { format!(" `{}`", p.label) }
            );
        }
        for d in &parsed.dropped {
            println!("not used: {:?} {}", d.reason, d.raw);
        }
        if parsed.none {
            println!("the model says: there are none");
        }
    }
    println!("outcome: {:?}{}", e.outcome, e.error.as_ref().map_or(String::new(), |x| format!(" ({x})")));
}

#[allow(clippy::print_stdout)]
pub fn probe(args: ProbeArgs) -> Result<()> {
    let (name, arg) = args.planner.split_once('=').unwrap_or((args.planner.as_str(), ""));
    if name != "molmo2" {
        bail!(
            "`gam planner probe` asks an HTTP pointing model: give --planner molmo2=URL or molmo2=FILE.toml, not `{}`",
            args.planner
        );
    }
    let planner = Molmo2Planner::from_arg(Some(arg))?;
    let form: QueryForm = serde_json::from_value(serde_json::Value::String(args.form.clone())).map_err(|_| {
        anyhow::anyhow!(
            "--form `{}`: expected object, covering_cup, start_position, any_remaining or free_spot",
            args.form
        )
    })?;
    let context: Vec<(String, Rgb8Image)> = args
        .context
        .iter()
        .map(|p| Ok((p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(), load_rgb(p)?)))
        .collect::<Result<_>>()?;
    let current = load_rgb(&args.image)?;
    let mut images: Vec<PromptImage<'_>> = context
        .iter()
        .map(|(label, rgb)| PromptImage { rgb, label, stamp_s: None, current: false, same_view: false })
        .collect();
    images.push(PromptImage { rgb: &current, label: "current", stamp_s: None, current: true, same_view: true });
    let query = TargetQuery {
        role: "object".into(),
        text: args.query.clone(),
        form,
        referent: None,
        candidates: Vec::new(),
        position_m: None,
    };
    let exchange = super::runtime()?.block_on(planner.ask(&images, &query, &args.instruction));
    print_exchange(&exchange);

    let mut img = image::RgbImage::from_raw(current.width_px, current.height_px, current.data.clone())
        .context("the current image's buffer")?;
    for p in &exchange.used {
        mark(&mut img, p.x_px, p.y_px, [255, 0, 255], PROBE_MARK);
    }
    for p in &exchange.unused {
        mark(&mut img, p.x_px, p.y_px, [0, 255, 255], PROBE_MARK);
    }
    let out = args.out.clone().unwrap_or_else(|| args.image.with_extension("points.png"));
    img.save(&out).with_context(|| format!("writing {}", out.display()))?;
    println!(
        "wrote {} ({} used point(s) in magenta, {} further in cyan)",
        out.display(),
        exchange.used.len(),
        exchange.unused.len()
    );
    if exchange.answer.is_none() {
        bail!("no answer: {}", exchange.error.as_deref().unwrap_or("the request failed"));
    }
    Ok(())
}
