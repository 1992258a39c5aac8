//! `gam bench peer-rtt`: the round trip of one planner `select` or one world `execute`
//! from gam's Rust client over loopback, against a Rust peer served in-process or against
//! any peer at `--connect` (a Python one, for example).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use async_trait::async_trait;
use gam_bus::world::WorldClient;
use gam_bus::{self as bus, BusConfig};
use gam_core::planner_wire::{SelectAnswer, Selection};
use gam_core::wire::ActionTarget;
use gam_planners::{Planner, PlannerEnv, PlannerError, SelectRequest};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Role {
    /// `<ns>/planner/<name>/select` with a 640x480 frame and one context frame.
    Planner,
    /// `<ns>/robot/execute` with a chunk of 8 targets holding the current pose.
    World,
}

#[derive(Debug, clap::Args)]
pub struct PeerRttArgs {
    /// Which call to time.
    #[arg(long, value_enum)]
    pub role: Role,
    /// Time a peer listening here (e.g. `tcp/127.0.0.1:7447`) instead of a Rust peer
    /// served in-process on a free loopback port.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Option<String>,
    /// Key namespace of the peer.
    #[arg(long, default_value = "gam/panda")]
    pub namespace: String,
    /// The planner's name (`<ns>/planner/<name>`), with --connect.
    #[arg(long, default_value = "py")]
    pub name: String,
    /// Calls to time (after 20 unmeasured ones).
    #[arg(long, default_value_t = 200)]
    pub n: usize,
    /// Also write the figures as JSON: role, target, n, p50_ms, p99_ms, mean_ms, max_ms.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// Warm-up calls before timing.
const WARMUP: usize = 20;

/// A planner that answers the image centre for every query at once: the served planner
/// of the in-process planner benchmark, so that it measures the protocol, not a model.
struct CentrePlanner;

#[async_trait]
impl Planner for CentrePlanner {
    fn name(&self) -> String {
        "centre".into()
    }

