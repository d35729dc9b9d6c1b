//! Every kind of bad experiment file is rejected before anything runs, with the line, column
//! and key at fault. One `check` helper touches the API; each case is data.

use std::path::Path;

use xslider_pipeline::parse_experiment;
use xslider_tests::{test_stages, Recorder};

/// Parses `yaml` and returns its diagnostics as `line:column key: message`.
fn diagnostics(yaml: &str) -> Vec<String> {
    let kinds = test_stages(&Recorder::default(), 1);
    match parse_experiment(Path::new("exp.yaml"), yaml, &kinds) {
        Ok(_) => Vec::new(),
        Err(e) => e
            .diagnostics
            .iter()
            .map(|d| format!("{}:{} {}: {}", d.line, d.column, d.key, d.message))
            .collect(),
    }
}

#[track_caller]
fn check(yaml: &str, expected: &[&str]) {
    let found = diagnostics(yaml);
    assert_eq!(found, expected, "\nfor:\n{yaml}");
}

const HEAD: &str = "experiment: bad\nstages:\n";

#[test]
fn a_valid_file_has_no_diagnostics() {
    check(
        &format!("{HEAD}  a:\n    kind: emit\n    params: {{ value: v }}\n"),
        &[],
    );
}

#[test]
fn unknown_keys_are_rejected_where_they_are() {
    check("experiment: bad\nstagez: {}\n", &["2:1 (document): unknown field `stagez`, expected one of `experiment`, `description`, `data`, `stages`, `report`"]);
    check(
        &format!("{HEAD}  a:\n    kind: emit\n    parms: {{ value: v }}\n"),
        &["5:5 stages.a: unknown field `parms`, expected one of `kind`, `description`, `params`, `inputs`, `sweep`, `seeds`"],
    );
    check(
        &format!("{HEAD}  a:\n    kind: emit\n    params: {{ value: v, colour: red }}\n"),
        &["5:25 stages.a.params.colour: unknown parameter of `emit`; it takes: value, salt, with_seed, fail, sleep_ms, series_steps, step_ms, weight, mode"],
    );
    check(
        &format!("{HEAD}  a:\n    kind: emit\n    params: {{ value: v }}\n  b:\n    kind: upper\n    inputs: {{ text: a, extra: a }}\n"),
        &["8:24 stages.b.inputs.extra: unknown input of `upper`; it takes: text"],
    );
}

#[test]
fn wrong_types_are_rejected_with_what_was_expected() {
    check(
        &format!("{HEAD}  a:\n    kind: emit\n    seeds: many\n    params: {{ value: v }}\n"),
        &["5:12 stages.a.seeds: invalid type: string \"many\", expected u32"],
    );
    check(
        &format!("{HEAD}  a:\n    kind: emit\n    params: {{ value: 3 }}\n"),
        &["5:22 stages.a.params.value: expected a string, found the number 3"],
    );
    check(
        &format!("{HEAD}  a:\n    kind: emit\n    params: {{ value: v, weight: 11 }}\n"),
        &["5:33 stages.a.params.weight: 11 is out of range: expected a number in [0, 10]"],
    );
    check(
        &format!("{HEAD}  a:\n    kind: emit\n    params: {{ value: v, salt: 1.5 }}\n"),
        &["5:31 stages.a.params.salt: expected an integer, found the number 1.5"],
    );
    check(
        &format!("{HEAD}  a:\n    kind: emit\n    params: {{ value: v, mode: odd }}\n"),
        &["5:31 stages.a.params.mode: unknown value `odd`: expected one of `plain`, `fancy`"],
    );
    check(
        &format!("{HEAD}  a:\n    kind: emit\n    params: {{ value: v, fail: yes please }}\n"),
        &["5:31 stages.a.params.fail: expected a boolean, found the string \"yes please\""],
    );
    check(&format!("{HEAD}  a:\n    kind: upper\n    inputs: {{ text: [a] }}\n"), &["5:21 stages.a.inputs.text: expected a stage name, `data.NAME`, a list of data sources or a mapping with `from`, found a list"]);
}

