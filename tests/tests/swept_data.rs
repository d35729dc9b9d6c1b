//! Data sources that sweep: `{axis}` placeholders in a path, their values listed or discovered
//! on disk, inherited by the stages that read them exactly as a stage's sweep is; each instance
//! keyed by its own content and coordinates.

use std::path::Path;

use xslider_pipeline::{NodeState, ParamValue};
use xslider_tests::Harness;

fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

/// A rig of two IMUs whose second lacks one mission, with two entries that fit no pattern.
fn rig(h: &Harness) {
    let root = h.path("rig");
    write(&root.join("imu1/loop.txt"), "1-loop");
    write(&root.join("imu1/figure8.txt"), "1-figure8");
    write(&root.join("imu2/loop.txt"), "2-loop");
    write(&root.join("imu2/notes.md"), "not a log");
    write(&root.join("README"), "a file where folders are expected");
}

const RIG: &str = "experiment: rig
data:
  logs:
    path: rig/imu{imu}/{mission}.txt
    discover: true
stages:
  read:
    kind: read-file
    inputs: { source: data.logs }
  per-imu:
    kind: concat
    inputs:
      parts: { from: read, gather: [mission] }
  all:
    kind: concat
    inputs:
      parts: { from: read, gather: [imu, mission] }
";

/// The text a done node of a test stage wrote.
async fn output_text(engine: &xslider_pipeline::Engine, experiment: &str, node: &str) -> String {
    let (outputs, _) = xslider_tests::done_node(&engine.registry, experiment, node).await;
    std::fs::read_to_string(engine.store.object_path(&outputs[0].hash)).unwrap()
}

fn states(plan: &xslider_pipeline::Plan) -> Vec<(String, NodeState)> {
    plan.nodes
        .iter()
        .map(|n| (n.node_id.clone(), n.state))
        .collect()
}

#[tokio::test]
async fn discovered_folders_become_nodes_and_what_does_not_match_is_listed() {
    let h = Harness::new();
    rig(&h);
    let file = h.write("rig.yaml", RIG);
    let (engine, experiment, dag) = h.load(&file).await;
    engine.registry.close().await;
    let logs = &experiment.data["logs"];
    assert_eq!(logs.axes, ["imu", "mission"]);
    let found: Vec<String> = logs
        .instances
        .iter()
        .map(|i| format!("{}/{}", i.axes["imu"], i.axes["mission"]))
        .collect();
    // The combinations that exist (imu2 has no figure8), numbers ordered as numbers.
    assert_eq!(found, ["1/figure8", "1/loop", "2/loop"]);
    assert_eq!(logs.instances[0].axes["imu"], ParamValue::Int(1));
    let unmatched: Vec<String> = logs
        .unmatched
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    assert_eq!(unmatched, ["README", "imu2/notes.md"]);
    let mut ids: Vec<&str> = dag.nodes.iter().map(|n| n.id.as_str()).collect();
    ids.sort();
    assert_eq!(
        ids,
        [
            "all",
            "per-imu[imu=1]",
            "per-imu[imu=2]",
            "read[imu=1,mission=figure8]",
            "read[imu=1,mission=loop]",
            "read[imu=2,mission=loop]",
        ]
    );

    let summary = h.run(&file).await;
    assert_eq!(summary.exit_code(), 0, "{:?}", summary.failed);
    let engine = h.engine().await;
    let text = |node: &'static str| output_text(&engine, "rig", node);
    // Gathered in the sources' order: by imu, then mission.
    assert_eq!(text("all").await, "1-figure8+1-loop+2-loop");
    assert_eq!(text("per-imu[imu=2]").await, "2-loop");
    engine.registry.close().await;
}

#[tokio::test]
async fn a_new_folder_adds_nodes_and_a_changed_file_reruns_only_what_reads_it() {
    let h = Harness::new();
    rig(&h);
    let file = h.write("rig.yaml", RIG);
    assert_eq!(h.run(&file).await.exit_code(), 0);
    h.recorder.take();

    // IMU2 records the missing mission: its node is new, its IMU's gather and the whole re-run,
    // everything of IMU1 stays cached.
    write(&h.path("rig/imu2/figure8.txt"), "2-figure8");
    let plan = h.plan(&file).await;
    let state = |id: &str| {
        states(&plan)
            .into_iter()
            .find(|(n, _)| n == id)
            .unwrap_or_else(|| panic!("no node {id}"))
            .1
    };
    assert_eq!(state("read[imu=2,mission=figure8]"), NodeState::Run);
    assert_eq!(state("read[imu=1,mission=loop]"), NodeState::Cached);
    assert_eq!(state("read[imu=2,mission=loop]"), NodeState::Cached);
    assert_eq!(state("per-imu[imu=1]"), NodeState::Cached);
    assert_eq!(state("per-imu[imu=2]"), NodeState::Pending);
    assert_eq!(h.run(&file).await.exit_code(), 0);
    assert_eq!(
        h.recorder.take(),
        ["all", "per-imu[imu=2]", "read[imu=2,mission=figure8]"]
    );

    // An edited file re-runs its node and what reads it, nothing else.
    write(&h.path("rig/imu1/loop.txt"), "1-loop, again");
    assert_eq!(h.run(&file).await.exit_code(), 0);
    assert_eq!(
        h.recorder.take(),
        ["all", "per-imu[imu=1]", "read[imu=1,mission=loop]"]
    );
    assert_eq!(h.run(&file).await.exit_code(), 0);
    assert!(h.recorder.take().is_empty(), "everything cached");
}

