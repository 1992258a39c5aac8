//! `report.svg`: the grouped bar chart of step completion, like the paper's Franka figure:
//! one group per task and one for the average; in each group an ID and an OOD bar per run
//! (one run for `gam eval`, one per directory for `gam report DIR DIR...`), Wilson 95%
//! whiskers on the task bars, the value on every bar and the retention written over the
//! average. Drawn with plotters' SVG backend.

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::model::{Report, ReportError};

/// Run colours (ID bars; the OOD bar is the same colour, lighter).
const RUN_COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
];

const HEIGHT_PX: u32 = 460;

fn lighter(c: RGBColor) -> RGBColor {
    let mix = |v: u8| (f64::from(v) + (255.0 - f64::from(v)) * 0.55).round() as u8;
    RGBColor(mix(c.0), mix(c.1), mix(c.2))
}

fn chart_err<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> ReportError {
    ReportError::Serialize { message: format!("drawing report.svg: {e}") }
}

/// One bar: its rate (0-1) and, for task bars, its interval.
#[derive(Debug, Clone, Copy)]
struct Bar {
    rate: f64,
    ci95: Option<[f64; 2]>,
}

/// The chart of one run (`gam eval`) or of several side by side (`gam report DIR DIR...`).
pub fn render_svg(runs: &[(String, &Report)]) -> Result<String, ReportError> {
    // Categories: every task of any run, in first-seen order, then the average.
    let mut tasks: Vec<String> = Vec::new();
    for (_, r) in runs {
        for t in &r.tasks {
            if !tasks.contains(&t.task) {
                tasks.push(t.task.clone());
            }
        }
    }
    let categories = tasks.len() + 1;
    let bars_per_group = (runs.len() * 2).max(1);
    let legend_px = 190u32;
    let width_px = (160 + categories * (40 + bars_per_group * 26)).max(480) as u32 + legend_px;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (width_px, HEIGHT_PX)).into_drawing_area();
        root.fill(&WHITE).map_err(chart_err)?;
        let (plot, legend) = root.split_horizontally(width_px - legend_px);
        let mut chart = ChartBuilder::on(&plot)
            .caption("Step completion (%)", ("sans-serif", 18))
            .margin(14)
            .x_label_area_size(56)
            .y_label_area_size(44)
            .build_cartesian_2d(0f64..categories as f64, 0f64..112f64)
            .map_err(chart_err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(0)
            .y_labels(12)
            .y_label_formatter(&|v| if *v <= 100.0 { format!("{v:.0}") } else { String::new() })
            .max_light_lines(1)
            .light_line_style(RGBColor(240, 240, 240))
            .bold_line_style(RGBColor(225, 225, 225))
            .draw()
            .map_err(chart_err)?;

        let slot = 0.8 / bars_per_group as f64;
        let mut legend_items: Vec<(String, RGBColor)> = Vec::new();
        let label_style = TextStyle::from(("sans-serif", 11).into_font()).pos(Pos::new(HPos::Center, VPos::Bottom));
        for (ri, (run, report)) in runs.iter().enumerate() {
            let colour = RUN_COLOURS[ri % RUN_COLOURS.len()];
            // The legend names each (run, variant) at its first bar.
            let mut labelled = [false; 2];
            for (ci, category) in tasks.iter().map(Some).chain([None]).enumerate() {
                let pair: [Option<Bar>; 2] = match category {
                    Some(task) => {
                        let t = report.tasks.iter().find(|t| &t.task == task);
                        let bar = |s: Option<&super::model::VariantStats>| {
                            s.map(|s| Bar { rate: s.step_completion, ci95: Some(s.ci95) })
                        };
                        [bar(t.and_then(|t| t.id.as_ref())), bar(t.and_then(|t| t.ood.as_ref()))]
                    }
                    None => [
                        report.average.id.map(|rate| Bar { rate, ci95: None }),
                        report.average.ood.map(|rate| Bar { rate, ci95: None }),
                    ],
                };
                for (vi, bar) in pair.iter().enumerate() {
                    let Some(bar) = bar else { continue };
                    let x0 = ci as f64 + 0.1 + (ri * 2 + vi) as f64 * slot;
                    let x1 = x0 + slot * 0.92;
                    let fill = if vi == 0 { colour } else { lighter(colour) };
                    let top = bar.rate * 100.0;
                    chart.draw_series([Rectangle::new([(x0, 0.0), (x1, top)], fill.filled())]).map_err(chart_err)?;
                    if !labelled[vi] {
                        labelled[vi] = true;
                        let variant = if vi == 0 { "ID" } else { "OOD" };
                        let name = if runs.len() == 1 { variant.to_owned() } else { format!("{run} {variant}") };
                        legend_items.push((name, fill));
                    }
                    let xm = (x0 + x1) / 2.0;
                    let mut label_y = top;
                    if let Some([lo, hi]) = bar.ci95 {
                        let (lo, hi) = (lo * 100.0, hi * 100.0);
                        let w = (x1 - x0) * 0.25;
                        let whisker = [
                            PathElement::new(vec![(xm, lo), (xm, hi)], BLACK.stroke_width(1)),
                            PathElement::new(vec![(xm - w, lo), (xm + w, lo)], BLACK.stroke_width(1)),
                            PathElement::new(vec![(xm - w, hi), (xm + w, hi)], BLACK.stroke_width(1)),
                        ];
                        chart.draw_series(whisker).map_err(chart_err)?;
                        label_y = hi;
                    }
                    chart
                        .draw_series([Text::new(format!("{top:.0}"), (xm, label_y + 1.0), label_style.clone())])
                        .map_err(chart_err)?;
                }
                if category.is_none() {
                    if let Some(retention) = report.average.retention {
                        let xm = ci as f64 + 0.1 + (ri * 2) as f64 * slot + slot;
                        let top = report.average.id.unwrap_or(0.0).max(report.average.ood.unwrap_or(0.0)) * 100.0;
                        let style = TextStyle::from(("sans-serif", 12).into_font().style(FontStyle::Bold))
                            .pos(Pos::new(HPos::Center, VPos::Bottom));
                        chart
                            .draw_series([Text::new(
                                format!("retention {:.0}%", retention * 100.0),
                                (xm, (top + 7.0).min(111.0)),
                                style,
                            )])
                            .map_err(chart_err)?;
                    }
                }
            }
        }
        // Category names under the axis.
        let name_style = TextStyle::from(("sans-serif", 13).into_font()).pos(Pos::new(HPos::Center, VPos::Top));
        for (ci, name) in tasks.iter().map(String::as_str).chain(["average"]).enumerate() {
            let (px, py) = chart.backend_coord(&(ci as f64 + 0.5, 0.0));
            plot.draw(&Text::new(name.to_owned(), (px, py + 8), name_style.clone())).map_err(chart_err)?;
        }
        // The legend, beside the plot so that it never covers a bar.
        let item_style = TextStyle::from(("sans-serif", 12).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
        for (i, (name, fill)) in legend_items.iter().enumerate() {
            let y = 60 + 22 * i as i32;
            legend.draw(&Rectangle::new([(8, y - 6), (22, y + 6)], fill.filled())).map_err(chart_err)?;
            legend.draw(&Text::new(name.clone(), (30, y), item_style.clone())).map_err(chart_err)?;
        }
        let note_style = TextStyle::from(("sans-serif", 11).into_font()).color(&RGBColor(90, 90, 90));
        let y = 60 + 22 * legend_items.len() as i32 + 10;
        legend.draw(&Text::new("whiskers: Wilson 95%".to_owned(), (8, y), note_style)).map_err(chart_err)?;
        root.present().map_err(chart_err)?;
    }
    Ok(svg)
}