    async fn select(&mut self, request: &SelectRequest<'_>) -> Result<SelectAnswer, PlannerError> {
        let c = &request.frame.header.intrinsics;
        let point = gam_core::PixelPoint::new(c.width_px as f64 / 2.0, c.height_px as f64 / 2.0);
        Ok(SelectAnswer {
            selections: request
                .queries
                .iter()
                .map(|q| Selection { role: q.role.clone(), points: vec![point], none: false })
                .collect(),
            raw: String::new(),
        })
    }
}

/// p50, p99, mean and max of samples (milliseconds).
fn figures(mut ms: Vec<f64>) -> (f64, f64, f64, f64) {
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    let mean = ms.iter().sum::<f64>() / ms.len() as f64;
    (at(0.5), at(0.99), mean, ms[ms.len() - 1])
}

async fn time_selects(planner: &mut dyn Planner, n: usize) -> Result<Vec<f64>> {
    let (trial, start, mut now, _) = super::bench::scenario_frames("restore_layout", gam_scenarios::Variant::Id)?;
    now.instance = None;
    let objects = trial.object_descriptions();
    let request = super::bench::first_step_request(&trial, &start, &now, &objects);
    planner.begin_episode(&gam_planners::EpisodeInfo { id: "bench_peer_rtt".into() }).await.context("planner begin")?;
    let mut ms = Vec::with_capacity(n);
    for i in 0..n + WARMUP {
        let t = Instant::now();
        let answer = planner.select(&request).await.context("planner select")?;
        let dt = t.elapsed().as_secs_f64() * 1e3;
        anyhow::ensure!(
            answer.selections.len() == request.queries.len(),
            "the planner answered {} selections for {} queries",
            answer.selections.len(),
            request.queries.len()
        );
        if i >= WARMUP {
            ms.push(dt);
        }
    }
    Ok(ms)
}

async fn time_executes(world: &WorldClient, n: usize) -> Result<Vec<f64>> {
    let mut ms = Vec::with_capacity(n);
    for i in 0..n + WARMUP {
        let state = world.state().await.context("robot/state")?;
        let hold = ActionTarget { q_rad: state.q_rad, gripper_width_m: state.gripper_width_m };
        let targets = vec![hold; 8];
        let t = Instant::now();
        let reply = world.execute(&targets).await.context("robot/execute")?;
        let dt = t.elapsed().as_secs_f64() * 1e3;
        std::hint::black_box(&reply);
        if i >= WARMUP {
            ms.push(dt);
        }
    }
    Ok(ms)
}

#[allow(clippy::print_stdout)]
pub fn peer_rtt(args: PeerRttArgs) -> Result<()> {
    anyhow::ensure!(args.n > 0, "--n must be at least 1");
    let keys = gam_core::KeySpace::new(&args.namespace).with_context(|| format!("--namespace {}", args.namespace))?;
    super::runtime()?.block_on(async move {
        // In-process: the Rust peer on its own session, listening on a free port.
        let mut served: Option<(zenoh::Session, Box<dyn FnOnce() + Send>)> = None;
        let connect = match &args.connect {
            Some(e) => e.clone(),
            None => {
                let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
                let session = bus::open(&BusConfig::serve_on(port)).await?;
                let stop: Box<dyn FnOnce() + Send> = match args.role {
                    Role::World => {
                        let mut world = gam_sim::world::World::new(gam_sim::world::WorldConfig::panda()?);
                        world
                            .reset(&gam_sim::scenes::sort_into_bowls(), 0)
                            .map_err(|e| anyhow::anyhow!("{e}"))?;
                        let server = gam_sim::server::WorldServer::start(&session, world, keys.clone()).await?;
                        Box::new(move || server.shutdown())
                    }
                    Role::Planner => {
                        let env = PlannerEnv { world: WorldClient::new(session.clone(), keys.clone(), "front") };
                        let server = gam_planners::remote::PlannerServer::new(&env, &args.name, Box::new(CentrePlanner))?;
                        let task = tokio::spawn(server.serve());
                        Box::new(move || task.abort())
                    }
                };
                served = Some((session, stop));
                format!("tcp/127.0.0.1:{port}")
            }
        };
        let session = bus::open(&BusConfig { connect: vec![connect.clone()], ..BusConfig::default() }).await?;
        let world = WorldClient::new(session.clone(), keys.clone(), "front");
        let target = match (&args.connect, args.role) {
            (None, Role::World) => "rust embedded world (gam serve world)".to_owned(),
            (None, Role::Planner) => "rust planner server (centre point)".to_owned(),
            (Some(e), Role::World) => format!("world at {e}"),
            (Some(e), Role::Planner) => format!("planner `{}` at {e}", args.name),
        };
        let ms = match args.role {
            Role::World => {
                let world = match world.info_or_assumed(Duration::from_secs(5)).await {
                    Ok(info) => world.with_info(&info),
                    Err(_) => world,
                };
                world.wait_alive(Duration::from_secs(10)).await.context("waiting for the world")?;
                time_executes(&world, args.n).await?
            }
            Role::Planner => {
                let env = PlannerEnv { world: world.clone() };
                let mut planner = gam_planners::remote::ZenohPlanner::new(&env, &args.name)?
                    .with_timeout(Duration::from_secs(10));
                let token = format!("{}/alive/planner/{}", keys.namespace(), args.name);
                bus::wait_alive(&session, &token, Duration::from_secs(10))
                    .await
                    .with_context(|| format!("waiting for the planner token `{token}`"))?;
                time_selects(&mut planner, args.n).await?
            }
        };
        let (p50, p99, mean, max) = figures(ms);
        let what = match args.role {
            Role::World => "world execute (8 targets)",
            Role::Planner => "planner select (640x480 + 1 context frame)",
        };
        println!(
            "{what}, rust client -> {target}, {} calls over loopback TCP: p50 {p50:.3} ms, p99 {p99:.3} ms, mean {mean:.3} ms, max {max:.3} ms",
            args.n
        );
        if let Some(path) = &args.json {
            let role = match args.role {
                Role::World => "world",
                Role::Planner => "planner",
            };
            let v = serde_json::json!({
                "role": role, "target": target, "n": args.n,
                "p50_ms": p50, "p99_ms": p99, "mean_ms": mean, "max_ms": max,
            });
            std::fs::write(path, serde_json::to_string_pretty(&v)?).with_context(|| format!("writing {}", path.display()))?;
        }
        session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        if let Some((s, stop)) = served {
            stop();
            s.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        Ok(())
    })
}
