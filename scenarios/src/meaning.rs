//! Task meaning, decided once: for each query form, which object or place is the right
//! target given the world's truth, and which world predicates say that a step is
//! achieved. The oracle planner, the evaluator's selection judge and its step scoring
//! all ask this module, so that they cannot disagree.
//!
//! "In a container" is transitive: an object rests in a container when the chain of what
//! it rests on reaches a container (a block on a block in a bowl is in the bowl), which is
//! what the world's geometric `inside` predicate sees too.

use gam_core::planner_wire::{QueryForm, TargetQuery};
use gam_core::wire::{ObjectKind, ObjectTruth, Predicate};

use crate::{Step, Success, Trial};

/// Whether `o` rests in a container, directly or on something that does.
pub fn in_container(all: &[ObjectTruth], o: &ObjectTruth) -> bool {
    let mut cur = o.resting_on.as_deref();
    // The chain is at most as long as the scene: a cycle (malformed truth) ends it.
    for _ in 0..all.len() {
        let Some(id) = cur else { return false };
        let Some(s) = by_id(all, id) else { return false };
        if s.kind.is_container() {
            return true;
        }
        cur = s.resting_on.as_deref();
    }
    false
}

/// Whether `o` is still to be done by an `any_remaining` query: not held and not in a
/// container.
pub fn is_remaining(all: &[ObjectTruth], o: &ObjectTruth) -> bool {
    !o.held && !in_container(all, o)
}

/// The right target of a query, from the truth at the start of the episode and now.
#[derive(Debug, Clone, PartialEq)]
pub enum RightTarget<'a> {
    /// Exactly this object.
    Object(&'a ObjectTruth),
    /// Any of these objects (in the query's candidate order).
    AnyOf(Vec<&'a ObjectTruth>),
    /// The place an object stood at the start of the episode (base x, y).
    StartPlace { object: &'a ObjectTruth, xy_m: [f64; 2] },
    /// A spot of free table (base x, y).
    FreeSpot { xy_m: [f64; 2] },
    /// The query does not say (no referent, or an object the scene does not have).
    Unknown,
}

/// The object called `id` in `list`.
pub fn by_id<'a>(list: &'a [ObjectTruth], id: &str) -> Option<&'a ObjectTruth> {
    list.iter().find(|o| o.id == id)
}

fn find<'a>(list: &'a [ObjectTruth], id: Option<&str>) -> Option<&'a ObjectTruth> {
    id.and_then(|id| by_id(list, id))
}

/// Base x, y of an object's centre (its box's): the footprint centre of an upright
/// object, and still its middle when it has tipped over or rolled.
pub fn xy_of(o: &ObjectTruth) -> [f64; 2] {
    [o.box_base.center_m[0], o.box_base.center_m[1]]
}

/// What `query` asks for, given the truth `start` (at the episode's start) and `now`.
pub fn right_target<'a>(query: &TargetQuery, start: &'a [ObjectTruth], now: &'a [ObjectTruth]) -> RightTarget<'a> {
    let referent = query.referent.as_deref();
    let target = match query.form {
        QueryForm::Object => find(now, referent).map(RightTarget::Object),
        QueryForm::CoveringCup => {
            let cup = find(now, referent).and_then(|b| b.covered_by.as_deref());
            find(now, cup).map(RightTarget::Object)
        }
        QueryForm::AnyRemaining => Some(RightTarget::AnyOf(
            query.candidates.iter().filter_map(|id| find(now, Some(id))).filter(|o| is_remaining(now, o)).collect(),
        )),
        QueryForm::StartPosition => {
            find(start, referent).map(|o| RightTarget::StartPlace { object: o, xy_m: xy_of(o) })
        }
        QueryForm::FreeSpot => query.position_m.map(|xy_m| RightTarget::FreeSpot { xy_m }),
    };
    target.unwrap_or(RightTarget::Unknown)
}

