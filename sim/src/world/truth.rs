//! Ground truth: object states and the predicates of the evaluator.

use super::*;

impl World {
    /// Ground truth of every object, in scene order.
    pub fn objects(&self) -> Vec<ObjectTruth> {
        self.objects
            .iter()
            .enumerate()
            .map(|(i, o)| ObjectTruth {
                id: o.spec.id.clone(),
                kind: o.spec.kind,
                instance_id: o.instance_id,
                color_rgb: o.spec.color_rgb,
                size_m: o.spec.size_m,
                pose: Pose::from_isometry(&o.pose),
                box_base: o.box_base(),
                resting_on: o.resting_on.map(|j| self.objects[j].spec.id.clone()),
                held: self.held == Some(i),
                covered_by: o.covered_by.map(|j| self.objects[j].spec.id.clone()),
                robot_contact_periods: (self.config.kind == WorldKind::Physics).then_some(o.robot_contact_periods),
                released_at_m: o.released_at.map(|p| [p.x, p.y, p.z]),
            })
            .collect()
    }

    pub fn held(&self) -> Option<String> {
        self.held.map(|i| self.objects[i].spec.id.clone())
    }

    /// Evaluates predicates; an unknown object is an error naming the predicate.
    pub fn evaluate(&self, predicates: &[Predicate]) -> Result<Vec<bool>, WorldError> {
        predicates
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let f = |name: &str| format!("predicates[{k}].{name}");
                Ok(match p {
                    Predicate::Inside { object, container } => {
                        let i = self.index_of(object, &f("object"))?;
                        let c = self.index_of(container, &f("container"))?;
                        self.inside(i, c)
                    }
                    Predicate::Near { object, position_m, tolerance_m } => {
                        let i = self.index_of(object, &f("object"))?;
                        if !tolerance_m.is_finite() || *tolerance_m < 0.0 {
                            return Err(WorldError::new(
                                ErrorCode::BadRequest,
                                "tolerance must be >= 0",
                                f("tolerance_m"),
                            ));
                        }
                        let xy = self.objects[i].xy();
                        self.held != Some(i) && (xy[0] - position_m[0]).hypot(xy[1] - position_m[1]) <= *tolerance_m
                    }
                    Predicate::Covered { block } => {
                        let i = self.index_of(block, &f("block"))?;
                        self.objects[i].covered_by.is_some()
                    }
                    Predicate::Held { object } => {
                        let i = self.index_of(object, &f("object"))?;
                        self.held == Some(i)
                    }
                })
            })
            .collect()
    }

    pub(super) fn inside(&self, i: usize, c: usize) -> bool {
        if i == c || self.held == Some(i) || self.held == Some(c) {
            return false;
        }
        let (o, k) = (&self.objects[i], &self.objects[c]);
        if !k.spec.kind.is_container() {
            return false;
        }
        let bottom = o.bottom_z();
        k.inner_contains(o.xy(), 0.0) && bottom >= k.bottom_z() - 1e-6 && bottom < k.bottom_z() + k.height()
    }
}
