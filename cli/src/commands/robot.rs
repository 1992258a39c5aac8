//! `gam robot check`: the camera-calibration check against a live robot (or world):
//! projects the robot's URDF silhouette at the current joint state with the calibration
//! the robot advertises over the live frame, prints the mismatch and the camera offset
//! that would remove it, and writes the overlay as a PNG.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use gam_bus as bus;
use gam_bus::world::WorldClient;
use serde::Serialize;

use crate::bus_args::BusArgs;

#[derive(Debug, clap::Args)]
pub struct CheckArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    /// The robot's URDF instead of the one `robot/info` carries.
    #[arg(long, value_name = "FILE")]
    pub urdf: Option<PathBuf>,
    /// Where to write the overlay (red: the advertised calibration's silhouette, green:
    /// the corrected one, yellow: both).
    #[arg(long, value_name = "FILE", default_value = "calibration-check.png")]
    pub out: PathBuf,
    /// Exit with status 1 when the estimated camera offset is larger than this, mm.
    #[arg(long, default_value_t = 5.0)]
    pub tolerance_mm: f64,
    /// Print the result as one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// How long to wait for the robot to be alive, seconds.
    #[arg(long, default_value_t = 30.0)]
    pub wait_s: f64,
}

/// The result as `--json` prints it.
#[derive(Debug, Serialize)]
struct Report {
    camera: String,
    silhouette_px: usize,
    mismatch_share: f64,
    offset_base_m: [f64; 3],
    offset_mm: f64,
    corrected_mismatch_share: f64,
    points_used: usize,
    residual_rms_m: f64,
    overlay: PathBuf,
    within_tolerance: bool,
}

/// The command's output is its report on stdout.
#[allow(clippy::print_stdout)]
pub fn check(args: CheckArgs) -> Result<()> {
    anyhow::ensure!(
        args.tolerance_mm.is_finite() && args.tolerance_mm > 0.0,
        "--tolerance-mm must be > 0, got {}",
        args.tolerance_mm
    );
    let keys = args.bus.keys()?;
    let mut bus_config = args.bus.config("tcp/127.0.0.1:0");
    if bus_config.connect.is_empty() && bus_config.config_file.is_none() {
        bus_config.connect = vec![format!("tcp/127.0.0.1:{}", bus::DEFAULT_PORT)];
    }
    let report = super::runtime()?.block_on(async {
        let session = bus::open(&bus_config).await.context("opening the zenoh session")?;
        let world = WorldClient::new(session.clone(), keys.clone(), gam_core::wire::DEFAULT_CAMERA);
        world
            .wait_alive(Duration::from_secs_f64(args.wait_s.max(0.1)))
            .await
            .with_context(|| format!("waiting for the robot under {}", keys.namespace()))?;
        let info = world.info_or_assumed(super::serve::INFO_TIMEOUT).await.context("asking for robot/info")?;
        let world = world.with_info(&info);
        let mut robot = super::serve::robot_model(&info, args.urdf.as_deref(), "the calibration check")?;
        let state = world.state().await.context("reading robot/state")?;
        let frame = world.frame(false).await.context("reading a camera frame")?;
        // The advertised calibration: robot/info's, or the frame header's without it.
        let camera = info.cameras.first().map_or_else(|| frame.camera(), |c| c.model.clone());
        let result =
            gam_perception::check_calibration(&mut robot, &camera, &frame, &state.q_rad, state.gripper_width_m)
                .with_context(|| format!("checking the calibration of camera `{}`", camera.name))?;
        session.close().await.map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
        let img = image::RgbImage::from_raw(result.width_px, result.height_px, result.overlay_rgb.clone())
            .context("the overlay has the wrong size")?;
        img.save(&args.out).with_context(|| format!("writing {}", args.out.display()))?;
        let offset_mm = result.offset_norm_m() * 1e3;
        Ok::<_, anyhow::Error>(Report {
            camera: camera.name.clone(),
            silhouette_px: result.silhouette_px,
            mismatch_share: result.mismatch_share,
            offset_base_m: result.offset_base_m,
            offset_mm,
            corrected_mismatch_share: result.corrected_mismatch_share,
            points_used: result.points_used,
            residual_rms_m: result.residual_rms_m,
            overlay: args.out.clone(),
            within_tolerance: offset_mm <= args.tolerance_mm,
        })
    })?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        let o = report.offset_base_m;
        println!("calibration check of camera `{}` ({})", report.camera, keys.namespace());
        println!(
            "  silhouette: {} px; {:.1}% of it has no depth-consistent pixel under it",
            report.silhouette_px,
            100.0 * report.mismatch_share
        );
        println!(
            "  advertised camera position is off by ({:+.4}, {:+.4}, {:+.4}) m (base frame): {:.1} mm",
            o[0], o[1], o[2], report.offset_mm
        );
        println!(
            "  corrected by it, the mismatch is {:.1}% ({} points, residual {:.1} mm RMS)",
            100.0 * report.corrected_mismatch_share,
            report.points_used,
            1e3 * report.residual_rms_m
        );
        println!("  overlay: {} (red: advertised, green: corrected, yellow: both)", report.overlay.display());
    }
    if !report.within_tolerance {
        anyhow::bail!(
            "the camera calibration is off by {:.1} mm (more than --tolerance-mm {}): subtract ({:+.4}, {:+.4}, {:+.4}) m \
             from the advertised T_base_camera translation",
            report.offset_mm,
            args.tolerance_mm,
            report.offset_base_m[0],
            report.offset_base_m[1],
            report.offset_base_m[2]
        );
    }
    Ok(())
}
