//! `report.html` in a real browser: headless Chromium driven over WebDriver
//! (chromedriver), where both are installed (Debian packages `chromium` and
//! `chromium-driver`; `.ci/run` installs them). The page of a small `gam eval` must have
//! one summary row per task, an inline chart that lays out with its bars, thumbnails that
//! decode, and no console errors. A page that logs an error is checked first, so the
//! console check is known to catch one.

use std::path::Path;

use crate::support::browser::Browser;
use crate::support::gam_command;
use serde_json::json;

fn small_eval(out: &Path) {
    let sc = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tasks");
    let output = gam_command()
        .arg("eval")
        .arg(sc.join("sort_into_bowls.toml"))
        .arg(sc.join("restore_layout.toml"))
        .args(["--trials-id", "1", "--trials-ood", "1", "--planner", "oracle", "--grounder", "sim-truth", "--out"])
        .arg(out)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(output.status.success(), "gam eval: {}", String::from_utf8_lossy(&output.stderr));
}

#[tokio::test(flavor = "multi_thread")]
async fn the_report_page_renders_in_headless_chromium() {
    let dir = std::env::temp_dir().join(format!("gam-test-browser-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run = dir.join("run");
    small_eval(&run);
    let page = run.join("report.html");
    assert!(page.is_file());

    let Some(d) = Browser::start(&dir).await else { return };

    // The console check catches an error.
    d.open("data:text/html,<script>console.error('gam-negative-control')</script>").await;
    let errors = d.console_errors().await;
    assert!(errors.iter().any(|e| e.contains("gam-negative-control")), "the console check missed an error: {errors:?}");

    d.open(&format!("file://{}", page.display())).await;
    let facts = d
        .script(
            "const svg = document.querySelector('#chart svg');
             const box = svg ? svg.getBoundingClientRect() : {width: 0, height: 0};
             const bars = svg ? [...svg.querySelectorAll('rect')].filter(r => r.getBBox().height > 1).length : 0;
             const imgs = [...document.images];
             return {rows: document.querySelectorAll('#summary tr.task').length,
                     tasks: [...document.querySelectorAll('#summary tr.task td:first-child')].map(td => td.textContent),
                     chart: [box.width, box.height], bars,
                     episodes: document.querySelectorAll('#episodes tr.episode').length,
                     images: imgs.length, decoded: imgs.filter(i => i.complete && i.naturalWidth > 0).length};",
        )
        .await;
    eprintln!("report.html in chromium: {facts}");
    assert_eq!(facts["rows"], 2, "one row per task: {facts}");
    assert_eq!(facts["tasks"], json!(["sort_into_bowls", "restore_layout"]));
    assert!(facts["chart"][0].as_f64().unwrap() > 300.0 && facts["chart"][1].as_f64().unwrap() > 200.0, "{facts}");
    assert!(facts["bars"].as_u64().unwrap() >= 6, "ID and OOD bars for 2 tasks and the average: {facts}");
    assert_eq!(facts["episodes"], 4);
    assert!(facts["images"].as_u64().unwrap() >= 4, "keyframe thumbnails: {facts}");
    assert_eq!(facts["images"], facts["decoded"], "every thumbnail decodes: {facts}");
    let errors = d.console_errors().await;
    assert!(errors.is_empty(), "console errors on report.html: {errors:?}");
    drop(d);
    let _ = std::fs::remove_dir_all(&dir);
}
