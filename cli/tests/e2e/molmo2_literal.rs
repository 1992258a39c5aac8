//! The Molmo2 planner's default prompts against a server that reads prompts literally,
//! beside the prompts they replaced.
//!
//! The server stands in for a VLM that does exactly what the words say and no more. For
//! an object it points at the first object, left to right in the image (as Molmo2 lists
//! points), that the words allow: "an object on the table that is not in the bin" allows
//! any object not in the bin, distractors included; "(one of: the yellow block, ...)"
//! allows only those. For a free spot it reads the place words as image directions
//! ("front" is the image's lower part, nearer the viewer; "upper left part of the
//! table"), and points at the free table pixel nearest the centre of that part of the
//! table (a third across, a half down of the table as the image shows it). It reads
//! "the cup that now covers the red block" and "the bin" from the world's truth, which
//! only this server sees.
//!
//! Measured: clear_the_table OOD step completion with the old `any_remaining` prompt, the
//! new one and the oracle planner; and uncover_rgb's free-spot placement error (the
//! report's Placement table) with the old and the new `free_spot` prompt.
//! `GAM_LITERAL_TRIALS` sets the trial count (default 4).

use std::path::{Path, PathBuf};

use crate::support::chat_server::{ChatServer, Reply, SeenRequest};
use crate::support::gam_command;
use gam_bus::world::WorldClient;
use gam_core::wire::{Frame, ObjectTruth};
use gam_core::PixelPoint;
use gam_planners::molmo2::{format_points, GroupSeparator, ImagePoints};

/// The phrase of "Point to <phrase>. ...", without an " in image N".
fn phrase(prompt: &str) -> Option<String> {
    let rest = prompt.strip_prefix("Point to ")?;
    // The sentence ends at the first ". " or ".\n" outside the parenthesis of `{one_of}`.
    let tail = rest.find(')').unwrap_or(0);
    let end = [". ", ".\n"].iter().filter_map(|e| rest[tail..].find(e).map(|i| i + tail)).min().unwrap_or(rest.len());
    Some(rest[..end].replace(" in image 2", "").replace(" in image 1", "").replace(" in the image", ""))
}

/// "the yellow block" -> "yellow_block"; "the bin" -> "bin".
fn id_of(words: &str) -> String {
    words.trim().trim_start_matches("the ").replace(' ', "_")
}

/// The object the words allow, leftmost first (see the module docs).
fn literal_object(words: &str, now: &[ObjectTruth], frame: &Frame) -> Option<PixelPoint> {
    let inst = frame.instance.as_ref()?;
    let visible = |o: &ObjectTruth| inst.visible_pixel(o.instance_id).map(|(c, r)| (c, r, o.id.clone()));
    let mut allowed: Vec<(u32, u32, String)> = if let Some(cup_of) = words.strip_prefix("the cup that now covers ") {
        let block = id_of(cup_of);
        let cup = now.iter().find(|o| o.id == block)?.covered_by.clone()?;
        now.iter().filter(|o| o.id == cup).filter_map(visible).collect()
    } else if let Some(list) = words.split_once("(one of: ").map(|(_, l)| l) {
        let names: Vec<String> = list.split(';').next()?.split(", ").map(id_of).collect();
        now.iter().filter(|o| names.contains(&o.id)).filter_map(visible).collect()
    } else if words.contains("an object") {
        now.iter().filter(|o| !o.kind.is_container()).filter_map(visible).collect()
    } else {
        let id = id_of(words);
        now.iter().filter(|o| o.id == id).filter_map(visible).collect()
    };
    if words.contains("not in the bin") {
        allowed.retain(|(_, _, id)| {
            now.iter().find(|o| &o.id == id).is_some_and(|o| !o.held && !gam_scenarios::meaning::in_container(now, o))
        });
    }
    allowed.sort_by_key(|(c, _, _)| *c);
    allowed.first().map(|&(c, r, _)| PixelPoint::new(f64::from(c), f64::from(r)))
}