#[test]
fn unknown_kinds_and_missing_parameters_and_inputs() {
    check(&format!("{HEAD}  a:\n    kind: emitt\n"), &["4:11 stages.a.kind: unknown stage kind `emitt`; known kinds: concat, emit, read-file, tag, upper"]);
    check(
        &format!("{HEAD}  a:\n    kind: emit\n"),
        &["3:3 stages.a: missing required parameter `value` of `emit` (what to write)"],
    );
    check(
        &format!("{HEAD}  a:\n    kind: upper\n"),
        &["3:3 stages.a: missing input `text` of `upper` (one text)"],
    );
}

#[test]
fn missing_references_are_rejected() {
    check(
        &format!("{HEAD}  b:\n    kind: upper\n    inputs: {{ text: nowhere }}\n"),
        &["5:21 stages.b.inputs.text: no stage `nowhere` in this experiment (an input names a stage, or `data.NAME` for a data source)"],
    );
    check(
        &format!("{HEAD}  b:\n    kind: read-file\n    inputs: {{ source: data.raw }}\n"),
        &["5:23 stages.b.inputs.source: no data source `raw` (declared: none)"],
    );
    check(
        "experiment: bad\ndata:\n  raw:\n    path: /definitely/not/here.csv\nstages:\n  b:\n    kind: read-file\n    inputs: { source: data.raw }\n",
        &["4:11 data.raw.path: cannot open `/definitely/not/here.csv`: No such file or directory (os error 2)"],
    );
    check(
        &format!("{HEAD}  b:\n    kind: concat\n    inputs:\n      parts: {{ gather: [seed] }}\n"),
        &["6:14 stages.b.inputs.parts: missing `from`: the stage or `data.NAME` this input reads"],
    );
}

#[test]
fn cycles_are_rejected_naming_every_stage_on_them() {
    check(
        &format!("{HEAD}  a:\n    kind: upper\n    inputs: {{ text: c }}\n  b:\n    kind: upper\n    inputs: {{ text: a }}\n  c:\n    kind: upper\n    inputs: {{ text: b }}\n"),
        &["5:21 stages.a.inputs.text: dependency cycle between stages: a -> b -> c"],
    );
    check(
        &format!("{HEAD}  a:\n    kind: upper\n    inputs: {{ text: a }}\n"),
        &["5:21 stages.a.inputs.text: dependency cycle between stages: a"],
    );
}

#[test]
fn bad_sweeps_are_rejected() {
    let emit =
        |rest: &str| format!("{HEAD}  a:\n    kind: emit\n    params: {{ value: v }}\n{rest}");
    check(
        &emit("    sweep:\n      speed: [1, 2]\n"),
        &["7:7 stages.a.sweep.speed: cannot sweep `speed`: `emit` has no such parameter (sweep `seed` or one of its parameters)"],
    );
    check(
        &emit("    sweep:\n      value: [x, y]\n"),
        &["7:7 stages.a.sweep.value: `value` is both set in `params` and swept; keep one"],
    );
    check(
        &emit("    sweep:\n      salt: 3\n"),
        &["7:13 stages.a.sweep.salt: expected a list of values to sweep, found the number 3"],
    );
    check(
        &emit("    sweep:\n      salt: [1, one]\n"),
        &["7:17 stages.a.sweep.salt.1: expected an integer, found the string \"one\""],
    );
    check(
        &emit("    sweep:\n      salt: [1, 1]\n"),
        &["7:17 stages.a.sweep.salt.1: `1` is swept twice"],
    );
    check(
        &emit("    seeds: 2\n    sweep:\n      seed: [0, 1]\n"),
        &["6:5 stages.a.seeds: `seeds` and `sweep.seed` both set the seeds; keep one"],
    );
    check(
        &emit("    seeds: 0\n"),
        &["6:12 stages.a.seeds: expected at least one seed"],
    );
}

