//! What a person at a real table is shown when a world cannot set a scene up itself (no
//! `sim/reset`, no `sim/event`): the trial's layout as a top-down drawing of the table
//! (objects at their footprints, in their colours, with ids), the objects as a list in
//! words, an instruction, and (when the caller can render one) the view from the
//! robot's camera with the robot's calibration.
//!
//! The drawing is SVG written here by hand: a handful of rectangles, circles and labels
//! in a fixed frame, which a plotting crate would only wrap.

use std::fmt::Write as _;
use std::sync::Arc;

use gam_core::wire::{ObjectKind, SceneSpec, SimEvent};
use gam_scenarios::Trial;
use serde::Serialize;

/// Renders the robot camera's view of `scene` after `event` (if any), as PNG bytes: the
/// embedded renderer with the robot's advertised calibration. Built by the caller, which
/// has a renderer.
pub type ViewRenderer = Arc<dyn Fn(&SceneSpec, Option<&SimEvent>, u64) -> Result<Vec<u8>, String> + Send + Sync>;

/// One object as the person must place it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LayoutObject {
    pub id: String,
    /// In words: `red block`.
    pub description: String,
    pub kind: ObjectKind,
    pub color_rgb: [u8; 3],
    pub size_m: [f64; 3],
    /// Footprint centre, base frame (x forward from the robot, y to its left).
    pub position_m: [f64; 2],
    pub yaw_rad: f64,
    /// Where an event moves it (drawn dashed).
    pub move_to_m: Option<[f64; 2]>,
    /// Whether the instruction is about it (drawn with a thick outline).
    pub highlighted: bool,
}

/// What to set up, or what to do, and the drawing of it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Layout {
    /// The episode (`<task>/<variant>/<trial>`).
    pub episode: String,
    /// `set-up`, or `event-<k>` for the k-th scripted event of the episode.
    pub label: String,
    /// What the person must do, in words.
    pub instruction: String,
    pub objects: Vec<LayoutObject>,
    /// The top-down drawing (SVG text).
    pub top_down_svg: String,
    /// The robot camera's view (PNG), when it could be rendered.
    #[serde(skip)]
    pub camera_png: Option<Vec<u8>>,
}

impl Layout {
    /// The layout of `trial`'s start scene: every object where the scene puts it.
    pub fn set_up(trial: &Trial, episode: &str, view: Option<&ViewRenderer>) -> Self {
        let objects = objects(trial, None);
        let list: Vec<String> = objects
            .iter()
            .map(|o| format!("{} `{}` at ({:.2}, {:.2}) m", o.description, o.id, o.position_m[0], o.position_m[1]))
            .collect();
        let instruction = format!(
            "Set the table up as drawn (x away from the robot base, y to its left; the arm at its ready pose): {}.",
            list.join("; ")
        );
        let top_down_svg = svg(&objects, &format!("{episode}: set-up"));
        let camera_png = render(view, &trial.scene, None, trial.seed);
        Self { episode: episode.into(), label: "set-up".into(), instruction, objects, top_down_svg, camera_png }
    }

    /// The layout of scripted event `k` of the episode: what to do, and the objects it
    /// moves highlighted (with where they go).
    pub fn event(trial: &Trial, episode: &str, k: usize, event: &SimEvent, view: Option<&ViewRenderer>) -> Self {
        let objects = objects(trial, Some(event));
        let name = |id: &str| describe(trial, id);
        let instruction = match event {
            SimEvent::CoverBlocks { covers, shuffle_blocks, .. } => {
                let covers: Vec<String> =
                    covers.iter().map(|c| format!("cover {} with {}", name(&c.block), name(&c.cup))).collect();
                let shuffle = if *shuffle_blocks {
                    "Swap the covered blocks' places as drawn (dashed: where each goes), then "
                } else {
                    ""
                };
                format!("{shuffle}{}, then confirm.", covers.join("; "))
            }
            SimEvent::MoveObjects { moves } => {
                let moves: Vec<String> = moves
                    .iter()
                    .map(|m| format!("move {} to ({:.2}, {:.2}) m", name(&m.id), m.position_m[0], m.position_m[1]))
                    .collect();
                format!("{}, then confirm.", moves.join("; "))
            }
        };
        let label = format!("event-{k}");
        let top_down_svg = svg(&objects, &format!("{episode}: {label}"));
        let camera_png = render(view, &trial.scene, Some(event), trial.seed);
        Self { episode: episode.into(), label, instruction, objects, top_down_svg, camera_png }
    }
}

fn render(view: Option<&ViewRenderer>, scene: &SceneSpec, event: Option<&SimEvent>, seed: u64) -> Option<Vec<u8>> {
    let view = view?;
    match view(scene, event, seed) {
        Ok(png) => Some(png),
        Err(e) => {
            tracing::warn!(error = %e, "rendering the camera's view of the layout failed");
            None
        }
    }
}

