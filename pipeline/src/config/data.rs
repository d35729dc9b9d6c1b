//! Data sources: a fixed path, or a path pattern whose `{axis}` placeholders take values listed
//! in the file (`sweep`) or found on disk (`discover`). A swept source is a set of instances,
//! one per combination of its axes' values, each with its own path; a stage that reads it
//! inherits its axes as it inherits a stage's sweep.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_yaml::Value;

use super::{valid_name, Lowering, SEED_AXIS};
use crate::params::{describe_yaml, ParamValue};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawDataSource {
    pub path: String,
    #[serde(default)]
    pub description: String,
    /// Axis -> the values its placeholder takes.
    #[serde(default)]
    pub sweep: BTreeMap<String, Value>,
    /// Take every placeholder's values from what exists on disk.
    #[serde(default)]
    pub discover: bool,
}

#[derive(Clone, Debug)]
pub struct DataSource {
    pub name: String,
    pub description: String,
    /// The path as resolved against the experiment file's directory, placeholders kept.
    pub pattern: String,
    /// The placeholders' axes, sorted; empty for a fixed path.
    pub axes: Vec<String>,
    /// One per combination of the axes' values (a fixed path has one, with no axes), in the
    /// order of their values: numbers numerically, strings lexically.
    pub instances: Vec<DataInstance>,
    /// What `discover` found on its way that does not fit the pattern, relative to the
    /// pattern's fixed root: reported, never silently skipped.
    pub unmatched: Vec<PathBuf>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct DataInstance {
    pub axes: BTreeMap<String, ParamValue>,
    /// Absolute and canonical.
    pub path: PathBuf,
}

impl DataSource {
    /// The instance at these coordinates (a fixed source's one for any).
    pub fn instance(&self, index: usize) -> &DataInstance {
        &self.instances[index]
    }
}

/// One part of a path component: literal text or a placeholder.
#[derive(Clone, Debug, PartialEq)]
enum Piece {
    Text(String),
    Axis(String),
}

/// A path split into components, each a sequence of pieces.
struct Pattern {
    components: Vec<Vec<Piece>>,
    absolute: bool,
}

impl Pattern {
    fn parse(path: &str) -> Result<Pattern, String> {
        let absolute = path.starts_with('/');
        let mut components = Vec::new();
        for component in path.split('/').filter(|c| !c.is_empty()) {
            let mut pieces = Vec::new();
            let mut rest = component;
            while let Some(open) = rest.find('{') {
                let Some(close) = rest[open..].find('}').map(|c| open + c) else {
                    return Err(format!("`{component}`: a `{{` without its `}}`"));
                };
                if open > 0 {
                    pieces.push(Piece::Text(rest[..open].to_owned()));
                }
                let axis = &rest[open + 1..close];
                if !valid_name(axis) {
                    return Err(format!(
                        "`{{{axis}}}`: a placeholder names an axis (letters, digits, `-` and `_`)"
                    ));
                }
                if matches!(pieces.last(), Some(Piece::Axis(_))) {
                    return Err(format!(
                        "`{component}`: two placeholders side by side cannot be told apart; put text between them"
                    ));
                }
                pieces.push(Piece::Axis(axis.to_owned()));
                rest = &rest[close + 1..];
            }
            if rest.contains('}') {
                return Err(format!("`{component}`: a `}}` without its `{{`"));
            }
            if !rest.is_empty() {
                pieces.push(Piece::Text(rest.to_owned()));
            }
            components.push(pieces);
        }
        Ok(Pattern {
            components,
            absolute,
        })
    }

    /// A relative pattern below `dir`, whose components are literal.
    fn under(self, dir: &Path) -> Pattern {
        if self.absolute {
            return self;
        }
        let mut components: Vec<Vec<Piece>> = dir
            .components()
            .filter_map(|c| match c {
                std::path::Component::Normal(name) => {
                    Some(vec![Piece::Text(name.to_string_lossy().into_owned())])
                }
                _ => None,
            })
            .collect();
        components.extend(self.components);
        Pattern {
            components,
            absolute: dir.is_absolute(),
        }
    }

    fn axes(&self) -> BTreeSet<String> {
        self.components
            .iter()
            .flatten()
            .filter_map(|p| match p {
                Piece::Axis(a) => Some(a.clone()),
                Piece::Text(_) => None,
            })
            .collect()
    }

