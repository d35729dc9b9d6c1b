//! `--set PATH=VALUE` overrides from the command line (as Hydra's and `dvc exp run -S`): each
//! replaces or adds one key of the experiment document before it is validated, so an override is
//! checked exactly as the file is, and its errors name the override instead of a line.

use serde_yaml::{Mapping, Value};

/// One override: a dotted key path and a YAML value.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Override {
    pub path: Vec<String>,
    /// The value as the user wrote it (YAML: `60`, `cpu`, `[0, 1]`, `{ epochs: 3 }`).
    pub value: String,
}

const TOP_LEVEL: [&str; 4] = ["experiment", "description", "data", "stages"];

impl Override {
    /// Parses `PATH=VALUE`; the error says what was expected.
    pub fn parse(arg: &str) -> Result<Override, String> {
        let Some((path, value)) = arg.split_once('=') else {
            return Err(format!(
                "`--set {arg}`: expected PATH=VALUE, for example stages.tracker.params.epochs=60"
            ));
        };
        let path: Vec<String> = path.trim().split('.').map(str::to_owned).collect();
        if path.iter().any(String::is_empty) {
            return Err(format!(
                "`--set {arg}`: the key path has an empty part (keys are separated by single dots)"
            ));
        }
        if value.trim().is_empty() {
            return Err(format!(
                "`--set {arg}`: expected a value after `=` (write '' for an empty string)"
            ));
        }
        if let Err(e) = serde_yaml::from_str::<Value>(value) {
            return Err(format!("`--set {arg}`: the value is not YAML: {e}"));
        }
        Ok(Override {
            path,
            value: value.to_owned(),
        })
    }

    /// `PATH=VALUE`, as it is written on the command line and recorded in the registry.
    pub fn arg(&self) -> String {
        format!("{}={}", self.path.join("."), self.value)
    }

    /// Whether this override set the key at `path` or one of its ancestors.
    pub fn covers(&self, path: &[&str]) -> bool {
        path.len() >= self.path.len() && self.path.iter().zip(path).all(|(a, b)| a == b)
    }

    /// Sets the key in `document`, creating missing mappings below a stage or data source. The
    /// named stage or data source must exist: an override changes an experiment, it does not
    /// write a new one.
    pub fn apply(&self, document: &mut Value) -> Result<(), String> {
        let value: Value =
            serde_yaml::from_str(&self.value).map_err(|e| format!("the value is not YAML: {e}"))?;
        let first = self.path[0].as_str();
        if !TOP_LEVEL.contains(&first) {
            return Err(format!(
                "unknown top-level key `{first}` (expected one of: {})",
                TOP_LEVEL.join(", ")
            ));
        }
        if matches!(first, "stages" | "data") && self.path.len() >= 2 {
            let entries = document.get(first).and_then(Value::as_mapping);
            let name = &self.path[1];
            if !entries.is_some_and(|m| m.contains_key(name.as_str())) {
                let known: Vec<&str> = entries
                    .map(|m| m.keys().filter_map(Value::as_str).collect())
                    .unwrap_or_default();
                let what = if first == "stages" {
                    "stage"
                } else {
                    "data source"
                };
                return Err(format!(
                    "the experiment has no {what} `{name}` (it has: {})",
                    super::known_or_none(&known)
                ));
            }
        }
        let mut node = document;
        for (depth, key) in self.path.iter().enumerate() {
            let last = depth + 1 == self.path.len();
            let here = self.path[..depth].join(".");
            if node.is_null() && depth > 0 {
                // `params:` written with nothing after it.
                *node = Value::Mapping(Mapping::new());
            }
            node = match node {
                Value::Mapping(map) => {
                    if last {
                        map.insert(Value::String(key.clone()), value);
                        return Ok(());
                    }
                    map.entry(Value::String(key.clone()))
                        .or_insert_with(|| Value::Mapping(Mapping::new()))
                }
                Value::Sequence(items) => {
                    let index: usize = key.parse().map_err(|_| {
                        format!("`{here}` is a list: index it with a number, not `{key}`")
                    })?;
                    let n = items.len();
                    let item = items.get_mut(index).ok_or_else(|| {
                        format!("`{here}` has {n} items, so there is no item {index}")
                    })?;
                    if last {
                        *item = value;
                        return Ok(());
                    }
                    item
                }
                other => {
                    return Err(format!(
                        "`{here}` is {}, so it has no key `{key}`",
                        crate::params::describe_yaml(other)
                    ))
                }
            };
        }
        unreachable!("the loop returns at the last key")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn doc() -> Value {
        serde_yaml::from_str(
            "experiment: e\nstages:\n  train:\n    kind: k\n    params: { epochs: 3 }\n    sweep: { domain: [0, 1] }\n  empty:\n    kind: k\n    params:\n",
        )
        .unwrap()
    }

    fn set(document: &mut Value, arg: &str) -> Result<(), String> {
        Override::parse(arg)?.apply(document)
    }

    #[test]
    fn values_are_yaml_and_missing_mappings_are_created() {
        let mut d = doc();
        set(&mut d, "stages.train.params.epochs=60").unwrap();
        set(&mut d, "stages.train.seeds=1").unwrap();
        set(&mut d, "stages.train.sweep.domain.1=7").unwrap();
        set(&mut d, "stages.empty.params.lr=0.5").unwrap();
        set(&mut d, "stages.train.params.device=cpu").unwrap();
        let train = &d["stages"]["train"];
        assert_eq!(train["params"]["epochs"], Value::from(60));
        assert_eq!(train["params"]["device"], Value::from("cpu"));
        assert_eq!(train["seeds"], Value::from(1));
        assert_eq!(train["sweep"]["domain"][1], Value::from(7));
        assert_eq!(d["stages"]["empty"]["params"]["lr"], Value::from(0.5));
    }

    #[test]
    fn bad_overrides_say_what_was_expected() {
        let mut d = doc();
        let errors = [
            ("stages.train.params.epochs", "expected PATH=VALUE"),
            ("stages..epochs=3", "empty part"),
            ("stages.train.params.epochs=", "expected a value"),
            ("stages.train.params.epochs=[1,", "not YAML"),
            ("stagse.train.seeds=1", "unknown top-level key `stagse`"),
            (
                "stages.trian.seeds=1",
                "no stage `trian` (it has: train, empty)",
            ),
            ("data.ds.path=x", "no data source `ds` (it has: none)"),
            (
                "stages.train.kind.x=1",
                "`stages.train.kind` is the string \"k\"",
            ),
            ("stages.train.sweep.domain.x=1", "index it with a number"),
            ("stages.train.sweep.domain.5=1", "has 2 items"),
        ];
        for (arg, expected) in errors {
            let error = set(&mut d, arg).unwrap_err();
            assert!(error.contains(expected), "{arg}: {error}");
        }
    }

    #[test]
    fn an_override_covers_its_key_and_everything_below() {
        let o = Override::parse("stages.train.params=7").unwrap();
        assert!(o.covers(&["stages", "train", "params"]));
        assert!(o.covers(&["stages", "train", "params", "epochs"]));
        assert!(!o.covers(&["stages", "train"]));
        assert!(!o.covers(&["stages", "other", "params"]));
        assert_eq!(o.arg(), "stages.train.params=7");
    }
}
