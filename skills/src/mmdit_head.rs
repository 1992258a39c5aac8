//! The MM-DiT network of `gam-mmdit` as an [`ActionHead`]: the observation's tokens and
//! the operation's sentence embedding in, an executable chunk out.

use std::sync::Arc;

use gam_core::robot::RobotModel;
use gam_core::skill_wire::{FailureCause, Phase};
use gam_mmdit::head::EMBEDDINGS_FILE;
use gam_mmdit::model::Modulations;
use gam_mmdit::{executable_chunk, Clamped, HeadFiles, HeadInputs};

use crate::head::{ActionHead, HeadContext, HeadOutput};
use crate::observation::{Observation, ObservationConfig};

/// Checks that the observation builder's config gives what the head's weights take.
pub fn check_observation(files: &HeadFiles, obs: &ObservationConfig) -> Result<(), String> {
    files.model.config().check_observation(&obs.shape())
}

/// The MM-DiT head of one goal.
#[derive(Debug)]
pub struct MmditHead {
    files: Arc<HeadFiles>,
    robot: RobotModel,
    query: u64,
    /// The adaLN modulations of the goal's operation (the same at every query).
    modulations: Option<Modulations>,
}

impl MmditHead {
    pub fn new(files: Arc<HeadFiles>, robot: RobotModel) -> Self {
        Self { files, robot, query: 0, modulations: None }
    }

    /// The network's inputs for an observation and an operation text.
    pub fn inputs(&self, obs: &Observation, operation: &str) -> Result<HeadInputs, String> {
        let c = self.files.model.config();
        if obs.feature_channels != c.feature_dim || obs.grid != c.grid {
            return Err(format!(
                "the observation has {} feature channels on a {}x{} grid, the weights in {} take {} on {}x{}",
                obs.feature_channels,
                obs.grid,
                obs.grid,
                self.files.dir.display(),
                c.feature_dim,
                c.grid,
                c.grid
            ));
        }
        let Some(sentence) = self.files.embeddings.lookup(operation) else {
            return Err(format!(
                "no sentence embedding for the operation {operation:?} in {} ({} texts, no default); \
                 add it, made with {}",
                self.files.dir.join(EMBEDDINGS_FILE).display(),
                self.files.embeddings.texts.len(),
                c.sentence_encoder
            ));
        };
        Ok(HeadInputs {
            image_tokens: obs.image_tokens.clone(),
            objects: obs.objects.iter().map(|o| (o.present, o.descriptor.clone(), o.points_base.clone())).collect(),
            state: obs.state_history.clone(),
            sentence: sentence.to_vec(),
        })
    }
}

impl ActionHead for MmditHead {
    fn name(&self) -> &str {
        "mmdit"
    }

    fn horizon(&self) -> usize {
        self.files.model.config().horizon
    }

