//! `gam eval --isolate`: the embedded worlds and skills as child processes of the eval
//! (`gam serve world`, `gam serve skill`), one of each per worker, each restarted by the
//! eval when it dies, so that a crash costs one episode and not the run.
//!
//! The children connect to the eval's session on a loopback port the OS picked; each
//! reads its stdin and exits when it closes, so none outlives the eval, even a killed
//! one. Their logs go to `logs/w<K>-<world|skill>.log` in the run directory.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use anyhow::{Context, Result};
use async_trait::async_trait;
use gam_orchestrator::episode::LostComponent;
use gam_orchestrator::suite::{Lost, Recovery, WaitForReturn};
use tokio::process::{Child, Command};
use tokio::sync::Mutex;

use super::serve::SkillComponents;
use gam_sim::world::WorldKind;

/// A loopback port that was free a moment ago, for the eval's session to listen on.
pub fn free_loopback_port() -> Result<u16> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").context("asking the OS for a free loopback port")?;
    Ok(listener.local_addr()?.port())
}

/// How to start one worker's world and skill.
#[derive(Debug, Clone)]
struct Recipe {
    worker: usize,
    namespace: String,
    /// The eval's session, and any other endpoints the skill needs (a tracker service).
    connect: Vec<String>,
    skill: SkillComponents,
    world: WorldKind,
    logs: Option<PathBuf>,
}

impl Recipe {
    fn args(&self, component: LostComponent) -> Vec<String> {
        let mut a: Vec<String> = vec!["serve".into(), component.as_str().into(), "--supervised".into()];
        a.extend(["--namespace".into(), self.namespace.clone(), "--listen".into(), "tcp/127.0.0.1:0".into()]);
        let connect = match component {
            LostComponent::World => &self.connect[..1],
            LostComponent::Skill => &self.connect[..],
        };
        for c in connect {
            a.extend(["--connect".into(), c.clone()]);
        }
        if component == LostComponent::World {
            a.extend(["--world".into(), self.world.name().into()]);
        }
        if component == LostComponent::Skill {
            let k = &self.skill;
            a.extend(["--grounder".into(), k.grounder.clone(), "--tracker".into(), k.tracker.clone()]);
            a.extend(["--head".into(), k.head.clone(), "--box-sigma-m".into(), k.box_sigma_m.to_string()]);
            a.extend(["--n-exec".into(), k.n_exec.to_string(), "--skill-seed".into(), k.skill_seed.to_string()]);
            if let Some([x, y, z]) = k.box_offset_m {
                a.push(format!("--box-offset-m={x},{y},{z}"));
            }
            if let Some(urdf) = &k.urdf {
                a.extend(["--urdf".into(), urdf.display().to_string()]);
            }
            if let Some(id) = &k.controller {
                a.extend(["--controller".into(), id.clone()]);
            }
        }
        a
    }

    fn log_file(&self, component: LostComponent) -> Option<PathBuf> {
        self.logs.as_ref().map(|d| d.join(format!("w{}-{}.log", self.worker, component.as_str())))
    }

    fn spawn(&self, component: LostComponent) -> Result<Child> {
        let exe = std::env::current_exe().context("finding the gam executable to start the children")?;
        let stderr = match self.log_file(component) {
            Some(path) => {
                let file = std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&path)
                    .with_context(|| format!("opening {}", path.display()))?;
                Stdio::from(file)
            }
            None => Stdio::null(),
        };
        let child = Command::new(exe)
            .args(self.args(component))
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(stderr)
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("starting the {} of worker {}", component.as_str(), self.worker))?;
        tracing::info!(
            worker = self.worker,
            component = component.as_str(),
            pid = child.id(),
            namespace = self.namespace,
            "started"
        );
        Ok(child)
    }
}

/// One worker's two children.
#[derive(Debug)]
struct Pair {
    recipe: Recipe,
    world: Child,
    skill: Child,
}

/// The children of every worker, and what restarts them.
#[derive(Debug)]
pub struct Supervisor {
    pairs: Mutex<Vec<Pair>>,
    wait: WaitForReturn,
}

impl Supervisor {
    /// Starts a world and a skill for each namespace, connecting to `eval_endpoint`
    /// (and, for the skill, to `extra_connect`); their logs go under `logs` when given.
    pub fn start(
        namespaces: &[String],
        eval_endpoint: &str,
        extra_connect: &[String],
        skill: &SkillComponents,
        world: WorldKind,
        logs: Option<&Path>,
        wait: Duration,
    ) -> Result<Self> {
        if let Some(dir) = logs {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let mut pairs = Vec::with_capacity(namespaces.len());
        for (worker, ns) in namespaces.iter().enumerate() {
            let mut connect = vec![eval_endpoint.to_owned()];
            connect.extend(extra_connect.iter().cloned());
            let recipe = Recipe {
                worker,
                namespace: ns.clone(),
                connect,
                skill: skill.clone(),
                world,
                logs: logs.map(Path::to_owned),
            };
            let world = recipe.spawn(LostComponent::World)?;
            let skill = recipe.spawn(LostComponent::Skill)?;
            pairs.push(Pair { recipe, world, skill });
        }
        Ok(Self { pairs: Mutex::new(pairs), wait: WaitForReturn { wait } })
    }

    /// Stops every child.
    pub async fn stop(&self) {
        for pair in self.pairs.lock().await.iter_mut() {
            for child in [&mut pair.world, &mut pair.skill] {
                // Closing stdin asks it to stop; the kill is for one that does not.
                drop(child.stdin.take());
                if tokio::time::timeout(Duration::from_secs(2), child.wait()).await.is_err() {
                    let _ = child.kill().await;
                }
            }
        }
    }
}

#[async_trait]
impl Recovery for Supervisor {
    async fn recover(&self, at: Lost<'_>) -> Result<(), String> {
        let (worker, lost) = (at.worker, at.component);
        {
            let mut pairs = self.pairs.lock().await;
            let pair = pairs.get_mut(worker).ok_or_else(|| format!("worker {worker} has no children"))?;
            let child = match lost {
                LostComponent::World => &mut pair.world,
                LostComponent::Skill => &mut pair.skill,
            };
            match child.try_wait() {
                Ok(Some(status)) => {
                    tracing::warn!(worker, component = lost.as_str(), %status, "exited; restarting it")
                }
                // Alive but not answering: it is replaced all the same.
                _ => {
                    tracing::warn!(worker, component = lost.as_str(), "not answering; killing and restarting it");
                    let _ = child.kill().await;
                }
            }
            *child = pair.recipe.spawn(lost).map_err(|e| format!("{e:#}"))?;
        }
        self.wait.recover(at).await
    }
}