    /// The leading components without placeholders, as a path, and the index of the first
    /// component with one.
    fn fixed_root(&self) -> (PathBuf, usize) {
        let mut root = PathBuf::from(if self.absolute { "/" } else { "" });
        for (i, component) in self.components.iter().enumerate() {
            match component.as_slice() {
                [Piece::Text(t)] => root.push(t),
                _ => return (root, i),
            }
        }
        (root, self.components.len())
    }

    /// The path with every placeholder replaced by its value's text.
    fn fill(&self, texts: &BTreeMap<String, String>) -> PathBuf {
        let mut path = PathBuf::from(if self.absolute { "/" } else { "" });
        for component in &self.components {
            let mut name = String::new();
            for piece in component {
                match piece {
                    Piece::Text(t) => name.push_str(t),
                    Piece::Axis(a) => name.push_str(&texts[a]),
                }
            }
            path.push(name);
        }
        path
    }
}

/// Matches one file name against a component's pieces, binding placeholders (each to a
/// non-empty text) consistently with what earlier components bound.
fn match_component(
    pieces: &[Piece],
    name: &str,
    bound: &BTreeMap<String, String>,
) -> Option<BTreeMap<String, String>> {
    fn go(pieces: &[Piece], name: &str, bound: &mut BTreeMap<String, String>) -> bool {
        match pieces.split_first() {
            None => name.is_empty(),
            Some((Piece::Text(t), rest)) => name
                .strip_prefix(t.as_str())
                .is_some_and(|tail| go(rest, tail, bound)),
            Some((Piece::Axis(axis), rest)) => {
                if let Some(value) = bound.get(axis).cloned() {
                    return name
                        .strip_prefix(value.as_str())
                        .is_some_and(|tail| go(rest, tail, bound));
                }
                // Shortest first, so that `run{n}_{part}` splits `run1_a_b` at its first `_`.
                for end in name.char_indices().map(|(i, c)| i + c.len_utf8()) {
                    bound.insert(axis.clone(), name[..end].to_owned());
                    if go(rest, &name[end..], bound) {
                        return true;
                    }
                }
                bound.remove(axis);
                false
            }
        }
    }
    let mut bound = bound.clone();
    go(pieces, name, &mut bound).then_some(bound)
}

/// An axis value from its text in a path: an integer, a decimal number or a string.
fn value_of_text(text: &str) -> ParamValue {
    let digits = text.strip_prefix('-').unwrap_or(text);
    let decimal = !digits.is_empty()
        && digits.chars().all(|c| c.is_ascii_digit() || c == '.')
        && digits.chars().filter(|&c| c == '.').count() <= 1
        && digits.starts_with(|c: char| c.is_ascii_digit())
        && digits.ends_with(|c: char| c.is_ascii_digit());
    if decimal {
        if let Ok(i) = text.parse::<i64>() {
            return ParamValue::Int(i);
        }
        if let Ok(x) = text.parse::<f64>() {
            return ParamValue::Float(x);
        }
    }
    ParamValue::Str(text.to_owned())
}

/// An axis value written in the file (a listed value, a key of a per-axis table): an integer,
/// a number or a string.
pub(super) fn axis_value(value: &Value) -> Option<ParamValue> {
    match value {
        Value::Number(n) => Some(match n.as_i64() {
            Some(i) => ParamValue::Int(i),
            None => ParamValue::Float(n.as_f64()?),
        }),
        Value::String(s) => Some(ParamValue::Str(s.clone())),
        _ => None,
    }
}

/// The text a listed value takes in a path.
fn text_of_value(value: &ParamValue) -> String {
    match value {
        ParamValue::Float(x) => format!("{x}"),
        other => other.to_string(),
    }
}

/// Orders axis values: numbers numerically, strings lexically (a well-typed axis never mixes).
pub fn compare_values(a: &ParamValue, b: &ParamValue) -> std::cmp::Ordering {
    match (a.as_number(), b.as_number()) {
        (Some(x), Some(y)) => x.total_cmp(&y),
        _ => a.to_string().cmp(&b.to_string()),
    }
}

/// The kind of an axis's values, for the mixed-types check.
fn value_kind(value: &ParamValue) -> &'static str {
    match value {
        ParamValue::Int(_) | ParamValue::Float(_) => "number",
        ParamValue::Str(_) => "string",
        ParamValue::Bool(_) => "boolean",
        ParamValue::List(_) => "list",
    }
}

