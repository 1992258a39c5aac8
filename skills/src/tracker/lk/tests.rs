use super::super::test_frames::{frame, Scene};
use super::*;

const W: u32 = 320;
const H: u32 = 240;

/// Points relative to the patch's top-left corner.
const ON_PATCH: [(f64, f64); 4] = [(30.0, 30.0), (90.0, 30.0), (60.0, 50.0), (30.0, 70.0)];

fn scene() -> Scene {
    Scene::new(W, H, 7, (120.0, 100.0))
}

fn points_at(origin: (f64, f64)) -> Vec<LabelledPoint> {
    ON_PATCH
        .iter()
        .enumerate()
        .map(|(i, (dx, dy))| LabelledPoint::new(format!("p{i}"), origin.0 + dx, origin.1 + dy))
        .collect()
}

fn assert_near(tracks: &[TrackedPoint], origin: (f64, f64), tol: f64, what: &str) {
    for (t, (dx, dy)) in tracks.iter().zip(ON_PATCH) {
        let (ex, ey) = (origin.0 + dx, origin.1 + dy);
        let err = ((t.point.x_px - ex).powi(2) + (t.point.y_px - ey).powi(2)).sqrt();
        assert!(t.visible, "{what}: {} lost: {t:?}", t.label);
        assert!(err <= tol, "{what}: {} at {:?}, expected ({ex}, {ey}), off by {err}", t.label, t.point);
    }
}

#[test]
fn lk_follows_subpixel_translation() {
    let scene = scene();
    let mut origin = (90.0, 80.0);
    let mut lk = LkTracker::default();
    lk.reinit(&frame(0, scene.render(Some(origin), None)), &points_at(origin)).unwrap();
    for k in 1..=10 {
        origin = (origin.0 + 2.5, origin.1 - 1.25);
        let tracks = lk.update(&frame(k, scene.render(Some(origin), None))).unwrap();
        assert_eq!(tracks.len(), 4);
        assert_near(&tracks, origin, 0.3, &format!("frame {k}"));
        assert!(tracks.iter().all(|t| t.error < 5.0), "{tracks:?}");
    }
    assert_eq!(lk.points(), lk.tracks);
}

#[test]
fn lk_follows_multi_pixel_jumps_through_the_pyramid() {
    let scene = scene();
    let mut origin = (80.0, 70.0);
    let mut lk = LkTracker::default();
    lk.reinit(&frame(0, scene.render(Some(origin), None)), &points_at(origin)).unwrap();
    for (k, jump) in [(12.0, 0.0), (-8.0, 9.0), (10.5, -11.25), (0.0, -12.0)].into_iter().enumerate() {
        origin = (origin.0 + jump.0, origin.1 + jump.1);
        let tracks = lk.update(&frame(k as u64 + 1, scene.render(Some(origin), None))).unwrap();
        assert_near(&tracks, origin, 0.3, &format!("jump {jump:?}"));
    }
}

#[test]
fn lk_single_level_cannot_follow_a_big_jump() {
    // The pyramid is what makes the 12 px jump trackable: without it the point is
    // lost (or would be wrong), never silently visible at a wrong place.
    let scene = scene();
    let origin = (80.0, 70.0);
    let mut lk = LkTracker::new(LkConfig { levels: 1, ..LkConfig::default() });
    lk.reinit(&frame(0, scene.render(Some(origin), None)), &points_at(origin)).unwrap();
    let moved = (origin.0 + 12.0, origin.1);
    let tracks = lk.update(&frame(1, scene.render(Some(moved), None))).unwrap();
    for (t, (dx, dy)) in tracks.iter().zip(ON_PATCH) {
        let err = ((t.point.x_px - moved.0 - dx).powi(2) + (t.point.y_px - moved.1 - dy).powi(2)).sqrt();
        assert!(!t.visible || err < 0.5, "{t:?} visible but {err} px off");
    }
}

#[test]
fn lk_loses_point_under_flat_occluder_and_stays_lost() {
    let scene = scene();
    let mut origin = (90.0, 80.0);
    let mut lk = LkTracker::default();
    lk.reinit(&frame(0, scene.render(Some(origin), None)), &points_at(origin)).unwrap();
    for k in 1..=2 {
        origin = (origin.0 + 1.5, origin.1 + 0.5);
        lk.update(&frame(k, scene.render(Some(origin), None))).unwrap();
    }
    let last_good = lk.points();
    // A flat red occluder over p2 (patch (60, 50)) only.
    let occ = (origin.0 + 45.0, origin.1 + 38.0, origin.0 + 75.0, origin.1 + 62.0);
    origin = (origin.0 + 1.5, origin.1 + 0.5);
    let tracks = lk.update(&frame(3, scene.render(Some(origin), Some(occ)))).unwrap();
    assert!(!tracks[2].visible, "occluded point still visible: {:?}", tracks[2]);
    assert_eq!(tracks[2].point, last_good[2].point, "a lost point keeps its last good position");
    for i in [0, 1, 3] {
        assert!(tracks[i].visible, "{:?}", tracks[i]);
    }
    // The occluder goes away: the lost point stays lost, the others go on.
    for k in 4..=6 {
        origin = (origin.0 + 1.5, origin.1 + 0.5);
        let tracks = lk.update(&frame(k, scene.render(Some(origin), None))).unwrap();
        assert!(!tracks[2].visible, "frame {k}: {:?}", tracks[2]);
        assert_eq!(tracks[2].point, last_good[2].point);
        assert!(tracks[2].error.is_finite());
        for i in [0, 1, 3] {
            let (dx, dy) = ON_PATCH[i];
            let err = ((tracks[i].point.x_px - origin.0 - dx).powi(2) + (tracks[i].point.y_px - origin.1 - dy).powi(2))
                .sqrt();
            assert!(tracks[i].visible && err < 0.3, "frame {k}: {:?} off by {err}", tracks[i]);
        }
    }
    assert!(!lk.points()[2].visible);
}

