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
    let error = match xslider_reports::load_experiment(&file, &registry, &[]) {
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

/// A column of a Parquet artifact, as numbers (nulls left out).
fn artifact_column(dir: &Path, bytes: &[u8], column: &str) -> Vec<f64> {
    let path = dir.join("artifact.parquet");
    std::fs::write(&path, bytes).unwrap();
    let (_, batches) = xslider_store::table::read_parquet(&path).unwrap();
    let mut values = Vec::new();
    for batch in batches {
        let array = batch.column_by_name(column).unwrap();
        let floats = xslider_store::table::column_f64(array).unwrap();
        values.extend(floats.into_iter().flatten());
    }
    values
}

#[tokio::test]
async fn artifact_items_pool_sequences_read_quantile_tables_and_draw_tracks() {
    let h = Harness::new();
    let file = h.write("artifacts.yaml", xslider_tests::SIMULATED_REPORT_EXPERIMENT);
    let report = xslider_tests::run_and_report_builtin(&file, &h.store()).await;
    let artifacts = xslider_tests::artifacts_by_node(&h.store(), "artifacts").await;
    let scratch = h.path("scratch");
    std::fs::create_dir_all(&scratch).unwrap();

    // The pooled CDF: one line per initial velocity, holding every test sequence of the three
    // domains and both seeds, its percentiles those of the pooled sample (NumPy's linear).
    let distance = &report.cdfs[0];
    assert_eq!(distance.lines.len(), 2, "{:?}", distance.lines);
    for line in &distance.lines {
        let velocity = xslider_reports::coordinate_text(&line.coordinates["initial_velocity"]);
        let mut pooled: Vec<f64> = artifacts
            .iter()
            .filter(|(node, output, _)| {
                output == "errors"
                    && node.starts_with("evaluate[")
                    && node.contains(&format!("initial_velocity={velocity}"))
            })
            .flat_map(|(_, _, bytes)| artifact_column(&scratch, bytes, "final_distance_m"))
            .collect();
        assert!(pooled.len() >= 6, "{}", pooled.len());
        assert_eq!(line.samples, pooled.len());
        assert_eq!((line.nodes, line.nodes_expected), (6, 6));
        assert!(line.complete);
        pooled.sort_by(f64::total_cmp);
        let numpy_linear = |q: f64| {
            let position = q * (pooled.len() - 1) as f64;
            let (lo, hi) = (position.floor() as usize, position.ceil() as usize);
            pooled[lo] + (pooled[hi] - pooled[lo]) * (position - lo as f64)
        };
        assert!((line.percentiles[0] - numpy_linear(0.5)).abs() < 1e-12);
        assert!((line.percentiles[1] - numpy_linear(0.9)).abs() < 1e-12);
        assert_eq!(line.paper, [None, Some(2.0)]);
        // Every value drawn, on a non-decreasing staircase that ends at probability 1.
        assert_eq!(line.points.len(), pooled.len());
        assert!(line
            .points
            .windows(2)
            .all(|w| w[0].0 <= w[1].0 && w[0].1 < w[1].1));
        assert_eq!(line.points.last().unwrap().1, 1.0);
    }

    // A quantile table split by domain: one line per domain, read at the table's own
    // probabilities (the median is the row at probability 0.5).
    let accel = &report.cdfs[1];
    assert_eq!(accel.lines.len(), 3);
    let shift_cdf = &artifacts
        .iter()
        .find(|(node, output, _)| node == "shift" && output == "cdf")
        .unwrap()
        .2;
    let probability = artifact_column(&scratch, shift_cdf, "probability");
    let value = artifact_column(&scratch, shift_cdf, "value_ms2");
    let domain = artifact_column(&scratch, shift_cdf, "domain");
    for line in &accel.lines {
        let d = line.split.as_ref().unwrap().as_f64().unwrap();
        // acc_norm is the first quantity the table holds: its rows come first.
        let median = (0..probability.len())
            .find(|&k| domain[k] == d && (probability[k] - 0.5).abs() < 1e-12)
            .map(|k| value[k])
            .unwrap();
        assert!((line.percentiles[1] - median).abs() < 1e-12, "domain {d}");
        assert!(
            line.percentiles[0] < line.percentiles[1] && line.percentiles[1] < line.percentiles[2]
        );
        assert!((9.0..10.5).contains(&line.percentiles[1]), "|f| is about g");
    }

    // The metric-pattern matrix: 3 x 3 over the domains, the upper triangle as recorded, the
    // lower mirrored, the diagonal empty.
    let matrix = &report.matrices[0];
    let domains: Vec<serde_json::Value> = [0, 3, 7].map(serde_json::Value::from).to_vec();
    assert_eq!(
        (&matrix.row_values, &matrix.column_values),
        (&domains, &domains)
    );
    let cells = &matrix.panels[0].cells;
    let shift_table = &report.tables[0];
    let recorded = shift_table.rows[0].cells[0]
        .as_ref()
        .unwrap()
        .statistics
        .mean;
    assert_eq!(cells[0][1].as_ref().unwrap().statistics.mean, recorded);
    assert_eq!(cells[1][0].as_ref().unwrap().statistics.mean, recorded);
    for (i, row) in cells.iter().enumerate().take(3) {
        assert!(row[i].is_none());
    }
    assert_eq!(cells.iter().flatten().filter(|c| c.is_some()).count(), 6);

    // Run times: one bar per seed group of the fusion baseline, both seeds in each.
    let bars = &report.bars[0];
    assert_eq!(bars.bars.len(), 6);
    assert!(bars
        .bars
        .iter()
        .all(|b| b.cell.statistics.n == 2 && b.cell.statistics.mean > 0.0));

    // Tracks: the first two test sequences of domain 3, from their start; the distance
    // between the ends is the sequence's final distance error.
    let tracks = &report.trajectories[0];
    assert_eq!(tracks.panels.len(), 2, "{:?}", tracks.missing);
    assert!(tracks.missing.is_empty());
    let errors = &artifacts
        .iter()
        .find(|(node, output, _)| {
            node == "evaluate[domain=3,initial_velocity=zero,seed=0]" && output == "errors"
        })
        .unwrap()
        .2;
    let sequences = artifact_column(&scratch, errors, "sequence");
    let finals = artifact_column(&scratch, errors, "final_distance_m");
    for panel in &tracks.panels {
        assert_eq!(panel.truth[0], (0.0, 0.0));
        assert_eq!(panel.lines.len(), 1, "seed 0 only");
        let line = &panel.lines[0];
        assert_eq!(line.source.seed, 0);
        assert_eq!(line.points.len(), panel.truth.len());
        let (t, p) = (panel.truth.last().unwrap(), line.points.last().unwrap());
        let k = sequences
            .iter()
            .position(|&s| s == panel.sequence as f64)
            .unwrap();
        assert!(((p.0 - t.0).hypot(p.1 - t.1) - finals[k]).abs() < 1e-9);
        assert!(panel.title.contains("domain=3"), "{}", panel.title);
    }

    // Every format carries them.
    let out = h.path("out");
    let written = xslider_reports::write_report(&report, &out, "").unwrap();
    for name in [
        "figures/distance.svg",
        "figures/raw-accel.svg",
        "figures/run-time.svg",
        "figures/tracks.svg",
        "tables/distance-percentiles.csv",
        "tables/tracks.csv",
    ] {
        assert!(written.contains(&out.join(name)), "{name}: {written:?}");
    }
    let svg = std::fs::read_to_string(out.join("figures/distance.svg")).unwrap();
    assert_eq!(svg.matches("class=\"cdf\"").count(), 2);
    let markdown = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        markdown.contains("final_distance_m.p90 | paper p90"),
        "{markdown}"
    );
    let text = xslider_reports::terminal(&report);
    assert!(text.contains("evaluate initial_velocity=zero"), "{text}");
}

