//! `gam bench ...`: benchmark figures, printed.

use std::time::Instant;

use anyhow::Result;
use gam_sim::world::{World, WorldConfig};

#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    /// Frames to render.
    #[arg(long, default_value_t = 100)]
    pub frames: usize,
}

/// Median, 90th percentile and minimum of samples (milliseconds).
fn summary(mut ms: Vec<f64>) -> (f64, f64, f64) {
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.9), ms[0])
}

#[allow(clippy::print_stdout)]
pub fn render(args: RenderArgs) -> Result<()> {
    anyhow::ensure!(args.frames > 0, "--frames must be at least 1");
    let mut world = World::new(WorldConfig::panda()?);
    let scene = gam_sim::scenes::sort_into_bowls();
    world.reset(&scene, 0).map_err(|e| anyhow::anyhow!("{e}"))?;
    let _ = world.render_now(); // warm the mesh cache
    let mut ms = Vec::with_capacity(args.frames);
    for _ in 0..args.frames {
        let t = Instant::now();
        let frame = world.render_now();
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(&frame);
    }
    let (p50, p90, min) = summary(ms);
    let c = world.camera().intrinsics;
    println!(
        "render {}x{} rgb+depth+instance, robot + table + {} objects, {} frames on one thread: median {p50:.2} ms, p90 {p90:.2} ms, min {min:.2} ms (target <= 10 ms)",
        c.width_px,
        c.height_px,
        scene.objects.len(),
        args.frames
    );
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct SkillRttArgs {
    /// Goals to send.
    #[arg(long, default_value_t = 300)]
    pub goals: usize,
}

/// A skill that answers at once: one feedback, then the result. It measures the
/// protocol (goal -> accepted -> feedback over loopback TCP), not a policy.
struct EchoSkill;

#[async_trait::async_trait]
impl gam_bus::skill::Skill for EchoSkill {
    async fn validate(&self, _goal: &gam_core::skill_wire::SkillGoal) -> Result<(), gam_core::wire::ErrorReply> {
        Ok(())
    }

    async fn run(
        &self,
        goal: gam_core::skill_wire::SkillGoal,
        ctx: gam_bus::skill::GoalContext,
    ) -> gam_core::skill_wire::SkillResult {
        use gam_core::skill_wire::{Phase, SkillFeedback, SkillResult};
        ctx.send_feedback(SkillFeedback {
            goal_id: goal.goal_id.clone(),
            chunk_index: 0,
            phase: Phase::Approach,
            grounded: Vec::new(),
            prompts: Vec::new(),
            frame_seq: 0,
            state: gam_core::wire::RobotState {
                v: gam_core::PROTOCOL_VERSION,
                seq: 0,
                stamp_s: 0.0,
                q_rad: gam_core::robot::PANDA_READY_Q,
                gripper_width_m: 0.08,
            },
            executed: Vec::new(),
            clouds: Vec::new(),
        });
        SkillResult::succeeded(&goal.goal_id, 1, 0.0)
    }
}

/// Goal -> first feedback of `goals` goals (after 20 unmeasured ones), milliseconds, sorted.
async fn time_goals(client: &gam_bus::skill::SkillClient, goals: usize) -> Result<Vec<f64>> {
    use gam_bus::skill::GoalEvent;
    use gam_core::skill_wire::{FrameRef, SkillGoal, SkillLimits, SkillTarget};
    let mut ms = Vec::with_capacity(goals);
    for i in 0..goals + 20 {
        let goal = SkillGoal {
            v: gam_core::PROTOCOL_VERSION,
            goal_id: format!("b{i}"),
            operation: "bench".into(),
            targets: vec![SkillTarget {
                role: "object".into(),
                label: String::new(),
                frame: FrameRef { camera: "front".into(), seq: None },
                points: vec![gam_core::PixelPoint::new(1.0, 1.0)],
                box_2d: None,
            }],
            limits: SkillLimits::default(),
            preempt: false,
            report_clouds: false,
        };
        let t = Instant::now();
        let mut handle = client.send(&goal).await?;
        let first = handle.next().await?;
        let dt = t.elapsed().as_secs_f64() * 1e3;
        anyhow::ensure!(matches!(first, GoalEvent::Feedback(_)), "expected feedback first");
        handle.result().await?;
        if i >= 20 {
            ms.push(dt);
        }
    }
    ms.sort_by(f64::total_cmp);
    Ok(ms)
}

/// Put -> subscriber callback -> put back -> the waiting task, `n` round trips (after 20
/// unmeasured ones), milliseconds, sorted: what zenoh itself costs on these sessions.
async fn zenoh_floor(server: &zenoh::Session, client: &zenoh::Session, n: usize) -> Result<Vec<f64>> {
    use zenoh::qos::CongestionControl;
    use zenoh::Wait;
    let zerr = |e: zenoh::Error| anyhow::anyhow!("{e}");
    let pong = std::sync::Arc::new(
        server
            .declare_publisher("bench/floor/pong")
            .express(true)
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(zerr)?,
    );
    let echo = pong.clone();
    let _echo = server
        .declare_subscriber("bench/floor/ping")
        .callback(move |sample| {
            let _ = echo.put(sample.payload().clone()).wait();
        })
        .await
        .map_err(zerr)?;
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
    let _pongs = client
        .declare_subscriber("bench/floor/pong")
        .callback(move |sample| {
            let _ = tx.send(sample.payload().len());
        })
        .await
        .map_err(zerr)?;
    let ping = client
        .declare_publisher("bench/floor/ping")
        .express(true)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(zerr)?;
    let deadline = std::time::Duration::from_secs(10);
    // The subscriptions propagate to the other session asynchronously.
    let started = Instant::now();
    while !(ping.matching_status().await.map_err(zerr)?.matching()
        && pong.matching_status().await.map_err(zerr)?.matching())
    {
        anyhow::ensure!(started.elapsed() < deadline, "the floor's echo subscriber never matched");
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    }
    let mut ms = Vec::with_capacity(n);
    for i in 0..n + 20 {
        let t = Instant::now();
        ping.put(vec![0_u8; 64]).await.map_err(zerr)?;
        tokio::time::timeout(deadline, rx.recv())
            .await
            .map_err(|_| anyhow::anyhow!("no pong within {} s (round trip {i})", deadline.as_secs()))?
            .ok_or_else(|| anyhow::anyhow!("the pong subscriber closed"))?;
        if i >= 20 {
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    ms.sort_by(f64::total_cmp);
    Ok(ms)
}

#[allow(clippy::print_stdout)]
pub fn skill_rtt(args: SkillRttArgs) -> Result<()> {
    use gam_bus::skill::{SkillClient, SkillServer};
    use gam_bus::{self as bus, BusConfig};
    anyhow::ensure!(args.goals > 0, "--goals must be at least 1");
    super::runtime()?.block_on(async move {
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        let server_session = bus::open(&BusConfig::serve_on(port)).await?;
        let client_session = bus::open(&BusConfig::connect_to(port)).await?;
        let keys = gam_core::KeySpace::new("bench/rtt")?;
        let _server = SkillServer::start(&server_session, &keys, "echo", std::sync::Arc::new(EchoSkill)).await?;
        let client = SkillClient::new(client_session.clone(), keys, "echo");
        client.wait_alive(std::time::Duration::from_secs(10)).await?;
        // The floor under both forms: a bare put, answered by a put from the other
        // session's subscriber callback, awaited by a task as the skill client awaits.
        let ms = zenoh_floor(&server_session, &client_session, args.goals).await?;
        let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
        println!(
            "zenoh floor: put -> subscriber callback -> put back over the same sessions, {} round trips: p50 {:.3} ms, p99 {:.3} ms",
            ms.len(),
            at(0.5),
            at(0.99)
        );
        // Both goal forms, the put form (what the client uses) last.
        for (form, client) in [("query form", client.clone().query_form_only()), ("put form", client)] {
            let ms = time_goals(&client, args.goals).await?;
            let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
            println!(
                "skill goal -> first feedback over loopback TCP ({form}; two sessions, echo skill, no world execute), {} goals: p50 {:.3} ms, p99 {:.3} ms",
                ms.len(),
                at(0.5),
                at(0.99)
            );
        }
        println!("(goal for the put form: p50 at most 0.15 ms, under half of benchmarks/ws_echo.py)");
        client_session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        server_session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(())
    })
}

#[derive(Debug, clap::Args)]
pub struct ObservationArgs {
    /// Observations to build.
    #[arg(long, default_value_t = 300)]
    pub iterations: usize,
}

/// Builds GAM observations for a rendered 640x480 frame of the sorting scene with four
/// grounded objects (true boxes; 2D boxes from the instance masks).
#[allow(clippy::print_stdout)]
pub fn observation(args: ObservationArgs) -> Result<()> {
    use gam_skills::observation::{GroundedObject, ObservationBuilder, ObservationConfig, ObservationInput};
    anyhow::ensure!(args.iterations > 0, "--iterations must be at least 1");
    let mut world = World::new(WorldConfig::panda()?);
    world.reset(&gam_sim::scenes::sort_into_bowls(), 0).map_err(|e| anyhow::anyhow!("{e}"))?;
    let frame = world.frame();
    let inst = frame.instance.as_ref().ok_or_else(|| anyhow::anyhow!("no instance ids"))?;
    let mut objects = Vec::new();
    for o in world.objects().iter().filter(|o| o.id.starts_with("block") || o.id == "bowl_green").take(4) {
        let w = inst.width_px as usize;
        let px: Vec<(f64, f64)> = inst
            .data
            .iter()
            .enumerate()
            .filter(|(_, &id)| id == o.instance_id)
            .map(|(i, _)| ((i % w) as f64, (i / w) as f64))
            .collect();
        let b = gam_core::Box2::around(px.iter().map(|&(x, y)| gam_core::PixelPoint::new(x, y)))
            .ok_or_else(|| anyhow::anyhow!("`{}` is not visible", o.id))?;
        objects.push(Some(GroundedObject {
            role: "object".into(),
            label: o.id.clone(),
            box_2d: b,
            box_base: o.box_base,
            score: 1.0,
        }));
    }
    let features = gam_skills::grounder::pixel_features(&frame);
    let camera = frame.camera();
    let config = ObservationConfig { max_objects: objects.len(), ..Default::default() };
    let mut builder = ObservationBuilder::new(config, gam_core::robot::RobotModel::panda()?);
    let state = world.state();
    let input = ObservationInput {
        camera: &camera,
        depth: &frame.depth,
        features: &features,
        objects: &objects,
        q_rad: state.q_rad,
        gripper_width_m: state.gripper_width_m,
        prev_q_rad: state.q_rad,
        prev_gripper_width_m: state.gripper_width_m,
    };
    let mut ms = Vec::with_capacity(args.iterations);
    let mut kept = 0;
    for _ in 0..args.iterations + 10 {
        let t = Instant::now();
        let obs = builder.build(&input)?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        kept = obs.kept_cells();
        std::hint::black_box(&obs);
    }
    let ms = ms.split_off(10);
    let (p50, p90, min) = summary(ms);
    println!(
        "observation {}x{} depth, {} objects, {kept} kept cells, {} builds on one thread: median {p50:.3} ms, p90 {p90:.3} ms, min {min:.3} ms (target <= 3 ms)",
        camera.intrinsics.width_px,
        camera.intrinsics.height_px,
        objects.len(),
        args.iterations
    );
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct PlannerArgs {
    /// Selections to time.
    #[arg(long, default_value_t = 50)]
    pub iterations: usize,
}

/// A rendered 640x480 frame of a paper scenario's trial after its start events, the start
/// frame, and the task objects' descriptions.
pub(crate) fn scenario_frames(
    task: &str,
    variant: gam_scenarios::Variant,
) -> Result<(gam_scenarios::Trial, gam_core::wire::Frame, gam_core::wire::Frame, World)> {
    let scenario = gam_scenarios::builtin()
        .map_err(|e| anyhow::anyhow!("{e}"))?
        .into_iter()
        .find(|s| s.name() == task)
        .ok_or_else(|| anyhow::anyhow!("no built-in scenario `{task}`"))?;
    let trial = scenario.trial(variant, 0, scenario.trial_seed(0, variant, 0)).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut world = World::new(WorldConfig::panda()?);
    world.reset(&trial.scene, trial.seed).map_err(|e| anyhow::anyhow!("{e}"))?;
    let start = world.render_now();
    for e in trial.events.iter().filter(|e| e.when == gam_scenarios::EventTime::AfterStart) {
        world.apply_event(&e.event).map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    let now = world.render_now();
    Ok((trial, start, now, world))
}

/// The paper tasks the perception benchmarks run on (first ID and OOD trial each).
const BENCH_TASKS: [&str; 4] = ["sort_into_bowls", "clear_the_table", "uncover_rgb", "restore_layout"];

/// The selection request of a trial's first step on `now`, with `start` as the context
/// frame the memory queries read.
pub(crate) fn first_step_request<'a>(
    trial: &'a gam_scenarios::Trial,
    start: &'a gam_core::wire::Frame,
    now: &'a gam_core::wire::Frame,
    objects: &'a [gam_core::planner_wire::ObjectDescription],
) -> gam_planners::SelectRequest<'a> {
    let step = &trial.steps[0];
    gam_planners::SelectRequest {
        step: &step.id,
        instruction: &trial.instruction,
        queries: &step.targets,
        frame: now,
        context: vec![gam_planners::ContextFrame { label: "start", stamp_s: 0.0, frame: start }],
        objects,
    }
}

/// Times the vision planner: segmentation of one frame, and a whole selection (both
/// target queries of a step; memory queries segment the start frame once per episode)
/// on the first ID and OOD trial of each paper task.
#[allow(clippy::print_stdout)]
pub fn planner(args: PlannerArgs) -> Result<()> {
    use gam_planners::vision::VisionPlanner;
    anyhow::ensure!(args.iterations > 0, "--iterations must be at least 1");
    let mut all = Vec::new();
    for task in BENCH_TASKS {
        for variant in [gam_scenarios::Variant::Id, gam_scenarios::Variant::Ood] {
            let (trial, start, mut now, _) = scenario_frames(task, variant)?;
            now.instance = None;
            let objects = trial.object_descriptions();
            let step = &trial.steps[0];
            let request = first_step_request(&trial, &start, &now, &objects);
            let mut planner = VisionPlanner::new();
            let mut seg_ms = Vec::new();
            let mut sel_ms = Vec::new();
            for i in 0..args.iterations + 3 {
                let t = Instant::now();
                std::hint::black_box(planner.segment(&now));
                let seg = t.elapsed().as_secs_f64() * 1e3;
                // A new episode each time: the start frame is segmented inside.
                planner.reset();
                let t = Instant::now();
                let answer = planner.select_now(&request)?;
                let sel = t.elapsed().as_secs_f64() * 1e3;
                std::hint::black_box(&answer);
                if i >= 3 {
                    seg_ms.push(seg);
                    sel_ms.push(sel);
                }
            }
            let (seg50, _, _) = summary(seg_ms);
            let (sel50, sel90, _) = summary(sel_ms.clone());
            all.extend(sel_ms);
            println!(
                "vision planner, {task} {} step `{}` ({} queries): segmentation median {seg50:.2} ms; selection median {sel50:.2} ms, p90 {sel90:.2} ms",
                variant.as_str(),
                step.id,
                step.targets.len()
            );
        }
    }
    let (p50, p90, _) = summary(all);
    println!(
        "vision planner selection over all, 640x480 on one thread: median {p50:.2} ms, p90 {p90:.2} ms (target < 20 ms)"
    );
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct GrounderArgs {
    /// Groundings to time.
    #[arg(long, default_value_t = 50)]
    pub iterations: usize,
}

/// Times the vision grounder on the first ID and OOD trial of each paper task: the
/// vision planner's points for the first step (object and destination) are the prompts,
/// with the robot view (self-filter) computed from the joint state.
#[allow(clippy::print_stdout)]
pub fn grounder(args: GrounderArgs) -> Result<()> {
    use gam_perception::{RobotView, DEFAULT_ROBOT_MARGIN_M};
    use gam_planners::vision::VisionPlanner;
    use gam_skills::grounder::{Prompt, VisionGrounder};
    anyhow::ensure!(args.iterations > 0, "--iterations must be at least 1");
    let mut robot = gam_core::robot::RobotModel::panda()?;
    let mut all = Vec::new();
    for task in BENCH_TASKS {
        for variant in [gam_scenarios::Variant::Id, gam_scenarios::Variant::Ood] {
            let (trial, start, mut now, world) = scenario_frames(task, variant)?;
            now.instance = None;
            let objects = trial.object_descriptions();
            let request = first_step_request(&trial, &start, &now, &objects);
            let answer = VisionPlanner::new().select_now(&request)?;
            let prompts: Vec<Prompt> = answer
                .selections
                .iter()
                .filter(|s| !s.none)
                .map(|s| Prompt { role: s.role.clone(), label: s.role.clone(), points: s.points.clone(), box_2d: None })
                .collect();
            anyhow::ensure!(!prompts.is_empty(), "{task} {}: the planner selected nothing", variant.as_str());
            let state = world.state();
            let camera = now.camera();
            let mut ms = Vec::new();
            let mut grounded = 0;
            for i in 0..args.iterations + 3 {
                let t = Instant::now();
                let view = RobotView::compute(
                    &mut robot,
                    &camera,
                    &state.q_rad,
                    state.gripper_width_m,
                    DEFAULT_ROBOT_MARGIN_M,
                );
                let grounder = VisionGrounder::default();
                let g = grounder.ground_frame(&now, &prompts, Some(&view))?;
                let dt = t.elapsed().as_secs_f64() * 1e3;
                grounded = g.objects.iter().filter(|o| o.is_some()).count();
                std::hint::black_box(&g);
                if i >= 3 {
                    ms.push(dt);
                }
            }
            let (p50, p90, _) = summary(ms.clone());
            all.extend(ms);
            println!(
                "vision grounder, {task} {}: {} prompts ({grounded} grounded), robot view included: median {p50:.2} ms, p90 {p90:.2} ms",
                variant.as_str(),
                prompts.len()
            );
        }
    }
    let (p50, p90, _) = summary(all);
    println!("vision grounding over all, 640x480 on one thread: median {p50:.2} ms, p90 {p90:.2} ms (target < 20 ms)");
    Ok(())
}
