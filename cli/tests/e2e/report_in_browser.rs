//! `report.html` in a real browser: headless Chromium driven over WebDriver
//! (chromedriver), where both are installed (Debian packages `chromium` and
//! `chromium-driver`; `.ci/run` installs them). The page of a small `gam eval` must have
//! one summary row per task, an inline chart that lays out with its bars, thumbnails that
//! decode, and no console errors. A page that logs an error is checked first, so the
//! console check is known to catch one.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{free_port, gam_bin, ChildGuard};
use serde_json::{json, Value};

fn which(names: &[&str]) -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    for name in names {
        for dir in std::env::split_paths(&path).chain([PathBuf::from("/usr/bin"), PathBuf::from("/usr/lib/chromium")]) {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

struct Driver {
    http: reqwest::Client,
    base: String,
    session: String,
}

impl Driver {
    async fn call(&self, method: reqwest::Method, path: &str, body: Option<Value>) -> Value {
        let url = format!("{}/session/{}{path}", self.base, self.session);
        let mut req = self.http.request(method, &url);
        if let Some(b) = body {
            req = req.json(&b);
        }
        let v: Value = req.send().await.unwrap().json().await.unwrap();
        assert!(v["value"].get("error").is_none(), "{url}: {v}");
        v["value"].clone()
    }

    async fn open(&self, url: &str) {
        self.call(reqwest::Method::POST, "/url", Some(json!({ "url": url }))).await;
    }

    async fn script(&self, script: &str) -> Value {
        self.call(reqwest::Method::POST, "/execute/sync", Some(json!({"script": script, "args": []}))).await
    }

    /// Console messages at level SEVERE since the last call.
    async fn console_errors(&self) -> Vec<String> {
        let logs = self.call(reqwest::Method::POST, "/se/log", Some(json!({"type": "browser"}))).await;
        logs.as_array()
            .map(|a| {
                a.iter()
                    .filter(|l| l["level"] == "SEVERE")
                    .map(|l| l["message"].as_str().unwrap_or_default().to_owned())
                    .collect()
            })
            .unwrap_or_default()
    }
}

fn small_eval(out: &Path) {
    let sc = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tasks");
    let output = Command::new(gam_bin())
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
    let (Some(chromium), Some(chromedriver)) = (which(&["chromium", "chromium-browser"]), which(&["chromedriver"]))
    else {
        assert!(
            std::env::var_os("GAM_REQUIRE_BROWSER").is_none(),
            "GAM_REQUIRE_BROWSER is set but chromium or chromedriver is missing"
        );
        eprintln!("SKIPPED: no chromium and chromedriver here (Debian: apt-get install chromium chromium-driver)");
        return;
    };
    let dir = std::env::temp_dir().join(format!("gam-test-browser-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run = dir.join("run");
    small_eval(&run);
    let page = run.join("report.html");
    assert!(page.is_file());

    let port = free_port();
    let _driver_process = ChildGuard {
        child: Command::new(&chromedriver)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    };
    let http = reqwest::Client::builder().timeout(Duration::from_secs(60)).build().unwrap();
    let base = format!("http://127.0.0.1:{port}");
    let t = Instant::now();
    loop {
        let ready = http.get(format!("{base}/status")).send().await.ok();
        let ready = match ready {
            Some(r) => r.json::<Value>().await.ok().is_some_and(|v| v["value"]["ready"] == true),
            None => false,
        };
        if ready {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(30), "chromedriver did not come up");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let profile = dir.join("profile");
    let caps = json!({"capabilities": {"alwaysMatch": {
        "browserName": "chrome",
        "goog:loggingPrefs": {"browser": "ALL"},
        "goog:chromeOptions": {
            "binary": chromium.display().to_string(),
            "args": ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                     "--disable-background-networking", "--disable-component-update", "--disable-sync",
                     "--disable-dev-shm-usage", format!("--user-data-dir={}", profile.display()),
                     "--window-size=1280,900"]
        }
    }}});
    let created: Value = http.post(format!("{base}/session")).json(&caps).send().await.unwrap().json().await.unwrap();
    let session = created["value"]["sessionId"].as_str().unwrap_or_else(|| panic!("no session: {created}")).to_owned();
    let d = Driver { http: http.clone(), base: base.clone(), session };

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
    let _ = http.delete(format!("{base}/session/{}", d.session)).send().await;
    let _ = std::fs::remove_dir_all(&dir);
}
