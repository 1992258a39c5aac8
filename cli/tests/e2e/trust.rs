//! zenoh with TLS, mutual authentication and access control, loaded through
//! `--zenoh-config`: certificates are made here with rcgen (a CA, a world, an
//! orchestrator, a skill and a viewer; a rogue CA for an impostor). A client without a
//! certificate of the CA cannot open a session to the TLS world; the orchestrator runs an
//! eval through it; the world's access control lets only the orchestrator's and the
//! skill's certificates execute, while the viewer's still receives frames.

use std::net::{IpAddr, Ipv4Addr};
use std::path::{Path, PathBuf};
use std::time::Duration;

use gam_bus::world::WorldClient;
use gam_bus::{self as bus, BusConfig, BusError};
use gam_core::keys::KeySpace;
use gam_core::wire::ActionTarget;
use rcgen::{
    BasicConstraints, Certificate, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair, KeyUsagePurpose,
    SanType,
};

use crate::support::{self, free_port, ChildGuard};

struct Ca {
    cert: Certificate,
    key: KeyPair,
}

impl Ca {
    fn new(name: &str) -> Self {
        let key = KeyPair::generate().unwrap();
        let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
        p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        p.distinguished_name.push(DnType::CommonName, name);
        p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
        let cert = p.self_signed(&key).unwrap();
        Self { cert, key }
    }

    /// A certificate for `cn` (also valid for 127.0.0.1 and localhost), its key and this
    /// CA written under `dir` as `<cn>.pem`, `<cn>.key` and `ca.pem`.
    fn issue(&self, dir: &Path, cn: &str) -> Identity {
        let key = KeyPair::generate().unwrap();
        let mut p = CertificateParams::new(vec!["localhost".to_string()]).unwrap();
        p.subject_alt_names.push(SanType::IpAddress(IpAddr::V4(Ipv4Addr::LOCALHOST)));
        p.distinguished_name.push(DnType::CommonName, cn);
        p.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
        let cert = p.signed_by(&key, &self.cert, &self.key).unwrap();
        let id = Identity {
            cert: dir.join(format!("{cn}.pem")),
            key: dir.join(format!("{cn}.key")),
            ca: dir.join("ca.pem"),
        };
        std::fs::write(&id.cert, cert.pem()).unwrap();
        std::fs::write(&id.key, key.serialize_pem()).unwrap();
        std::fs::write(&id.ca, self.cert.pem()).unwrap();
        id
    }
}

struct Identity {
    cert: PathBuf,
    key: PathBuf,
    ca: PathBuf,
}

