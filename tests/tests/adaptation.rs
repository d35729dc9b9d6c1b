//! `adapt-tracker` end to end on simulated domains: which domains are labelled, what the
//! adapted training reads of the others, and its errors.

use xslider_tests::Harness;

/// `experiment: NAME` and the data stages every test here starts from: simulated sessions of
/// `duration_s` in `domains`, synced, labelled and cut into 10 s sequences (`block_sequences` a
/// block of the split), for the test's own stages to follow.
fn with_data(name: &str, duration_s: u32, domains: &str, block_sequences: u32) -> String {
    format!(
        "experiment: {name}
stages:
  simulate:
    kind: simulate
    params: {{ duration_s: {duration_s} }}
    sweep: {{ domain: {domains} }}
  ingest:
    kind: ingest
    inputs: {{ recording: simulate }}
  sync:
    kind: sync
    inputs: {{ streams: ingest }}
  labels:
    kind: label-translation
    inputs: {{ synced: sync }}
  segments:
    kind: segmentation
    inputs: {{ synced: sync, labels: labels }}
    params: {{ sequence_s: 10, block_sequences: {block_sequences} }}
"
    )
}

fn experiment(sources: &str, methods: &str) -> String {
    let data = with_data("adapt", 120, "[0, 3, 7]", 1);
    format!(
        r#"{data}  adapted:
    kind: adapt-tracker
    inputs:
      segments: {{ from: segments, gather: [domain] }}
    params:
      sources: {sources}
      conv_channels: 8
      lstm_hidden: 16
      latent: 8
      regressor_hidden: 8
      epochs: 2
      batch_size: 4
      ot_points: 64
    sweep: {{ method: {methods} }}
  predict:
    kind: predict
    inputs: {{ model: adapted, segments: segments }}
  evaluate:
    kind: evaluate
    inputs: {{ predictions: predict, segments: segments }}
report:
  matrices:
    - name: adaptation
      stages: [evaluate]
      metric: final_distance_m.p90
      rows: method
      columns: domain
"#
    )
}

#[tokio::test]
async fn sources_train_labelled_the_other_domains_adapt_and_every_domain_is_evaluated() {
    let h = Harness::new();
    let file = h.write(
        "adapt.yaml",
        &experiment("[0]", "[augment, ot, cida, pcida]"),
    );
    let report = xslider_tests::run_and_report_builtin(&file, &h.store()).await;
    let engine = xslider_tests::builtin_engine(&h.store()).await;
    let metric = |node: &str, name: &str| {
        let registry = &engine.registry;
        let node = node.to_owned();
        let name = name.to_owned();
        async move {
            let (_, metrics) = xslider_tests::done_node(registry, "adapt", &node).await;
            metrics
                .iter()
                .find(|(n, _)| *n == name)
                .unwrap_or_else(|| panic!("{node} has no metric {name}: {metrics:?}"))
                .1
        }
    };
    // The labelled training sequences are domain 0's alone (less its validation share).
    let source_train = metric("segments[domain=0]", "train_sequences").await;
    for method in ["augment", "ot", "cida", "pcida"] {
        let node = format!("adapted[method={method}]");
        assert_eq!(metric(&node, "source_domains").await, 1.0);
        assert_eq!(metric(&node, "target_domains").await, 2.0);
        let (train, validation) = (
            metric(&node, "train_sequences").await,
            metric(&node, "validation_sequences").await,
        );
        assert_eq!(train + validation, source_train, "{method}");
        // What the training cost: per epoch, and to the epoch whose model is kept.
        let (per_epoch, to_best) = (
            metric(&node, "epoch_time_s").await,
            metric(&node, "time_to_best_epoch_s").await,
        );
        let best = metric(&node, "best_epoch").await;
        assert!(per_epoch > 0.0 && to_best > 0.0, "{method}");
        assert!(to_best <= per_epoch * (best + 1.0) * 1.5 + 1e-3, "{method}");
    }
    // The adapting methods read the targets' sequences, both unlabelled domains'.
    let targets = metric("segments[domain=3]", "train_sequences").await
        + metric("segments[domain=7]", "train_sequences").await;
    for method in ["ot", "cida", "pcida"] {
        let node = format!("adapted[method={method}]");
        assert_eq!(metric(&node, "target_sequences").await, targets);
        assert_eq!(metric(&node, "adapted").await, 1.0);
    }
    assert_eq!(metric("adapted[method=augment]", "adapted").await, 0.0);
    // CIDA's encoder takes the domain index: 0, 3 and 7 map onto [0, 1], one more channel.
    for (method, indexed) in [
        ("augment", false),
        ("ot", false),
        ("cida", true),
        ("pcida", true),
    ] {
        let (outputs, _) = xslider_tests::done_node(
            &engine.registry,
            "adapt",
            &format!("adapted[method={method}]"),
        )
        .await;
        let model = outputs.iter().find(|o| o.name == "model").unwrap();
        let (card, _, _) = xslider_stages::learn::load_model(
            &engine.store.object_path(&model.hash),
            &xslider_models::Device::flex(),
        )
        .unwrap();
        let xslider_stages::learn::Architecture::Tracker(config) = &card.architecture else {
            panic!("a tracker")
        };
        let sensors = card.normalisation.channels.len();
        if indexed {
            let index = card.domain_index.expect("an index");
            assert_eq!((index.first, index.last), (0.0, 7.0));
            assert!((index.of(3.0) - 3.0 / 7.0).abs() < 1e-7);
            assert_eq!(config.channels, sensors + 1, "{method}");
            assert!(config.domain_index);
        } else {
            assert!(card.domain_index.is_none(), "{method}");
            assert_eq!(config.channels, sensors, "{method}");
        }
    }
    // Every model is evaluated on all three domains (CIDA's with each domain's index): 4 x 3.
    let matrix = &report.matrices[0];
    assert_eq!(
        matrix.panels[0].cells.iter().flatten().flatten().count(),
        12
    );
    engine.registry.close().await;
}

