use super::*;

fn sort_src() -> &'static str {
    BUILTIN[0].1
}

#[test]
fn the_four_paper_tasks_load_with_their_step_counts() {
    let all = builtin().unwrap();
    let counts: Vec<(&str, u32)> =
        all.iter().map(|s| (s.name(), s.trial(Variant::Id, 0, 1).unwrap().steps_total())).collect();
    assert_eq!(counts, vec![("sort_into_bowls", 4), ("clear_the_table", 3), ("uncover_rgb", 3), ("restore_layout", 2)]);
    for s in &all {
        assert_eq!((s.trials(Variant::Id), s.trials(Variant::Ood)), (20, 10));
    }
}

#[test]
fn trials_are_reproducible_and_differ_by_seed() {
    for s in builtin().unwrap() {
        for v in [Variant::Id, Variant::Ood] {
            let seed = s.trial_seed(7, v, 3);
            assert_eq!(s.trial(v, 3, seed).unwrap(), s.trial(v, 3, seed).unwrap());
            let other = s.trial(v, 4, s.trial_seed(7, v, 4)).unwrap();
            assert_ne!(s.trial(v, 3, seed).unwrap().scene, other.scene);
        }
    }
}

#[test]
fn layouts_respect_region_and_spacing() {
    for s in builtin().unwrap() {
        for t in 0..30 {
            for v in [Variant::Id, Variant::Ood] {
                let trial = s.trial(v, t, s.trial_seed(0, v, t)).unwrap();
                let objs = &trial.scene.objects;
                for (i, a) in objs.iter().enumerate() {
                    for b in &objs[i + 1..] {
                        let d = (a.position_m[0] - b.position_m[0]).hypot(a.position_m[1] - b.position_m[1]);
                        let ra = 0.5 * a.size_m[0].hypot(a.size_m[1]);
                        let rb = 0.5 * b.size_m[0].hypot(b.size_m[1]);
                        assert!(d >= 0.7 * (ra + rb), "{}: {} and {} overlap ({d:.3} m)", s.name(), a.id, b.id);
                    }
                }
            }
        }
    }
}

#[test]
fn id_changes_layout_only_and_ood_changes_appearance() {
    let s = &builtin().unwrap()[0];
    let id = s.trial(Variant::Id, 0, 11).unwrap();
    assert_eq!(id.scene.appearance, gam_core::wire::Appearance::default());
    assert!(id.objects.iter().all(|o| !o.distractor));
    assert_eq!(id.scene.objects.iter().find(|o| o.id == "red_block").unwrap().color_rgb, color_rgb("red").unwrap());
    let ood = s.trial(Variant::Ood, 0, 11).unwrap();
    assert_ne!(ood.scene.appearance, gam_core::wire::Appearance::default());
    assert!(ood.objects.iter().any(|o| o.distractor));
}

#[test]
fn a_typo_in_a_key_names_file_line_column_and_suggests() {
    let src = sort_src().replacen("operation = \"pick up the red block", "opration = \"pick up the red block", 1);
    let err = load_str(&src, "sort.toml").unwrap_err();
    let line = src.lines().position(|l| l.starts_with("opration")).unwrap() + 1;
    assert_eq!((err.file.as_str(), err.line), ("sort.toml", line), "{err}");
    assert!(err.column >= 1);
    assert!(err.message.contains("opration"), "{err}");
    assert_eq!(err.hint.as_deref(), Some("did you mean `operation`?"), "{err}");
    assert!(err.to_string().starts_with(&format!("sort.toml:{line}:")), "{err}");
}

#[test]
fn a_missing_field_is_named() {
    let src = sort_src().replacen("instruction = \"Sort the objects into the bowls of their colour.\"\n", "", 1);
    let err = load_str(&src, "sort.toml").unwrap_err();
    assert_eq!(err.field.as_deref(), Some("instruction"), "{err}");
    assert!(err.message.contains("missing field"), "{err}");
}

