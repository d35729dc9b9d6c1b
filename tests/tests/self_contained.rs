//! A clone of the repository is all a user has: the shipped experiments read only data inside
//! it, and no file of the project points at material beside the clone.

use std::path::{Path, PathBuf};

fn repository_root() -> PathBuf {
    std::fs::canonicalize(Path::new(env!("CARGO_MANIFEST_DIR")).join(".."))
        .expect("the repository root exists")
}

/// Every file of the project, outside the build output and git's own folder.
fn project_files(dir: &Path, files: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if path.is_dir() {
            if name != "target" && name != ".git" && name != ".xslider" {
                project_files(&path, files);
            }
        } else {
            files.push(path);
        }
    }
}

#[test]
fn every_shipped_experiment_reads_data_inside_the_repository() {
    let root = repository_root();
    let kinds = xslider_stages::builtin_stages();
    let mut checked = 0;
    for entry in std::fs::read_dir(root.join("experiments")).unwrap() {
        let file = entry.unwrap().path();
        if file.extension().and_then(|e| e.to_str()) != Some("yaml") {
            continue;
        }
        let experiment = xslider_pipeline::config::load_experiment(&file, &kinds)
            .unwrap_or_else(|e| panic!("{} does not load on its own:\n{e}", file.display()));
        for source in experiment.data.values() {
            for instance in &source.instances {
                assert!(
                    instance.path.starts_with(&root),
                    "{}: data source `{}` reads {}, outside the repository",
                    file.display(),
                    source.name,
                    instance.path.display()
                );
            }
        }
        checked += 1;
    }
    assert!(
        checked >= 5,
        "the shipped experiments were found ({checked})"
    );
}

#[test]
fn no_project_file_points_beside_the_clone() {
    let root = repository_root();
    let mut files = Vec::new();
    project_files(&root, &mut files);
    // Spelled in two parts so that this file does not match itself.
    let beside = ["../", "shared"].concat();
    let folders = ["data/", "bench/", "reference/", "paper/", "hooks/", "STYLE"]
        .map(|f| ["shared/", f].concat());
    let mut offenders = Vec::new();
    for file in &files {
        let Ok(text) = std::fs::read_to_string(file) else {
            continue;
        };
        for (n, line) in text.lines().enumerate() {
            if line.contains(&beside) || folders.iter().any(|f| line.contains(f.as_str())) {
                offenders.push(format!(
                    "{}:{}: {}",
                    file.strip_prefix(&root).unwrap().display(),
                    n + 1,
                    line.trim()
                ));
            }
        }
    }
    assert!(
        offenders.is_empty(),
        "files that point outside the clone:\n{}",
        offenders.join("\n")
    );
}