#[tokio::test]
async fn the_k_lowest_domains_are_labelled_and_a_choice_made_twice_is_refused() {
    let h = Harness::new();
    let text = experiment("[]", "[augment]").replace("      sources: []\n", "      labelled: 2\n");
    assert!(text.contains("labelled: 2"));
    let file = h.write("adapt.yaml", &text);
    xslider_tests::run_and_report_builtin(&file, &h.store()).await;
    let engine = xslider_tests::builtin_engine(&h.store()).await;
    let (_, metrics) =
        xslider_tests::done_node(&engine.registry, "adapt", "adapted[method=augment]").await;
    let get = |name: &str| metrics.iter().find(|(n, _)| n == name).unwrap().1;
    assert_eq!((get("source_domains"), get("target_domains")), (2.0, 1.0));
    engine.registry.close().await;

    let h = Harness::new();
    let both = experiment("[0]", "[augment]").replace(
        "      sources: [0]\n",
        "      sources: [0]\n      labelled: 1\n",
    );
    let file = h.write("adapt.yaml", &both);
    let (engine, _, summary) =
        xslider_tests::run_builtin(&file, &h.store(), &Default::default()).await;
    assert_eq!(summary.exit_code(), 1);
    assert!(
        format!("{:?}", summary.failed).contains("give one"),
        "{:?}",
        summary.failed
    );
    engine.registry.close().await;
}

#[tokio::test]
async fn sources_that_are_not_among_the_gathered_domains_are_refused() {
    let h = Harness::new();
    let file = h.write("adapt.yaml", &experiment("[5]", "[ot]"));
    let (engine, _, summary) =
        xslider_tests::run_builtin(&file, &h.store(), &Default::default()).await;
    assert_eq!(summary.exit_code(), 1);
    let failed = format!("{:?}", summary.failed);
    assert!(
        failed.contains("none of the gathered domains is a source [5]"),
        "{failed}"
    );
    engine.registry.close().await;
}

#[tokio::test]
async fn latent_shift_compares_each_domain_with_the_others_under_its_own_model() {
    let h = Harness::new();
    let text = with_data("latent", 120, "[0, 3, 7]", 1)
        + r#"  tracker:
    kind: train-tracker
    inputs: { segments: segments }
    params: { conv_channels: 8, lstm_hidden: 16, latent: 8, regressor_hidden: 8, epochs: 2, batch_size: 4 }
  shift:
    kind: latent-shift
    inputs:
      models: { from: tracker, gather: [domain] }
      segments: { from: segments, gather: [domain] }
    params: { points: 200 }
report:
  matrices:
    - name: latent
      stages: [shift]
      metric: "latent_w.{model}_{data}"
      rows: model
      columns: data
"#;
    let file = h.write("latent.yaml", &text);
    let report = xslider_tests::run_and_report_builtin(&file, &h.store()).await;
    let matrix = &report.matrices[0];
    let domains: Vec<serde_json::Value> = [0, 3, 7].map(serde_json::Value::from).to_vec();
    assert_eq!(matrix.row_values, domains);
    let cells = &matrix.panels[0].cells;
    for (i, row) in cells.iter().enumerate() {
        for (j, cell) in row.iter().enumerate() {
            if i == j {
                assert!(cell.is_none(), "no cell compares a domain with itself");
            } else {
                let value = cell.as_ref().expect("every other pair").statistics.mean;
                assert!(value.is_finite() && value > -1e-6, "({i}, {j}): {value}");
            }
        }
    }
}

#[tokio::test]
async fn imu1_test_sequences_overlap_no_imu2_training_sequence_and_an_overlap_is_caught() {
    let h = Harness::new();
    let text = with_data("overlap", 240, "[0, 5]", 2)
        + r#"  segments-imu1:
    kind: segmentation
    inputs: { synced: sync, labels: labels }
    params: { sequence_s: 10, block_sequences: 2, imu: imu1 }
  leakage:
    kind: split-overlap
    inputs: { test: segments-imu1, train: segments }
    params: { fail: false }
  # A split cut with other blocks: its test sequences fall on the first one's training time.
  segments-other:
    kind: segmentation
    inputs: { synced: sync, labels: labels }
    params: { sequence_s: 10, block_sequences: 3 }
  leakage-other:
    kind: split-overlap
    inputs: { test: segments-other, train: segments }
    params: { fail: false }
report:
  tables:
    - name: leakage
      stages: [leakage]
      metrics: [test_sequences, train_sequences, overlapping, overlap_s]
    - name: other
      stages: [leakage-other]
      metrics: [overlapping, overlap_s]
"#;
    let file = h.write("overlap.yaml", &text);
    let report = xslider_tests::run_and_report_builtin(&file, &h.store()).await;
    let table = &report.tables[0];
    assert_eq!(table.rows.len(), 2);
    for row in &table.rows {
        let value = |k: usize| row.cells[k].as_ref().unwrap().statistics.mean;
        assert!(value(0) > 0.0 && value(1) > 0.0);
        assert_eq!(
            value(2),
            0.0,
            "IMU1's test sequences overlap IMU2's training ones"
        );
    }
    let other = &report.tables[1];
    let caught: f64 = other
        .rows
        .iter()
        .map(|row| row.cells[0].as_ref().unwrap().statistics.mean)
        .sum();
    assert!(
        caught > 0.0,
        "other blocks put test sequences on training time"
    );
}