/// Where the report measures a placement when a step says no tolerance.
pub const DEFAULT_PLACEMENT_TOLERANCE_M: f64 = 0.05;

/// What a step puts where: the object it moves and the spot it should end on.
#[derive(Debug, Clone, PartialEq)]
pub struct PlacementTarget {
    /// The placed object: the step's `object` target (an `object` query's referent, or
    /// the cup the trial's `cover_blocks` event put over a `covering_cup` query's block).
    pub object: String,
    /// The spot (base x, y): a `start_position` target's start pose, a `free_spot`'s
    /// position.
    pub xy_m: [f64; 2],
    /// The step's `placed_near` or `near_start` tolerance, else
    /// [`DEFAULT_PLACEMENT_TOLERANCE_M`].
    pub tolerance_m: f64,
}

/// The cup the trial's `cover_blocks` event puts over `block`.
fn covering_cup_of<'t>(trial: &'t Trial, block: &str) -> Option<&'t str> {
    trial.events.iter().find_map(|e| match &e.event {
        gam_core::wire::SimEvent::CoverBlocks { covers, .. } => {
            covers.iter().find(|c| c.block == block).map(|c| c.cup.as_str())
        }
        gam_core::wire::SimEvent::MoveObjects { .. } => None,
    })
}

/// The placement a step makes, when it moves a known object to a spot (a
/// `start_position` or `free_spot` target); `None` otherwise (a destination object such
/// as a bowl, or an object chosen at run time).
pub fn placement_target(trial: &Trial, step: &Step, start: &[ObjectTruth]) -> Option<PlacementTarget> {
    let object_query = step.targets.iter().find(|t| t.role == "object")?;
    let object = match object_query.form {
        QueryForm::Object => object_query.referent.clone()?,
        QueryForm::CoveringCup => covering_cup_of(trial, object_query.referent.as_deref()?)?.to_owned(),
        _ => return None,
    };
    let xy_m = step.targets.iter().find_map(|t| match t.form {
        QueryForm::StartPosition => find(start, t.referent.as_deref()).map(xy_of),
        QueryForm::FreeSpot => t.position_m,
        _ => None,
    })?;
    let tolerance_m = step
        .success
        .iter()
        .find_map(|s| match s {
            Success::PlacedNear { tolerance_m } => Some(*tolerance_m),
            Success::NearStart { object: o, tolerance_m } if *o == object => Some(*tolerance_m),
            _ => None,
        })
        .unwrap_or(DEFAULT_PLACEMENT_TOLERANCE_M);
    Some(PlacementTarget { object, xy_m, tolerance_m })
}

/// How far `target`'s object is from its spot now (metres, in x, y), also when it is
/// still held (never put down: a miss); `None` when it is not in the scene.
pub fn placement_error_m(target: &PlacementTarget, now: &[ObjectTruth]) -> Option<f64> {
    let o = find(now, Some(&target.object))?;
    let [x, y] = xy_of(o);
    Some((x - target.xy_m[0]).hypot(y - target.xy_m[1]))
}

/// The objects a step may move on purpose: its `object` query's referent, the cup
/// covering an `covering_cup` query's block (in `now`), or an `any_remaining` query's
/// candidates. Anything else that moves was moved by accident.
pub fn step_objects(step: &Step, now: &[ObjectTruth]) -> Vec<String> {
    let Some(q) = step.targets.iter().find(|t| t.role == "object") else { return Vec::new() };
    match q.form {
        QueryForm::Object => q.referent.iter().cloned().collect(),
        QueryForm::CoveringCup => {
            find(now, q.referent.as_deref()).and_then(|b| b.covered_by.clone()).into_iter().collect()
        }
        QueryForm::AnyRemaining => q.candidates.clone(),
        QueryForm::StartPosition | QueryForm::FreeSpot => Vec::new(),
    }
}

/// The container a step puts its object into: the container of its `inside` or
/// `inside_count` success rule.
pub fn step_container(step: &Step) -> Option<&str> {
    step.success.iter().find_map(|s| match s {
        Success::Inside { container, .. } | Success::InsideCount { container, .. } => Some(container.as_str()),
        _ => None,
    })
}

