//! Drawing a trial from a scenario and a seed: the layout (ID and OOD), and for OOD the
//! background, lighting, object instances, hue shifts and distractors.

use gam_core::color::{hsv_to_rgb, kelvin_rgb, rgb_to_hsv};
use gam_core::wire::{Appearance, Cover, ObjectKind, ObjectMove, ObjectSpec, SceneSpec, SimEvent, Surface};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::schema::{EventKind, ObjectDecl, OodDecl, SuccessDecl, When};
use crate::{
    color_rgb, EventTime, ObjectInfo, Scenario, ScenarioError, Step, Success, TargetQuery, Trial, TrialEvent, Variant,
};

fn footprint_radius(kind: ObjectKind, size: &[f64; 3]) -> f64 {
    match kind {
        ObjectKind::Block | ObjectKind::Bin => 0.5 * size[0].hypot(size[1]),
        _ => 0.5 * size[0],
    }
}

fn surface(rng: &mut ChaCha8Rng, near: &[[u8; 3]]) -> Surface {
    let base: [u8; 3] = [rng.gen_range(60..230), rng.gen_range(60..230), rng.gen_range(60..230)];
    // Sometimes a colour near one of the objects'.
    let a = if !near.is_empty() && rng.gen_bool(0.4) {
        let c = near[rng.gen_range(0..near.len())];
        c.map(|v| (i32::from(v) + rng.gen_range(-25..=25)).clamp(0, 255) as u8)
    } else {
        base
    };
    let b = a.map(|v| (i32::from(v) + rng.gen_range(-70..=70)).clamp(0, 255) as u8);
    match rng.gen_range(0..3) {
        0 => Surface::Checker { rgb_a: a, rgb_b: b, cell_m: rng.gen_range(0.03..0.12) },
        1 => Surface::Stripes {
            rgb_a: a,
            rgb_b: b,
            period_m: rng.gen_range(0.03..0.15),
            angle_rad: rng.gen_range(0.0..std::f64::consts::PI),
        },
        _ => Surface::Noise { rgb_a: a, rgb_b: b, scale_m: rng.gen_range(0.03..0.2), seed: rng.gen() },
    }
}

/// An OOD look: textured table and background (sometimes near one of `near` colours)
/// when `ood.backgrounds`, light intensity, ambient, colour temperature and direction in
/// `ood`'s ranges.
fn draw_appearance(rng: &mut ChaCha8Rng, ood: &OodDecl, near: &[[u8; 3]]) -> Appearance {
    let mut appearance = Appearance::default();
    if ood.backgrounds {
        appearance.table = surface(rng, near);
        appearance.background = surface(rng, near);
    }
    appearance.light_intensity = rng.gen_range(ood.light_intensity[0]..=ood.light_intensity[1]);
    appearance.ambient = rng.gen_range(ood.ambient[0]..=ood.ambient[1]);
    appearance.light_rgb = kelvin_rgb(rng.gen_range(ood.color_temperature_k[0]..=ood.color_temperature_k[1]));
    appearance.light_direction_base = [rng.gen_range(-0.8..0.8), rng.gen_range(-0.8..0.8), -1.0];
    appearance
}

/// An OOD look drawn from `seed` with the default OOD ranges (what a scenario without an
/// `[variants.ood]` table gets), for perception tests outside this crate.
pub fn ood_appearance(seed: u64, near: &[[u8; 3]]) -> Appearance {
    draw_appearance(&mut ChaCha8Rng::seed_from_u64(seed), &OodDecl::default(), near)
}

/// A place touching-close (4 to 12 mm) to one of the task objects already placed, that
/// overlaps nothing; `None` when no angle around the chosen object is free.
fn clutter_position(rng: &mut ChaCha8Rng, task: &[ObjectSpec], placed: &[Placed], radius: f64) -> Option<[f64; 2]> {
    if task.is_empty() {
        return None;
    }
    let o = &task[rng.gen_range(0..task.len())];
    let r_o = footprint_radius(o.kind, &o.size_m);
    let gap = rng.gen_range(0.004..0.012);
    let start = rng.gen_range(0.0..std::f64::consts::TAU);
    for k in 0..12 {
        let a = start + k as f64 * std::f64::consts::TAU / 12.0;
        let d = r_o + radius + gap;
        let xy = [o.position_m[0] + d * a.cos(), o.position_m[1] + d * a.sin()];
        let clear = placed.iter().all(|p| (p.xy[0] - xy[0]).hypot(p.xy[1] - xy[1]) >= p.radius + radius + 0.003);
        // Stay on the reachable part of the table.
        let on_table = (0.3..=0.7).contains(&xy[0]) && xy[1].abs() <= 0.38;
        if clear && on_table {
            return Some(xy);
        }
    }
    None
}