#[test]
fn artifact_items_are_checked_against_the_stages_outputs_and_axes() {
    let h = Harness::new();
    let bad = xslider_tests::SIMULATED_REPORT_EXPERIMENT
        .replace("output: errors", "output: erors")
        .replace(
            "\"w1.acc_norm.{domain_a}_{domain_b}\"",
            "\"w1.acc_norm.{domain_a}_{b}\"",
        )
        .replace("pool: [domain]", "pool: [domian]")
        .replace("first: 2", "first: 2\n      sequences: [1]")
        .replace("select: { domain: 3,", "select: { domain: 3, head: polar,");
    let file = h.write("bad.yaml", &bad);
    let error =
        match xslider_reports::load_experiment(&file, &xslider_stages::builtin_stages(), &[]) {
            Ok(_) => panic!("the report section is wrong"),
            Err(e) => e,
        };
    let found: Vec<(&str, &str)> = error
        .diagnostics
        .iter()
        .map(|d| (d.key.as_str(), d.message.as_str()))
        .collect();
    let expect = [
        ("report.matrices.0.metric", "names its rows and columns once each, as `{domain_a}` and `{domain_b}`; found `{domain_a}`, `{b}`"),
        ("report.cdfs.0.output", "stage `evaluate` has no output `erors` (its outputs: errors, cdf, tracks)"),
        ("report.cdfs.0.stages.0", "stage `evaluate` is not swept along `domian`"),
        ("report.trajectories.0.first", "`first` and `sequences` each choose the sequences; give one"),
        ("report.trajectories.0.select.head", "none of the stages evaluate is swept along `head`"),
    ];
    for (key, message) in expect {
        assert!(
            found.iter().any(|(k, m)| *k == key && m.contains(message)),
            "{key}: {message}\n{found:#?}"
        );
    }
    assert_eq!(found.len(), expect.len(), "{found:#?}");
}