#[test]
fn lk_loses_points_when_the_patch_vanishes() {
    let scene = scene();
    let origin = (90.0, 80.0);
    let mut lk = LkTracker::default();
    lk.reinit(&frame(0, scene.render(Some(origin), None)), &points_at(origin)).unwrap();
    let tracks = lk.update(&frame(1, scene.render(None, None))).unwrap();
    assert!(tracks.iter().all(|t| !t.visible), "{tracks:?}");
    // It comes back: the points stay lost until reinit.
    let tracks = lk.update(&frame(2, scene.render(Some(origin), None))).unwrap();
    assert!(tracks.iter().all(|t| !t.visible), "{tracks:?}");
    lk.reinit(&frame(3, scene.render(Some(origin), None)), &points_at(origin)).unwrap();
    assert!(lk.points().iter().all(|t| t.visible));
}

#[test]
fn lk_point_leaving_the_image_becomes_not_visible() {
    let scene = scene();
    let mut origin = (150.0, 80.0);
    let mut lk = LkTracker::default();
    let start = LabelledPoint::new("object", origin.0 + 90.0, origin.1 + 50.0);
    lk.reinit(&frame(0, scene.render(Some(origin), None)), std::slice::from_ref(&start)).unwrap();
    let mut was_lost = false;
    for k in 1..=20 {
        origin.0 += 7.0;
        let truth = (origin.0 + 90.0, origin.1 + 50.0);
        let t = lk.update(&frame(k, scene.render(Some(origin), None))).unwrap().remove(0);
        if was_lost {
            assert!(!t.visible, "frame {k}: a lost point came back: {t:?}");
        }
        if t.visible {
            assert!((t.point.x_px - truth.0).abs() < 0.5 && (t.point.y_px - truth.1).abs() < 0.5, "{k}: {t:?}");
            assert!(t.point.is_inside(W, H));
        } else {
            was_lost = true;
        }
        if truth.0 > f64::from(W) - 0.5 {
            assert!(!t.visible, "frame {k}: true x {} is off the image but {t:?}", truth.0);
        }
    }
    assert!(was_lost);
}

#[test]
fn lk_flat_region_is_lost_not_frozen() {
    let flat = gam_core::Rgb8Image::filled(W, H, 90);
    let mut lk = LkTracker::default();
    lk.reinit(&frame(0, flat.clone()), &[LabelledPoint::new("destination", 100.0, 100.0)]).unwrap();
    let tracks = lk.update(&frame(1, flat)).unwrap();
    assert!(!tracks[0].visible, "{tracks:?}");
}

#[test]
fn lk_reinit_replaces_all_tracks() {
    let scene = scene();
    let origin = (90.0, 80.0);
    let mut lk = LkTracker::default();
    lk.reinit(&frame(0, scene.render(Some(origin), None)), &points_at(origin)).unwrap();
    // Lose them all, then reinit with other labels.
    lk.update(&frame(1, scene.render(None, None))).unwrap();
    let new = [LabelledPoint::new("object", 150.0, 130.0), LabelledPoint::new("destination", 20.0, 20.0)];
    lk.reinit(&frame(2, scene.render(Some(origin), None)), &new).unwrap();
    let pts = lk.points();
    assert_eq!(pts.len(), 2);
    assert_eq!(pts.iter().map(|p| p.label.as_str()).collect::<Vec<_>>(), ["object", "destination"]);
    for (p, n) in pts.iter().zip(&new) {
        assert_eq!(p.point, n.point);
        assert!(p.visible);
        assert_eq!(p.error, 0.0);
    }
    let tracks = lk.update(&frame(3, scene.render(Some(origin), None))).unwrap();
    assert_eq!(tracks.len(), 2);
    assert!(tracks.iter().all(|t| t.visible), "{tracks:?}");
    // An empty reinit clears the tracks.
    lk.reinit(&frame(4, scene.render(Some(origin), None)), &[]).unwrap();
    assert!(lk.points().is_empty());
    assert!(lk.update(&frame(5, scene.render(Some(origin), None))).unwrap().is_empty());
}