/// Integers among floats become floats, so an axis has one numeric type; a mix of numbers and
/// strings is refused, naming one of each.
fn unify(values: &mut [ParamValue]) -> Result<(), String> {
    let kinds: BTreeSet<&str> = values.iter().map(value_kind).collect();
    if kinds.len() > 1 {
        let example = |kind: &str| {
            values
                .iter()
                .find(|v| value_kind(v) == kind)
                .map(|v| format!("`{v}`"))
                .unwrap_or_default()
        };
        let described: Vec<String> = kinds
            .iter()
            .map(|k| format!("{k}s ({})", example(k)))
            .collect();
        return Err(format!(
            "the axis mixes {}; its values must all be numbers or all strings",
            described.join(" and ")
        ));
    }
    if values.iter().any(|v| matches!(v, ParamValue::Float(_))) {
        for v in values.iter_mut() {
            if let ParamValue::Int(i) = v {
                *v = ParamValue::Float(*i as f64);
            }
        }
    }
    Ok(())
}

pub(super) fn lower_data_source(
    lw: &mut Lowering<'_>,
    base_dir: &Path,
    name: &str,
    raw: &RawDataSource,
) -> Option<DataSource> {
    let at_path = ["data", name, "path"];
    // Absolute, so that `plan` and the registry show where the pattern points.
    let base_dir = std::fs::canonicalize(base_dir).unwrap_or_else(|_| base_dir.to_path_buf());
    let joined = base_dir.join(&raw.path);
    let pattern_text = joined.to_string_lossy().into_owned();
    // Only the path as written holds placeholders; the directory of the file is taken as it is.
    let pattern = match Pattern::parse(&raw.path) {
        Ok(p) => p.under(&base_dir),
        Err(message) => {
            lw.value_error(&at_path, message);
            return None;
        }
    };
    let axes = pattern.axes();
    let source = |instances, unmatched| DataSource {
        name: name.to_owned(),
        description: raw.description.clone(),
        pattern: pattern_text.clone(),
        axes: axes.iter().cloned().collect(),
        instances,
        unmatched,
    };
    if axes.is_empty() {
        if raw.discover {
            lw.key_error(
                &["data", name, "discover"],
                "the path has no `{axis}` placeholder to discover values of",
            );
        }
        for axis in raw.sweep.keys() {
            lw.key_error(
                &["data", name, "sweep", axis],
                format!("the path has no placeholder `{{{axis}}}`: put it in the path or remove the axis"),
            );
        }
        return match std::fs::canonicalize(&joined) {
            Ok(path) => Some(source(
                vec![DataInstance {
                    axes: BTreeMap::new(),
                    path,
                }],
                Vec::new(),
            )),
            Err(e) => {
                lw.value_error(&at_path, format!("cannot open `{}`: {e}", joined.display()));
                None
            }
        };
    }
    if axes.contains(SEED_AXIS) {
        lw.value_error(
            &at_path,
            format!(
                "`{{{SEED_AXIS}}}` is the axis of the model seed; name the placeholder otherwise"
            ),
        );
        return None;
    }
    let found = if raw.discover {
        if !raw.sweep.is_empty() {
            lw.key_error(
                &["data", name, "discover"],
                "`discover` finds every placeholder's values on disk; remove `sweep` or `discover`",
            );
            return None;
        }
        discover(lw, name, &pattern)?
    } else {
        listed(lw, name, &pattern, &axes, &raw.sweep)?
    };
    let (instances, unmatched) = found;
    Some(source(instances, unmatched))
}

/// The instances of a source whose values are listed: the cartesian product, each path checked.
fn listed(
    lw: &mut Lowering<'_>,
    name: &str,
    pattern: &Pattern,
    axes: &BTreeSet<String>,
    sweep: &BTreeMap<String, Value>,
) -> Option<(Vec<DataInstance>, Vec<PathBuf>)> {
    let mut ok = true;
    for axis in axes {
        if !sweep.contains_key(axis) {
            lw.value_error(
                &["data", name, "path"],
                format!("the placeholder `{{{axis}}}` has no values: list them in `sweep: {{ {axis}: [...] }}` or set `discover: true`"),
            );
            ok = false;
        }
    }
    let mut value_lists: Vec<(String, Vec<(ParamValue, String)>)> = Vec::new();
    for (axis, values) in sweep {
        let at = ["data", name, "sweep", axis.as_str()];
        if !axes.contains(axis) {
            lw.key_error(
                &at,
                format!("the path has no placeholder `{{{axis}}}`: put it in the path or remove the axis"),
            );
            ok = false;
            continue;
        }
        match axis_values(lw, &at, values) {
            Some(pairs) => value_lists.push((axis.clone(), pairs)),
            None => ok = false,
        }
    }
    if !ok {
        return None;
    }
    let mut instances = Vec::new();
    for (axes, texts) in combinations(&value_lists) {
        let path = pattern.fill(&texts);
        match std::fs::canonicalize(&path) {
            Ok(path) => instances.push(DataInstance { axes, path }),
            Err(e) => {
                let values: Vec<String> = axes.iter().map(|(a, v)| format!("{a}={v}")).collect();
                lw.value_error(
                    &["data", name, "path"],
                    format!(
                        "{}: cannot open `{}`: {e}",
                        values.join(","),
                        path.display()
                    ),
                );
                ok = false;
            }
        }
    }
    ok.then_some((instances, Vec::new()))
}

