//! Reports from the registry: statistics over seeds, incomplete groups marked in every format,
//! provenance, byte-identical renderings, and the `report:` section validated with the file.

use std::path::Path;

use xslider_tests::Harness;

const EXPERIMENT: &str = r#"experiment: rep
stages:
  grid:
    kind: emit
    params: { series_steps: 3 }
    seeds: 3
    sweep:
      value: [a, bb]
      mode: [plain, fancy]
report:
  title: A report
  tables:
    - name: by-value
      label: tab:values
      caption: Seeds per value & mode.
      stages: [grid]
      metrics: [seed, length]
      paper: { length: 2.0 }
  matrices:
    - name: lengths
      stages: [grid]
      metric: length
      rows: value
      columns: mode
  curves:
    - name: progress
      stage: grid
      series: [progress]
"#;

fn read_dir_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files = Vec::new();
    for sub in ["", "tables", "figures"] {
        let mut entries: Vec<_> = std::fs::read_dir(dir.join(sub))
            .unwrap()
            .flatten()
            .filter(|e| e.path().is_file())
            .collect();
        entries.sort_by_key(|e| e.path());
        for e in entries {
            files.push((
                format!("{sub}/{}", e.file_name().to_string_lossy()),
                std::fs::read(e.path()).unwrap(),
            ));
        }
    }
    files
}

#[tokio::test]
async fn a_report_holds_seed_statistics_provenance_and_every_format() {
    let h = Harness::new();
    let file = h.write("rep.yaml", EXPERIMENT);
    assert_eq!(h.run(&file).await.exit_code(), 0);
    let report = h.report(&file).await;

    // One row per seed group; the seeds 0, 1, 2: mean 1, std 1, Student's t with 2 df.
    let table = &report.tables[0];
    assert_eq!(table.rows.len(), 4);
    assert_eq!(table.axes, ["mode", "value"]);
    let seed = table.rows[0].cells[0].as_ref().unwrap();
    assert_eq!(seed.statistics.mean, 1.0);
    assert_eq!(seed.statistics.std, Some(1.0));
    assert!((seed.statistics.ci95.unwrap() - 4.303 / 3f64.sqrt()).abs() < 1e-9);
    assert!(seed.statistics.complete);
    assert_eq!(seed.sources.len(), 3);
    assert!(seed.sources.iter().all(|s| s.key.len() == 64));
    // A 2 x 2 matrix of the output's length ("a" or "bb", whatever the mode).
    let matrix = &report.matrices[0];
    assert_eq!(
        matrix.row_values,
        [serde_json::json!("a"), serde_json::json!("bb")]
    );
    assert_eq!((matrix.min, matrix.max), (1.0, 2.0));
    assert_eq!(matrix.panels[0].cells.iter().flatten().flatten().count(), 4);
    // Per-step series averaged over the three seeds of each group.
    let curve = &report.curves[0];
    assert_eq!(curve.lines.len(), 4);
    assert_eq!(
        curve.lines[0].points,
        vec![(0, 0.0, 3), (1, 0.5, 3), (2, 1.0, 3)]
    );

    let a = h.path("a");
    let written = xslider_reports::write_report(&report, &a, "Generated today.").unwrap();
    assert_eq!(written.len(), 4 + 3 + 2);
    let html = std::fs::read_to_string(a.join("index.html")).unwrap();
    // Self-contained: nothing to fetch, figures inline, provenance on hover and in the footer.
    assert!(!html.contains("src=") && !html.contains("href=") && !html.contains("<script"));
    assert_eq!(html.matches("<svg").count(), 2);
    assert!(html.contains(&format!(
        "title=\"grid[mode=fancy,seed=0,value=a] (seed 0) key {}",
        seed_key(&report)
    )));
    assert!(html.contains("Generated today."));
    assert!(html.contains("The paper: length 2.000."));
    let markdown = std::fs::read_to_string(a.join("report.md")).unwrap();
    assert!(
        markdown.contains("| grid | fancy | a | 1.000 ± 2.484 (3/3) | 1.000 ± 0 (3/3) |"),
        "{markdown}"
    );
    let csv = std::fs::read_to_string(a.join("tables/by-value.csv")).unwrap();
    assert!(csv.starts_with("stage,mode,value,seed.mean,seed.std,seed.ci95,seed.n,seed.n_seeds,seed.complete,length.mean"));
    let latex = std::fs::read_to_string(a.join("report.tex")).unwrap();
    assert!(latex.contains("\\toprule") && latex.contains("\\label{tab:values}"));
    assert!(latex.contains("Seeds per value \\& mode."));
    assert!(latex.contains("1.000 $\\pm$ 2.484 (3/3)"));
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.join("report.json")).unwrap()).unwrap();
    assert_eq!(json["tables"][0]["rows"][0]["cells"][0]["n"], 3);

    // The same store gives the same bytes; only the date line may differ.
    let b = h.path("b");
    xslider_reports::write_report(&h.report(&file).await, &b, "Generated today.").unwrap();
    assert_eq!(read_dir_files(&a), read_dir_files(&b));
}

