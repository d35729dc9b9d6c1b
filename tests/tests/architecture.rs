//! Banned dependency edges (as buck2's `app_dep_graph_rules`): the layers in ARCHITECTURE.md
//! hold only while nothing reaches upwards.

use std::collections::BTreeMap;
use std::process::Command;

/// crate -> crates it must never depend on.
const BANNED: &[(&str, &[&str])] = &[
    (
        "xslider-store",
        &[
            "xslider-pipeline",
            "xslider-stages",
            "xslider-reports",
            "xslider",
        ],
    ),
    (
        "xslider-pipeline",
        &["xslider-stages", "xslider-reports", "xslider"],
    ),
    ("xslider-stages", &["xslider-reports", "xslider"]),
    (
        "xslider-models",
        &[
            "xslider-store",
            "xslider-pipeline",
            "xslider-stages",
            "xslider-reports",
            "xslider",
        ],
    ),
    // Reports read the experiment file's `report:` section, whose schema the pipeline's
    // config owns, but never stages.
    ("xslider-reports", &["xslider-stages", "xslider"]),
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
    for (krate, banned) in BANNED {
        let deps = edges
            .get(*krate)
            .unwrap_or_else(|| panic!("{krate} is a workspace member"));
        for b in *banned {
            assert!(
                !deps.contains(&b.to_string()),
                "{krate} must not depend on {b}"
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