#[tokio::test]
async fn listed_values_are_numbers_in_order_and_coordinates_are_keyed_where_read() {
    let h = Harness::new();
    // Slider positions in cm; two folders hold the same bytes.
    for (position, text) in [("-0.4", "same"), ("0.6", "same"), ("10.6", "far")] {
        write(&h.path(&format!("pos{position}/log.txt")), text);
    }
    let file = h.write(
        "pos.yaml",
        "experiment: pos
data:
  logs:
    path: pos{position}/log.txt
    sweep: { position: [10.6, -0.4, 0.6] }
stages:
  read:
    kind: read-file
    inputs: { source: data.logs }
  all:
    kind: concat
    inputs:
      parts: { from: read, gather: [position] }
  tags:
    kind: tag
    inputs:
      parts: { from: read, gather: [position] }
",
    );
    let (engine, _, dag) = h.load(&file).await;
    engine.registry.close().await;
    let read: Vec<&str> = dag
        .nodes
        .iter()
        .filter(|n| n.stage == "read")
        .map(|n| n.id.as_str())
        .collect();
    assert_eq!(
        read,
        [
            "read[position=-0.4]",
            "read[position=0.6]",
            "read[position=10.6]"
        ]
    );
    assert_eq!(h.run(&file).await.exit_code(), 0);
    // `read-file` reads no coordinate, so the two folders of the same bytes are one key, done
    // once; the gatherers run once each.
    let ran = h.recorder.take();
    assert_eq!(ran.len(), 4, "{ran:?}");
    let engine = h.engine().await;
    let text = |node: &'static str| output_text(&engine, "pos", node);
    // Numerically ordered: -0.4 < 0.6 < 10.6 (as text, "10.6" would sort before "0.6").
    assert_eq!(text("all").await, "same+same+far");
    assert_eq!(
        text("tags").await,
        "position=-0.4\nposition=0.6\nposition=10.6"
    );
    engine.registry.close().await;

    // The same bytes at another coordinate: renaming the folder 0.6 to 1.6 leaves what reads
    // only bytes cached and re-runs the stage that reads the coordinate, saying why.
    std::fs::rename(h.path("pos0.6"), h.path("pos1.6")).unwrap();
    let moved = std::fs::read_to_string(&file)
        .unwrap()
        .replace("[10.6, -0.4, 0.6]", "[10.6, -0.4, 1.6]");
    std::fs::write(&file, moved).unwrap();
    let lines = h.plan_lines(&file).await;
    for cached in ["read[position=1.6]", "read[position=-0.4]", "all"] {
        assert!(
            lines.iter().any(|l| l == &format!("Cached {cached}: ")),
            "{cached}: {lines:?}"
        );
    }
    assert!(
        lines.contains(&"Run tags: input `parts` is bound at other coordinates".to_owned()),
        "{lines:?}"
    );
    assert_eq!(h.run(&file).await.exit_code(), 0);
    assert_eq!(h.recorder.take(), ["tags"]);
}

#[tokio::test]
async fn a_parameter_can_take_its_value_per_axis_value() {
    let h = Harness::new();
    for imu in ["front", "rear"] {
        write(&h.path(&format!("car/{imu}/log.txt")), imu);
    }
    let file = h.write(
        "car.yaml",
        "experiment: car
data:
  logs:
    path: car/{imu}/log.txt
    discover: true
stages:
  read:
    kind: read-file
    inputs: { source: data.logs }
  mounted:
    kind: concat
    inputs:
      parts: { from: read, gather: [] }
    params:
      sleep_ms: { per: imu, values: { front: 1, rear: 2 } }
",
    );
    let (engine, _, dag) = h.load(&file).await;
    engine.registry.close().await;
    let param = |id: &str| {
        let node = &dag.nodes[dag.index_of(id).unwrap_or_else(|| panic!("{id}"))];
        node.params.0["sleep_ms"].clone()
    };
    assert_eq!(param("mounted[imu=front]"), ParamValue::Int(1));
    assert_eq!(param("mounted[imu=rear]"), ParamValue::Int(2));
}
