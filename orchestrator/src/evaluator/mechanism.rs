//! Why a failed step failed, read from the world's truth before and after the attempt:
//! the object was let go of above its container and came to rest outside it
//! (`dropped-outside`), it or its container ended tipped over (`toppled`), or the robot
//! moved an object it did not hold by touching it (`knocked`). Only state decides: where an object
//! was let go of (`released_at_m`), how it is turned, and how many control periods the
//! robot touched it (`robot_contact_periods`, from a world with contacts).

use gam_core::geometry::OrientedBox3;
use gam_core::nalgebra::{Point3, UnitQuaternion, Vector3};
use gam_core::wire::ObjectTruth;
use gam_scenarios::meaning::{by_id as find, step_container, step_objects};
use gam_scenarios::Step;

use crate::episode::StepCause;

/// How far (metres) an object the attempt did not hold must have moved, with the robot
/// touching it, to count as knocked.
pub const KNOCKED_M: f64 = 0.03;

/// How far (radians) an object's up axis must turn to count as toppled (45 degrees).
pub const TOPPLED_RAD: f64 = std::f64::consts::FRAC_PI_4;

/// How far outside a container's footprint (metres) a release still counts as above it.
pub const ABOVE_CONTAINER_MARGIN_M: f64 = 0.01;

fn up_axis(o: &ObjectTruth) -> Vector3<f64> {
    let [w, x, y, z] = o.pose.rotation_wxyz;
    UnitQuaternion::from_quaternion(gam_core::nalgebra::Quaternion::new(w, x, y, z)) * Vector3::z()
}

/// The angle (radians) between `o`'s up axis before and after.
fn tilt_rad(before: &ObjectTruth, after: &ObjectTruth) -> f64 {
    up_axis(before).dot(&up_axis(after)).clamp(-1.0, 1.0).acos()
}

fn center(o: &ObjectTruth) -> Vector3<f64> {
    Vector3::from(o.box_base.center_m)
}

/// Whether `p` lies above (or below) `container`'s footprint, with a margin.
fn above(container: &OrientedBox3, p: [f64; 3]) -> bool {
    let b = container.inflated(ABOVE_CONTAINER_MARGIN_M);
    let local = b.pose().inverse_transform_point(&Point3::from(p));
    let h = 0.5 * b.extents();
    local.x.abs() <= h.x && local.y.abs() <= h.y
}

/// The objects the attempt had in its fingers: held now, or let go of since `before`
/// (their `released_at_m` changed).
pub fn let_go<'a>(before: &[ObjectTruth], after: &'a [ObjectTruth]) -> Vec<&'a ObjectTruth> {
    after
        .iter()
        .filter(|o| {
            o.held
                || (o.released_at_m.is_some() && find(before, &o.id).is_none_or(|b| b.released_at_m != o.released_at_m))
        })
        .collect()
}

/// One failed attempt at a step: the truth `before` it and `after` it (objects settled),
/// the step's own objects (as they were before), and what the attempt let go of, read
/// once.
#[derive(Debug)]
pub struct Attempt<'a> {
    before: &'a [ObjectTruth],
    after: &'a [ObjectTruth],
    own: Vec<String>,
    container: Option<&'a str>,
    /// The objects the attempt had in its fingers ([`let_go`]).
    grasped: Vec<&'a ObjectTruth>,
    /// The step's own objects among them that are not held now.
    released_own: Vec<String>,
}

impl<'a> Attempt<'a> {
    pub fn new(step: &'a Step, before: &'a [ObjectTruth], after: &'a [ObjectTruth]) -> Self {
        let own = step_objects(step, before);
        let grasped = let_go(before, after);
        let released_own = grasped.iter().filter(|o| !o.held && own.contains(&o.id)).map(|o| o.id.clone()).collect();
        Self { before, after, own, container: step_container(step), grasped, released_own }
    }