/// One axis's listed values, typed alike and sorted, each beside its own text for the path
/// (`1` stays `1` on an axis that unifies to floats).
fn axis_values(
    lw: &mut Lowering<'_>,
    at: &[&str],
    values: &Value,
) -> Option<Vec<(ParamValue, String)>> {
    let Value::Sequence(items) = values else {
        lw.value_error(
            at,
            format!("expected a list of values, found {}", describe_yaml(values)),
        );
        return None;
    };
    if items.is_empty() {
        lw.value_error(at, "expected at least one value");
        return None;
    }
    let mut ok = true;
    let mut list = Vec::new();
    for (i, item) in items.iter().enumerate() {
        let index = i.to_string();
        let value = match axis_value(item) {
            Some(ParamValue::Str(s)) if s.is_empty() || s.contains('/') => None,
            value => value,
        };
        let Some(value) = value else {
            lw.value_error(
                &[at, &[index.as_str()]].concat(),
                format!(
                    "expected a number or a string without `/`, found {}",
                    describe_yaml(item)
                ),
            );
            ok = false;
            continue;
        };
        if list.contains(&value) {
            lw.value_error(
                &[at, &[index.as_str()]].concat(),
                format!("`{value}` is listed twice"),
            );
            ok = false;
        }
        list.push(value);
    }
    let texts: Vec<String> = list.iter().map(text_of_value).collect();
    if let Err(message) = unify(&mut list) {
        lw.value_error(at, message);
        return None;
    }
    let mut pairs: Vec<(ParamValue, String)> = list.into_iter().zip(texts).collect();
    pairs.sort_by(|a, b| compare_values(&a.0, &b.0));
    ok.then_some(pairs)
}

/// Every combination of the axes' values, with the texts that fill the path, in the axes'
/// order.
fn combinations(
    value_lists: &[(String, Vec<(ParamValue, String)>)],
) -> Vec<(BTreeMap<String, ParamValue>, BTreeMap<String, String>)> {
    let mut combos: Vec<(BTreeMap<String, ParamValue>, BTreeMap<String, String>)> =
        vec![Default::default()];
    for (axis, values) in value_lists {
        combos = combos
            .into_iter()
            .flat_map(|(c, t)| {
                values.iter().map(move |(v, text)| {
                    let (mut c, mut t) = (c.clone(), t.clone());
                    c.insert(axis.clone(), v.clone());
                    t.insert(axis.clone(), text.clone());
                    (c, t)
                })
            })
            .collect();
    }
    combos
}

/// The instances that exist on disk: every path matching the pattern, component by component.
fn discover(
    lw: &mut Lowering<'_>,
    name: &str,
    pattern: &Pattern,
) -> Option<(Vec<DataInstance>, Vec<PathBuf>)> {
    let at = ["data", name, "path"];
    let (root, first) = pattern.fixed_root();
    if !root.is_dir() {
        lw.value_error(
            &at,
            format!(
                "cannot discover values: `{}` is not a directory",
                root.display()
            ),
        );
        return None;
    }
    let (matched, unmatched) = walk_pattern(lw, &at, pattern, &root, first)?;
    if matched.is_empty() {
        lw.value_error(
            &at,
            format!(
                "`discover` found nothing matching the pattern under `{}`",
                root.display()
            ),
        );
        return None;
    }
    let typed = typed_bindings(lw, &at, &pattern.axes(), &matched)?;
    // The entries' names are the directory's own and the root is canonical, so the paths need
    // no resolving of their own (10,000 `realpath` calls would dominate a large discovery).
    let instances = matched
        .into_iter()
        .zip(typed)
        .map(|((path, bound), axes)| (DataInstance { axes, path }, bound.into_values().collect()))
        .collect();
    let instances = sorted_and_distinct(lw, &at, instances)?;
    Some((instances, unmatched))
}