/// The cups that could cover something now: every cup not held.
pub fn cups(now: &[ObjectTruth]) -> impl Iterator<Item = &ObjectTruth> {
    now.iter().filter(|o| o.kind == ObjectKind::Cup && !o.held)
}

/// The world predicates that decide whether a scored step is achieved, and how to read
/// their values ([`StepCheck::achieved`]).
#[derive(Debug, Clone, PartialEq)]
pub struct StepCheck {
    /// Ask the world these, in order.
    pub predicates: Vec<Predicate>,
    /// Ranges of `predicates` of which more must hold than the step's iterations achieved
    /// before this one ("one more of these").
    count_groups: Vec<(usize, usize)>,
    /// Where the trial's uncover order starts in `predicates` (one `covered` per block).
    order_index: usize,
    /// Where the step's `uncovered` blocks start (one `covered` per block).
    uncovered_index: usize,
    /// The step's `uncovered` blocks.
    uncovered: Vec<String>,
    /// The trial's uncover order.
    uncover_order: Vec<String>,
}

/// A step's achievement, read from the world's answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Achieved {
    Yes,
    No,
    /// An `uncovered` step done out of the trial's order (a later block is uncovered).
    WrongOrder,
}

impl StepCheck {
    /// The check of `step` in `trial`; `start` is the truth at the start of the episode
    /// (for "back where it was"). Errors name an object with no start pose.
    pub fn new(trial: &Trial, step: &Step, start: &[ObjectTruth]) -> Result<Self, String> {
        let mut predicates = Vec::new();
        let mut count_groups = Vec::new();
        let mut uncovered = Vec::new();
        for s in &step.success {
            match s {
                Success::Inside { object, container } => {
                    predicates.push(Predicate::Inside { object: object.clone(), container: container.clone() })
                }
                Success::NearStart { object, tolerance_m } => {
                    let o = find(start, Some(object)).ok_or_else(|| format!("no start pose of `{object}`"))?;
                    predicates.push(Predicate::Near {
                        object: object.clone(),
                        position_m: xy_of(o),
                        tolerance_m: *tolerance_m,
                    });
                }
                Success::Uncovered { block } => uncovered.push(block.clone()),
                Success::PlacedNear { .. } => {
                    let t = placement_target(trial, step, start)
                        .ok_or_else(|| format!("step `{}`: placed_near needs an object and a spot", step.id))?;
                    predicates.push(Predicate::Near {
                        object: t.object.clone(),
                        position_m: t.xy_m,
                        tolerance_m: t.tolerance_m,
                    });
                }
                Success::InsideCount { objects, container } => {
                    let from = predicates.len();
                    for o in objects {
                        predicates.push(Predicate::Inside { object: o.clone(), container: container.clone() });
                    }
                    count_groups.push((from, predicates.len()));
                }
            }
        }
        let order_index = predicates.len();
        for b in &trial.uncover_order {
            predicates.push(Predicate::Covered { block: b.clone() });
        }
        let uncovered_index = predicates.len();
        for b in &uncovered {
            predicates.push(Predicate::Covered { block: b.clone() });
        }
        Ok(Self {
            predicates,
            count_groups,
            order_index,
            uncovered_index,
            uncovered,
            uncover_order: trial.uncover_order.clone(),
        })
    }