#[test]
fn gathers_and_inherited_axes_are_checked() {
    let base = format!("{HEAD}  a:\n    kind: emit\n    params: {{ value: v }}\n    seeds: 2\n");
    check(
        &format!("{base}  b:\n    kind: concat\n    inputs:\n      parts: {{ from: a, gather: [salt] }}\n"),
        &["10:33 stages.b.inputs.parts.gather: stage `a` is not swept along `salt` (its axes: seed)"],
    );
    check(
        &format!("{base}  b:\n    kind: upper\n    inputs:\n      text: {{ from: a, gather: [seed] }}\n"),
        &["10:13 stages.b.inputs.text: input `text` of `upper` takes one upstream node; it cannot gather"],
    );
    check(
        &format!("{base}  b:\n    kind: upper\n    inputs: {{ text: a }}\n    sweep:\n      seed: [0, 1]\n"),
        &["11:7 stages.b.sweep.seed: `seed` is already swept upstream; this stage inherits it"],
    );
    check(
        &format!("{base}  b:\n    kind: upper\n    inputs:\n      text: {{ from: a, rename: {{ salt: s }} }}\n"),
        &["10:40 stages.b.inputs.text.rename.salt: stage `a` is not swept along `salt`"],
    );
    check(
        &format!("{base}  b:\n    kind: upper\n    inputs:\n      text: {{ from: a, rename: [seed] }}\n"),
        &["10:32 stages.b.inputs.text.rename: expected a mapping of upstream axes to new names, found a list"],
    );
}

#[test]
fn yaml_syntax_errors_and_duplicates_have_locations() {
    check(
        "experiment: bad\nstages:\n  a:\n    kind: emit\n   params: {}\n",
        &["5:4 (document): did not find expected key"],
    );
    check(
        &format!("{HEAD}  a:\n    kind: emit\n    params: {{ value: v }}\n  a:\n    kind: emit\n"),
        &["6:3 stages: duplicate key `a`"],
    );
    check(
        "- just\n- a list\n",
        &["1:1 (document): invalid type: sequence, expected struct RawExperiment"],
    );
}

#[test]
fn every_problem_is_reported_not_just_the_first() {
    let found = diagnostics(&format!("{HEAD}  a:\n    kind: emit\n    params: {{ value: 1, weight: -1 }}\n  b:\n    kind: upper\n    inputs: {{ text: zz }}\n"));
    assert_eq!(found.len(), 3, "{found:#?}");
}

#[test]
fn data_source_sweeps_become_an_axis_and_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["one.txt", "two.txt"] {
        std::fs::write(dir.path().join(name), name).unwrap();
    }
    let file = dir.path().join("exp.yaml");
    let yaml = "experiment: sweep\ndata:\n  one: { path: one.txt }\n  two: { path: two.txt }\nstages:\n  read:\n    kind: read-file\n    inputs: { source: [data.one, data.two] }\n  up:\n    kind: upper\n    inputs: { text: read }\n";
    let kinds = test_stages(&Recorder::default(), 1);
    let experiment = parse_experiment(&file, yaml, &kinds).unwrap();
    let dag = xslider_pipeline::Dag::expand(&experiment);
    let ids: Vec<&str> = dag.nodes.iter().map(|n| n.id.as_str()).collect();
    assert_eq!(
        ids,
        vec![
            "read[source=one]",
            "read[source=two]",
            "up[source=one]",
            "up[source=two]"
        ]
    );
    assert!(
        dag.nodes[0].params.0.is_empty(),
        "an input axis is not a parameter"
    );
    let errors: Vec<String> = parse_experiment(
        &file,
        &yaml.replace("[data.one, data.two]", "[data.one, data.one]"),
        &kinds,
    )
    .err()
    .unwrap()
    .diagnostics
    .iter()
    .map(|d| format!("{}:{} {}: {}", d.line, d.column, d.key, d.message))
    .collect();
    assert_eq!(
        errors,
        vec!["8:34 stages.read.inputs.source.1: `data.one` is listed twice"]
    );
    let errors = parse_experiment(
        &file,
        &yaml.replace("[data.one, data.two]", "[data.one, data.three]"),
        &kinds,
    )
    .err()
    .unwrap();
    assert_eq!(
        errors.diagnostics[0].message,
        "no data source `three` (declared: one, two)"
    );
}