const SEEN_UNSEEN: &str = r#"experiment: seen
stages:
  grid:
    kind: emit
    params: { value: abc }
    sweep:
      salt: [1, 2]
      weight: [0, 1, 2]
report:
  matrices:
    - name: lengths
      stages: [grid]
      metric: length
      rows: salt
      columns: weight
      seen_unseen: true
    - name: seeds
      stages: [grid]
      metric: seed
      rows: salt
      columns: weight
  correlations:
    - name: rank
      caption: Whether one matrix follows the other.
      matrices: [lengths, seeds]
"#;

#[tokio::test]
async fn matrices_split_into_seen_and_unseen_cells_and_correlate_off_their_diagonal() {
    let h = Harness::new();
    let file = h.write("seen.yaml", SEEN_UNSEEN);
    assert_eq!(h.run(&file).await.exit_code(), 0);
    let report = h.report(&file).await;
    // Row k: the columns below k are seen.
    let split = &report.matrices[0].seen_unseen;
    let counts: Vec<(usize, usize)> = split
        .iter()
        .map(|r| (r.seen_cells, r.unseen_cells))
        .collect();
    assert_eq!(counts, [(1, 2), (2, 1)]);
    assert!(split
        .iter()
        .all(|r| r.seen == Some(3.0) && r.unseen == Some(3.0)));
    assert!(report.matrices[1].seen_unseen.is_empty());
    // Off the diagonal (salt != weight): four common cells; constant metrics have no ranks.
    let pair = &report.correlations[0].pairs[0];
    assert_eq!(
        (pair.a.as_str(), pair.b.as_str()),
        ("lengths/grid", "seeds/grid")
    );
    assert_eq!((pair.cells, pair.rho), (4, None));
    let dir = h.path("out");
    xslider_reports::write_report(&report, &dir, "today").unwrap();
    let markdown = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(
        markdown.contains("| grid | 2 | 3.000 (2) | 3.000 (1) |"),
        "{markdown}"
    );
    assert!(
        markdown.contains("| lengths/grid | seeds/grid | — | 4 | — |"),
        "{markdown}"
    );
    let html = std::fs::read_to_string(dir.join("index.html")).unwrap();
    assert!(html.contains("Whether one matrix follows the other."));
    assert!(dir.join("tables/lengths-seen-unseen.csv").is_file());
    assert!(dir.join("tables/rank.csv").is_file());

    let bad = SEEN_UNSEEN.replace("matrices: [lengths, seeds]", "matrices: [lengths, nowhere]");
    let file = h.write("bad.yaml", &bad);
    let registry = xslider_tests::test_stages(&h.recorder, 1);
    let error = match xslider_reports::load_experiment(&file, &registry, &[]) {
        Ok(_) => panic!("no matrix `nowhere`"),
        Err(e) => e,
    };
    assert_eq!(error.diagnostics.len(), 1);
    assert_eq!(error.diagnostics[0].key, "report.correlations.0.matrices.1");
    assert!(error.diagnostics[0]
        .message
        .contains("no matrix `nowhere` in this report (its matrices: lengths, seeds)"));
}
