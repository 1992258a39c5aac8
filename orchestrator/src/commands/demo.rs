//! `gam demo`: the embedded world served over zenoh in this process, and a scripted
//! pick-and-place (IK on the true poses) driving it through the same protocol a robot
//! bridge serves. It writes the camera frames before and after as PNG.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use gam_core::bus::{self, BusConfig};
use gam_core::keys::KeySpace;
use gam_core::robot::RobotModel;
use gam_core::wire::{Frame, Predicate};
use gam_core::world_client::WorldClient;
use gam_sim::server::WorldServer;
use gam_sim::world::{World, WorldConfig};

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Where the frames go.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// The block to move.
    #[arg(long, default_value = "block_red")]
    pub object: String,
    /// The bowl to put it in.
    #[arg(long, default_value = "bowl_red")]
    pub into: String,
}

fn save_png(frame: &Frame, path: &Path) -> Result<()> {
    let img = image::RgbImage::from_raw(frame.rgb.width_px, frame.rgb.height_px, frame.rgb.data.clone())
        .context("frame size does not match its pixels")?;
    img.save(path).with_context(|| format!("writing {}", path.display()))
}

#[allow(clippy::print_stdout)]
pub fn run(args: DemoArgs) -> Result<()> {
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    super::runtime()?.block_on(async move {
        let session = bus::open(&BusConfig::default()).await?;
        let keys = KeySpace::default();
        let server = WorldServer::start(&session, World::new(WorldConfig::panda()?), keys.clone()).await?;
        let world = WorldClient::new(session.clone(), keys, "front");
        let reply = world.reset(&gam_sim::scenes::sort_into_bowls(), 0).await?;
        let find = |id: &str| reply.objects.iter().find(|o| o.id == id).cloned();
        let object = find(&args.object).with_context(|| format!("no object `{}` in the scene", args.object))?;
        let bowl = find(&args.into).with_context(|| format!("no object `{}` in the scene", args.into))?;
        save_png(&world.frame(false).await?, &args.out.join("before.png"))?;
        let mut robot = RobotModel::panda()?;
        let dest = bowl.box_base.center_m;
        let targets = gam_sim::script::pick_and_place(
            &mut robot,
            reply.state.q_rad,
            reply.control_period_s,
            &object.box_base,
            [dest[0], dest[1]],
            bowl.box_base.center_m[2] + 0.02,
        )?;
        for chunk in targets.chunks(16) {
            let r = world.execute(chunk).await?;
            println!(
                "executed {} steps: t = {:.1} s, gripper {:.3} m",
                r.executed_steps, r.state.stamp_s, r.state.gripper_width_m
            );
        }
        let truth =
            world.truth(&[Predicate::Inside { object: args.object.clone(), container: args.into.clone() }]).await?;
        save_png(&world.frame(false).await?, &args.out.join("after.png"))?;
        println!("inside({}, {}) = {}; frames in {}", args.object, args.into, truth.values[0], args.out.display());
        server.shutdown();
        session.close().await.map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
        anyhow::ensure!(truth.values[0], "the object did not end up inside the container");
        Ok(())
    })
}