/// Parses `yaml` with `--set` overrides; diagnostics as `line:column key: message (set)`.
fn diagnostics_with(
    yaml: &str,
    sets: &[&str],
) -> Result<xslider_pipeline::Experiment, Vec<String>> {
    let kinds = test_stages(&Recorder::default(), 1);
    let overrides: Vec<xslider_pipeline::Override> = sets
        .iter()
        .map(|s| xslider_pipeline::Override::parse(s).unwrap())
        .collect();
    xslider_pipeline::parse_experiment_with(Path::new("exp.yaml"), yaml, &kinds, &overrides)
        .map_err(|e| {
            e.diagnostics
                .iter()
                .map(|d| {
                    format!(
                        "{}:{} {}: {} ({})",
                        d.line,
                        d.column,
                        d.key,
                        d.message,
                        d.set.as_deref().unwrap_or("file")
                    )
                })
                .collect()
        })
}

const OVERRIDABLE: &str = "experiment: over\nstages:\n  a:\n    kind: emit\n    params: { value: v, weight: 2.0 }\n    seeds: 2\n";

#[test]
fn overrides_change_the_experiment_and_its_spec_hash() {
    let plain = diagnostics_with(OVERRIDABLE, &[]).unwrap();
    let set = diagnostics_with(
        OVERRIDABLE,
        &[
            "stages.a.params.weight=3.5",
            "stages.a.seeds=3",
            "stages.a.params.mode=fancy",
        ],
    )
    .unwrap();
    let a = &set.stages["a"];
    assert_eq!(a.params["weight"], xslider_pipeline::ParamValue::Float(3.5));
    assert_eq!(
        a.params["mode"],
        xslider_pipeline::ParamValue::Str("fancy".into())
    );
    assert_eq!(a.sweep[0].1.len(), 3, "three seeds");
    assert_eq!(
        set.overrides,
        [
            "stages.a.params.weight=3.5",
            "stages.a.seeds=3",
            "stages.a.params.mode=fancy"
        ]
    );
    assert!(plain.overrides.is_empty());
    assert_ne!(plain.spec_hash, set.spec_hash);
    let later_wins =
        diagnostics_with(OVERRIDABLE, &["stages.a.seeds=3", "stages.a.seeds=1"]).unwrap();
    assert_eq!(later_wins.stages["a"].sweep[0].1.len(), 1);
}

#[test]
fn bad_overrides_are_validated_like_the_file_and_named() {
    let cases: &[(&[&str], &[&str])] = &[
        (
            &["stages.a.params.weight=11"],
            &["0:0 stages.a.params.weight: 11 is out of range: expected a number in [0, 10] (stages.a.params.weight=11)"],
        ),
        (
            &["stages.a.params.wieght=1"],
            &["0:0 stages.a.params.wieght: unknown parameter of `emit`; it takes: value, salt, with_seed, fail, sleep_ms, series_steps, step_ms, weight, mode (stages.a.params.wieght=1)"],
        ),
        (
            &["stages.a.params.weight=1", "stages.a.seeds=many"],
            &["0:0 stages.a.seeds: invalid type: string \"many\", expected u32 (stages.a.seeds=many)"],
        ),
        (
            &["stages.b.seeds=1"],
            &["0:0 stages.b.seeds: the experiment has no stage `b` (it has: a) (stages.b.seeds=1)"],
        ),
        (
            &["stages.a.kind=nothing"],
            &["0:0 stages.a.kind: unknown stage kind `nothing`; known kinds: concat, emit, read-file, tag, upper (stages.a.kind=nothing)"],
        ),
    ];
    for (sets, expected) in cases {
        let found = diagnostics_with(OVERRIDABLE, sets)
            .err()
            .unwrap_or_default();
        assert_eq!(found, *expected, "for {sets:?}");
    }
}

