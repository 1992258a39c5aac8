//! Helpers for the end-to-end tests: start `gam` processes, pick free
//! loopback ports, and stop children when a test ends (also when it fails); and a
//! loopback chat-completions server for the Molmo2 planner ([`chat_server`]).

pub mod browser;
pub mod chat_server;

use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use gam_bus::{self as bus, BusConfig};
use gam_core::keys::KeySpace;

/// The `gam` binary cargo built for this test run (`CARGO_BIN_EXE_gam`: the binary of
/// this package, built before its integration tests with the same features).
pub fn gam_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_gam"))
}

/// `gam` as a command, on the kinematic world unless the test's arguments say
/// `--world` (`GAM_WORLD=kinematic`): these tests check orchestration, memory, faults
/// and protocols, which the fast reference world shows as well as physics does; the
/// physics world has its own tests (`physics_world.rs`, and `gam-sim`'s).
pub fn gam_command() -> Command {
    let mut c = Command::new(gam_bin());
    c.env("GAM_WORLD", "kinematic");
    c
}

/// A fresh directory path `gam-test-<name>-<pid>` under the temp dir (removed if it
/// was there; not created).
pub fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gam-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Runs `gam <args>` to the end with warnings-only logs and returns its output.
pub fn gam_output(args: &[&str]) -> std::process::Output {
    match gam_command().args(args).env("RUST_LOG", "warn").output() {
        Ok(o) => o,
        Err(e) => panic!("running {}: {e}", gam_bin().display()),
    }
}

/// A loopback TCP port that was free a moment ago.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).unwrap_or(0)
}

/// A child process that is killed when dropped.
#[derive(Debug)]
pub struct ChildGuard {
    pub child: Child,
}