/// The free table pixel nearest the centre of the named part of the table.
fn literal_spot(words: &str, frame: &Frame) -> Option<PixelPoint> {
    let inst = frame.instance.as_ref()?;
    let table = gam_core::wire::instance_ids::TABLE;
    let (w, h) = (inst.width_px, inst.height_px);
    let (mut cols, mut rows) = (Vec::new(), Vec::new());
    for r in 0..h {
        for c in 0..w {
            if inst.get(c, r) == table {
                cols.push(c);
                rows.push(r);
            }
        }
    }
    if cols.is_empty() {
        return None;
    }
    cols.sort_unstable();
    rows.sort_unstable();
    let pct = |v: &[u32], q: f64| f64::from(v[((v.len() - 1) as f64 * q).round() as usize]);
    let (x0, x1, y0, y1) = (pct(&cols, 0.02), pct(&cols, 0.98), pct(&rows, 0.02), pct(&rows, 0.98));
    // Image directions: new wording "upper"/"lower"; old wording "front" (nearer the
    // viewer: lower) and "back" (upper), read as a person reading the image would.
    let down = if words.contains("upper") || words.contains("back") { 0.25 } else { 0.75 };
    let across = if words.contains("left") {
        1.0 / 6.0
    } else if words.contains("right") {
        5.0 / 6.0
    } else {
        0.5
    };
    let (tx, ty) = (x0 + across * (x1 - x0), y0 + down * (y1 - y0));
    let mut best: Option<(f64, u32, u32)> = None;
    for r in 0..h {
        for c in 0..w {
            if inst.get(c, r) == table {
                let d = (f64::from(c) - tx).hypot(f64::from(r) - ty);
                if best.is_none_or(|b| d < b.0) {
                    best = Some((d, c, r));
                }
            }
        }
    }
    best.map(|(_, c, r)| PixelPoint::new(f64::from(c), f64::from(r)))
}

/// Answers as the module docs say.
fn answer(world: &WorldClient, rt: &tokio::runtime::Handle, r: &SeenRequest) -> Reply {
    let Some(words) = phrase(r.prompt()) else { return Reply::Answer("There are none.".into()) };
    let Some(img) = r.images.last() else { return Reply::Status(400, "no image".into()) };
    let seen = rt.block_on(async { Some((world.truth(&[]).await.ok()?.objects, world.frame(true).await.ok()?)) });
    let Some((now, frame)) = seen else { return Reply::Status(500, "the world did not answer".into()) };
    let point =
        if words.contains("free spot") { literal_spot(&words, &frame) } else { literal_object(&words, &now, &frame) };
    match point {
        Some(p) => {
            let points = [p];
            let group = ImagePoints {
                image: r.images.len(),
                width_px: img.width_px,
                height_px: img.height_px,
                points: &points,
            };
            Reply::Answer(format_points(&words, None, &[group], GroupSeparator::Semicolon))
        }
        None => Reply::Answer("There are none.".into()),
    }
}

fn scenario(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tasks").join(name).display().to_string()
}

/// The prompts the defaults replaced.
const OLD_PROMPTS: &str = r#"
[prompts]
any_remaining = "Point to {query}{in_current}.\nPlease say 'There are none.' if it is not in the image."
free_spot = "Point to {query}{in_current}.\nPlease say 'There are none.' if it is not in the image."
"#;

/// Runs `gam eval` of `task` (OOD or ID trials) with `planner` on the external world and
/// skill; returns the run directory.
fn eval(task: &str, ood: bool, trials: u32, planner: &str, ns: &str, ports: &[u16], out: &Path) -> PathBuf {
    let n = trials.to_string();
    let (id, ood_n) = if ood { ("0", n.as_str()) } else { (n.as_str(), "0") };
    let mut args: Vec<String> =
        ["eval", &scenario(task), "--trials-id", id, "--trials-ood", ood_n, "--planner", planner]
            .iter()
            .map(|s| s.to_string())
            .collect();
    args.extend(["--namespace".into(), ns.into(), "--external".into()]);
    for p in ports {
        args.extend(["--connect".into(), format!("tcp/127.0.0.1:{p}")]);
    }
    args.extend(["--out".into(), out.display().to_string()]);
    let output = gam_command().args(&args).env("RUST_LOG", "warn").output().unwrap();
    assert!(output.status.success(), "gam eval {planner}: {}", String::from_utf8_lossy(&output.stderr));
    out.to_owned()
}