#[test]
fn the_files_own_errors_keep_their_lines_beside_overrides() {
    let yaml = OVERRIDABLE.replace("weight: 2.0", "weight: 20.0");
    let found = diagnostics_with(&yaml, &["stages.a.seeds=3"])
        .err()
        .unwrap();
    assert_eq!(
        found,
        ["5:33 stages.a.params.weight: 20 is out of range: expected a number in [0, 10] (file)"]
    );
}

/// A directory of data folders for the swept-source cases: `d0`, `d1` and `x` (no number).
fn data_dir() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for name in ["d0", "d1", "dx", "e1"] {
        std::fs::create_dir(dir.path().join(name)).unwrap();
    }
    dir
}

fn with_source(dir: &Path, source: &str, stages: &str) -> String {
    format!(
        "experiment: bad\ndata:\n  logs:\n    path: {}/{source}\nstages:\n{stages}",
        dir.display()
    )
}

const READ: &str = "  read:\n    kind: read-file\n    inputs: { source: data.logs }\n";

#[test]
fn swept_data_sources_are_checked_value_by_value() {
    let dir = data_dir();
    let d = dir.path().display().to_string();
    check(
        &with_source(dir.path(), "d{domain}", READ),
        &["4:11 data.logs.path: the placeholder `{domain}` has no values: list them in `sweep: { domain: [...] }` or set `discover: true`"],
    );
    check(
        &with_source(dir.path(), "d{domain}\n    sweep: { domain: [0], imu: [1] }", READ),
        &["5:27 data.logs.sweep.imu: the path has no placeholder `{imu}`: put it in the path or remove the axis"],
    );
    check(
        &with_source(dir.path(), "d{domain}\n    sweep: { domain: [0, 1, 5] }", READ),
        &[&format!("4:11 data.logs.path: domain=5: cannot open `{d}/d5`: No such file or directory (os error 2)")],
    );
    check(
        &with_source(dir.path(), "run{n}\n    discover: true", READ),
        &[&format!(
            "4:11 data.logs.path: `discover` found nothing matching the pattern under `{d}`"
        )],
    );
    check(
        &with_source(dir.path(), "d{domain}\n    discover: true", READ),
        &["4:11 data.logs.path: `{domain}`: the axis mixes numbers (`0`) and strings (`x`); its values must all be numbers or all strings"],
    );
    check(
        &with_source(dir.path(), "d{domain}\n    sweep: { domain: [0, x] }", READ),
        &["5:22 data.logs.sweep.domain: the axis mixes numbers (`0`) and strings (`x`); its values must all be numbers or all strings"],
    );
    check(
        &with_source(dir.path(), "d{domain}\n    sweep: { domain: [0, 0] }", READ),
        &["5:26 data.logs.sweep.domain.1: `0` is listed twice"],
    );
    check(
        &with_source(dir.path(), "d{domain}\n    sweep: { domain: [] }", READ),
        &["5:22 data.logs.sweep.domain: expected at least one value"],
    );
    check(
        &with_source(dir.path(), "d{domain}\n    sweep: { domain: 0 }", READ),
        &["5:22 data.logs.sweep.domain: expected a list of values, found the number 0"],
    );
    check(
        &with_source(dir.path(), "d{domain}\n    sweep: { domain: [a/b] }", READ),
        &["5:23 data.logs.sweep.domain.0: expected a number or a string without `/`, found the string \"a/b\""],
    );
    check(
        &with_source(dir.path(), "d{seed}\n    sweep: { seed: [0] }", READ),
        &["4:11 data.logs.path: `{seed}` is the axis of the model seed; name the placeholder otherwise"],
    );
    check(
        &with_source(dir.path(), "d{domain}{imu}\n    discover: true", READ),
        &["4:11 data.logs.path: `d{domain}{imu}`: two placeholders side by side cannot be told apart; put text between them"],
    );
}