    /// Whether an iteration of the step is achieved, given the world's `values` for
    /// [`StepCheck::predicates`] (missing values count as false); `achieved_before` is how
    /// many earlier iterations of the step were achieved. A count rule asks for one object
    /// more than those: each iteration must add its own, and one that failed (an object
    /// that slipped onto the floor) does not fail the iterations after it.
    pub fn achieved(&self, values: &[bool], achieved_before: u32) -> Achieved {
        let v = |i: usize| values.get(i).copied().unwrap_or(false);
        let grouped = |i: usize| self.count_groups.iter().any(|(a, b)| (*a..*b).contains(&i));
        let mut ok = (0..self.order_index).all(|i| grouped(i) || v(i));
        for (a, b) in &self.count_groups {
            let n = (*a..*b).filter(|i| v(*i)).count();
            ok &= n > achieved_before as usize;
        }
        for (k, b) in self.uncovered.iter().enumerate() {
            if v(self.uncovered_index + k) {
                ok = false;
            }
            // Order rule: no block later in the order may already be uncovered.
            if let Some(pos) = self.uncover_order.iter().position(|x| x == b) {
                if (pos + 1..self.uncover_order.len()).any(|j| !v(self.order_index + j)) {
                    return Achieved::WrongOrder;
                }
            }
        }
        if ok {
            Achieved::Yes
        } else {
            Achieved::No
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use gam_core::geometry::{OrientedBox3, Pose};

    fn truth(id: &str, kind: ObjectKind, resting_on: Option<&str>) -> ObjectTruth {
        ObjectTruth {
            id: id.into(),
            kind,
            instance_id: 10,
            color_rgb: [0, 0, 0],
            size_m: [0.04; 3],
            pose: Pose::identity(),
            box_base: OrientedBox3 { center_m: [0.0; 3], extents_m: [0.04; 3], rotation_wxyz: [1.0, 0.0, 0.0, 0.0] },
            resting_on: resting_on.map(Into::into),
            held: false,
            covered_by: None,
            robot_contact_periods: None,
            released_at_m: None,
        }
    }

    fn any_remaining(candidates: &[&str]) -> TargetQuery {
        TargetQuery {
            role: "object".into(),
            text: "any block left".into(),
            form: QueryForm::AnyRemaining,
            referent: None,
            candidates: candidates.iter().map(|c| (*c).to_string()).collect(),
            position_m: None,
        }
    }

    /// The disagreement this module ends: a block stacked on a block that is in a bowl is
    /// in the bowl (the oracle said so, the selection judge did not); it is no longer a
    /// remaining candidate for either.
    #[test]
    fn a_block_on_a_block_in_a_bowl_is_in_the_bowl() {
        let now = vec![
            truth("bowl", ObjectKind::Bowl, None),
            truth("low", ObjectKind::Block, Some("bowl")),
            truth("top", ObjectKind::Block, Some("low")),
            truth("free", ObjectKind::Block, None),
            truth("on_free", ObjectKind::Block, Some("free")),
        ];
        assert!(in_container(&now, &now[1]) && in_container(&now, &now[2]));
        assert!(!in_container(&now, &now[3]) && !in_container(&now, &now[4]));
        let q = any_remaining(&["low", "top", "free", "on_free"]);
        match right_target(&q, &[], &now) {
            RightTarget::AnyOf(objects) => {
                let ids: Vec<&str> = objects.iter().map(|o| o.id.as_str()).collect();
                assert_eq!(ids, ["free", "on_free"]);
            }
            other => panic!("{other:?}"),
        }
    }

    fn builtin_trial(name: &str) -> Trial {
        let s = crate::builtin().unwrap().into_iter().find(|s| s.name() == name).unwrap();
        s.trial(crate::Variant::Id, 0, s.trial_seed(0, crate::Variant::Id, 0)).unwrap()
    }

    #[test]
    fn placements_name_the_moved_object_and_its_spot() {
        // uncover_rgb: the cup the cover event put over the red block, to the free spot.
        let t = builtin_trial("uncover_rgb");
        let p = placement_target(&t, &t.steps[0], &[]).unwrap();
        assert_eq!((p.object.as_str(), p.xy_m, p.tolerance_m), ("cup_a", [0.3, -0.3], DEFAULT_PLACEMENT_TOLERANCE_M));
        // restore_layout: the block back to its start pose, with the step's tolerance.
        let t = builtin_trial("restore_layout");
        let mut start = truth("red_block", ObjectKind::Block, None);
        start.box_base.center_m = [0.5, 0.1, 0.02];
        let p = placement_target(&t, &t.steps[0], std::slice::from_ref(&start)).unwrap();
        assert_eq!((p.object.as_str(), p.xy_m, p.tolerance_m), ("red_block", [0.5, 0.1], 0.04));
        let mut now = start.clone();
        now.box_base.center_m = [0.53, 0.14, 0.02];
        assert!((placement_error_m(&p, &[now.clone()]).unwrap() - 0.05).abs() < 1e-9);
        now.held = true;
        assert!((placement_error_m(&p, std::slice::from_ref(&now)).unwrap() - 0.05).abs() < 1e-9, "held: measured");
        now.id = "other".into();
        assert_eq!(placement_error_m(&p, &[now]), None, "not in the scene");
        // sort_into_bowls: the destination is a bowl, not a spot.
        let t = builtin_trial("sort_into_bowls");
        assert_eq!(placement_target(&t, &t.steps[0], &[]), None);
    }

    #[test]
    fn placed_near_is_a_near_predicate_on_the_placed_object() {
        let mut t = builtin_trial("uncover_rgb");
        t.steps[0].success.push(Success::PlacedNear { tolerance_m: 0.03 });
        let check = StepCheck::new(&t, &t.steps[0], &[]).unwrap();
        assert!(check.predicates.contains(&Predicate::Near {
            object: "cup_a".into(),
            position_m: [0.3, -0.3],
            tolerance_m: 0.03
        }));
        assert_eq!(placement_target(&t, &t.steps[0], &[]).unwrap().tolerance_m, 0.03);
    }

    /// clear_the_table: each iteration must add one object to the bin, and an iteration
    /// that failed (its object slipped onto the table) does not fail the ones after it.
    #[test]
    fn a_count_rule_asks_one_more_than_the_iterations_achieved_before() {
        let t = builtin_trial("clear_the_table");
        let check = StepCheck::new(&t, &t.steps[0], &[]).unwrap();
        assert_eq!(check.predicates.len(), 3, "one `inside` per object: {:?}", check.predicates);
        let one_in = [false, true, false];
        assert_eq!(check.achieved(&[false; 3], 0), Achieved::No);
        assert_eq!(check.achieved(&one_in, 0), Achieved::Yes, "the first object in");
        assert_eq!(check.achieved(&one_in, 1), Achieved::No, "the next attempt added none");
        assert_eq!(check.achieved(&[true, true, false], 1), Achieved::Yes);
        // The rule does not see the iteration's index: iteration 2 after a failed
        // iteration 1 is the `one_in, 0` case above, achieved.
        assert_eq!(check.achieved(&[true; 3], 2), Achieved::Yes);
        assert_eq!(check.achieved(&[true, true], 2), Achieved::No, "a missing value counts as false");
    }

    #[test]
    fn a_cycle_in_the_truth_ends() {
        let now = vec![truth("a", ObjectKind::Block, Some("b")), truth("b", ObjectKind::Block, Some("a"))];
        assert!(!in_container(&now, &now[0]));
    }

    #[test]
    fn a_held_object_is_not_remaining_and_the_covering_cup_is_the_truths() {
        let mut now = vec![truth("cup", ObjectKind::Cup, None), truth("b", ObjectKind::Block, None)];
        now[1].covered_by = Some("cup".into());
        let q = TargetQuery { form: QueryForm::CoveringCup, referent: Some("b".into()), ..any_remaining(&[]) };
        assert!(matches!(right_target(&q, &[], &now), RightTarget::Object(o) if o.id == "cup"));
        now[1].held = true;
        assert!(!is_remaining(&now, &now[1]));
        let q = TargetQuery { referent: Some("gone".into()), form: QueryForm::Object, ..any_remaining(&[]) };
        assert_eq!(right_target(&q, &[], &now), RightTarget::Unknown);
    }
}
