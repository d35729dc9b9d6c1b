//! Typed stage parameters: the schema a stage kind registers, and the canonical values that go
//! into cache keys.

use std::collections::BTreeMap;
use std::fmt;

use serde::{Deserialize, Serialize};

/// A resolved parameter value. Serialised untagged, so the canonical JSON of a parameter map is
/// what a user would write by hand; maps are `BTreeMap`s, hence sorted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ParamValue {
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    List(Vec<ParamValue>),
}

impl fmt::Display for ParamValue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ParamValue::Bool(b) => write!(f, "{b}"),
            ParamValue::Int(i) => write!(f, "{i}"),
            ParamValue::Float(x) => write!(f, "{x:?}"),
            ParamValue::Str(s) => f.write_str(s),
            ParamValue::List(items) => {
                f.write_str("[")?;
                for (i, item) in items.iter().enumerate() {
                    if i > 0 {
                        f.write_str(", ")?;
                    }
                    write!(f, "{item}")?;
                }
                f.write_str("]")
            }
        }
    }
}

impl ParamValue {
    /// The value as a number, for integers and floats.
    pub fn as_number(&self) -> Option<f64> {
        match self {
            ParamValue::Int(i) => Some(*i as f64),
            ParamValue::Float(x) => Some(*x),
            _ => None,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum ParamType {
    Bool,
    Int { min: Option<i64>, max: Option<i64> },
    Float { min: Option<f64>, max: Option<f64> },
    Str,
    Choice(Vec<&'static str>),
    List(Box<ParamType>),
}

impl ParamType {
    pub fn describe(&self) -> String {
        match self {
            ParamType::Bool => "a boolean".into(),
            ParamType::Int { min, max } => format!(
                "an integer{}",
                range_text(min.map(|v| v as f64), max.map(|v| v as f64))
            ),
            ParamType::Float { min, max } => format!("a number{}", range_text(*min, *max)),
            ParamType::Str => "a string".into(),
            ParamType::Choice(choices) => format!(
                "one of {}",
                choices
                    .iter()
                    .map(|c| format!("`{c}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            ParamType::List(item) => format!(
                "a list of {}",
                item.describe()
                    .trim_start_matches("a ")
                    .trim_start_matches("an ")
            ),
        }
    }

    /// Checks a YAML value against the type and returns its canonical form. Integers are accepted
    /// where numbers are expected and stored as floats, so `lr: 1` and `lr: 1.0` share a key.
    pub fn coerce(&self, value: &serde_yaml::Value) -> Result<ParamValue, String> {
        use serde_yaml::Value as Y;
        let mismatch = || {
            format!(
                "expected {}, found {}",
                self.describe(),
                describe_yaml(value)
            )
        };
        match (self, value) {
            (ParamType::Bool, Y::Bool(b)) => Ok(ParamValue::Bool(*b)),
            (ParamType::Int { min, max }, Y::Number(n)) => {
                let v = n.as_i64().ok_or_else(mismatch)?;
                if min.is_some_and(|m| v < m) || max.is_some_and(|m| v > m) {
                    return Err(format!("{v} is out of range: expected {}", self.describe()));
                }
                Ok(ParamValue::Int(v))
            }
            (ParamType::Float { min, max }, Y::Number(n)) => {
                let v = n.as_f64().ok_or_else(mismatch)?;
                if !v.is_finite() {
                    return Err(format!("expected a finite number, found {v}"));
                }
                if min.is_some_and(|m| v < m) || max.is_some_and(|m| v > m) {
                    return Err(format!("{v} is out of range: expected {}", self.describe()));
                }
                Ok(ParamValue::Float(v))
            }
            (ParamType::Str, Y::String(s)) => Ok(ParamValue::Str(s.clone())),
            (ParamType::Choice(choices), Y::String(s)) => {
                if choices.contains(&s.as_str()) {
                    Ok(ParamValue::Str(s.clone()))
                } else {
                    Err(format!("unknown value `{s}`: expected {}", self.describe()))
                }
            }
            (ParamType::List(item), Y::Sequence(items)) => items
                .iter()
                .enumerate()
                .map(|(i, v)| item.coerce(v).map_err(|e| format!("item {i}: {e}")))
                .collect::<Result<Vec<_>, _>>()
                .map(ParamValue::List),
            _ => Err(mismatch()),
        }
    }
}

fn range_text(min: Option<f64>, max: Option<f64>) -> String {
    match (min, max) {
        (Some(a), Some(b)) => format!(" in [{a}, {b}]"),
        (Some(a), None) => format!(" >= {a}"),
        (None, Some(b)) => format!(" <= {b}"),
        (None, None) => String::new(),
    }
}

pub(crate) fn describe_yaml(value: &serde_yaml::Value) -> String {
    use serde_yaml::Value as Y;
    match value {
        Y::Null => "nothing (null)".into(),
        Y::Bool(b) => format!("the boolean {b}"),
        Y::Number(n) => format!("the number {n}"),
        Y::String(s) => format!("the string {s:?}"),
        Y::Sequence(_) => "a list".into(),
        Y::Mapping(_) => "a mapping".into(),
        Y::Tagged(t) => format!("a value tagged {}", t.tag),
    }
}

/// One parameter of a stage kind.
#[derive(Clone, Debug)]
pub struct ParamSpec {
    pub name: &'static str,
    pub ty: ParamType,
    /// None: the parameter is required.
    pub default: Option<ParamValue>,
    pub doc: &'static str,
}

impl ParamSpec {
    pub fn new(name: &'static str, ty: ParamType, doc: &'static str) -> ParamSpec {
        ParamSpec {
            name,
            ty,
            default: None,
            doc,
        }
    }
    pub fn int(name: &'static str, doc: &'static str) -> ParamSpec {
        ParamSpec::new(
            name,
            ParamType::Int {
                min: None,
                max: None,
            },
            doc,
        )
    }
    pub fn float(name: &'static str, doc: &'static str) -> ParamSpec {
        ParamSpec::new(
            name,
            ParamType::Float {
                min: None,
                max: None,
            },
            doc,
        )
    }
    pub fn string(name: &'static str, doc: &'static str) -> ParamSpec {
        ParamSpec::new(name, ParamType::Str, doc)
    }
    pub fn boolean(name: &'static str, doc: &'static str) -> ParamSpec {
        ParamSpec::new(name, ParamType::Bool, doc)
    }
    pub fn choice(name: &'static str, choices: &[&'static str], doc: &'static str) -> ParamSpec {
        ParamSpec::new(name, ParamType::Choice(choices.to_vec()), doc)
    }
    pub fn list(name: &'static str, item: ParamType, doc: &'static str) -> ParamSpec {
        ParamSpec::new(name, ParamType::List(Box::new(item)), doc)
    }
    pub fn default_value(mut self, value: ParamValue) -> ParamSpec {
        self.default = Some(value);
        self
    }
    pub fn default_int(self, value: i64) -> ParamSpec {
        self.default_value(ParamValue::Int(value))
    }
    pub fn default_float(self, value: f64) -> ParamSpec {
        self.default_value(ParamValue::Float(value))
    }
    pub fn default_str(self, value: &str) -> ParamSpec {
        self.default_value(ParamValue::Str(value.to_owned()))
    }
    pub fn default_bool(self, value: bool) -> ParamSpec {
        self.default_value(ParamValue::Bool(value))
    }
    /// Bounds for numbers; ignored for other types.
    pub fn range(mut self, min: Option<f64>, max: Option<f64>) -> ParamSpec {
        self.ty = match self.ty {
            ParamType::Int { .. } => ParamType::Int {
                min: min.map(|v| v as i64),
                max: max.map(|v| v as i64),
            },
            ParamType::Float { .. } => ParamType::Float { min, max },
            other => other,
        };
        self
    }
}

/// A stage's fully resolved parameters: every declared parameter has a value.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Params(pub BTreeMap<String, ParamValue>);

impl Params {
    pub fn get(&self, name: &str) -> Option<&ParamValue> {
        self.0.get(name)
    }
    pub fn canonical_json(&self) -> String {
        serde_json::to_string(&self.0).expect("parameter maps always serialise")
    }
}
