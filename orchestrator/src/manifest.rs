//! `run.json`: what a run directory was started with (scenarios with content hashes, trial
//! counts, seed, components, gam version and git revision, shard), so that a resumed eval
//! and a merge of shards can refuse a run that is not the same one.
//!
//! It holds nothing that varies between identical runs (no times, no worker count, no
//! endpoints), so the same eval writes the same bytes whatever its workers or shards.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The file in a run directory.
pub const RUN_JSON: &str = "run.json";
/// Version of the `run.json` format.
pub const RUN_MANIFEST_VERSION: u32 = 1;

/// What went wrong with a `run.json` or a shard spec.
#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    /// Reading or writing the file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not a `run.json` this build reads.
    #[error("{}: line {line}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// `--shard` was not `K/N` with 1 <= K <= N.
    #[error("--shard `{spec}`: {message}")]
    Shard {
        /// What was given.
        spec: String,
        /// What was wrong.
        message: String,
    },
}

/// One scenario of the suite.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ScenarioRef {
    /// The scenario's name (its task).
    pub name: String,
    /// Where it was loaded from (a path or `builtin:<name>`).
    pub source: String,
    /// SHA-256 of the scenario file's text, lowercase hex.
    pub sha256: String,
}

/// Slice `index` (1-based) of `count`: the episodes whose 0-based plan position `i` has
/// `i % count == index - 1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// 1-based.
    pub index: u32,
    /// How many shards the plan is cut into.
    pub count: u32,
}

impl Shard {
    /// Parses `K/N`.
    pub fn parse(spec: &str) -> Result<Self, ManifestError> {
        let fail = |message: &str| ManifestError::Shard { spec: spec.to_owned(), message: message.to_owned() };
        let (k, n) = spec.split_once('/').ok_or_else(|| fail("expected K/N, e.g. 1/4"))?;
        let index: u32 = k.trim().parse().map_err(|_| fail("K is not a whole number"))?;
        let count: u32 = n.trim().parse().map_err(|_| fail("N is not a whole number"))?;
        if count == 0 || index == 0 || index > count {
            return Err(fail("K must be between 1 and N"));
        }
        Ok(Self { index, count })
    }

    /// Whether plan position `i` (0-based) belongs to this shard.
    pub fn contains(self, i: usize) -> bool {
        i % self.count as usize == (self.index - 1) as usize
    }

    /// How many of `plan_len` episodes this shard holds.
    pub fn len_of(self, plan_len: usize) -> usize {
        (0..plan_len).filter(|&i| self.contains(i)).count()
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// The content of `run.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunManifest {
    /// [`RUN_MANIFEST_VERSION`].
    pub v: u32,
    /// The version of gam that ran it.
    pub gam_version: String,
    /// The git revision gam was built from (`unknown` when built outside a git checkout).
    pub git_revision: String,
    /// The suite, in plan order.
    pub scenarios: Vec<ScenarioRef>,
    /// `--trials-id` (the scenarios' own counts when absent).
    pub trials_id: Option<u32>,
    /// `--trials-ood`.
    pub trials_ood: Option<u32>,
    /// The run seed.
    pub seed: u64,
    /// The planner spec, secrets redacted ([`redact_spec`]).
    pub planner: String,
    /// The grounder spec, secrets redacted.
    pub grounder: String,
    /// The tracker spec, secrets redacted.
    pub tracker: String,
    /// The evaluator spec.
    pub evaluator: String,
    /// The skill's other settings (head, noise, actions per query, seed), as `key=value`
    /// strings with secrets redacted.
    pub skill: Vec<String>,
    /// `embedded` (the world and skill in the eval process) or `external`.
    pub world: String,
    /// Whether episodes are recorded to `episode.rrd`.
    pub record: bool,
    /// Episodes in the whole plan (all shards).
    pub plan_episodes: usize,
    /// The shard this directory holds; absent for the whole plan.
    pub shard: Option<Shard>,
}

impl RunManifest {
    /// What the report says the run was.
    pub fn meta(&self) -> crate::report::RunMeta {
        crate::report::RunMeta {
            planner: self.planner.clone(),
            grounder: self.grounder.clone(),
            tracker: self.tracker.clone(),
            seed: self.seed,
        }
    }

