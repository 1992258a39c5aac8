//! The workspace's layout, checked: ARCHITECTURE.md's crate graph is the one `cargo
//! metadata` reports; no source file outside tests is over 800 lines; no crate has a
//! file-level import cycle (see [`import_edges`] for what counts as an import).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The most lines a source file outside tests may have.
const MAX_LINES: usize = 800;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `crate -> workspace crates it depends on` (normal and build dependencies, optional ones
/// included), from `cargo metadata`.
fn metadata_graph() -> BTreeMap<String, BTreeSet<String>> {
    let out = Command::new(env!("CARGO"))
        .args(["metadata", "--format-version", "1", "--no-deps", "--offline"])
        .current_dir(root())
        .output()
        .expect("running cargo metadata");
    assert!(out.status.success(), "cargo metadata: {}", String::from_utf8_lossy(&out.stderr));
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let packages = meta["packages"].as_array().unwrap();
    let members: BTreeSet<String> = packages.iter().map(|p| p["name"].as_str().unwrap().to_owned()).collect();
    let mut graph = BTreeMap::new();
    for p in packages {
        let deps: BTreeSet<String> = p["dependencies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| d["kind"].as_str() != Some("dev"))
            .map(|d| d["name"].as_str().unwrap().to_owned())
            .filter(|n| members.contains(n))
            .collect();
        graph.insert(p["name"].as_str().unwrap().to_owned(), deps);
    }
    graph
}

/// The graph written in ARCHITECTURE.md between the `crate-graph` markers: one line per
/// crate, `crate: dep, dep`.
fn documented_graph() -> BTreeMap<String, BTreeSet<String>> {
    let text = std::fs::read_to_string(root().join("ARCHITECTURE.md")).unwrap();
    let start = text.find("<!-- crate-graph: begin -->").expect("ARCHITECTURE.md has no crate-graph block");
    let end = text.find("<!-- crate-graph: end -->").expect("ARCHITECTURE.md's crate-graph block is not closed");
    let mut graph = BTreeMap::new();
    for line in text[start..end].lines().skip(1) {
        let line = line.trim();
        if line.is_empty() || line.starts_with("```") {
            continue;
        }
        let (name, deps) = line.split_once(':').unwrap_or_else(|| panic!("ARCHITECTURE.md crate graph: `{line}`"));
        let deps = deps.split(',').map(str::trim).filter(|d| !d.is_empty()).map(str::to_owned).collect();
        graph.insert(name.trim().to_owned(), deps);
    }
    graph
}

#[test]
fn the_documented_crate_graph_is_the_real_one() {
    let real = metadata_graph();
    let documented = documented_graph();
    let show = |g: &BTreeMap<String, BTreeSet<String>>| {
        g.iter()
            .map(|(k, v)| format!("{k}: {}", v.iter().cloned().collect::<Vec<_>>().join(", ")))
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert_eq!(
        show(&documented),
        show(&real),
        "ARCHITECTURE.md's crate graph (left) differs from cargo metadata (right)"
    );
}

/// Every `.rs` file under each crate's `src/`, with its crate directory.
fn source_files() -> Vec<(String, PathBuf)> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else { return };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
    let mut files = Vec::new();
    for (name, _) in metadata_graph() {
        let dir = root().join(crate_dir(&name));
        let mut f = Vec::new();
        walk(&dir.join("src"), &mut f);
        f.sort();
        files.extend(f.into_iter().map(|p| (name.clone(), p)));
    }
    files
}

fn crate_dir(name: &str) -> &str {
    name.strip_prefix("gam-").unwrap_or(name)
}

fn is_test_file(path: &Path) -> bool {
    path.file_stem().and_then(|s| s.to_str()).is_some_and(|s| s == "tests" || s.ends_with("_tests"))
}

/// The part of a file before its `#[cfg(test)]` items.
fn code_of(text: &str) -> &str {
    match text.find("\n#[cfg(test)]") {
        Some(i) => &text[..i],
        None => text,
    }
}

#[test]
fn no_source_file_outside_tests_is_over_800_lines() {
    let mut long = Vec::new();
    for (_, path) in source_files() {
        if is_test_file(&path) {
            continue;
        }
        let n = std::fs::read_to_string(&path).unwrap().lines().count();
        if n > MAX_LINES {
            long.push(format!("{} ({n} lines)", path.display()));
        }
    }
    assert!(long.is_empty(), "over {MAX_LINES} lines: {long:#?}");
}

/// The module path of a source file (`["report", "chart"]` for `src/report/chart.rs`).
fn module_of(src: &Path, path: &Path) -> Vec<String> {
    let rel = path.strip_prefix(src).unwrap();
    let mut parts: Vec<String> = rel.iter().map(|p| p.to_string_lossy().into_owned()).collect();
    let last = parts.pop().unwrap();
    let stem = last.trim_end_matches(".rs");
    if !(stem == "mod" || (parts.is_empty() && (stem == "lib" || stem == "main"))) {
        parts.push(stem.to_owned());
    }
    parts
}

/// The files of one crate a file imports: every `crate::a::b` or `super::...` path and
/// every `child::...` path to one of its own child modules, resolved to the deepest file
/// it names. Not counted: `mod` declarations, `pub use` re-exports (a module's facade),
/// and anything under `#[cfg(test)]`.
fn import_edges(modules: &BTreeMap<Vec<String>, PathBuf>, me: &[String], text: &str) -> BTreeSet<Vec<String>> {
    let code: String = code_of(text)
        .lines()
        .filter(|l| {
            let t = l.trim_start();
            !(t.starts_with("pub use ") || t.starts_with("pub(crate) use ") || t.starts_with("//"))
        })
        .collect::<Vec<_>>()
        .join("\n");
    let children: BTreeSet<String> =
        modules.keys().filter(|m| m.len() == me.len() + 1 && m.starts_with(me)).map(|m| m[me.len()].clone()).collect();
    let mut edges = BTreeSet::new();
    let bytes = code.as_bytes();
    let ident = |b: u8| b.is_ascii_alphanumeric() || b == b'_';
    let mut i = 0;
    while i < bytes.len() {
        if !ident(bytes[i]) || (i > 0 && (ident(bytes[i - 1]) || bytes[i - 1] == b':')) {
            i += 1;
            continue;
        }
        let start = i;
        while i < bytes.len() && (ident(bytes[i]) || (bytes[i] == b':' && bytes.get(i + 1) == Some(&b':'))) {
            i += if bytes[i] == b':' { 2 } else { 1 };
        }
        let path: Vec<&str> = code[start..i].split("::").filter(|s| !s.is_empty()).collect();
        if path.len() < 2 {
            continue;
        }
        let mut target: Vec<String> = match path[0] {
            "crate" => Vec::new(),
            "super" | "self" => me.to_vec(),
            first if children.contains(first) => me.to_vec(),
            _ => continue,
        };
        for seg in &path {
            match *seg {
                "crate" | "self" => {}
                "super" => {
                    target.pop();
                }
                s => target.push(s.to_owned()),
            }
        }
        while !target.is_empty() && !modules.contains_key(&target) {
            target.pop();
        }
        if target != me && modules.contains_key(&target) {
            edges.insert(target);
        }
    }
    edges
}

#[test]
fn no_crate_has_a_file_level_import_cycle() {
    let mut by_crate: BTreeMap<String, Vec<PathBuf>> = BTreeMap::new();
    for (name, path) in source_files() {
        if !is_test_file(&path) {
            by_crate.entry(name).or_default().push(path);
        }
    }
    let mut cycles = Vec::new();
    for (name, files) in by_crate {
        let src = root().join(crate_dir(&name)).join("src");
        let modules: BTreeMap<Vec<String>, PathBuf> = files.iter().map(|p| (module_of(&src, p), p.clone())).collect();
        let graph: BTreeMap<Vec<String>, BTreeSet<Vec<String>>> = modules
            .iter()
            .map(|(m, p)| (m.clone(), import_edges(&modules, m, &std::fs::read_to_string(p).unwrap())))
            .collect();
        // Depth-first search for a back edge.
        fn visit(
            n: &Vec<String>,
            g: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
            state: &mut BTreeMap<Vec<String>, u8>,
            stack: &mut Vec<Vec<String>>,
            found: &mut Vec<String>,
        ) {
            state.insert(n.clone(), 1);
            stack.push(n.clone());
            for m in g.get(n).into_iter().flatten() {
                match state.get(m).copied().unwrap_or(0) {
                    0 => visit(m, g, state, stack, found),
                    1 => {
                        let at = stack.iter().position(|s| s == m).unwrap_or(0);
                        let cycle: Vec<String> =
                            stack[at..].iter().chain([m]).map(|s| format!("/{}", s.join("/"))).collect();
                        found.push(cycle.join(" -> "));
                    }
                    _ => {}
                }
            }
            stack.pop();
            state.insert(n.clone(), 2);
        }
        let mut state = BTreeMap::new();
        let mut found = Vec::new();
        for n in graph.keys() {
            if state.get(n).copied().unwrap_or(0) == 0 {
                visit(n, &graph, &mut state, &mut Vec::new(), &mut found);
            }
        }
        cycles.extend(found.into_iter().map(|c| format!("{name}: {c}")));
    }
    assert!(cycles.is_empty(), "file-level import cycles: {cycles:#?}");
}
