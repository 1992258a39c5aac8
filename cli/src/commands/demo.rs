//! `gam demo`: the embedded world and the GAM skill served over zenoh in this process,
//! and a client that sorts the four blocks into bowls by sending one skill goal per
//! block. Targets are chosen as 2D points on the visible pixels of each object's
//! instance mask (an oracle selection); everything else (tracking, grounding, observation,
//! expert head, lockstep execution) is the real pipeline. Frames are written as PNG.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use gam_bus::skill::SkillClient;
use gam_bus::world::WorldClient;
use gam_bus::{self as bus, BusConfig};
use gam_core::keys::KeySpace;
use gam_core::skill_wire::{FrameRef, Outcome, SkillGoal, SkillLimits, SkillTarget};
use gam_core::wire::{Frame, ObjectTruth, Predicate, PROTOCOL_VERSION};
use gam_sim::server::WorldServer;
use gam_sim::world::{World, WorldConfig};

use super::serve::SkillComponents;

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Where the frames go.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    #[command(flatten)]
    pub skill: SkillComponents,
}

fn save_png(frame: &Frame, path: &Path) -> Result<()> {
    let img = image::RgbImage::from_raw(frame.rgb.width_px, frame.rgb.height_px, frame.rgb.data.clone())
        .context("frame size does not match its pixels")?;
    img.save(path).with_context(|| format!("writing {}", path.display()))
}

/// A visible pixel of the object (what an oracle selection would point at).
fn point_on(frame: &Frame, o: &ObjectTruth) -> Result<gam_core::PixelPoint> {
    gam_planners::visible_point(frame, o.instance_id).with_context(|| format!("`{}` is not visible", o.id))
}

#[allow(clippy::print_stdout)]
pub fn run(args: DemoArgs) -> Result<()> {
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    super::runtime()?.block_on(async move {
        let session = bus::open(&BusConfig::default()).await?;
        let keys = KeySpace::default();
        let server = WorldServer::start(&session, World::new(WorldConfig::panda()?), keys.clone()).await?;
        let world = WorldClient::new(session.clone(), keys.clone(), "front");
        world.reset(&gam_sim::scenes::sort_into_bowls(), 0).await?;
        let served = super::serve::start_gam_skill(&session, &keys, &args.skill).await?;
        let skill = SkillClient::new(session.clone(), keys.clone(), "gam");
        skill.wait_alive(std::time::Duration::from_secs(10)).await?;
        save_png(&world.frame(false).await?, &args.out.join("before.png"))?;
        let mut placed = 0;
        let pairs = [
            ("block_red", "bowl_red"),
            ("block_green", "bowl_green"),
            ("block_blue", "bowl_blue"),
            ("block_yellow", "bowl_green"),
        ];
        for (i, (block, bowl)) in pairs.iter().enumerate() {
            let truth = world.truth(&[]).await?;
            let frame = world.frame(true).await?;
            let find =
                |id: &str| truth.objects.iter().find(|o| o.id == id).cloned().with_context(|| format!("no `{id}`"));
            let (b, w) = (find(block)?, find(bowl)?);
            let target = |role: &str, label: &str, p| SkillTarget {
                role: role.into(),
                label: label.into(),
                frame: FrameRef { camera: "front".into(), seq: Some(frame.header.seq) },
                points: vec![p],
                box_2d: None,
            };
            let goal = SkillGoal {
                v: PROTOCOL_VERSION,
                goal_id: format!("demo-{i}"),
                operation: format!(
                    "pick up the {} and place it in the {}",
                    block.replace('_', " "),
                    bowl.replace('_', " ")
                ),
                targets: vec![
                    target("object", block, point_on(&frame, &b)?),
                    target("destination", bowl, point_on(&frame, &w)?),
                ],
                limits: SkillLimits::default(),
                preempt: false,
                report_clouds: false,
            };
            let result = skill.run(&goal, |_| {}).await?;
            let inside =
                world.truth(&[Predicate::Inside { object: (*block).into(), container: (*bowl).into() }]).await?.values
                    [0];
            placed += usize::from(inside);
            println!(
                "{}: {:?}{} after {} chunks; inside({block}, {bowl}) = {inside}",
                goal.operation,
                result.outcome,
                result.cause.map(|c| format!(" ({})", c.as_str())).unwrap_or_default(),
                result.chunks
            );
            if result.outcome != Outcome::Succeeded {
                println!("  {}", result.message);
            }
        }
        save_png(&world.frame(false).await?, &args.out.join("after.png"))?;
        println!("{placed}/{} blocks in their bowls; frames in {}", pairs.len(), args.out.display());
        drop(served);
        server.shutdown();
        session.close().await.map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
        Ok(())
    })
}
