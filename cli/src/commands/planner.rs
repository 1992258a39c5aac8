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

#[derive(Debug, clap::Args)]
pub struct DoctorArgs {
    /// The planner: `molmo2=URL` or `molmo2=FILE.toml`.
    #[arg(long)]
    pub planner: String,
}

/// Checks a served Molmo2 before an eval: its model list, a one-image probe and a
/// two-image probe of an embedded scene (the first trial of restore_layout, whose red
/// block a scripted event moves between the two images), each point judged against the
/// scene's instance ids. Exits non-zero when a check fails, each failure explained with
/// its fix.
#[allow(clippy::print_stdout)]
pub fn doctor(args: DoctorArgs) -> Result<()> {
    use gam_planners::molmo2::doctor::{check_models, check_probe, Finding};
    let Some(arg) = args.planner.strip_prefix("molmo2=") else {
        bail!("`gam planner doctor` checks an HTTP pointing model: give --planner molmo2=URL or molmo2=FILE.toml, not `{}`", args.planner);
    };
    let mut config = Molmo2Planner::config_from_arg(Some(arg))?;
    // One try per request: the doctor reports what the server does, it does not wait it out.
    config.http.retries = 0;
    let max_tokens = config.max_tokens;
    let planner = Molmo2Planner::new(config)?;
    let (trial, start, now, world) = super::bench::scenario_frames("restore_layout", gam_scenarios::Variant::Id)?;
    let red = world
        .objects()
        .iter()
        .find(|o| o.id == "red_block")
        .map(|o| o.instance_id)
        .context("the probe scene has no red_block")?;
    let on = |frame: &gam_core::wire::Frame, p: gam_core::PixelPoint| {
        frame.instance.as_ref().is_some_and(|inst| {
            p.pixel(inst.width_px, inst.height_px).is_some_and(|(c, r)| {
                // Within 3 px of a pixel of the block: a point on its edge counts.
                (-3i64..=3).any(|dr| {
                    (-3i64..=3).any(|dc| {
                        let (c, r) = (i64::from(c) + dc, i64::from(r) + dr);
                        c >= 0
                            && r >= 0
                            && c < i64::from(inst.width_px)
                            && r < i64::from(inst.height_px)
                            && inst.get(c as u32, r as u32) == red
                    })
                })
            })
        })
    };
    let query = TargetQuery {
        role: "object".into(),
        text: "the red block".into(),
        form: QueryForm::Object,
        referent: None,
        candidates: Vec::new(),
        position_m: None,
    };
    let current = PromptImage {
        rgb: &now.rgb,
        label: "current",
        stamp_s: Some(now.header.stamp_s),
        current: true,
        same_view: true,
    };
    let earlier = PromptImage {
        rgb: &start.rgb,
        label: "start",
        stamp_s: Some(start.header.stamp_s),
        current: false,
        same_view: true,
    };
    let findings: Vec<Finding> = super::runtime()?.block_on(async {
        let models = check_models(&planner.list_models().await, &planner.config().model);
        let one = planner.ask(&[current], &query, &trial.instruction).await;
        let two = planner.ask(&[earlier, current], &query, &trial.instruction).await;
        let on_now = |p| on(&now, p);
        let on_start = |p| on(&start, p) && !on(&now, p);
        vec![
            models,
            check_probe("one image", &one, max_tokens, &on_now, None),
            check_probe("two images", &two, max_tokens, &on_now, Some(&on_start)),
        ]
    });
    println!("gam planner doctor: {} at {}", planner.config().model, planner.config().endpoint());
    for f in &findings {
        println!("{} {}: {}", if f.ok { "ok  " } else { "FAIL" }, f.check, f.detail);
        if let Some(fix) = &f.fix {
            println!("     fix: {fix}");
        }
    }
    let failed = findings.iter().filter(|f| !f.ok).count();
    if failed > 0 {
        bail!("{failed} of {} checks failed: the planner would fail in an eval", findings.len());
    }
    println!("all {} checks passed", findings.len());
    Ok(())
}
