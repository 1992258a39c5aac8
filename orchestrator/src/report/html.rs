//! `report.html`: one self-contained page (no network, no script) a person reads before
//! trusting a number: the step-completion table, the chart of `report.svg` inline, the
//! causes of failed steps, and a row per episode with its keyframe thumbnails (JPEG data
//! URLs) with the planner's points drawn on them, each step's outcome and cause, and links
//! to the episode's record and recording.
//!
//! The points of a step are drawn on the keyframe taken before it (the start keyframe for
//! the first step): the camera does not move, and the planner was asked with the arm back
//! at its observation pose right after that keyframe.

use std::fmt::Write as _;
use std::io::Cursor;
use std::path::Path;

use base64::Engine;

use super::model::{Report, ReportError};

/// Thumbnail width; the height keeps the frame's aspect.
const THUMB_WIDTH_PX: u32 = 160;
const THUMB_JPEG_QUALITY: u8 = 70;

const STYLE: &str = "body{font-family:system-ui,sans-serif;margin:24px;color:#222}\
table{border-collapse:collapse;margin:8px 0 20px}\
th,td{border:1px solid #ccc;padding:4px 8px;text-align:left;vertical-align:top}\
th{background:#f3f3f3}td.num{text-align:right;font-variant-numeric:tabular-nums}\
.meta{color:#555}.ok{color:#1a7f37}.fail{color:#b42318}\
figure{margin:0 0 20px}.thumbs{display:flex;gap:4px;flex-wrap:wrap}\
.thumb{font-size:11px;color:#555;width:160px}.thumb img{display:block;width:160px}\
ul.steps{margin:0;padding-left:16px}";

/// Escapes text for HTML content and attribute values.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

fn pct(rate: Option<f64>) -> String {
    rate.map_or_else(|| "—".to_owned(), |r| format!("{:.1}%", r * 100.0))
}

fn stats(s: Option<&super::model::VariantStats>) -> String {
    match s {
        None => "—".to_owned(),
        Some(s) => format!(
            "{:.1}% <small>[{:.1}, {:.1}] ({}/{})</small>",
            s.step_completion * 100.0,
            s.ci95[0] * 100.0,
            s.ci95[1] * 100.0,
            s.steps_completed,
            s.steps_total
        ),
    }
}

/// One keyframe of an episode record, as the page shows it.
#[derive(Debug, Clone)]
struct Thumb {
    caption: String,
    data_url: String,
}

/// A labelled point in pixels of the full frame.
type Point = (String, f64, f64);

fn role_colour(role: &str) -> [u8; 3] {
    match role {
        "object" => [255, 0, 255],
        "destination" => [0, 230, 255],
        _ => [255, 220, 0],
    }
}

/// The shape of a point marker: a cross with arms to `arm_px` (a hole of `gap_px` in the
/// middle) and rings of these radii.
#[derive(Debug, Clone, Copy)]
pub struct Mark {
    pub arm_px: i64,
    pub gap_px: i64,
    pub ring_radii_px: &'static [f64],
}

/// The marker of the thumbnails.
const THUMB_MARK: Mark = Mark { arm_px: 5, gap_px: 0, ring_radii_px: &[4.0] };

/// Draws a marker at (`x`, `y`) px; hand-written because a drawing crate (imageproc)
/// would bring a large dependency tree for these few pixels.
pub fn mark(img: &mut image::RgbImage, x: f64, y: f64, colour: [u8; 3], shape: Mark) {
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    let mut put = |x: i64, y: i64| {
        if (0..w).contains(&x) && (0..h).contains(&y) {
            img.put_pixel(x as u32, y as u32, image::Rgb(colour));
        }
    };
    for d in -shape.arm_px..=shape.arm_px {
        if shape.gap_px == 0 || d.abs() > shape.gap_px {
            put(cx + d, cy);
            put(cx, cy + d);
        }
    }
    for step in 0..96 {
        let a = f64::from(step) / 96.0 * std::f64::consts::TAU;
        for r in shape.ring_radii_px {
            put(cx + (r * a.cos()).round() as i64, cy + (r * a.sin()).round() as i64);
        }
    }
}

/// A thumbnail of `png` with `points` drawn, as a JPEG data URL; `None` when the file is
/// missing or unreadable (the page then says so).
fn thumbnail(png: &Path, points: &[Point]) -> Option<String> {
    let img = image::open(png).ok()?.to_rgb8();
    let scale = f64::from(THUMB_WIDTH_PX) / f64::from(img.width().max(1));
    let h = ((f64::from(img.height()) * scale).round() as u32).max(1);
    let mut small = image::imageops::resize(&img, THUMB_WIDTH_PX, h, image::imageops::FilterType::Triangle);
    for (role, x, y) in points {
        mark(&mut small, (x + 0.5) * scale - 0.5, (y + 0.5) * scale - 0.5, role_colour(role), THUMB_MARK);
    }
    let mut buf = Cursor::new(Vec::new());
    small.write_with_encoder(image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, THUMB_JPEG_QUALITY)).ok()?;
    Some(format!("data:image/jpeg;base64,{}", base64::engine::general_purpose::STANDARD.encode(buf.into_inner())))
}

