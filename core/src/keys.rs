//! Key expressions of one robot's namespace (default `gam/<robot>`); see PROTOCOL.md.

use serde::{Deserialize, Serialize};

/// The default robot name of the namespace.
pub const DEFAULT_ROBOT: &str = "panda";

/// A namespace is not a valid key prefix.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("namespace `{ns}`: {reason}")]
pub struct KeyError {
    pub ns: String,
    pub reason: &'static str,
}

/// The key expressions under one namespace.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct KeySpace {
    ns: String,
}

impl Default for KeySpace {
    fn default() -> Self {
        Self::for_robot(DEFAULT_ROBOT)
    }
}

fn check_chunk(s: &str) -> bool {
    !s.is_empty() && !s.contains(['*', '$', '?', '#', '/']) && !s.contains(char::is_whitespace)
}

impl KeySpace {
    /// `gam/<robot>`.
    pub fn for_robot(robot: &str) -> Self {
        Self { ns: format!("gam/{robot}") }
    }

    /// A namespace like `gam/panda` or `lab/arm2`: chunks separated by `/`, no wildcards.
    pub fn new(ns: &str) -> Result<Self, KeyError> {
        if ns.is_empty() {
            return Err(KeyError { ns: ns.into(), reason: "is empty" });
        }
        if !ns.split('/').all(check_chunk) {
            return Err(KeyError {
                ns: ns.into(),
                reason: "chunks must be non-empty and hold no `*`, `$`, `?`, `#` or spaces",
            });
        }
        Ok(Self { ns: ns.to_owned() })
    }

    pub fn namespace(&self) -> &str {
        &self.ns
    }

    pub fn camera_frame(&self, camera: &str) -> String {
        format!("{}/camera/{camera}/frame", self.ns)
    }
    pub fn robot_state(&self) -> String {
        format!("{}/robot/state", self.ns)
    }
    pub fn robot_info(&self) -> String {
        format!("{}/robot/info", self.ns)
    }
    pub fn robot_execute(&self) -> String {
        format!("{}/robot/execute", self.ns)
    }
    pub fn skill_goal(&self, skill: &str) -> String {
        format!("{}/skill/{skill}/goal", self.ns)
    }
    pub fn skill_cancel(&self, skill: &str) -> String {
        format!("{}/skill/{skill}/cancel", self.ns)
    }
    /// Where client `client` puts its goals (the skill subscribes to every client's:
    /// [`Self::skill_goal_puts`]).
    pub fn skill_goal_put(&self, skill: &str, client: &str) -> String {
        format!("{}/skill/{skill}/goals/{client}", self.ns)
    }
    /// Every client's goal puts: `<ns>/skill/<name>/goals/*`.
    pub fn skill_goal_puts(&self, skill: &str) -> String {
        format!("{}/skill/{skill}/goals/*", self.ns)
    }
    /// Where the skill puts the replies to client `client`'s goals.
    pub fn skill_replies(&self, skill: &str, client: &str) -> String {
        format!("{}/skill/{skill}/replies/{client}", self.ns)
    }
    pub fn tracker_reinit(&self, tracker: &str) -> String {
        format!("{}/tracker/{tracker}/reinit", self.ns)
    }
    pub fn tracker_track(&self, tracker: &str) -> String {
        format!("{}/tracker/{tracker}/track", self.ns)
    }
    pub fn tracker_info(&self, tracker: &str) -> String {
        format!("{}/tracker/{tracker}/info", self.ns)
    }
    pub fn sim_reset(&self) -> String {
        format!("{}/sim/reset", self.ns)
    }
    pub fn sim_event(&self) -> String {
        format!("{}/sim/event", self.ns)
    }
    pub fn sim_truth(&self) -> String {
        format!("{}/sim/truth", self.ns)
    }

    pub fn sim_info(&self) -> String {
        format!("{}/sim/info", self.ns)
    }

    /// The test-only stand-in for the person at a robot: sets a scene up the way
    /// `sim/reset` does, served only by `gam serve world --no-sim --test-hooks`.
    pub fn test_reset(&self) -> String {
        format!("{}/test/reset", self.ns)
    }

    /// The test-only stand-in for the person performing a scripted event (`sim/event`'s
    /// payload), served only with `--test-hooks`.
    pub fn test_event(&self) -> String {
        format!("{}/test/event", self.ns)
    }
    /// Liveliness token of a component (`world`, `skill/gam`, `tracker/lk`, ...).
    pub fn alive(&self, component: &str) -> String {
        format!("{}/alive/{component}", self.ns)
    }
    /// The liveliness token of controller `id` (who sends `robot/execute` under a lease).
    pub fn alive_controller(&self, id: &str) -> String {
        format!("{}/alive/controller/{id}", self.ns)
    }
    /// Every controller's liveliness tokens: `<ns>/alive/controller/**`.
    pub fn alive_controllers(&self) -> String {
        format!("{}/alive/controller/**", self.ns)
    }
}

/// Whether `id` can name a controller: one key chunk (non-empty; no `/`, `*`, `$`, `?`,
/// `#` or whitespace).
pub fn valid_controller_id(id: &str) -> bool {
    check_chunk(id)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_validation() {
        let k = KeySpace::default();
        assert_eq!(k.camera_frame("front"), "gam/panda/camera/front/frame");
        assert_eq!(k.alive("world"), "gam/panda/alive/world");
        assert_eq!(KeySpace::new("lab/arm2").unwrap().robot_execute(), "lab/arm2/robot/execute");
        assert!(KeySpace::new("gam/*").is_err());
        assert!(KeySpace::new("gam//x").is_err());
        assert!(KeySpace::new("").is_err());
    }
}