fn seed_key(report: &xslider_reports::Report) -> String {
    report.tables[0].rows[0].cells[0].as_ref().unwrap().sources[0]
        .key
        .clone()
}

#[tokio::test]
async fn an_incomplete_seed_group_is_marked_in_every_format() {
    let h = Harness::new();
    let file = h.write("rep.yaml", EXPERIMENT);
    let options = xslider_pipeline::RunOptions {
        targets: vec![
            "grid[mode=plain,seed=0,value=a]".into(),
            "grid[mode=plain,seed=1,value=a]".into(),
        ],
        ..Default::default()
    };
    assert_eq!(h.run_with(&file, options).await.exit_code(), 0);
    let report = h.report(&file).await;
    let table = &report.tables[0];
    assert_eq!(table.rows.len(), 1, "only the group that ran has values");
    let cell = table.rows[0].cells[0].as_ref().unwrap();
    assert_eq!((cell.statistics.n, cell.statistics.n_seeds), (2, 3));
    assert!(!cell.statistics.complete);
    let dir = h.path("out");
    xslider_reports::write_report(&report, &dir, "").unwrap();
    for (file, marker) in [
        ("report.md", "(2/3, INCOMPLETE)"),
        ("report.tex", "(2/3, INCOMPLETE)"),
        ("index.html", "class=\"num incomplete\""),
        ("tables/by-value.csv", ",2,3,false,"),
        ("report.json", "\"complete\": false"),
    ] {
        let text = std::fs::read_to_string(dir.join(file)).unwrap();
        assert!(text.contains(marker), "{file}: {text}");
    }
    assert!(xslider_reports::terminal(&report).contains("(2/3, INCOMPLETE)"));
    // The other ten nodes never started: the table says so.
    assert_eq!(table.not_done.len(), 10);
    let markdown = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(markdown.contains("10 node(s) not done yet"), "{markdown}");
}

#[tokio::test]
async fn a_failed_node_is_named_with_its_error() {
    let h = Harness::new();
    let file = h.write(
        "broken.yaml",
        "experiment: broken\nstages:\n  ok:\n    kind: emit\n    params: { value: a }\n  bad:\n    kind: emit\n    params: { value: b, fail: true }\nreport:\n  tables:\n    - { name: all, stages: [ok, bad] }\n",
    );
    let options = xslider_pipeline::RunOptions {
        on_failure: xslider_pipeline::OnFailure::KeepGoing,
        ..Default::default()
    };
    assert_eq!(h.run_with(&file, options).await.exit_code(), 1);
    let report = h.report(&file).await;
    let table = &report.tables[0];
    assert_eq!(table.rows.len(), 1, "the node that is done");
    assert_eq!(table.not_done.len(), 1);
    assert_eq!(table.not_done[0].state.as_deref(), Some("failed"));
    let text = xslider_reports::terminal(&report);
    assert!(text.contains("FAILED bad: "), "{text}");
    assert!(text.contains("asked to fail (value b)"), "{text}");
    assert!(xslider_reports::markdown(&report).contains("FAILED bad: "));
}

#[test]
fn a_bad_report_section_is_rejected_with_line_and_key() {
    let h = Harness::new();
    let bad = EXPERIMENT
        .replace(
            "stages: [grid]\n      metrics",
            "stages: [grid, nowhere]\n      metrics",
        )
        .replace("rows: value", "rows: colour")
        .replace("name: progress", "name: lengths");
    let file = h.write("bad.yaml", &bad);
    let registry = xslider_tests::test_stages(&h.recorder, 1);
    let error = match xslider_pipeline::load_experiment(&file, &registry) {
        Ok(_) => panic!("the report section is wrong"),
        Err(e) => e,
    };
    let found: Vec<(usize, &str, &str)> = error
        .diagnostics
        .iter()
        .map(|d| (d.line, d.key.as_str(), d.message.as_str()))
        .collect();
    assert_eq!(found.len(), 3, "{found:#?}");
    assert_eq!((found[0].0, found[0].1), (16, "report.tables.0.stages.1"));
    assert!(found[0]
        .2
        .starts_with("no stage `nowhere`; the experiment has: grid"));
    assert_eq!(found[1].1, "report.matrices.0.stages.0");
    assert!(found[1]
        .2
        .contains("is not swept along `colour` (its axes: mode, seed, value)"));
    assert_eq!(found[2].1, "report.curves.0.name");
    assert!(found[2].2.contains("`lengths` names two report items"));
}