/// `the red block `red_block``, from the trial's words for its objects.
fn describe(trial: &Trial, id: &str) -> String {
    match trial.objects.iter().find(|o| o.id == id) {
        Some(o) => format!("the {} {} `{id}`", o.color, kind_word(o.kind)),
        None => format!("`{id}`"),
    }
}

fn kind_word(kind: ObjectKind) -> &'static str {
    match kind {
        ObjectKind::Block => "block",
        ObjectKind::Cylinder => "cylinder",
        ObjectKind::Ball => "ball",
        ObjectKind::Bowl => "bowl",
        ObjectKind::Cup => "cup",
        ObjectKind::Bin => "bin",
        ObjectKind::Plate => "plate",
    }
}

fn objects(trial: &Trial, event: Option<&SimEvent>) -> Vec<LayoutObject> {
    let (moved, involved): (Vec<(String, [f64; 2])>, Vec<String>) = match event {
        Some(SimEvent::MoveObjects { moves }) => {
            (moves.iter().map(|m| (m.id.clone(), m.position_m)).collect(), moves.iter().map(|m| m.id.clone()).collect())
        }
        Some(SimEvent::CoverBlocks { covers, .. }) => {
            (Vec::new(), covers.iter().flat_map(|c| [c.block.clone(), c.cup.clone()]).collect())
        }
        None => (Vec::new(), Vec::new()),
    };
    trial
        .scene
        .objects
        .iter()
        .map(|o| {
            let words = trial.objects.iter().find(|w| w.id == o.id);
            LayoutObject {
                id: o.id.clone(),
                description: words
                    .map_or_else(|| kind_word(o.kind).to_owned(), |w| format!("{} {}", w.color, kind_word(o.kind))),
                kind: o.kind,
                color_rgb: o.color_rgb,
                size_m: o.size_m,
                position_m: o.position_m,
                yaw_rad: o.yaw_rad,
                move_to_m: moved.iter().find(|(id, _)| id == &o.id).map(|(_, p)| *p),
                highlighted: involved.contains(&o.id),
            }
        })
        .collect()
}

/// Pixels per metre of the drawing, and the table area it shows (base frame, metres).
const PX_PER_M: f64 = 800.0;
const X_RANGE_M: [f64; 2] = [0.15, 0.85];
const Y_RANGE_M: [f64; 2] = [-0.45, 0.45];

/// Drawing coordinates of a base-frame point: the robot at the bottom, x up the page,
/// y to the left (as seen from behind the robot).
fn to_px(p: [f64; 2]) -> (f64, f64) {
    ((Y_RANGE_M[1] - p[1]) * PX_PER_M + 20.0, (X_RANGE_M[1] - p[0]) * PX_PER_M + 30.0)
}

fn svg(objects: &[LayoutObject], title: &str) -> String {
    let w = (Y_RANGE_M[1] - Y_RANGE_M[0]) * PX_PER_M + 40.0;
    let h = (X_RANGE_M[1] - X_RANGE_M[0]) * PX_PER_M + 70.0;
    let mut s = String::new();
    let _ = write!(
        s,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}" font-family="sans-serif" font-size="12">"##
    );
    let (tx0, ty0) = to_px([X_RANGE_M[1], Y_RANGE_M[1]]);
    let _ = write!(
        s,
        r##"<rect x="{tx0:.1}" y="{ty0:.1}" width="{:.1}" height="{:.1}" fill="#c8c4bc" stroke="#888"/>"##,
        (Y_RANGE_M[1] - Y_RANGE_M[0]) * PX_PER_M,
        (X_RANGE_M[1] - X_RANGE_M[0]) * PX_PER_M
    );
    let _ = write!(s, r##"<text x="10" y="18" font-size="14">{}</text>"##, escape(title));
    // The robot base (x = 0) is below the drawn area: an arrow marks its direction.
    let (bx, by) = to_px([X_RANGE_M[0], 0.0]);
    let _ = write!(
        s,
        r##"<text x="{bx:.1}" y="{:.1}" text-anchor="middle">robot base (x = 0) ↓ · grid 10 cm</text>"##,
        by + 25.0
    );
    let mut x = (X_RANGE_M[0] * 10.0).ceil() / 10.0;
    while x <= X_RANGE_M[1] + 1e-9 {
        let (x0, y0) = to_px([x, Y_RANGE_M[1]]);
        let (x1, _) = to_px([x, Y_RANGE_M[0]]);
        let _ = write!(
            s,
            r##"<line x1="{x0:.1}" y1="{y0:.1}" x2="{x1:.1}" y2="{y0:.1}" stroke="#aaa" stroke-width="0.5"/>"##
        );
        x += 0.1;
    }
    let mut y = (Y_RANGE_M[0] * 10.0).ceil() / 10.0;
    while y <= Y_RANGE_M[1] + 1e-9 {
        let (x0, y0) = to_px([X_RANGE_M[1], y]);
        let (_, y1) = to_px([X_RANGE_M[0], y]);
        let _ = write!(
            s,
            r##"<line x1="{x0:.1}" y1="{y0:.1}" x2="{x0:.1}" y2="{y1:.1}" stroke="#aaa" stroke-width="0.5"/>"##
        );
        y += 0.1;
    }
    for o in objects {
        shape(&mut s, o, o.position_m, false);
        if let Some(to) = o.move_to_m {
            shape(&mut s, o, to, true);
            let (ax, ay) = to_px(o.position_m);
            let (bx, by) = to_px(to);
            let _ = write!(
                s,
                r##"<line x1="{ax:.1}" y1="{ay:.1}" x2="{bx:.1}" y2="{by:.1}" stroke="#222" stroke-width="1.5" stroke-dasharray="4 3"/>"##
            );
        }
        let (lx, ly) = to_px(o.position_m);
        let _ = write!(
            s,
            r##"<text x="{lx:.1}" y="{:.1}" text-anchor="middle">{}</text>"##,
            ly + 0.5 * o.size_m[1].max(o.size_m[0]) * PX_PER_M + 14.0,
            escape(&o.id)
        );
    }
    s.push_str("</svg>\n");
    s
}

