//! `gam bench physics`: milliseconds of simulation per control period in the physics world
//! (the robot and eight objects, one thread), beside the kinematic world on the same motion.

use std::time::Instant;

use anyhow::Result;
use gam_core::nalgebra::Vector3;
use gam_core::robot::RobotModel;
use gam_core::wire::{ActionTarget, SceneSpec};
use gam_sim::script::{pick_and_place, top_down, Motion};
use gam_sim::world::{World, WorldConfig, WorldKind};

#[derive(Debug, clap::Args)]
pub struct BenchPhysicsArgs {
    /// Times to run the motion (a pick and place, a sweep, a hold) in each world.
    #[arg(long, default_value_t = 5)]
    pub rounds: usize,
}

/// The benchmark scene: the sorting scene's two bowls and two blocks and four more
/// objects, eight in all.
fn scene() -> SceneSpec {
    use gam_core::wire::{ObjectKind, ObjectSpec};
    let mut s = gam_sim::scenes::sort_into_bowls();
    let extra = [
        ("cup", ObjectKind::Cup, [0.08, 0.08, 0.09], [0.62, -0.3]),
        ("ball", ObjectKind::Ball, [0.05; 3], [0.66, 0.3]),
        ("cyl", ObjectKind::Cylinder, [0.04, 0.04, 0.08], [0.35, 0.32]),
        ("plate", ObjectKind::Plate, [0.12, 0.12, 0.015], [0.33, -0.32]),
    ];
    for (id, kind, size_m, position_m) in extra {
        s.objects.push(ObjectSpec {
            id: id.into(),
            kind,
            color_rgb: [180, 180, 60],
            size_m,
            position_m,
            yaw_rad: 0.0,
            mass_kg: None,
            friction: None,
        });
    }
    s.objects.truncate(8);
    s
}

/// The motion: pick the first block into the second bowl, then hold still.
fn motion(world: &World, robot: &mut RobotModel) -> Result<Vec<ActionTarget>> {
    let objects = world.objects();
    let (block, bowl) = (&objects[0], &objects[3]);
    let c = bowl.box_base.center_m;
    let mut targets = pick_and_place(
        robot,
        world.state().q_rad,
        world.control_period_s(),
        &block.box_base,
        [c[0], c[1]],
        bowl.size_m[2] + 0.02,
    )?;
    let last = targets.last().map_or(world.state().q_rad, |t| t.q_rad);
    let open = robot.max_gripper_width_m();
    let mut m = Motion::new(robot, last, open, world.control_period_s());
    m.move_to(&top_down(Vector3::new(0.45, 0.0, 0.3), 0.0))?;
    m.gripper(open, 20);
    targets.extend(m.finish());
    Ok(targets)
}

/// Times every control period of `targets` in a world of `kind`, `rounds` times.
fn time_periods(kind: WorldKind, scene: &SceneSpec, rounds: usize) -> Result<(Vec<f64>, usize)> {
    let mut robot = RobotModel::panda()?;
    let mut ms = Vec::new();
    let mut periods = 0;
    for _ in 0..rounds {
        let mut world = World::new(WorldConfig { kind, ..WorldConfig::panda()? });
        world.reset(scene, 0).map_err(|e| anyhow::anyhow!("{e}"))?;
        let targets = motion(&world, &mut robot)?;
        periods = targets.len();
        for t in &targets {
            let start = Instant::now();
            world.execute(std::slice::from_ref(t)).map_err(|e| anyhow::anyhow!("{e}"))?;
            ms.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok((ms, periods))
}

#[allow(clippy::print_stdout)]
pub fn bench_physics(args: BenchPhysicsArgs) -> Result<()> {
    anyhow::ensure!(args.rounds > 0, "--rounds must be at least 1");
    let scene = scene();
    let period_s = WorldConfig::panda()?.control_period_s;
    println!(
        "physics: robot + {} objects, {:.0} Hz physics ({} steps per {period_s} s control period), one thread",
        scene.objects.len(),
        gam_sim::physics::PHYSICS_RATE_HZ,
        (period_s * gam_sim::physics::PHYSICS_RATE_HZ).round()
    );
    for kind in [WorldKind::Kinematic, WorldKind::Physics] {
        let (mut ms, periods) = time_periods(kind, &scene, args.rounds)?;
        ms.sort_by(f64::total_cmp);
        let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
        let mean = ms.iter().sum::<f64>() / ms.len() as f64;
        let realtime = period_s * 1e3 / mean;
        println!(
            "  {kind:<9} {} periods x {} rounds: mean {mean:.3} ms, median {:.3} ms, p99 {:.3} ms, max {:.3} ms per period; {realtime:.0}x real time{}",
            periods,
            args.rounds,
            at(0.5),
            at(0.99),
            at(1.0),
            if kind == WorldKind::Physics { " (target: mean under 2 ms, 50x)" } else { "" }
        );
    }
    Ok(())
}