/// Completed steps per trial, in trial order.
fn per_trial(dir: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(dir.join("episodes.jsonl")).unwrap();
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v["steps"].as_array().unwrap().iter().filter(|s| s["completed"] == true).count() as u64
        })
        .collect()
}

/// Mean placement error (m) over the report's Placement rows.
fn mean_placement_m(dir: &Path) -> f64 {
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
    let rows: Vec<(f64, f64)> = report["tasks"][0]["placement"]
        .as_array()
        .map(|a| a.iter().map(|p| (p["mean_error_m"].as_f64().unwrap(), p["placed"].as_f64().unwrap())).collect())
        .unwrap_or_default();
    let placed: f64 = rows.iter().map(|r| r.1).sum();
    assert!(placed > 0.0, "no placement measured: {}", report["tasks"][0]);
    rows.iter().map(|(m, n)| m * n).sum::<f64>() / placed
}

#[tokio::test(flavor = "multi_thread")]
async fn the_new_prompts_beat_the_old_ones_with_a_literal_reader() {
    let trials: u32 = std::env::var("GAM_LITERAL_TRIALS").ok().and_then(|s| s.parse().ok()).unwrap_or(4);
    let ns = "test/molmo2-literal";
    let (_world, _skill, ports, world) = crate::support::world_and_skill(ns).await;
    let [wport, sport] = ports;
    let rt = tokio::runtime::Handle::current();
    let server = ChatServer::start(move |r| answer(&world, &rt, r)).unwrap();

    let dir = std::env::temp_dir().join(format!("gam-test-molmo2-literal-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let old_config = dir.join("old-prompts.toml");
    std::fs::write(&old_config, format!("url = \"{}\"\n{OLD_PROMPTS}", server.url())).unwrap();
    let new = format!("molmo2={}", server.url());
    let old = format!("molmo2={}", old_config.display());
    let ports = [wport, sport];

    let results = tokio::task::spawn_blocking(move || {
        let clear = |planner: &str, name: &str| {
            per_trial(&eval("clear_the_table.toml", true, trials, planner, ns, &ports, &dir.join(name)))
        };
        let oracle = clear("oracle", "clear-oracle");
        let new_clear = clear(&new, "clear-new");
        let old_clear = clear(&old, "clear-old");
        let spots = |planner: &str, name: &str| {
            mean_placement_m(&eval("uncover_rgb.toml", false, trials, planner, ns, &ports, &dir.join(name)))
        };
        let new_spot = spots(&new, "uncover-new");
        let old_spot = spots(&old, "uncover-old");
        let _ = std::fs::remove_dir_all(&dir);
        (oracle, new_clear, old_clear, new_spot, old_spot)
    })
    .await
    .unwrap();
    let (oracle, new_clear, old_clear, new_spot, old_spot) = results;
    let sum = |v: &[u64]| v.iter().sum::<u64>();
    eprintln!(
        "clear_the_table OOD, {trials} trials x 3 steps: oracle {} {oracle:?}, new any_remaining prompt {} {new_clear:?}, old {} {old_clear:?}",
        sum(&oracle),
        sum(&new_clear),
        sum(&old_clear)
    );
    eprintln!(
        "uncover_rgb ID free-spot placement, mean error: new free_spot prompt {:.0} mm, old {:.0} mm",
        new_spot * 1e3,
        old_spot * 1e3
    );
    for (k, (n, o)) in new_clear.iter().zip(&oracle).enumerate() {
        assert!(n >= o, "trial {k}: the new prompt completed {n} steps, the oracle {o}");
    }
    assert!(sum(&new_clear) >= sum(&old_clear), "new {new_clear:?} vs old {old_clear:?}");
    assert!(new_spot < old_spot, "placement: new {new_spot:.3} m vs old {old_spot:.3} m");
    // The new wording reads within the part of the table: within a quarter metre.
    assert!(new_spot < 0.25, "new placement error {new_spot:.3} m");
}
