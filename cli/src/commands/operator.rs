//! The person at a real robot, for `--evaluator operator`: the terminal operator
//! (questions on stderr, answers on stdin; layouts written as files it names) and the
//! renderer of a layout's camera view (the embedded renderer with the robot's advertised
//! calibration).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use gam_core::robot::RobotModel;
use gam_core::wire::RobotInfo;
use gam_orchestrator::evaluator::Operator;
use gam_orchestrator::layout::{Layout, ViewRenderer};
use gam_sim::world::{World, WorldConfig};

/// A person at this terminal. Layouts are written under `dir` as
/// `<episode>/<label>.svg` (the top-down drawing) and `<label>.png` (the camera's view).
pub(crate) struct TerminalOperator {
    pub dir: PathBuf,
}

impl TerminalOperator {
    /// Writes `layout`'s drawings and returns their paths.
    fn write(&self, layout: &Layout) -> Result<Vec<PathBuf>, String> {
        let dir = self.dir.join(layout.episode.replace(['/', '\\'], "_"));
        std::fs::create_dir_all(&dir).map_err(|e| format!("creating {}: {e}", dir.display()))?;
        let mut out = Vec::new();
        let svg = dir.join(format!("{}.svg", layout.label));
        std::fs::write(&svg, &layout.top_down_svg).map_err(|e| format!("writing {}: {e}", svg.display()))?;
        out.push(svg);
        if let Some(png) = &layout.camera_png {
            let p = dir.join(format!("{}.png", layout.label));
            std::fs::write(&p, png).map_err(|e| format!("writing {}: {e}", p.display()))?;
            out.push(p);
        }
        Ok(out)
    }
}

impl Operator for TerminalOperator {
    fn ask(&self, question: &str) -> Result<String, String> {
        use std::io::{BufRead, Write};
        let mut err = std::io::stderr();
        let _ = write!(err, "{question} ");
        let _ = err.flush();
        let mut line = String::new();
        std::io::stdin().lock().read_line(&mut line).map_err(|e| format!("reading the terminal: {e}"))?;
        Ok(line.trim().to_lowercase())
    }

    /// The login name of the person at the terminal (`$USER`), else `operator`.
    fn who(&self) -> String {
        std::env::var("USER").ok().filter(|u| !u.trim().is_empty()).unwrap_or_else(|| "operator".into())
    }

    fn set_up(&self, layout: &Layout) -> Result<(), String> {
        let files = self.write(layout)?;
        let mut text = format!("\n== {} ({}) ==\n{}\n", layout.episode, layout.label, layout.instruction);
        for o in &layout.objects {
            let to = o.move_to_m.map(|t| format!(" -> ({:.3}, {:.3})", t[0], t[1])).unwrap_or_default();
            text.push_str(&format!(
                "  {:<16} {:<16} at ({:.3}, {:.3}) m, yaw {:.0} deg{to}\n",
                o.id,
                o.description,
                o.position_m[0],
                o.position_m[1],
                o.yaw_rad.to_degrees()
            ));
        }
        for f in files {
            text.push_str(&format!("  drawing: {}\n", f.display()));
        }
        self.ask(&format!("{text}Press Enter when the table matches.")).map(|_| ())
    }
}

/// The terminal operator of a run: layouts under `<run>/operator` when there is a run
/// directory, else under the system's temporary directory.
pub(crate) fn terminal_operator(record_dir: Option<&Path>) -> Arc<dyn Operator> {
    let dir = record_dir.map_or_else(
        || std::env::temp_dir().join(format!("gam-operator-{}", std::process::id())),
        |d| d.join("operator"),
    );
    Arc::new(TerminalOperator { dir })
}

/// Renders a layout as the robot's camera would see it: the embedded renderer, the
/// robot model, and the first camera of `info` with the calibration it advertises.
pub(crate) fn view_renderer(info: &RobotInfo, robot: &RobotModel) -> anyhow::Result<ViewRenderer> {
    let mut config = WorldConfig::panda()?;
    config.robot = robot.clone();
    if let Some(c) = info.cameras.first() {
        config.camera = c.model.clone();
    }
    let config = std::sync::Mutex::new(config);
    Ok(Arc::new(move |scene, event, seed| {
        let config = config.lock().map_err(|_| "the renderer's lock is poisoned".to_owned())?.clone();
        let mut world = World::new(config);
        world.reset(scene, seed).map_err(|e| format!("the layout's scene: {e}"))?;
        if let Some(e) = event {
            world.apply_event(e).map_err(|e| format!("the layout's event: {e}"))?;
        }
        let frame = world.frame();
        let img = image::RgbImage::from_raw(frame.rgb.width_px, frame.rgb.height_px, frame.rgb.data)
            .ok_or("the rendered image has the wrong size")?;
        let mut png = std::io::Cursor::new(Vec::new());
        img.write_to(&mut png, image::ImageFormat::Png).map_err(|e| format!("encoding the view: {e}"))?;
        Ok(png.into_inner())
    }))
}