    fn act(&mut self, obs: &Observation, ctx: &HeadContext<'_>) -> HeadOutput {
        let inputs = match self.inputs(obs, ctx.operation) {
            Ok(i) => i,
            Err(message) => return HeadOutput::Failed { cause: FailureCause::Internal, message },
        };
        let model = &self.files.model;
        let mods = match self.modulations.take() {
            Some(m) if m.sentence() == inputs.sentence.as_slice() => m,
            _ => match model.modulations(&inputs.sentence) {
                Ok(m) => m,
                Err(e) => {
                    return HeadOutput::Failed { cause: FailureCause::Internal, message: format!("mmdit head: {e}") }
                }
            },
        };
        let mods = self.modulations.insert(mods);
        let x = match model.sample_with(&inputs, model.noise(self.query), mods) {
            Ok(x) => x,
            Err(e) => return HeadOutput::Failed { cause: FailureCause::Internal, message: format!("mmdit head: {e}") },
        };
        self.query += 1;
        let (targets, clamped) = executable_chunk(&x, &self.files.stats, &self.robot, &ctx.q_rad, ctx.control_period_s);
        if clamped != Clamped::default() {
            tracing::debug!(?clamped, query = self.query, "mmdit chunk clamped to the robot's limits");
        }
        // A learned head has no phases: the feedback says whether the chunk ends with the
        // gripper commanded closed (carrying) or open (approaching).
        let closed = targets.last().is_some_and(|t| t.gripper_width_m < 0.5 * self.robot.max_gripper_width_m());
        HeadOutput::Chunk { targets, phase: if closed { Phase::Transfer } else { Phase::Approach } }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use gam_core::robot::PANDA_READY_Q;
    use gam_mmdit::MmditConfig;

    use super::*;
    use crate::observation::{descriptor_len, ObjectTokenInput};

    fn observation(c: &MmditConfig, present: [bool; 2]) -> Observation {
        let g2 = c.grid * c.grid;
        let mut image_tokens = vec![0.0; g2 * c.feature_dim];
        for (i, v) in image_tokens.iter_mut().enumerate() {
            *v = ((i * 37 % 11) as f32) / 11.0;
        }
        let objects = present
            .iter()
            .enumerate()
            .map(|(slot, p)| {
                let z = descriptor_len(c.fourier_freqs);
                let descriptor =
                    if *p { (0..z).map(|i| ((i + slot) % 7) as f32 * 0.1).collect() } else { vec![0.0; z] };
                let points_base = if *p {
                    (0..c.points_per_object)
                        .map(|i| [0.5 + 0.001 * i as f32, (i % 5) as f32 * 0.01 - 0.02, 0.02 + (i % 3) as f32 * 0.01])
                        .collect()
                } else {
                    Vec::new()
                };
                ObjectTokenInput { present: *p, descriptor, points_base, points_in_box: c.points_per_object }
            })
            .collect();
        let mut state = PANDA_READY_Q.map(|q| q as f32).to_vec();
        state.push(0.04);
        state.extend(PANDA_READY_Q.map(|q| q as f32));
        state.push(0.04);
        Observation {
            grid: c.grid,
            cell_kept: vec![true; g2],
            box_cover: vec![0.0; g2],
            silhouette_cover: vec![0.0; g2],
            image_tokens,
            feature_channels: c.feature_dim,
            objects,
            state_history: state,
        }
    }

    #[test]
    fn the_head_gives_executable_chunks_that_depend_on_what_it_sees() {
        let dir = tempfile::tempdir().unwrap();
        let c = MmditConfig::tiny();
        HeadFiles::write_random(dir.path(), &c, 3).unwrap();
        let files = Arc::new(HeadFiles::load(dir.path()).unwrap());
        let robot = RobotModel::panda().unwrap();
        let mut head = MmditHead::new(files.clone(), robot.clone());
        let ctx = HeadContext {
            operation: "pick up the cup",
            q_rad: PANDA_READY_Q,
            gripper_width_m: 0.04,
            control_period_s: 0.1,
        };
        let HeadOutput::Chunk { targets, .. } = head.act(&observation(&c, [true, true]), &ctx) else {
            panic!("no chunk")
        };
        assert_eq!(targets.len(), c.horizon);
        let mut prev = PANDA_READY_Q;
        for t in &targets {
            robot.check_limits(&t.q_rad).unwrap();
            for (j, l) in robot.limits().iter().enumerate() {
                assert!((t.q_rad[j] - prev[j]).abs() <= l.velocity_rad_s * 0.1);
            }
            prev = t.q_rad;
        }
        assert!(targets.iter().any(|t| t.q_rad != PANDA_READY_Q), "the arm moves");

        // Same query index, another observation: another chunk; the same: the same chunk.
        let model = &files.model;
        let seen = head.inputs(&observation(&c, [true, true]), "x").unwrap();
        let missing = head.inputs(&observation(&c, [true, false]), "x").unwrap();
        let a = model.sample(&seen, model.noise(0)).unwrap();
        let b = model.sample(&seen, model.noise(0)).unwrap();
        let d = model.sample(&missing, model.noise(0)).unwrap();
        assert_eq!(a, b);
        assert!(a.iter().zip(&d).any(|(x, y)| (x - y).abs() > 1e-4), "an absent object changes the chunk");
        // The head's cached modulations give the chunk a fresh computation gives.
        let mods = model.modulations(&seen.sentence).unwrap();
        assert_eq!(model.sample_with(&seen, model.noise(0), &mods).unwrap(), a);
        let mut other = seen.clone();
        other.sentence[0] = 1.0;
        assert!(model.sample_with(&other, model.noise(0), &mods).is_err(), "modulations of another sentence");
        let HeadOutput::Chunk { targets: again, .. } = head.act(&observation(&c, [true, true]), &ctx) else { panic!() };
        let (want, _) = executable_chunk(
            &model
                .sample(&head.inputs(&observation(&c, [true, true]), ctx.operation).unwrap(), model.noise(1))
                .unwrap(),
            &files.stats,
            &robot,
            &PANDA_READY_Q,
            0.1,
        );
        assert_eq!(again, want, "the second query (cached modulations, noise stream 1)");

        let bad = Observation { feature_channels: 3, image_tokens: vec![0.0; 16 * 3], ..observation(&c, [true, true]) };
        let HeadOutput::Failed { message, .. } = head.act(&bad, &ctx) else { panic!("accepted 3 channels") };
        assert!(message.contains("3 feature channels") && message.contains("take 4"), "{message}");
    }

    #[test]
    fn an_operation_without_an_embedding_fails_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let c = MmditConfig::tiny();
        HeadFiles::write_random(dir.path(), &c, 4).unwrap();
        let mut texts = std::collections::BTreeMap::new();
        texts.insert("Pick up the cup".to_owned(), vec![0.5f32; 768]);
        let emb = gam_mmdit::Embeddings { encoder: c.sentence_encoder.clone(), texts, default: None };
        std::fs::write(dir.path().join("embeddings.json"), serde_json::to_string(&emb).unwrap()).unwrap();
        let files = Arc::new(HeadFiles::load(dir.path()).unwrap());
        let head = MmditHead::new(files, RobotModel::panda().unwrap());
        assert!(head.inputs(&observation(&c, [true, true]), "pick  up the CUP").is_ok());
        let e = head.inputs(&observation(&c, [true, true]), "stack the blocks").unwrap_err();
        assert!(e.contains("\"stack the blocks\"") && e.contains("embeddings.json"), "{e}");
    }
}
