//! Banned dependency edges (as buck2's `app_dep_graph_rules`): the layers in ARCHITECTURE.md
//! hold only while nothing reaches upwards.

use std::collections::BTreeMap;
use std::process::Command;

/// Every workspace crate -> the workspace crates it may depend on: the layers of
/// ARCHITECTURE.md, lowest first. Any other edge is banned, and a new crate must say where it
/// sits.
const ALLOWED: &[(&str, &[&str])] = &[
    // Statistics are pure functions of numbers.
    ("xslider-stats", &[]),
    // The store knows nothing of stages, experiments or the DAG.
    ("xslider-store", &[]),
    // The recording format knows the format only.
    ("xslider-recording", &[]),
    // MQTT and the format; nothing of stages or the store.
    ("xslider-acquisition", &["xslider-recording"]),
    // The simulator writes sessions through the format; no engine, no store.
    ("xslider-sim", &["xslider-recording"]),
    // The engine knows no stage kind and no model.
    ("xslider-pipeline", &["xslider-store"]),
    // The models know no stage, no store, no table format.
    ("xslider-models", &[]),
    (
        "xslider-stages",
        &[
            "xslider-models",
            "xslider-pipeline",
            "xslider-recording",
            "xslider-sim",
            "xslider-stats",
            "xslider-store",
        ],
    ),
    // Reports read the registry and the experiment's `report:` section, never stages.
    (
        "xslider-reports",
        &["xslider-pipeline", "xslider-stats", "xslider-store"],
    ),
    ("xslider", EVERYTHING),
    ("xslider-tests", EVERYTHING),
];

const EVERYTHING: &[&str] = &[
    "xslider-acquisition",
    "xslider-models",
    "xslider-pipeline",
    "xslider-recording",
    "xslider-reports",
    "xslider-sim",
    "xslider-stages",
    "xslider-stats",
    "xslider-store",
];

#[test]
fn no_crate_depends_on_a_layer_above_it() {
    let output = Command::new(env!("CARGO"))
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo metadata runs");
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let metadata: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let mut edges: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for package in metadata["packages"].as_array().unwrap() {
        let deps = package["dependencies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| d["kind"].is_null())
            .map(|d| d["name"].as_str().unwrap().to_owned())
            .collect();
        edges.insert(package["name"].as_str().unwrap().to_owned(), deps);
    }
    for krate in edges.keys() {
        assert!(
            ALLOWED.iter().any(|(k, _)| k == krate),
            "{krate} is not placed in a layer of ARCHITECTURE.md (tests/tests/architecture.rs)"
        );
    }
    for (krate, allowed) in ALLOWED {
        let deps = edges
            .get(*krate)
            .unwrap_or_else(|| panic!("{krate} is a workspace member"));
        for dep in deps.iter().filter(|d| d.starts_with("xslider")) {
            assert!(
                allowed.contains(&dep.as_str()),
                "{krate} must not depend on {dep}"
            );
        }
    }
    // Only the binary picks a burn backend or talks to the terminal.
    for (krate, deps) in &edges {
        if krate != "xslider" {
            assert!(
                !deps.iter().any(|d| d == "indicatif" || d == "anyhow"),
                "{krate} must not print progress or use anyhow"
            );
        }
    }
}
