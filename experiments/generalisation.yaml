# The paper's generalisation experiment (section "Generalisation", Fig. generalisation_cdfs):
# OT against augmentation with the same labelled domains, here the k = 4 setting of
# adaptation.yaml (domains 0-3 labelled; OT sees 4-7 unlabelled, augmentation not at all), the
# paper's "index 3" point from which OT's error flattens. Both are evaluated (a) on the IMU2 test
# splits of all 8 domains and (b) on the stationary IMU1's test splits, a sensor neither saw:
# final-distance CDFs pooled over domains and seeds. The IMU1 segmentation cuts the same synced
# sessions with the same block split and seed as IMU2's; `imu1-leakage` fails if any IMU1 test
# sequence overlaps an IMU2 training sequence in time. Data stages as in paper.yaml.
experiment: generalisation
description: OT vs augmentation (domains 0-3 labelled) on all IMU2 domains and on the unseen IMU1, 8 seeds.

stages:
  simulate:
    kind: simulate
    params: { scale: paper }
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
    params: { block_sequences: 10 }

  segments-imu1:
    kind: segmentation
    inputs: { synced: sync, labels: labels }
    params: { block_sequences: 10, imu: imu1 }

  imu1-leakage:
    kind: split-overlap
    inputs: { test: segments-imu1, train: segments }

  model:
    kind: adapt-tracker
    inputs:
      segments: { from: segments, gather: [domain] }
    params: { labelled: 4 }
    seeds: 8
    sweep:
      method: [augment, ot]

  predict-imu2:
    kind: predict
    inputs: { model: model, segments: segments }

  evaluate-imu2:
    kind: evaluate
    inputs: { predictions: predict-imu2, segments: segments }

  predict-imu1:
    kind: predict
    inputs: { model: model, segments: segments-imu1 }

  evaluate-imu1:
    kind: evaluate
    inputs: { predictions: predict-imu1, segments: segments-imu1 }

report:
  title: Generalisation to seen and unseen sensors
  cdfs:
    - name: imu2
      label: fig:generalisation_cdfs
      caption: (a) Final distance error on the IMU2 test splits of all 8 domains, pooled over domains and seeds.
      stages: [evaluate-imu2]
      output: errors
      column: final_distance_m
      unit: m
      pool: [domain]
      percentiles: [50, 90, 99]
    - name: imu1
      label: fig:generalisation_cdfs
      caption: (b) The same on the stationary IMU1, which neither model saw.
      stages: [evaluate-imu1]
      output: errors
      column: final_distance_m
      unit: m
      pool: [domain]
      percentiles: [50, 90, 99]
  matrices:
    - name: by-domain
      caption: 90th-percentile final distance error per domain and method on IMU2.
      stages: [evaluate-imu2]
      metric: final_distance_m.p90
      rows: method
      columns: domain