/// `deploy/zenoh/<template>` with its placeholders filled in, written to `dir/<name>`.
fn from_template(template: &str, dir: &Path, name: &str, id: &Identity, port: u16, ns: &str) -> PathBuf {
    let path = format!("{}/../deploy/zenoh/{template}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let text = text
        .replace("@PORT@", &port.to_string())
        .replace("@HOST@", "127.0.0.1")
        .replace("@NS@", ns)
        .replace("@CA@", id.ca.to_str().unwrap())
        .replace("@CERT@", id.cert.to_str().unwrap())
        .replace("@KEY@", id.key.to_str().unwrap());
    let left = text.split('@').skip(1).step_by(2).find(|w| !w.is_empty() && w.chars().all(|c| c.is_ascii_uppercase()));
    assert!(left.is_none(), "{path}: placeholder @{}@ is left", left.unwrap_or_default());
    let out = dir.join(name);
    std::fs::write(&out, text).unwrap();
    out
}

/// The world's config: TLS with mTLS on `port`; `orchestrator` and `skill` may do
/// anything under `ns`, `viewer` may only subscribe to frames and state.
fn world_config(dir: &Path, id: &Identity, port: u16, ns: &str) -> PathBuf {
    from_template("world-tls-acl.json5", dir, "world.json5", id, port, ns)
}

/// A client's config: client mode, connecting to the world over TLS with `id`.
fn client_config(dir: &Path, name: &str, id: &Identity, port: u16) -> PathBuf {
    from_template("client-tls.json5", dir, &format!("{name}.json5"), id, port, "")
}

async fn open(config: &Path) -> Result<zenoh::Session, BusError> {
    bus::open(&BusConfig { listen: Vec::new(), config_file: Some(config.to_owned()), ..BusConfig::default() }).await
}

/// [`open`], again until the world listens (it was just started).
async fn open_when_up(config: &Path) -> zenoh::Session {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    loop {
        match open(config).await {
            Ok(s) => return s,
            Err(e) if tokio::time::Instant::now() < deadline => {
                eprintln!("not yet: {e}");
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("{}: {e}", config.display()),
        }
    }
}

fn gam(args: &[&str]) -> ChildGuard {
    support::spawn_gam(args)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_with_mutual_authentication_and_access_control() {
    let dir = support::out_dir("trust");
    std::fs::create_dir_all(&dir).unwrap();
    let ns = format!("trust/t{}", std::process::id());
    let keys = KeySpace::new(&ns).unwrap();
    let ca = Ca::new("gam test CA");
    let port = free_port();
    let world_cfg = world_config(&dir, &ca.issue(&dir, "world"), port, &ns);
    let orchestrator = client_config(&dir, "orchestrator", &ca.issue(&dir, "orchestrator"), port);
    let skill = client_config(&dir, "skill", &ca.issue(&dir, "skill"), port);
    let viewer = client_config(&dir, "viewer", &ca.issue(&dir, "viewer"), port);
    let rogue_dir = dir.join("rogue");
    std::fs::create_dir_all(&rogue_dir).unwrap();
    let impostor = client_config(&dir, "impostor", &Ca::new("rogue CA").issue(&rogue_dir, "orchestrator"), port);

    let _world = gam(&["serve", "world", "--zenoh-config", world_cfg.to_str().unwrap(), "--namespace", &ns]);
    let session = open_when_up(&orchestrator).await;
    let world = WorldClient::new(session.clone(), keys.clone(), "front");
    world.wait_alive(Duration::from_secs(60)).await.unwrap();
    world.reset(&gam_sim::scenes::blocks_and_cups(), 0).await.unwrap();

    // A certificate of another CA: no session to the world.
    match open(&impostor).await {
        Err(e) => eprintln!("the impostor could not open a session: {e}"),
        Ok(s) => {
            let w = WorldClient::new(s.clone(), keys.clone(), "front");
            assert!(w.wait_alive(Duration::from_secs(3)).await.is_err(), "a rogue certificate reached the world");
            let err = w.state().await.unwrap_err();
            assert!(matches!(err, BusError::NoReply { .. }), "{err}");
        }
    }
    // No certificate at all (plain TCP to the TLS port): no session either.
    let plain = bus::open(&BusConfig {
        listen: Vec::new(),
        connect: vec![format!("tcp/127.0.0.1:{port}")],
        mode: bus::Mode::Client,
        ..BusConfig::default()
    })
    .await;
    assert!(plain.is_err(), "a plain TCP client opened a session to the TLS world");

    // The viewer sees frames but cannot move the arm.
    let viewer_session = open(&viewer).await.unwrap_or_else(|e| panic!("the viewer's session: {e}"));
    let frames = viewer_session.declare_subscriber(keys.camera_frame("front")).await.unwrap();
    let viewer_world =
        WorldClient::new(viewer_session.clone(), keys.clone(), "front").with_timeout(Duration::from_secs(2));
    viewer_world.wait_alive(Duration::from_secs(10)).await.unwrap();
    let q0 = world.state().await.unwrap().q_rad;
    let mut q1 = q0;
    q1[0] += 0.05;
    let denied = viewer_world.execute(&[ActionTarget { q_rad: q1, gripper_width_m: 0.08 }]).await;
    assert!(matches!(denied, Err(BusError::NoReply { .. })), "the viewer's execute: {denied:?}");
    assert_eq!(world.state().await.unwrap().q_rad, q0, "the viewer's execute moved the arm");
    // The orchestrator's execute runs, and the viewer receives the frame it publishes.
    tokio::time::sleep(Duration::from_millis(300)).await;
    world.execute(&[ActionTarget { q_rad: q1, gripper_width_m: 0.08 }]).await.unwrap();
    let frame = tokio::time::timeout(Duration::from_secs(10), frames.recv_async()).await;
    assert!(matches!(frame, Ok(Ok(_))), "the viewer got no frame: {frame:?}");

    // A skill and an eval over TLS: one episode, goals included.
    let _skill = gam(&["serve", "skill", "--zenoh-config", skill.to_str().unwrap(), "--namespace", &ns]);
    let out = dir.join("eval");
    let sc = format!("{}/../scenarios/tasks/restore_layout.toml", env!("CARGO_MANIFEST_DIR"));
    let output = support::gam_command()
        .args(["eval", &sc, "--external", "--namespace", &ns, "--trials-id", "1", "--trials-ood", "0"])
        .args(["--zenoh-config", orchestrator.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(output.status.success(), "the eval over TLS: {}", String::from_utf8_lossy(&output.stderr));
    let line = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    let v: serde_json::Value = serde_json::from_str(line.lines().next().unwrap()).unwrap();
    let attempts: u64 = v["steps"].as_array().unwrap().iter().map(|s| s["attempts"].as_u64().unwrap()).sum();
    assert!(attempts > 0, "skill goals ran over TLS: {v}");
    let _ = std::fs::remove_dir_all(&dir);
}