struct Placed {
    xy: [f64; 2],
    radius: f64,
}

fn draw_position(
    rng: &mut ChaCha8Rng,
    s: &Scenario,
    placed: &[Placed],
    radius: f64,
    avoid: Option<[f64; 2]>,
    what: &str,
) -> Result<[f64; 2], ScenarioError> {
    let l = &s.file.layout;
    for _ in 0..300 {
        let x = rng.gen_range(l.x_m[0] + radius..=(l.x_m[1] - radius).max(l.x_m[0] + radius));
        let y = rng.gen_range(l.y_m[0] + radius..=(l.y_m[1] - radius).max(l.y_m[0] + radius));
        let clear = placed.iter().all(|p| (p.xy[0] - x).hypot(p.xy[1] - y) >= p.radius + radius + l.spacing_m);
        let away = avoid.is_none_or(|a| (a[0] - x).hypot(a[1] - y) >= 2.0 * radius + l.spacing_m);
        if clear && away {
            return Ok([x, y]);
        }
    }
    Err(ScenarioError {
        file: s.source.clone(),
        line: 0,
        column: 0,
        field: Some("layout".into()),
        message: format!("no room in the layout for `{what}` (region too small for the objects and spacing)"),
        hint: Some("widen layout.x_m / layout.y_m or lower layout.spacing_m".into()),
    })
}

/// A variant of an object for OOD trials: another instance of the same kind (the query
/// text names the kind, so the kind stays): other proportions and size. A block becomes
/// a cuboid of another aspect, a cylinder another radius and height.
fn other_instance(rng: &mut ChaCha8Rng, o: &ObjectDecl) -> (ObjectKind, [f64; 3]) {
    let s = o.size_m;
    match o.kind {
        ObjectKind::Block if o.vary_instance => {
            let scale = rng.gen_range(0.85..1.15);
            let aspect = rng.gen_range(0.75..1.0);
            (
                (ObjectKind::Block),
                [(s[0] * scale).min(0.06), (s[1] * scale * aspect).min(0.06), s[2] * rng.gen_range(0.8..1.25)],
            )
        }
        ObjectKind::Cylinder if o.vary_instance => {
            let w = (s[0] * rng.gen_range(0.8..1.15)).min(0.06);
            (ObjectKind::Cylinder, [w, w, s[2] * rng.gen_range(0.85..1.3)])
        }
        ObjectKind::Bowl if o.vary_instance => {
            let scale = rng.gen_range(0.9..1.1);
            (ObjectKind::Bowl, [s[0] * scale, s[1] * scale, s[2] * rng.gen_range(0.85..1.15)])
        }
        kind => (kind, s),
    }
}

impl Scenario {
    /// Draws one trial.
    pub fn trial(&self, variant: Variant, trial: u32, seed: u64) -> Result<Trial, ScenarioError> {
        draw(self, variant, trial, seed)
    }
}