#[test]
fn swept_axes_meet_stage_sweeps_and_other_sources_consistently() {
    let dir = data_dir();
    let d = dir.path().display();
    // A stage sweeping the axis its data source already gives it.
    check(
        &with_source(
            dir.path(),
            "d{sleep_ms}\n    sweep: { sleep_ms: [0, 1] }",
            "  read:\n    kind: read-file\n    inputs: { source: data.logs }\n  joined:\n    kind: concat\n    inputs:\n      parts: { from: read, gather: [] }\n    sweep:\n      sleep_ms: [1]\n",
        ),
        &["15:7 stages.joined.sweep.sleep_ms: `sleep_ms` is an axis of data source `logs`, which this stage reads; it inherits it and cannot sweep it too"],
    );
    // Two sources joined on an axis whose values differ: the join would drop domain 0.
    let two = |b: &str| {
        format!(
            "experiment: bad\ndata:\n  a:\n    path: {d}/d{{domain}}\n    sweep: {{ domain: [0, 1] }}\n  b:\n    path: {d}/{b}\nstages:\n  segments:\n    kind: segmentation\n    inputs: {{ synced: data.a, labels: data.b }}\n"
        )
    };
    let kinds = xslider_stages::builtin_stages();
    let diagnostics = |yaml: &str| -> Vec<String> {
        match parse_experiment(Path::new("exp.yaml"), yaml, &kinds) {
            Ok(_) => Vec::new(),
            Err(e) => e
                .diagnostics
                .iter()
                .map(|d| format!("{}:{} {}: {}", d.line, d.column, d.key, d.message))
                .collect(),
        }
    };
    assert_eq!(
        diagnostics(&two("e{domain}\n    discover: true")),
        ["12:23 stages.segments.inputs.synced: input `synced` (data source `a`) and input `labels` are joined on the axis `domain`, but their values differ: [0, 1] against [1]; a join would drop the values one of them lacks"]
    );
    // The same values join; a fixed source joins anything.
    assert_eq!(
        diagnostics(&two("d{domain}\n    sweep: { domain: [1, 0] }")),
        Vec::<String>::new()
    );
    assert_eq!(diagnostics(&two("d1")), Vec::<String>::new());
    // A list of data sources takes fixed paths only.
    check(
        &format!("experiment: bad\ndata:\n  a:\n    path: {d}/d{{domain}}\n    sweep: {{ domain: [0] }}\n  b:\n    path: {d}/d1\nstages:\n  read:\n    kind: read-file\n    inputs: {{ source: [data.a, data.b] }}\n"),
        &["11:23 stages.read.inputs.source: a list of data sources takes fixed paths, but `data.a` is swept along domain; read it alone as `data.a`"],
    );
}

#[test]
fn per_axis_parameters_need_a_value_for_every_value_of_their_axis() {
    let dir = data_dir();
    let stages = |values: &str| {
        format!("  read:\n    kind: read-file\n    inputs: {{ source: data.logs }}\n  all:\n    kind: concat\n    inputs:\n      parts: {{ from: read, gather: [] }}\n    params:\n      sleep_ms: {values}\n")
    };
    let source = "d{domain}\n    sweep: { domain: [0, 1] }";
    check(
        &with_source(
            dir.path(),
            source,
            &stages("{ per: domain, values: { 0: 5, 1: 6 } }"),
        ),
        &[],
    );
    check(
        &with_source(dir.path(), source, &stages("{ per: domain, values: { 0: 5 } }")),
        &["15:40 stages.all.params.sleep_ms.values: no value for domain = [1]: every value of the axis needs one"],
    );
    check(
        &with_source(
            dir.path(),
            source,
            &stages("{ per: imu, values: { 0: 5 } }"),
        ),
        &["15:24 stages.all.params.sleep_ms.per: this stage has no axis `imu` (its axes: domain)"],
    );
    check(
        &with_source(dir.path(), source, &stages("{ per: domain, values: { 0: 5, 1: soon } }")),
        &["15:51 stages.all.params.sleep_ms.values.1: expected an integer, found the string \"soon\""],
    );
}