#[test]
fn lk_errors_leave_the_tracks_alone() {
    let scene = scene();
    let origin = (90.0, 80.0);
    let mut lk = LkTracker::default();
    let f0 = frame(0, scene.render(Some(origin), None));
    assert!(matches!(lk.update(&f0), Err(TrackerError::NotInitialised { .. })));
    lk.reinit(&f0, &points_at(origin)).unwrap();
    let before = lk.points();
    let outside = [LabelledPoint::new("object", 10.0, 10.0), LabelledPoint::new("destination", 320.0, 10.0)];
    let err = lk.reinit(&f0, &outside).unwrap_err();
    assert!(matches!(err, TrackerError::PointOutsideFrame { ref label, .. } if label == "destination"), "{err}");
    assert_eq!(lk.points(), before);
    let small = frame(1, Scene::new(160, 120, 7, (40.0, 40.0)).render(None, None));
    assert!(matches!(lk.update(&small), Err(TrackerError::FrameSizeChanged { width_px: 160, .. })));
    let mut broken = f0.clone();
    broken.rgb.data.pop();
    assert!(matches!(lk.update(&broken), Err(TrackerError::MalformedFrame(_))));
    assert_eq!(lk.points(), before);
    // Still tracking from f0.
    let moved = (origin.0 + 2.0, origin.1 + 1.0);
    assert_near(&lk.update(&frame(2, scene.render(Some(moved), None))).unwrap(), moved, 0.3, "after errors");
}

#[test]
fn lk_is_deterministic() {
    let scene = scene();
    let run = || {
        let mut origin = (90.0, 80.0);
        let mut lk = LkTracker::default();
        lk.reinit(&frame(0, scene.render(Some(origin), None)), &points_at(origin)).unwrap();
        let mut all = Vec::new();
        for k in 1..=3 {
            origin = (origin.0 + 3.3, origin.1 + 1.7);
            all.push(lk.update(&frame(k, scene.render(Some(origin), None))).unwrap());
        }
        all
    };
    assert_eq!(run(), run());
}

#[test]
fn pyramid_levels_and_gray() {
    let mut rgb = gam_core::Rgb8Image::filled(101, 64, 200);
    rgb.put(0, 0, [255, 255, 255]);
    rgb.put(1, 0, [0, 0, 0]);
    let mut pyr = Pyramid::default();
    pyr.build(&rgb, &LkConfig::default());
    assert_eq!(pyr.levels[0].data[0], 255.0);
    assert_eq!(pyr.levels[0].data[1], 0.0);
    assert_eq!(pyr.levels[0].data[2], 200.0);
    let sizes: Vec<_> = pyr.levels.iter().map(|l| (l.w, l.h)).collect();
    // 101x64 -> 51x32 -> 26x16 (16 < 21: not built).
    assert_eq!(sizes, [(101, 64), (51, 32)]);
    assert!((pyr.levels[1].data[51 * 20 + 30] - 200.0).abs() < 1e-3);
    // Rebuilding with a bigger image reuses the buffers.
    pyr.build(&gam_core::Rgb8Image::filled(640, 480, 10), &LkConfig::default());
    assert_eq!(pyr.levels.len(), 4);
    assert_eq!((pyr.levels[3].w, pyr.levels[3].h), (80, 60));
}

#[test]
fn sample_patch_interpolates_and_replicates_the_border() {
    let plane = Plane { w: 4, h: 3, data: (0..12).map(|v| v as f32).collect() };
    let mut out = Vec::new();
    sample_patch(&plane, 1.5, 1.0, 0, &mut out);
    assert_eq!(out, [5.5]);
    sample_patch(&plane, 0.0, 0.0, 1, &mut out);
    assert_eq!(out, [0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 4.0, 4.0, 5.0]);
    sample_patch(&plane, 1e9, f32::NAN, 1, &mut out);
    assert_eq!(out.len(), 9);
}

#[test]
#[ignore = "timing; run in release with --ignored --nocapture"]
fn lk_timing() {
    let scene = Scene::new(640, 480, 11, (200.0, 160.0));
    let frames: Vec<_> = (0..41)
        .map(|k| {
            let o = (200.0 + 1.7 * k as f64, 150.0 + 0.6 * k as f64);
            frame(k, scene.render(Some(o), None))
        })
        .collect();
    let pts: Vec<_> = [(250.0, 200.0), (330.0, 220.0), (280.0, 260.0), (360.0, 270.0)]
        .iter()
        .enumerate()
        .map(|(i, &(x, y))| LabelledPoint::new(format!("p{i}"), x, y))
        .collect();
    let mut lk = LkTracker::default();
    lk.reinit(&frames[0], &pts).unwrap();
    let mut ms = Vec::new();
    for f in &frames[1..] {
        let t0 = std::time::Instant::now();
        let tracks = lk.update(f).unwrap();
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
        assert!(tracks.iter().all(|t| t.visible), "{tracks:?}");
    }
    ms.sort_by(f64::total_cmp);
    eprintln!(
        "lk_timing: update of 4 points on 640x480: median {:.3} ms, min {:.3} ms, max {:.3} ms",
        ms[ms.len() / 2],
        ms[0],
        ms[ms.len() - 1]
    );
}