fn draw(s: &Scenario, variant: Variant, trial: u32, seed: u64) -> Result<Trial, ScenarioError> {
    let f = &s.file;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let ood = (variant == Variant::Ood).then_some(&f.variants.ood);
    let mut objects: Vec<ObjectSpec> = Vec::new();
    let mut infos: Vec<ObjectInfo> = Vec::new();
    let mut placed: Vec<Placed> = Vec::new();
    // Draw kinds, sizes and colours first; then the layout: fixed positions, then the
    // rest largest first, restarting the whole layout when one does not fit.
    let drawn: Vec<(ObjectKind, [f64; 3], [u8; 3])> = f
        .objects
        .iter()
        .map(|o| {
            let (kind, size) = match ood {
                Some(v) if v.instances => other_instance(&mut rng, o),
                _ => (o.kind, o.size_m),
            };
            let mut rgb = color_rgb(o.color.get_ref()).unwrap_or([128, 128, 128]);
            if let Some(v) = ood {
                let (h, sat, val) = rgb_to_hsv(rgb);
                if sat > 0.25 {
                    rgb = hsv_to_rgb(
                        h + rng.gen_range(-v.hue_shift_deg..=v.hue_shift_deg),
                        sat,
                        (val * rng.gen_range(0.85..1.1)).min(1.0),
                    );
                }
            }
            (kind, size, rgb)
        })
        .collect();
    let mut order: Vec<usize> = (0..f.objects.len()).filter(|&i| f.objects[i].position_m.is_none()).collect();
    order.sort_by(|&a, &b| {
        footprint_radius(drawn[b].0, &drawn[b].1).total_cmp(&footprint_radius(drawn[a].0, &drawn[a].1))
    });
    let mut specs: Vec<Option<ObjectSpec>> = vec![None; f.objects.len()];
    let mut last_err = None;
    for _attempt in 0..100 {
        placed.clear();
        specs.iter_mut().for_each(|x| *x = None);
        let mut ok = true;
        for i in (0..f.objects.len()).filter(|&i| f.objects[i].position_m.is_some()).chain(order.iter().copied()) {
            let o = &f.objects[i];
            let (kind, size, rgb) = drawn[i];
            let radius = footprint_radius(kind, &size);
            let xy = match o.position_m {
                Some(p) => p,
                None => match draw_position(&mut rng, s, &placed, radius, None, o.id.get_ref()) {
                    Ok(p) => p,
                    Err(e) => {
                        last_err = Some(e);
                        ok = false;
                        break;
                    }
                },
            };
            placed.push(Placed { xy, radius });
            let yaw = if kind == ObjectKind::Block { rng.gen_range(-0.6..0.6) } else { 0.0 };
            specs[i] = Some(ObjectSpec {
                id: o.id.get_ref().clone(),
                kind,
                color_rgb: rgb,
                size_m: size,
                position_m: xy,
                yaw_rad: yaw,
                mass_kg: o.mass_kg,
                friction: o.friction,
            });
        }
        if ok {
            last_err = None;
            break;
        }
    }
    if let Some(e) = last_err {
        return Err(e);
    }
    for (o, spec) in f.objects.iter().zip(specs) {
        if let Some(spec) = spec {
            infos.push(ObjectInfo {
                id: spec.id.clone(),
                kind: spec.kind,
                color: o.color.get_ref().clone(),
                size_m: spec.size_m,
                distractor: false,
            });
            objects.push(spec);
        }
    }
    let mut appearance = Appearance::default();
    if let Some(v) = ood {
        let task_colours: Vec<[u8; 3]> = objects.iter().map(|o| o.color_rgb).collect();
        let n = rng.gen_range(v.distractors[0]..=v.distractors[1].max(v.distractors[0]));
        let used: Vec<&str> = f.objects.iter().map(|o| o.color.get_ref().as_str()).collect();
        for k in 0..n {
            // Alternate: same colour as a task object but another kind; another colour of a task kind.
            // Alternate: the colour of a task object on another kind (a ball or a plate);
            // a task object's kind in the unused palette colour nearest to its colour
            // (an orange block beside the red one).
            let graspable: Vec<&ObjectDecl> =
                f.objects.iter().filter(|o| matches!(o.kind, ObjectKind::Block | ObjectKind::Cylinder)).collect();
            let (kind, color) = if k % 2 == 0 && !used.is_empty() {
                (
                    if rng.gen_bool(0.5) { ObjectKind::Ball } else { ObjectKind::Plate },
                    used[rng.gen_range(0..used.len())].to_owned(),
                )
            } else {
                let free: Vec<&str> = crate::PALETTE.iter().map(|(n, _)| *n).filter(|n| !used.contains(n)).collect();
                let like = graspable.get(rng.gen_range(0..graspable.len().max(1))).copied();
                let kind = like.map_or(ObjectKind::Block, |o| o.kind);
                let near = like.and_then(|o| color_rgb(o.color.get_ref())).and_then(|rgb| {
                    let lab = gam_core::color::srgb_to_lab(rgb);
                    gam_core::color::nearest_named(&lab, &free, 0.5).map(|(n, _)| n)
                });
                let c = near.or_else(|| free.get(rng.gen_range(0..free.len().max(1))).copied()).unwrap_or("gray");
                (kind, c.to_owned())
            };
            let size = match kind {
                ObjectKind::Plate => [0.09, 0.09, 0.012],
                ObjectKind::Ball => [0.045, 0.045, 0.045],
                _ => [0.04, 0.04, 0.045],
            };
            let radius = footprint_radius(kind, &size);
            let id = format!("distractor_{k}");
            // Half of them stand in clutter: next to a task object, a few millimetres
            // off, where a segmentation by colour and depth has to tell them apart.
            let beside = if rng.gen_bool(0.5) { clutter_position(&mut rng, &objects, &placed, radius) } else { None };
            let xy = match beside {
                Some(xy) => xy,
                None => match draw_position(&mut rng, s, &placed, radius, None, &id) {
                    Ok(xy) => xy,
                    Err(_) => break,
                },
            };
            placed.push(Placed { xy, radius });
            let rgb = color_rgb(&color).unwrap_or([128, 128, 128]);
            objects.push(ObjectSpec {
                id: id.clone(),
                kind,
                color_rgb: rgb,
                size_m: size,
                position_m: xy,
                yaw_rad: rng.gen_range(-0.6..0.6),
                mass_kg: None,
                friction: None,
            });
            infos.push(ObjectInfo { id, kind, color, size_m: size, distractor: true });
        }
        appearance = draw_appearance(&mut rng, v, &task_colours);
    }
    // Events, resolved with positions drawn now.
    let mut events = Vec::new();
    for e in &f.events {
        let when = &e.when;
        let event = match e.kind {
            EventKind::CoverBlocks => SimEvent::CoverBlocks {
                covers: e
                    .covers
                    .iter()
                    .map(|c| Cover { cup: c.cup.get_ref().clone(), block: c.block.get_ref().clone() })
                    .collect(),
                shuffle_blocks: false,
                seed: 0,
            },
            EventKind::MoveAway => {
                let ids: Vec<&str> = e.objects.iter().map(|m| m.get_ref().as_str()).collect();
                // Everything that stays where it is, plus the moved objects' old places.
                let mut occupied: Vec<Placed> = objects
                    .iter()
                    .filter(|o| !ids.contains(&o.id.as_str()))
                    .map(|o| Placed { xy: o.position_m, radius: footprint_radius(o.kind, &o.size_m) })
                    .collect();
                let mut moves = Vec::new();
                for id in &ids {
                    let Some(o) = objects.iter().find(|o| o.id == *id) else { continue };
                    let radius = footprint_radius(o.kind, &o.size_m);
                    let old: Vec<[f64; 2]> =
                        objects.iter().filter(|x| ids.contains(&x.id.as_str())).map(|x| x.position_m).collect();
                    let mut xy = o.position_m;
                    for _ in 0..200 {
                        xy = draw_position(&mut rng, s, &occupied, radius, Some(o.position_m), id)?;
                        if old.iter().all(|p| (p[0] - xy[0]).hypot(p[1] - xy[1]) >= 2.0 * radius + f.layout.spacing_m) {
                            break;
                        }
                    }
                    occupied.push(Placed { xy, radius });
                    moves.push(ObjectMove { id: (*id).to_owned(), position_m: xy, yaw_rad: rng.gen_range(-0.6..0.6) });
                }
                SimEvent::MoveObjects { moves }
            }
        };
        let when = match when {
            When::AfterStart => EventTime::AfterStart,
            When::BeforeStep(s) => EventTime::BeforeStep(s.get_ref().clone()),
        };
        events.push(TrialEvent { when, event });
    }
    let steps = f
        .steps
        .iter()
        .map(|st| Step {
            id: st.id.get_ref().clone(),
            operation: st.operation.clone(),
            targets: st
                .targets
                .iter()
                .map(|(role, t)| TargetQuery {
                    role: role.clone(),
                    text: t.text.clone(),
                    form: t.form,
                    referent: t.referent.as_ref().map(|r| r.get_ref().clone()),
                    candidates: t.candidates.iter().map(|c| c.get_ref().clone()).collect(),
                    position_m: t.position_m,
                })
                .collect(),
            context: st.context,
            depends_on: st.depends_on.iter().map(|d| d.get_ref().clone()).collect(),
            attempts: st.attempts,
            time_limit_s: st.time_limit_s,
            on_failure: st.on_failure,
            repeat_max: st.repeat.map(|r| r.max),
            success: st
                .success
                .iter()
                .map(|p| match p {
                    SuccessDecl::Inside { object, container } => {
                        Success::Inside { object: object.get_ref().clone(), container: container.get_ref().clone() }
                    }
                    SuccessDecl::NearStart { object, tolerance_m } => {
                        Success::NearStart { object: object.get_ref().clone(), tolerance_m: *tolerance_m }
                    }
                    SuccessDecl::Uncovered(b) => Success::Uncovered { block: b.get_ref().clone() },
                    SuccessDecl::PlacedNear { tolerance_m } => Success::PlacedNear { tolerance_m: *tolerance_m },
                    SuccessDecl::InsideCount { objects, container } => Success::InsideCount {
                        objects: objects.iter().map(|o| o.get_ref().clone()).collect(),
                        container: container.get_ref().clone(),
                    },
                })
                .collect(),
        })
        .collect();
    Ok(Trial {
        task: f.name.clone(),
        variant,
        trial,
        seed,
        instruction: f.instruction.clone(),
        scene: SceneSpec { objects, appearance, robot_q_rad: None, camera: None },
        objects: infos,
        events,
        steps,
        uncover_order: f.uncover_order.iter().map(|b| b.get_ref().clone()).collect(),
    })
}