    /// The suite's task names, in plan order.
    pub fn task_order(&self) -> Vec<String> {
        self.scenarios.iter().map(|s| s.name.clone()).collect()
    }

    /// Reads `<dir>/run.json`; `Ok(None)` when there is none.
    pub fn read(dir: &Path) -> Result<Option<Self>, ManifestError> {
        let path = dir.join(RUN_JSON);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(source) => return Err(ManifestError::Io { path, source }),
        };
        serde_json::from_str(&text).map(Some).map_err(|e| ManifestError::Parse {
            path,
            line: e.line(),
            message: e.to_string(),
        })
    }

    /// Writes `<dir>/run.json` (pretty, one trailing newline).
    pub fn write(&self, dir: &Path) -> Result<(), ManifestError> {
        let path = dir.join(RUN_JSON);
        let text = serde_json::to_string_pretty(self).map_err(|e| ManifestError::Parse {
            path: path.clone(),
            line: 0,
            message: e.to_string(),
        })?;
        std::fs::write(&path, text + "\n").map_err(|source| ManifestError::Io { path, source })
    }

    /// Every field where `self` (what a directory recorded) and `now` differ, as
    /// `` `field`: A in the run directory, B now `` lines; `ignore` names top-level fields
    /// left out (a merge ignores `shard`).
    ///
    /// A scenario's `source` is not compared (the same file may be reached by another
    /// path, on another host): its `name` and `sha256` are.
    pub fn differences(&self, now: &Self, ignore: &[&str]) -> Vec<String> {
        let unsourced = |m: &Self| {
            let mut m = m.clone();
            m.scenarios.iter_mut().for_each(|s| s.source.clear());
            serde_json::to_value(m)
        };
        let (Ok(a), Ok(b)) = (unsourced(self), unsourced(now)) else {
            return vec!["the run configurations could not be compared".into()];
        };
        let mut out = Vec::new();
        if let (serde_json::Value::Object(a), serde_json::Value::Object(b)) = (&a, &b) {
            for (key, va) in a {
                if ignore.contains(&key.as_str()) {
                    continue;
                }
                let vb = b.get(key).unwrap_or(&serde_json::Value::Null);
                diff_value(key, va, vb, &mut out);
            }
        }
        out
    }
}

fn diff_value(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
    use serde_json::Value;
    match (a, b) {
        (Value::Array(xs), Value::Array(ys)) if xs.len() == ys.len() => {
            for (i, (x, y)) in xs.iter().zip(ys).enumerate() {
                diff_value(&format!("{path}[{i}]"), x, y, out);
            }
        }
        (Value::Object(xs), Value::Object(ys)) => {
            for (k, x) in xs {
                diff_value(&format!("{path}.{k}"), x, ys.get(k).unwrap_or(&Value::Null), out);
            }
        }
        _ if a != b => out.push(format!("`{path}`: {a} in the run directory, {b} now")),
        _ => {}
    }
}

/// What a secret looks like in a spec's query parameters: their values are redacted.
const SECRET_PARAMS: [&str; 5] = ["key", "token", "secret", "password", "auth"];

