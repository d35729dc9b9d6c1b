//! The paper's domain experiments on recorded sessions: a campaign written as one folder per
//! domain (as `xslider simulate --out` writes it, or a rig records it) goes through the same
//! stages as the simulate-driven route, to the same bytes, and adapts end to end.

use std::collections::BTreeMap;
use std::path::Path;

use xslider_tests::{artifacts_by_node, Harness};

const DOMAINS: [u32; 3] = [0, 3, 7];
const DURATION_S: f64 = 120.0;

/// The data stages after the sessions, shared by both routes.
const DATA_STAGES: &str = "  sync:
    kind: sync
    inputs: { streams: ingest }
  labels:
    kind: label-translation
    inputs: { synced: sync }
  segments:
    kind: segmentation
    inputs: { synced: sync, labels: labels }
    params: { sequence_s: 10, block_sequences: 1 }
";

/// IMU2's slider coordinate in cm for a domain index, as the folder is named (`pos-0.4`).
fn position_cm(domain: u32) -> String {
    format!("{}", domain as f64 - 0.4)
}

fn write_campaign(dir: &Path) {
    for domain in DOMAINS {
        let spec = xslider_sim::SessionSpec::with_duration(domain, DURATION_S, 0);
        xslider_sim::simulate_session(&spec, &dir.join(format!("pos{}", position_cm(domain))))
            .expect("simulate");
    }
}

/// node id -> artifact name -> bytes, for one experiment's nodes of some stages.
async fn artifacts(store: &Path, experiment: &str) -> BTreeMap<String, BTreeMap<String, Vec<u8>>> {
    let mut by_node: BTreeMap<String, BTreeMap<String, Vec<u8>>> = BTreeMap::new();
    for (node, name, bytes) in artifacts_by_node(store, experiment).await {
        by_node.entry(node).or_default().insert(name, bytes);
    }
    by_node
}

#[tokio::test]
async fn folders_of_recorded_sessions_give_the_simulated_routes_bytes_and_adapt_end_to_end() {
    let h = Harness::new();
    let campaign = h.path("campaign");
    write_campaign(&campaign);

    // The simulate-driven route, in a store of its own.
    let simulated = h.write(
        "simulated.yaml",
        &format!(
            "experiment: simulated
stages:
  simulate:
    kind: simulate
    params: {{ duration_s: {DURATION_S} }}
    sweep: {{ domain: [0, 3, 7] }}
  ingest:
    kind: ingest
    inputs: {{ recording: simulate }}
{DATA_STAGES}"
        ),
    );
    let simulated_store = h.path("simulated-store");
    xslider_tests::run_builtin_ok(&simulated, &simulated_store).await;

    // The folder route: the domains are the folders' slider positions in cm, found on disk.
    let recorded = h.write(
        "recorded.yaml",
        &format!(
            "experiment: recorded
data:
  sessions:
    path: campaign/pos{{domain}}
    discover: true
stages:
  ingest:
    kind: ingest
    inputs: {{ recording: data.sessions }}
{DATA_STAGES}  adapted:
    kind: adapt-tracker
    inputs:
      segments: {{ from: segments, gather: [domain] }}
    params:
      labelled: 1
      conv_channels: 8
      lstm_hidden: 16
      latent: 8
      regressor_hidden: 8
      epochs: 2
      batch_size: 4
      ot_points: 64
    sweep: {{ method: [ot, cida] }}
  predict:
    kind: predict
    inputs: {{ model: adapted, segments: segments }}
  evaluate:
    kind: evaluate
    inputs: {{ predictions: predict, segments: segments }}
"
        ),
    );
    let recorded_store = h.path("recorded-store");
    xslider_tests::run_builtin_ok(&recorded, &recorded_store).await;

    let a = artifacts(&simulated_store, "simulated").await;
    let b = artifacts(&recorded_store, "recorded").await;
    for domain in DOMAINS {
        let cm = position_cm(domain);
        for stage in ["ingest", "sync", "labels", "segments"] {
            let (x, y) = (
                &a[&format!("{stage}[domain={domain}]")],
                &b[&format!("{stage}[domain={cm}]")],
            );
            assert_eq!(
                x.keys().collect::<Vec<_>>(),
                y.keys().collect::<Vec<_>>(),
                "{stage} {domain}"
            );
            for (name, bytes) in x {
                if (stage, name.as_str()) == ("ingest", "report") {
                    // The report names the file it read: the store's object for the simulated
                    // route, the session's own name in its folder. Nothing else may differ.
                    let without_file = |bytes: &[u8]| {
                        let mut report: serde_json::Value = serde_json::from_slice(bytes).unwrap();
                        report.as_object_mut().unwrap().remove("source_file");
                        report
                    };
                    assert_eq!(without_file(bytes), without_file(&y[name]), "{domain}");
                    continue;
                }
                assert!(
                    bytes == &y[name],
                    "{stage}[domain={domain}] and {stage}[domain={cm}] differ in `{name}`"
                );
            }
        }
    }

    // Adapted from the folders: the lowest position labelled, the two others adapted to; CIDA
    // indexes the positions themselves onto [0, 1].
    let engine = xslider_tests::builtin_engine(&recorded_store).await;
    let (_, lowest) =
        xslider_tests::done_node(&engine.registry, "recorded", "segments[domain=-0.4]").await;
    let lowest_train = lowest
        .iter()
        .find(|(n, _)| n == "train_sequences")
        .unwrap()
        .1;
    for method in ["ot", "cida"] {
        let node = format!("adapted[method={method}]");
        let (outputs, metrics) =
            xslider_tests::done_node(&engine.registry, "recorded", &node).await;
        let metric = |name: &str| metrics.iter().find(|(n, _)| n == name).map(|m| m.1);
        assert_eq!(metric("source_domains"), Some(1.0), "{method}");
        assert_eq!(metric("target_domains"), Some(2.0), "{method}");
        assert_eq!(metric("adapted"), Some(1.0), "{method}");
        // `labelled: 1` is the lowest position, -0.4 cm: its training split is the labelled one.
        let labelled = metric("train_sequences").unwrap() + metric("validation_sequences").unwrap();
        assert_eq!(labelled, lowest_train, "{method}");
        let model = outputs.iter().find(|o| o.name == "model").unwrap();
        let (card, _, _) = xslider_stages::learn::load_model(
            &engine.store.object_path(&model.hash),
            &xslider_models::Device::flex(),
        )
        .unwrap();
        match (method, card.domain_index) {
            ("cida", Some(index)) => {
                assert_eq!((index.first, index.last), (-0.4, 6.6));
                assert!((index.of(2.6) - 3.0 / 7.0).abs() < 1e-6);
            }
            ("ot", None) => {}
            (m, index) => panic!("{m}: {index:?}"),
        }
        for domain in DOMAINS {
            let evaluate = format!("evaluate[domain={},method={method}]", position_cm(domain));
            let (_, metrics) =
                xslider_tests::done_node(&engine.registry, "recorded", &evaluate).await;
            assert!(
                metrics
                    .iter()
                    .any(|(n, v)| n == "final_distance_m.p90" && v.is_finite()),
                "{evaluate}"
            );
        }
    }
    engine.registry.close().await;
}