/// The thumbnails of one episode record directory.
fn episode_thumbs(dir: &Path) -> Vec<Thumb> {
    let Ok(record) = gam_memory::EpisodeRecord::read(dir) else { return Vec::new() };
    // The points each step's tracker was (last) reinitialised with.
    let points_of = |step: &str| -> Vec<Point> {
        let last = record.entries().rev().find_map(|e| match e {
            gam_memory::Entry::TrackerReinit { step: s, points, .. } if s == step => Some(points),
            _ => None,
        });
        last.map(|ps| ps.iter().map(|p| (p.label.clone(), p.point.x_px, p.point.y_px)).collect()).unwrap_or_default()
    };
    let mut thumbs = Vec::new();
    for (i, k) in record.keyframes.iter().enumerate() {
        // `step:<id>:end` names the step with its iteration (`clear#2`); `step` does not.
        let next_step = record
            .keyframes
            .get(i + 1)
            .and_then(|n| n.label.strip_prefix("step:").and_then(|l| l.strip_suffix(":end")).or(n.step.as_deref()));
        let points = next_step.map(points_of).unwrap_or_default();
        let caption = match next_step {
            Some(s) if !points.is_empty() => format!("{} · points for {s}", k.label),
            _ => k.label.clone(),
        };
        if let Some(data_url) = thumbnail(&dir.join(gam_memory::KEYFRAMES_DIR).join(&k.rgb_file), &points) {
            thumbs.push(Thumb { caption, data_url });
        }
    }
    thumbs
}

