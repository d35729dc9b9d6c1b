# The quickstart: the whole data path on simulated xSlider sessions, in under a minute on 2 cores.
# Eight sessions (one per slider domain) of 10 minutes each are simulated, ingested, put on one
# 70 Hz time line, labelled (SLAM anchor -> centre of mass -> each IMU), cut into 20 s sequences
# split 80/20 by blocks, and compared across domains (CDFs of the acceleration norm and of the
# quantities a lever arm changes, and their Wasserstein distances).
experiment: quickstart
description: Simulate 8 short xSlider sessions, take them from raw messages to segmented sequences, and train and evaluate a small deep inertial tracker against the fusion baseline.

stages:
  simulate:
    kind: simulate
    params: { scale: smoke, duration_s: 600 }
    sweep:
      domain: [0, 1, 2, 3, 4, 5, 6, 7]

  ingest:
    kind: ingest
    inputs: { recording: simulate }

  sync:
    kind: sync
    inputs: { streams: ingest }

  labels:
    kind: label-translation
    inputs: { synced: sync }

  segments:
    kind: segmentation
    inputs: { synced: sync, labels: labels }
    params: { block_sequences: 2 }

  # The paper's acceleration norm beside the quantities a lever arm changes at first order.
  domain-shift:
    kind: domain-shift
    inputs:
      synced: { from: sync, gather: [domain] }
    params:
      quantities: [acc_norm, horizontal_specific_force, imu_difference, radial_difference]

  # The conventional fusion baseline of the paper, evaluated on each domain's test split.
  fusion:
    kind: fusion-baseline
    inputs: { synced: sync, segments: segments }
    # The true initial velocity is a gift the learners do not get: both, side by side
    # (`evaluate` records it as `given.initial_velocity`).
    sweep:
      initial_velocity: [ground-truth, zero]

  evaluate-fusion:
    kind: evaluate
    inputs: { predictions: fusion, segments: segments }

  # The paper's deep inertial tracker, small enough to train in seconds on 2 cores:
  # trained on the pooled training splits of all eight domains, evaluated on each test split.
  tracker:
    kind: train-tracker
    inputs:
      segments: { from: segments, gather: [domain] }
    params:
      conv_channels: 32
      lstm_hidden: 64
      latent: 32
      regressor_hidden: 32
      epochs: 25
      batch_size: 16
      learning_rate: 0.003

  predict-tracker:
    kind: predict
    inputs: { model: tracker, segments: segments }

  evaluate-tracker:
    kind: evaluate
    inputs: { predictions: predict-tracker, segments: segments }

# What `xslider report quickstart` shows (`--out DIR` also writes HTML, SVG, CSV, Markdown,
# LaTeX and JSON): docs/reports.md.
report:
  title: Quickstart
  tables:
    - name: tracker
      label: fig:navigation_vs_baselines
      caption: The deep inertial tracker on each domain's 20 s test sequences; the paper's figure is from 8 seeds of a far larger model and data set.
      stages: [evaluate-tracker]
      metrics: [final_distance_m.p50, final_distance_m.p90, heading_error_deg.p90]
      paper: { final_distance_m.p90: 0.10 }
    - name: fusion
      caption: The conventional fusion baseline, with and without the true initial velocity.
      stages: [evaluate-fusion]
      metrics: [final_distance_m.p50, final_distance_m.p90, heading_error_deg.p90, yaw_error_deg.p90]
      paper: { final_distance_m.p90: 2.0, heading_error_deg.p90: 9.0 }
  matrices:
    - name: fusion-by-domain
      caption: The fusion baseline's 90th-percentile final distance error per domain, by initial velocity.
      stages: [evaluate-fusion]
      metric: final_distance_m.p90
      rows: initial_velocity
      columns: domain
  curves:
    - name: training
      caption: The tracker's losses per epoch.
      stage: tracker
      series: [train_loss, validation_loss]
