//! The one plug-in pattern of gam: a [`Registry`] of named constructors, each with a
//! one-line help and the form of its argument. A component is asked for on the command
//! line by a spec `NAME` or `NAME=ARG` (`oracle`, `molmo2=http://gpu:8000`,
//! `mmdit=heads/rand`); planners, grounders, heads, trackers and evaluators all use it,
//! and `--help` lists what each registry holds ([`Registry::help`]).

use std::collections::BTreeMap;

/// A parsed `NAME` or `NAME=ARG`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Spec<'a> {
    pub name: &'a str,
    pub arg: Option<&'a str>,
}

impl<'a> Spec<'a> {
    /// Splits at the first `=`.
    pub fn parse(spec: &'a str) -> Self {
        match spec.split_once('=') {
            Some((name, arg)) => Self { name, arg: Some(arg) },
            None => Self { name: spec, arg: None },
        }
    }
}

/// Whether an entry takes an argument after `=`, and its form for the help (`DIR`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arg {
    /// `NAME` only.
    None,
    /// `NAME=FORM`, required.
    Required(&'static str),
    /// `NAME` or `NAME=FORM`.
    Optional(&'static str),
}

/// A spec the registry cannot build.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PluginError {
    #[error("unknown {kind} `{name}` (known: {known})")]
    Unknown { kind: &'static str, name: String, known: String },
    #[error("{kind} `{name}` needs an argument: {name}={form}")]
    MissingArg { kind: &'static str, name: String, form: &'static str },
    #[error("{kind} `{name}` takes no argument (got `{name}={arg}`)")]
    UnexpectedArg { kind: &'static str, name: String, arg: String },
}

type Maker<T, Env, E> = Box<dyn Fn(&Env, Option<&str>) -> Result<T, E> + Send + Sync>;

struct Entry<T, Env: ?Sized, E> {
    arg: Arg,
    help: String,
    make: Maker<T, Env, E>,
}

/// Named constructors of one kind of component (`T`), each given an environment (`Env`:
/// what the caller has, such as a world client) and the text after `=`.
pub struct Registry<T, Env: ?Sized, E> {
    kind: &'static str,
    entries: BTreeMap<String, Entry<T, Env, E>>,
}

impl<T, Env: ?Sized, E> std::fmt::Debug for Registry<T, Env, E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Registry")
            .field("kind", &self.kind)
            .field("names", &self.entries.keys().collect::<Vec<_>>())
            .finish()
    }
}

impl<T, Env: ?Sized, E: From<PluginError>> Registry<T, Env, E> {
    /// An empty registry of `kind` (`planner`, `grounder`), the word its errors use.
    pub fn new(kind: &'static str) -> Self {
        Self { kind, entries: BTreeMap::new() }
    }

    /// The kind of component, as its errors name it.
    pub fn kind(&self) -> &'static str {
        self.kind
    }

    /// Adds (or replaces) `name`; `make` gets the environment and the text after `=`
    /// (checked against `arg` first).
    pub fn register(
        &mut self,
        name: &str,
        arg: Arg,
        help: &str,
        make: impl Fn(&Env, Option<&str>) -> Result<T, E> + Send + Sync + 'static,
    ) {
        self.entries.insert(name.to_owned(), Entry { arg, help: help.to_owned(), make: Box::new(make) });
    }

    /// The registered names, sorted.
    pub fn names(&self) -> Vec<String> {
        self.entries.keys().cloned().collect()
    }

    /// Whether `name` is registered.
    pub fn contains(&self, name: &str) -> bool {
        self.entries.contains_key(name)
    }

    /// Builds the component for `spec` (`NAME` or `NAME=ARG`).
    pub fn build(&self, spec: &str, env: &Env) -> Result<T, E> {
        let Spec { name, arg } = Spec::parse(spec);
        let Some(entry) = self.entries.get(name) else {
            return Err(
                PluginError::Unknown { kind: self.kind, name: name.into(), known: self.names().join(", ") }.into()
            );
        };
        match (entry.arg, arg) {
            (Arg::Required(form), None) => {
                Err(PluginError::MissingArg { kind: self.kind, name: name.into(), form }.into())
            }
            (Arg::None, Some(arg)) => {
                Err(PluginError::UnexpectedArg { kind: self.kind, name: name.into(), arg: arg.into() }.into())
            }
            _ => (entry.make)(env, arg),
        }
    }

    /// One line per entry, `  NAME[=FORM]  help`, aligned, for `--help`.
    pub fn help(&self) -> String {
        let usage = |name: &str, arg: Arg| match arg {
            Arg::None => name.to_owned(),
            Arg::Required(form) => format!("{name}={form}"),
            Arg::Optional(form) => format!("{name}[={form}]"),
        };
        let width = self.entries.iter().map(|(n, e)| usage(n, e.arg).len()).max().unwrap_or(0);
        self.entries
            .iter()
            .map(|(n, e)| format!("  {:width$}  {}", usage(n, e.arg), e.help))
            .collect::<Vec<_>>()
            .join("\n")
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn registry() -> Registry<String, str, PluginError> {
        let mut r = Registry::new("widget");
        r.register("plain", Arg::None, "a plain widget", |env: &str, _| Ok(format!("plain in {env}")));
        r.register("dir", Arg::Required("DIR"), "a widget from a directory", |_, arg| Ok(format!("dir {arg:?}")));
        r.register("maybe", Arg::Optional("N"), "a widget, optionally numbered", |_, arg| Ok(format!("{arg:?}")));
        r
    }

    #[test]
    fn specs_build_and_bad_specs_are_named() {
        let r = registry();
        assert_eq!(r.build("plain", "here").unwrap(), "plain in here");
        assert_eq!(r.build("dir=a=b", "").unwrap(), "dir Some(\"a=b\")");
        assert_eq!(r.build("maybe", "").unwrap(), "None");
        assert_eq!(r.build("nope", "").unwrap_err().to_string(), "unknown widget `nope` (known: dir, maybe, plain)");
        assert_eq!(r.build("dir", "").unwrap_err().to_string(), "widget `dir` needs an argument: dir=DIR");
        assert_eq!(r.build("plain=3", "").unwrap_err().to_string(), "widget `plain` takes no argument (got `plain=3`)");
    }

    #[test]
    fn help_lists_every_entry_with_its_argument() {
        let help = registry().help();
        assert_eq!(
            help,
            "  dir=DIR    a widget from a directory\n  maybe[=N]  a widget, optionally numbered\n  plain      a plain widget"
        );
    }
}