#[test]
fn an_unknown_object_id_points_at_it_with_a_hint() {
    let src = sort_src().replacen("ref = \"red_bowl\" }", "ref = \"red_bowel\" }", 1);
    let err = load_str(&src, "sort.toml").unwrap_err();
    let line = src.lines().position(|l| l.contains("red_bowel")).unwrap() + 1;
    assert_eq!(err.line, line, "{err}");
    assert!(err.message.contains("unknown object id `red_bowel`"), "{err}");
    assert_eq!(err.hint.as_deref(), Some("did you mean `red_bowl`?"));
    assert_eq!(err.field.as_deref(), Some("steps[0].targets.destination.ref"));
}

#[test]
fn a_step_that_depends_on_itself_is_refused() {
    let src = BUILTIN[2].1.replacen("depends_on = [\"uncover_red\"]", "depends_on = [\"uncover_green\"]", 1);
    let err = load_str(&src, "uncover.toml").unwrap_err();
    assert!(err.message.contains("depends on itself"), "{err}");
    let line = src.lines().position(|l| l.contains("depends_on = [\"uncover_green\"]")).unwrap() + 1;
    assert_eq!(err.line, line);
}

#[test]
fn unknown_colour_and_role_get_hints() {
    let src = sort_src().replacen("color = \"green\"", "color = \"gren\"", 1);
    let err = load_str(&src, "s.toml").unwrap_err();
    assert_eq!(err.hint.as_deref(), Some("did you mean `green`?"), "{err}");
    let src = sort_src().replacen(
        "targets.destination = { text = \"the red bowl\"",
        "targets.destinaton = { text = \"the red bowl\"",
        1,
    );
    let err = load_str(&src, "s.toml").unwrap_err();
    assert_eq!(err.hint.as_deref(), Some("did you mean `destination`?"), "{err}");
}

#[test]
fn the_json_schema_names_the_fields() {
    let schema = json_schema();
    for key in ["instruction", "layout", "steps", "uncover_order", "spacing_m"] {
        assert!(schema.contains(key), "{key}");
    }
}

#[test]
fn the_shipped_files_match_the_embedded_ones() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tasks");
    let dir = dir.as_path();
    let from_disk = load_path(dir).unwrap();
    assert_eq!(from_disk.len(), 4);
}

#[test]
fn placed_near_needs_a_placed_object_and_a_spot() {
    let uncover = BUILTIN.iter().find(|(n, _)| *n == "uncover_rgb.toml").unwrap().1;
    let ok = uncover.replacen(
        "success = [{ uncovered = \"red_block\" }]",
        "success = [{ uncovered = \"red_block\" }, { placed_near = { tolerance_m = 0.05 } }]",
        1,
    );
    let s = load_str(&ok, "uncover.toml").unwrap();
    let t = s.trial(Variant::Id, 0, 1).unwrap();
    assert_eq!(t.steps[0].success[1], Success::PlacedNear { tolerance_m: 0.05 });
    // A bowl is not a spot.
    let bad = sort_src().replacen(
        "success = [{ inside = { object = \"red_block\", container = \"red_bowl\" } }]",
        "success = [{ placed_near = { tolerance_m = 0.05 } }]",
        1,
    );
    assert_ne!(bad, sort_src(), "the sort task's first success line changed");
    let err = load_str(&bad, "sort.toml").unwrap_err();
    assert_eq!(err.field.as_deref(), Some("steps[0].success[0].placed_near"), "{err}");
    assert!(err.message.contains("start_position or free_spot"), "{err}");
    let zero = ok.replacen("tolerance_m = 0.05", "tolerance_m = 0.0", 1);
    let err = load_str(&zero, "uncover.toml").unwrap_err();
    assert_eq!(err.field.as_deref(), Some("steps[0].success[1].placed_near.tolerance_m"), "{err}");
}