    /// The step's container, when its success rule names one.
    pub fn container(&self) -> Option<&'a str> {
        self.container
    }

    /// Whether one of the step's objects is still in the fingers.
    pub fn still_held(&self) -> bool {
        self.after.iter().any(|o| o.held && self.own.contains(&o.id))
    }

    /// The step's objects let go of during the attempt (not held now): the ones whose
    /// `inside` the step's container [`Attempt::diagnose`] needs to know.
    pub fn released_own(&self) -> &[String] {
        &self.released_own
    }

    /// The mechanism that made the attempt fail; `inside(id)` says whether object `id`
    /// (one of [`Attempt::released_own`]) is inside the step's container now. `None`
    /// when the truth shows no mechanism.
    pub fn diagnose(&self, inside: &dyn Fn(&str) -> bool) -> Option<StepCause> {
        let (before, after, grasped, container) = (self.before, self.after, &self.grasped, self.container);
        if let Some(c) = container.and_then(|c| find(before, c)) {
            let outside = self.released_own.iter().any(|id| {
                !inside(id) && find(after, id).and_then(|o| o.released_at_m).is_some_and(|p| above(&c.box_base, p))
            });
            if outside {
                return Some(StepCause::DroppedOutside);
            }
        }
        let mut watched: Vec<&str> = grasped.iter().map(|o| o.id.as_str()).collect();
        watched.extend(container);
        let toppled = watched.iter().any(|id| match (find(before, id), find(after, id)) {
            (Some(b), Some(a)) => !a.held && tilt_rad(b, a) > TOPPLED_RAD,
            _ => false,
        });
        if toppled {
            return Some(StepCause::Toppled);
        }
        let knocked = after.iter().any(|a| {
            let Some(b) = find(before, &a.id) else { return false };
            // What the attempt held moved on purpose; anything else the robot moved, the
            // step's own object included when it was pushed away instead of grasped, was
            // knocked.
            let meant = grasped.iter().any(|g| g.id == a.id);
            let touched = matches!((b.robot_contact_periods, a.robot_contact_periods), (Some(x), Some(y)) if y > x);
            !meant && touched && (center(a) - center(b)).norm() > KNOCKED_M
        });
        knocked.then_some(StepCause::Knocked)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use gam_core::geometry::Pose;
    use gam_core::planner_wire::{QueryForm, TargetQuery};
    use gam_core::wire::ObjectKind;
    use gam_scenarios::{Context, OnFailure, Success};

    fn obj(id: &str, kind: ObjectKind, xyz: [f64; 3], size: f64) -> ObjectTruth {
        ObjectTruth {
            id: id.into(),
            kind,
            instance_id: 10,
            color_rgb: [0, 0, 0],
            size_m: [size; 3],
            pose: Pose { translation_m: [xyz[0], xyz[1], xyz[2] - 0.5 * size], rotation_wxyz: [1.0, 0.0, 0.0, 0.0] },
            box_base: OrientedBox3 { center_m: xyz, extents_m: [size; 3], rotation_wxyz: [1.0, 0.0, 0.0, 0.0] },
            resting_on: None,
            held: false,
            covered_by: None,
            robot_contact_periods: Some(0),
            released_at_m: None,
        }
    }

    fn query(role: &str, referent: &str) -> TargetQuery {
        TargetQuery {
            role: role.into(),
            text: referent.into(),
            form: QueryForm::Object,
            referent: Some(referent.into()),
            candidates: Vec::new(),
            position_m: None,
        }
    }

    /// "Put the red block in the bowl".
    fn step() -> Step {
        Step {
            id: "red".into(),
            operation: "put the red block in the bowl".into(),
            targets: vec![query("object", "red"), query("destination", "bowl")],
            context: Context::None,
            depends_on: Vec::new(),
            attempts: 1,
            time_limit_s: 30.0,
            on_failure: OnFailure::Continue,
            repeat_max: None,
            success: vec![Success::Inside { object: "red".into(), container: "bowl".into() }],
        }
    }

    fn scene() -> Vec<ObjectTruth> {
        vec![
            obj("red", ObjectKind::Block, [0.4, 0.0, 0.02], 0.04),
            obj("bowl", ObjectKind::Bowl, [0.5, 0.2, 0.03], 0.14),
            obj("blue", ObjectKind::Block, [0.5, -0.1, 0.02], 0.04),
        ]
    }

    #[test]
    fn let_go_of_above_the_bowl_and_resting_beside_it_is_dropped_outside() {
        let before = scene();
        let mut after = scene();
        after[0].box_base.center_m = [0.59, 0.2, 0.02];
        after[0].released_at_m = Some([0.52, 0.21, 0.12]);
        assert_eq!(Attempt::new(&step(), &before, &after).diagnose(&|_| false), Some(StepCause::DroppedOutside));
        // Inside after all (the step failed for another reason): not this mechanism.
        assert_eq!(Attempt::new(&step(), &before, &after).diagnose(&|id| id == "red"), None);
        // Let go of far from the bowl: not this mechanism (and nothing else either).
        after[0].released_at_m = Some([0.3, -0.2, 0.12]);
        assert_eq!(Attempt::new(&step(), &before, &after).diagnose(&|_| false), None);
    }

    #[test]
    fn a_block_put_down_on_its_side_is_toppled() {
        let before = scene();
        let mut after = scene();
        // Let go of (slipped) on the way, away from the bowl.
        after[0].released_at_m = Some([0.42, 0.05, 0.15]);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        after[0].pose.rotation_wxyz = [h, h, 0.0, 0.0];
        assert_eq!(Attempt::new(&step(), &before, &after).diagnose(&|_| false), Some(StepCause::Toppled));
        // Turned 30 degrees: not toppled.
        let (s, c) = (15f64.to_radians().sin(), 15f64.to_radians().cos());
        after[0].pose.rotation_wxyz = [c, s, 0.0, 0.0];
        assert_eq!(Attempt::new(&step(), &before, &after).diagnose(&|_| false), None);
    }

    #[test]
    fn a_neighbour_the_arm_touched_and_moved_is_knocked_and_one_it_did_not_touch_is_not() {
        let before = scene();
        let mut after = scene();
        after[2].box_base.center_m = [0.5, -0.14, 0.02];
        // Moved 4 cm, not touched by the robot (pushed by something else): not knocked.
        assert_eq!(Attempt::new(&step(), &before, &after).diagnose(&|_| false), None);
        after[2].robot_contact_periods = Some(3);
        assert_eq!(Attempt::new(&step(), &before, &after).diagnose(&|_| false), Some(StepCause::Knocked));
        // Touched but moved 2 cm: not knocked.
        after[2].box_base.center_m = [0.5, -0.12, 0.02];
        assert_eq!(Attempt::new(&step(), &before, &after).diagnose(&|_| false), None);
        // A world without contacts cannot tell.
        after[2].box_base.center_m = [0.5, -0.2, 0.02];
        after[2].robot_contact_periods = None;
        assert_eq!(Attempt::new(&step(), &before, &after).diagnose(&|_| false), None);
    }

    #[test]
    fn the_step_s_object_pushed_away_is_knocked_and_carried_is_not() {
        let before = scene();
        let mut after = scene();
        after[0].box_base.center_m = [0.45, 0.0, 0.02];
        after[0].robot_contact_periods = Some(5);
        assert_eq!(
            Attempt::new(&step(), &before, &after).diagnose(&|_| false),
            Some(StepCause::Knocked),
            "pushed, never held"
        );
        after[0].released_at_m = Some([0.3, -0.2, 0.1]);
        assert_eq!(
            Attempt::new(&step(), &before, &after).diagnose(&|_| false),
            None,
            "held and let go of: moved on purpose"
        );
    }
}