/// A component spec with its secrets replaced by `REDACTED`: a URL's `user:password@` and
/// the values of query parameters whose name holds `key`, `token`, `secret`, `password`
/// or `auth`. Specs without secrets come back as they are.
pub fn redact_spec(spec: &str) -> String {
    let mut out = spec.to_owned();
    // user:password@host in `scheme://...`
    if let Some(scheme_end) = out.find("://") {
        let rest = &out[scheme_end + 3..];
        let authority_end = rest.find(['/', '?', '#']).unwrap_or(rest.len());
        if let Some(at) = rest[..authority_end].rfind('@') {
            out = format!("{}REDACTED{}", &out[..scheme_end + 3], &out[scheme_end + 3 + at..]);
        }
    }
    let Some(q) = out.find('?') else { return out };
    let (head, query) = out.split_at(q + 1);
    let (query, fragment) = match query.find('#') {
        Some(h) => (&query[..h], &query[h..]),
        None => (query, ""),
    };
    let params: Vec<String> = query
        .split('&')
        .map(|p| match p.split_once('=') {
            Some((k, _)) if SECRET_PARAMS.iter().any(|s| k.to_ascii_lowercase().contains(s)) => format!("{k}=REDACTED"),
            _ => p.to_owned(),
        })
        .collect();
    format!("{head}{}{fragment}", params.join("&"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest() -> RunManifest {
        RunManifest {
            v: RUN_MANIFEST_VERSION,
            gam_version: "0.1.0".into(),
            git_revision: "abc".into(),
            scenarios: vec![ScenarioRef { name: "a".into(), source: "builtin:a".into(), sha256: "00".into() }],
            trials_id: None,
            trials_ood: Some(2),
            seed: 0,
            planner: "vision".into(),
            grounder: "vision".into(),
            tracker: "flow".into(),
            evaluator: "sim".into(),
            skill: vec!["head=expert".into()],
            world: "embedded".into(),
            record: false,
            plan_episodes: 12,
            shard: None,
        }
    }

    #[test]
    fn shards_cut_the_plan_round_robin() {
        let s = Shard::parse("2/3").unwrap();
        let got: Vec<usize> = (0..8).filter(|&i| s.contains(i)).collect();
        assert_eq!(got, [1, 4, 7]);
        assert_eq!(s.len_of(8), 3);
        assert_eq!(s.to_string(), "2/3");
        for bad in ["0/2", "3/2", "1/0", "x/2", "2", "1/y"] {
            assert!(Shard::parse(bad).is_err(), "{bad}");
        }
        let total: usize = (1..=3).map(|k| Shard { index: k, count: 3 }.len_of(8)).sum();
        assert_eq!(total, 8);
    }

    #[test]
    fn differences_name_the_field() {
        let a = manifest();
        assert!(a.differences(&a, &[]).is_empty());
        let mut b = manifest();
        b.seed = 3;
        b.scenarios[0].sha256 = "11".into();
        b.shard = Some(Shard { index: 1, count: 2 });
        b.scenarios[0].source = "/elsewhere/a.toml".into();
        let d = a.differences(&b, &[]);
        assert_eq!(d.len(), 3, "{d:?}");
        assert!(d.iter().any(|l| l == "`seed`: 0 in the run directory, 3 now"), "{d:?}");
        assert!(d.iter().any(|l| l.starts_with("`scenarios[0].sha256`")), "{d:?}");
        assert_eq!(a.differences(&b, &["shard"]).len(), 2);
    }

    #[test]
    fn it_reads_back_what_it_wrote_and_names_a_bad_field() {
        let dir = std::env::temp_dir().join(format!("gam-manifest-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert!(RunManifest::read(&dir).unwrap().is_none());
        let m = manifest();
        m.write(&dir).unwrap();
        assert_eq!(RunManifest::read(&dir).unwrap(), Some(m));
        std::fs::write(dir.join(RUN_JSON), "{\n  \"v\": 1,\n  \"sed\": 0\n}\n").unwrap();
        let e = RunManifest::read(&dir).unwrap_err().to_string();
        assert!(e.contains("run.json") && e.contains("line 3") && e.contains("sed"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn secrets_are_redacted() {
        assert_eq!(redact_spec("vision"), "vision");
        assert_eq!(redact_spec("molmo2=http://gpu-host:8000/v1"), "molmo2=http://gpu-host:8000/v1");
        assert_eq!(redact_spec("molmo2=https://me:pw@host:1/v1?x=1"), "molmo2=https://REDACTED@host:1/v1?x=1");
        assert_eq!(
            redact_spec("molmo2=http://h/v1?api_key=s3cret&model=m&Token=t"),
            "molmo2=http://h/v1?api_key=REDACTED&model=m&Token=REDACTED"
        );
        assert_eq!(redact_spec("zenoh=lab/planner?timeout_s=5"), "zenoh=lab/planner?timeout_s=5");
    }
}