fn shape(s: &mut String, o: &LayoutObject, at: [f64; 2], dashed: bool) {
    let (cx, cy) = to_px(at);
    let fill = if dashed {
        "none".to_owned()
    } else {
        format!("rgb({},{},{})", o.color_rgb[0], o.color_rgb[1], o.color_rgb[2])
    };
    let stroke_width = if o.highlighted { 3.0 } else { 1.0 };
    let dash = if dashed { r#" stroke-dasharray="5 3""# } else { "" };
    let round = matches!(
        o.kind,
        ObjectKind::Cylinder | ObjectKind::Ball | ObjectKind::Bowl | ObjectKind::Cup | ObjectKind::Plate
    );
    if round {
        let r = 0.5 * o.size_m[0] * PX_PER_M;
        let _ = write!(
            s,
            r##"<circle cx="{cx:.1}" cy="{cy:.1}" r="{r:.1}" fill="{fill}" stroke="#111" stroke-width="{stroke_width}"{dash}/>"##
        );
    } else {
        let (wx, wy) = (o.size_m[1] * PX_PER_M, o.size_m[0] * PX_PER_M);
        // Drawing axes are (-y, -x): a yaw about base z turns the other way on the page.
        let deg = -o.yaw_rad.to_degrees();
        let _ = write!(
            s,
            r##"<rect x="{:.1}" y="{:.1}" width="{wx:.1}" height="{wy:.1}" fill="{fill}" stroke="#111" stroke-width="{stroke_width}"{dash} transform="rotate({deg:.1} {cx:.1} {cy:.1})"/>"##,
            cx - 0.5 * wx,
            cy - 0.5 * wy
        );
    }
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use gam_scenarios::Variant;

    fn restore_trial() -> Trial {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../scenarios/tasks/restore_layout.toml");
        let sc = gam_scenarios::load_file(std::path::Path::new(path)).unwrap();
        sc.trial(Variant::Id, 0, sc.trial_seed(0, Variant::Id, 0)).unwrap()
    }

    #[test]
    fn set_up_and_event_layouts_name_every_object_and_move() {
        let trial = restore_trial();
        let setup = Layout::set_up(&trial, "restore_layout/id/0", None);
        assert_eq!(setup.objects.len(), trial.scene.objects.len());
        for o in &trial.scene.objects {
            assert!(setup.instruction.contains(&o.id), "{}", setup.instruction);
            assert!(setup.top_down_svg.contains(&format!(">{}<", o.id)), "the drawing labels {}", o.id);
        }
        assert!(setup.top_down_svg.starts_with("<svg") && setup.top_down_svg.ends_with("</svg>\n"));
        let (k, event) = trial.events.iter().enumerate().next().map(|(k, e)| (k, e.event.clone())).unwrap();
        let ev = Layout::event(&trial, "restore_layout/id/0", k, &event, None);
        let SimEvent::MoveObjects { moves } = &event else { panic!("restore_layout moves objects") };
        for m in moves {
            assert!(ev.instruction.contains(&format!("`{}`", m.id)), "{}", ev.instruction);
            let o = ev.objects.iter().find(|o| o.id == m.id).unwrap();
            assert_eq!(o.move_to_m, Some(m.position_m));
            assert!(o.highlighted);
        }
        assert!(ev.top_down_svg.contains("stroke-dasharray"), "moves are drawn dashed");
        assert!(ev.instruction.contains("the red block `red_block`"), "{}", ev.instruction);
    }

    #[test]
    fn the_renderer_is_used_and_its_failure_is_not_fatal() {
        let trial = restore_trial();
        let ok: ViewRenderer = Arc::new(|_, _, _| Ok(vec![1, 2, 3]));
        assert_eq!(Layout::set_up(&trial, "e", Some(&ok)).camera_png, Some(vec![1, 2, 3]));
        let failing: ViewRenderer = Arc::new(|_, _, _| Err("no renderer".into()));
        assert_eq!(Layout::set_up(&trial, "e", Some(&failing)).camera_png, None);
    }
}