/// A path matched so far: the directory reached and the placeholders bound on the way.
type PartialMatch = (PathBuf, BTreeMap<String, String>);

/// Every path under `root` that matches the pattern's components from `first` on, and the
/// entries that did not match (relative to `root`).
fn walk_pattern(
    lw: &mut Lowering<'_>,
    at: &[&str],
    pattern: &Pattern,
    root: &Path,
    first: usize,
) -> Option<(Vec<PartialMatch>, Vec<PathBuf>)> {
    let mut frontier: Vec<PartialMatch> = vec![(root.to_path_buf(), BTreeMap::new())];
    let mut unmatched = Vec::new();
    let last = pattern.components.len() - 1;
    for (i, component) in pattern.components.iter().enumerate().skip(first) {
        let mut next = Vec::new();
        for (dir, bound) in frontier {
            if let [Piece::Text(t)] = component.as_slice() {
                let path = dir.join(t);
                if path.exists() {
                    next.push((path, bound));
                } else {
                    unmatched.push(relative(&dir, root).join(t));
                }
                continue;
            }
            for (file_name, is_dir) in list_directory(lw, at, &dir)? {
                let fits = i == last || is_dir;
                match match_component(component, &file_name, &bound) {
                    Some(bound) if fits => next.push((dir.join(&file_name), bound)),
                    _ => unmatched.push(relative(&dir, root).join(&file_name)),
                }
            }
        }
        frontier = next;
    }
    Some((frontier, unmatched))
}

/// A directory's entries by name, each with whether it is a directory (a symbolic link
/// counting as what it points to).
fn list_directory(lw: &mut Lowering<'_>, at: &[&str], dir: &Path) -> Option<Vec<(String, bool)>> {
    let listed: std::io::Result<Vec<(String, bool)>> = std::fs::read_dir(dir).and_then(|entries| {
        entries
            .map(|entry| {
                let entry = entry?;
                let is_dir = match entry.file_type() {
                    Ok(t) if t.is_symlink() => entry.path().is_dir(),
                    Ok(t) => t.is_dir(),
                    Err(_) => entry.path().is_dir(),
                };
                Ok((entry.file_name().to_string_lossy().into_owned(), is_dir))
            })
            .collect()
    });
    match listed {
        Ok(mut names) => {
            names.sort();
            Some(names)
        }
        Err(e) => {
            lw.value_error(at, format!("cannot list `{}`: {e}", dir.display()));
            None
        }
    }
}

/// The bound texts as typed values, one type per axis.
fn typed_bindings(
    lw: &mut Lowering<'_>,
    at: &[&str],
    axes: &BTreeSet<String>,
    matched: &[PartialMatch],
) -> Option<Vec<BTreeMap<String, ParamValue>>> {
    let mut typed: Vec<BTreeMap<String, ParamValue>> = matched
        .iter()
        .map(|(_, bound)| {
            bound
                .iter()
                .map(|(a, t)| (a.clone(), value_of_text(t)))
                .collect()
        })
        .collect();
    let mut ok = true;
    for axis in axes {
        let mut column: Vec<ParamValue> = typed.iter().map(|t| t[axis].clone()).collect();
        if let Err(message) = unify(&mut column) {
            lw.value_error(at, format!("`{{{axis}}}`: {message}"));
            ok = false;
            continue;
        }
        for (t, v) in typed.iter_mut().zip(column) {
            t.insert(axis.clone(), v);
        }
    }
    ok.then_some(typed)
}