impl ChildGuard {
    /// Kills the process now and waits for it.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Whether it is still running.
    pub fn is_running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Starts `gam <args>` with its logs on this test's stderr.
pub fn spawn_gam(args: &[&str]) -> ChildGuard {
    let child = gam_command()
        .args(args)
        .env("RUST_LOG", "info,zenoh=warn,k=warn")
        .stdin(Stdio::null())
        .stdout(Stdio::inherit())
        .stderr(Stdio::inherit())
        .spawn();
    match child {
        Ok(child) => ChildGuard { child },
        Err(e) => panic!("starting {}: {e}", gam_bin().display()),
    }
}

/// Starts `gam serve world` listening on a fresh loopback port; returns the child and
/// the port.
pub fn spawn_world(namespace: &str) -> (ChildGuard, u16) {
    spawn_world_with(namespace, &[])
}

/// [`spawn_world`] with extra arguments (`--no-sim`, `--urdf FILE`, ...).
pub fn spawn_world_with(namespace: &str, extra: &[&str]) -> (ChildGuard, u16) {
    let port = free_port();
    let listen = format!("tcp/127.0.0.1:{port}");
    let mut args = vec!["serve", "world", "--listen", &listen, "--namespace", namespace];
    args.extend_from_slice(extra);
    (spawn_gam(&args), port)
}

/// A client session connected to loopback `port`, once the world there is alive.
pub async fn connect_and_wait_world(port: u16, keys: &KeySpace) -> zenoh::Session {
    let session = match bus::open(&BusConfig::connect_to(port)).await {
        Ok(s) => s,
        Err(e) => panic!("opening a client session to port {port}: {e}"),
    };
    if let Err(e) = bus::wait_alive(&session, &keys.alive("world"), Duration::from_secs(60)).await {
        panic!("the world on port {port} never came up: {e}");
    }
    session
}

/// Starts `gam serve skill` listening on a fresh port, connected to the world on
/// `world_port`, with extra arguments; returns the child and its port.
pub fn spawn_skill(namespace: &str, world_port: u16, extra: &[&str]) -> (ChildGuard, u16) {
    let port = free_port();
    let listen = format!("tcp/127.0.0.1:{port}");
    let connect = format!("tcp/127.0.0.1:{world_port}");
    let mut args = vec!["serve", "skill", "--listen", &listen, "--connect", &connect, "--namespace", namespace];
    args.extend_from_slice(extra);
    (spawn_gam(&args), port)
}

/// Starts `gam serve <what> --<what> <name>` (a planner, a tracker) listening on a fresh
/// port, connected to the world on `world_port`; returns the child and its port.
pub fn spawn_served(what: &str, name: &str, namespace: &str, world_port: u16) -> (ChildGuard, u16) {
    let port = free_port();
    let (listen, connect) = (format!("tcp/127.0.0.1:{port}"), format!("tcp/127.0.0.1:{world_port}"));
    let flag = format!("--{what}");
    let args = ["serve", what, &flag, name, "--listen", &listen, "--connect", &connect, "--namespace", namespace];
    (spawn_gam(&args), port)
}

/// A client session connected to several loopback ports.
pub async fn connect_to_ports(ports: &[u16]) -> zenoh::Session {
    let cfg =
        BusConfig { connect: ports.iter().map(|p| format!("tcp/127.0.0.1:{p}")).collect(), ..BusConfig::default() };
    match bus::open(&cfg).await {
        Ok(s) => s,
        Err(e) => panic!("opening a client session to {ports:?}: {e}"),
    }
}

/// A `gam serve world` and a `gam serve skill` for `namespace` as processes, and a world
/// client on a session to both once the world is alive: (world, skill, their ports, client).
pub async fn world_and_skill(namespace: &str) -> (ChildGuard, ChildGuard, [u16; 2], gam_bus::world::WorldClient) {
    let keys = KeySpace::new(namespace).unwrap_or_else(|e| panic!("namespace {namespace}: {e}"));
    let (world, wport) = spawn_world(namespace);
    let (skill, sport) = spawn_skill(namespace, wport, &[]);
    let session = connect_to_ports(&[wport, sport]).await;
    if let Err(e) = bus::wait_alive(&session, &keys.alive("world"), Duration::from_secs(90)).await {
        panic!("the world of {namespace} did not come up: {e}");
    }
    (world, skill, [wport, sport], gam_bus::world::WorldClient::new(session, keys, "front"))
}

/// The pixel where a base-frame point projects in a frame.
pub fn project(frame: &gam_core::wire::Frame, p: [f64; 3]) -> gam_core::PixelPoint {
    let cam = frame.camera();
    match cam.project_base(&gam_core::nalgebra::Point3::new(p[0], p[1], p[2])) {
        Some((px, _)) => px,
        None => panic!("{p:?} does not project into the camera"),
    }
}

/// `gam eval --external` of `restore_layout.toml` (2 ID trials, 1 OOD) in namespace `ns`
/// against the components on loopback `ports`, with `extra` arguments (`--planner X`,
/// `--tracker Y`); returns its `report.json`.
pub fn eval_restore_layout(ns: &str, extra: &[&str], ports: &[u16], out: &std::path::Path) -> serde_json::Value {
    let sc = format!("{}/../scenarios/tasks/restore_layout.toml", env!("CARGO_MANIFEST_DIR"));
    let mut args: Vec<String> =
        ["eval", &sc, "--trials-id", "2", "--trials-ood", "1"].iter().map(|s| s.to_string()).collect();
    args.extend(extra.iter().map(|s| s.to_string()));
    args.extend(["--namespace".into(), ns.into(), "--external".into()]);
    for p in ports {
        args.extend(["--connect".into(), format!("tcp/127.0.0.1:{p}")]);
    }
    args.extend(["--out".into(), out.display().to_string()]);
    let t = std::time::Instant::now();
    let output = match gam_command().args(&args).env("RUST_LOG", "warn").output() {
        Ok(o) => o,
        Err(e) => panic!("running {}: {e}", gam_bin().display()),
    };
    assert!(output.status.success(), "gam {args:?}: {}", String::from_utf8_lossy(&output.stderr));
    eprintln!("eval {extra:?}: {:.1} s", t.elapsed().as_secs_f64());
    match std::fs::read(out.join("report.json")).map(|b| serde_json::from_slice(&b)) {
        Ok(Ok(v)) => v,
        other => panic!("reading {}/report.json: {other:?}", out.display()),
    }
}

/// `v` without the field `key`, wherever it appears (the fields that name a component).
pub fn without_key(mut v: serde_json::Value, key: &str) -> serde_json::Value {
    fn strip(v: &mut serde_json::Value, key: &str) {
        match v {
            serde_json::Value::Object(m) => {
                m.remove(key);
                m.values_mut().for_each(|v| strip(v, key));
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(|v| strip(v, key)),
            _ => {}
        }
    }
    strip(&mut v, key);
    v
}