/// The page for `report`, whose episode records and recordings are under `run_dir`;
/// `svg` is the chart (`report.svg`).
pub fn render_html(
    report: &Report,
    svg: &str,
    run_dir: &Path,
    latency: Option<&super::latency::PlannerLatency>,
) -> Result<String, ReportError> {
    let mut out = String::new();
    let _ = write!(
        out,
        "<!doctype html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>gam report: {}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n",
        escape(&report.planner)
    );
    let _ = writeln!(out, "<h1>Step completion report</h1>");
    let _ = writeln!(
        out,
        "<p class=\"meta\">planner <code>{}</code> · grounder <code>{}</code> · tracker <code>{}</code>{} · seed {} · {} episodes</p>",
        escape(&report.planner),
        escape(&report.grounder),
        escape(&report.tracker),
        report.world.as_deref().map(|w| format!(" · world <code>{}</code>", escape(w))).unwrap_or_default(),
        report.seed,
        report.episodes.len()
    );

    let _ = writeln!(out, "<table id=\"summary\">\n<thead><tr><th>task</th><th>ID</th><th>OOD</th><th>retention</th></tr></thead>\n<tbody>");
    for t in &report.tasks {
        let _ = writeln!(
            out,
            "<tr class=\"task\"><td>{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td></tr>",
            escape(&t.task),
            stats(t.id.as_ref()),
            stats(t.ood.as_ref()),
            pct(t.retention)
        );
    }
    let _ = writeln!(
        out,
        "<tr class=\"average\"><th>average</th><th class=\"num\">{}</th><th class=\"num\">{}</th><th class=\"num\">{}</th></tr>\n</tbody>\n</table>",
        pct(report.average.id),
        pct(report.average.ood),
        pct(report.average.retention)
    );

    // The chart inline; its XML prolog (if any) is not valid inside HTML.
    let svg_body = svg.find("<svg").map_or(svg, |at| &svg[at..]);
    let _ = writeln!(out, "<figure id=\"chart\">\n{svg_body}\n</figure>");

    let _ = writeln!(out, "<h2>Causes of failed steps</h2>");
    let causes: std::collections::BTreeSet<&String> =
        report.tasks.iter().flat_map(|t| t.causes.id.keys().chain(t.causes.ood.keys())).collect();
    if causes.is_empty() {
        let _ = writeln!(out, "<p id=\"causes\">No step failed.</p>");
    } else {
        let _ = write!(out, "<table id=\"causes\">\n<thead><tr><th>cause</th>");
        for t in &report.tasks {
            let _ = write!(out, "<th>{} ID</th><th>{} OOD</th>", escape(&t.task), escape(&t.task));
        }
        let _ = writeln!(out, "<th>total</th></tr></thead>\n<tbody>");
        for cause in causes {
            let _ = write!(out, "<tr><td>{}</td>", escape(cause));
            for t in &report.tasks {
                let id = t.causes.id.get(cause).copied().unwrap_or(0);
                let ood = t.causes.ood.get(cause).copied().unwrap_or(0);
                let _ = write!(out, "<td class=\"num\">{id}</td><td class=\"num\">{ood}</td>");
            }
            let total = report.causes_total.get(cause).copied().unwrap_or(0);
            let _ = writeln!(out, "<td class=\"num\">{total}</td></tr>");
        }
        let _ = writeln!(out, "</tbody>\n</table>");
    }

    if let Some(l) = latency {
        let _ = writeln!(
            out,
            "<h2>Planner latency</h2>\n<table id=\"latency\">\n<thead><tr><th>planner</th><th>requests</th><th>per step</th><th>median (ms)</th><th>p90 (ms)</th><th>max (ms)</th><th>model calls</th><th>asks again</th></tr></thead>\n<tbody>\n<tr><td>{}</td><td class=\"num\">{}</td><td class=\"num\">{:.2}</td><td class=\"num\">{:.1}</td><td class=\"num\">{:.1}</td><td class=\"num\">{:.1}</td><td class=\"num\">{}</td><td class=\"num\">{}</td></tr>\n</tbody>\n</table>",
            escape(&l.planner),
            l.requests,
            l.requests_per_step,
            l.median_ms,
            l.p90_ms,
            l.max_ms,
            l.model_calls,
            l.asks_again
        );
    }

    if report.tasks.iter().any(|t| !t.placement.is_empty()) {
        let _ = writeln!(
            out,
            "<h2>Placement</h2>\n<table id=\"placement\">\n<thead><tr><th>task</th><th>step</th><th>variant</th><th>placed</th><th>mean (mm)</th><th>max (mm)</th><th>beyond tolerance</th></tr></thead>\n<tbody>"
        );
        for t in &report.tasks {
            for p in &t.placement {
                let _ = writeln!(
                    out,
                    "<tr><td>{}</td><td>{}</td><td>{}</td><td class=\"num\">{}</td><td class=\"num\">{:.0}</td><td class=\"num\">{:.0}</td><td class=\"num\">{} (&gt; {:.0} mm)</td></tr>",
                    escape(&t.task),
                    escape(&p.step),
                    p.variant.as_str().to_uppercase(),
                    p.placed,
                    p.mean_error_m * 1e3,
                    p.max_error_m * 1e3,
                    p.misses,
                    p.tolerance_m * 1e3
                );
            }
        }
        let _ = writeln!(out, "</tbody>\n</table>");
    }

    let _ = writeln!(
        out,
        "<h2>Episodes</h2>\n<table id=\"episodes\">\n<thead><tr><th>episode</th><th>keyframes</th><th>steps</th><th>files</th></tr></thead>\n<tbody>"
    );
    for e in &report.episodes {
        let id = format!("{}_{}_{:03}", e.task, e.variant.as_str(), e.trial);
        let rel = format!("episodes/{id}");
        let dir = run_dir.join(&rel);
        let _ = write!(
            out,
            "<tr class=\"episode\" id=\"{}\"><td>{}<br><small>seed {}</small></td><td><div class=\"thumbs\">",
            escape(&id),
            escape(&id),
            e.seed
        );
        let thumbs = episode_thumbs(&dir);
        if thumbs.is_empty() {
            let _ = write!(out, "<span class=\"meta\">no keyframes recorded</span>");
        }
        for t in thumbs {
            let _ = write!(
                out,
                "<div class=\"thumb\"><img src=\"{}\" alt=\"{}\">{}</div>",
                t.data_url,
                escape(&t.caption),
                escape(&t.caption)
            );
        }
        let _ = write!(out, "</div></td><td><ul class=\"steps\">");
        for s in &e.steps {
            match (&s.completed, &s.cause) {
                (true, _) => {
                    let _ = write!(out, "<li class=\"ok\">{} ✓</li>", escape(&s.id));
                }
                (false, cause) => {
                    let cause = cause.as_ref().map_or("unknown".to_owned(), |c| c.as_str().to_owned());
                    let _ = write!(out, "<li class=\"fail\">{} ✗ {}</li>", escape(&s.id), escape(&cause));
                }
            }
        }
        let _ = write!(out, "</ul></td><td>");
        if dir.join("episode.json").exists() {
            let _ = write!(out, "<a href=\"{rel}/episode.json\">record</a>");
        }
        if dir.join("episode.rrd").exists() {
            let _ = write!(out, " <a href=\"{rel}/episode.rrd\">recording</a>");
        }
        let _ = writeln!(out, "</td></tr>");
    }
    let _ = writeln!(out, "</tbody>\n</table>\n</body>\n</html>");
    Ok(out)
}