/// The instances in the order of their values, an error where two give one combination (each
/// instance beside the texts its values came from).
fn sorted_and_distinct(
    lw: &mut Lowering<'_>,
    at: &[&str],
    mut instances: Vec<(DataInstance, Vec<String>)>,
) -> Option<Vec<DataInstance>> {
    instances.sort_by(|a, b| {
        a.0.axes
            .values()
            .zip(b.0.axes.values())
            .map(|(x, y)| compare_values(x, y))
            .find(|o| o.is_ne())
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    // Two folders giving one combination (`imu1` and `imu01`) sort next to each other.
    for pair in instances.windows(2) {
        let ((a, _), (b, texts)) = (&pair[0], &pair[1]);
        if a.axes == b.axes {
            let values: Vec<String> = a.axes.iter().map(|(k, v)| format!("{k}={v}")).collect();
            lw.value_error(
                at,
                format!(
                    "`{}` and `{}` both give {} (from `{}`); rename one",
                    a.path.display(),
                    b.path.display(),
                    values.join(","),
                    texts.join(", ")
                ),
            );
            return None;
        }
    }
    Some(instances.into_iter().map(|(i, _)| i).collect())
}

fn relative(path: &Path, root: &Path) -> PathBuf {
    path.strip_prefix(root).unwrap_or(path).to_path_buf()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bind(pattern: &str, name: &str) -> Option<BTreeMap<String, String>> {
        let p = Pattern::parse(pattern).unwrap();
        match_component(&p.components[0], name, &BTreeMap::new())
    }

    #[test]
    fn placeholders_match_part_of_a_component() {
        let b = bind("imu{domain}", "imu12").unwrap();
        assert_eq!(b["domain"], "12");
        assert!(bind("imu{domain}", "imu").is_none());
        assert!(bind("imu{domain}", "gps1").is_none());
        let b = bind("run{n}_{part}", "run1_a_b").unwrap();
        assert_eq!((b["n"].as_str(), b["part"].as_str()), ("1", "a_b"));
        let b = bind("{mission}.csv", "loop.csv").unwrap();
        assert_eq!(b["mission"], "loop");
        assert!(bind("{mission}.csv", "loop.json").is_none());
    }

    #[test]
    fn a_placeholder_bound_earlier_must_repeat_its_text() {
        let p = Pattern::parse("x{d}").unwrap();
        let bound = BTreeMap::from([("d".to_owned(), "3".to_owned())]);
        assert!(match_component(&p.components[0], "x3", &bound).is_some());
        assert!(match_component(&p.components[0], "x4", &bound).is_none());
    }

    #[test]
    fn patterns_refuse_what_cannot_be_matched() {
        assert!(Pattern::parse("a/{x}{y}").is_err());
        assert!(Pattern::parse("a/{x").is_err());
        assert!(Pattern::parse("a/x}").is_err());
        assert!(Pattern::parse("a/{x y}").is_err());
        let p = Pattern::parse("/data/imu{domain}/{mission}/log.csv").unwrap();
        assert_eq!(p.fixed_root(), (PathBuf::from("/data"), 1));
        assert_eq!(
            p.axes().into_iter().collect::<Vec<_>>(),
            ["domain", "mission"]
        );
    }

    #[test]
    fn the_directory_of_the_file_is_taken_literally() {
        let p = Pattern::parse("d{x}/log")
            .unwrap()
            .under(Path::new("/home/{me}"));
        assert_eq!(p.axes().into_iter().collect::<Vec<_>>(), ["x"]);
        assert_eq!(p.fixed_root(), (PathBuf::from("/home/{me}"), 2));
        let texts = BTreeMap::from([("x".to_owned(), "3".to_owned())]);
        assert_eq!(p.fill(&texts), PathBuf::from("/home/{me}/d3/log"));
    }

    #[test]
    fn texts_become_typed_values() {
        assert_eq!(value_of_text("3"), ParamValue::Int(3));
        assert_eq!(value_of_text("-2"), ParamValue::Int(-2));
        assert_eq!(value_of_text("1.5"), ParamValue::Float(1.5));
        for text in ["nan", "inf", "1e3", "1.", ".5", "ds1", "1-2", ""] {
            assert_eq!(value_of_text(text), ParamValue::Str(text.into()), "{text}");
        }
        let mut mixed = vec![ParamValue::Int(1), ParamValue::Float(0.5)];
        unify(&mut mixed).unwrap();
        assert_eq!(mixed, [ParamValue::Float(1.0), ParamValue::Float(0.5)]);
        let mut mixed = vec![ParamValue::Int(1), ParamValue::Str("a".into())];
        let message = unify(&mut mixed).unwrap_err();
        assert!(
            message.contains("numbers (`1`) and strings (`a`)"),
            "{message}"
        );
    }

    #[test]
    fn values_order_numerically() {
        let mut v = vec![ParamValue::Int(10), ParamValue::Int(2), ParamValue::Int(-1)];
        v.sort_by(compare_values);
        assert_eq!(
            v,
            [ParamValue::Int(-1), ParamValue::Int(2), ParamValue::Int(10)]
        );
    }
}
