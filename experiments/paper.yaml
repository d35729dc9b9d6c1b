# Paper scale: 8 sessions of 6.75 h (about 54 h, ~20 km per IMU), one per slider domain, from raw
# messages to segmented 20 s sequences, and the Wasserstein analysis of the paper's Fig. (domain
# shift). The model stages join in later experiments that read these nodes' outputs.
experiment: paper
description: The xSlider data set at the paper's scale, simulated, and its domain-shift analysis.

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

  # The paper's acceleration norm beside the quantities a lever arm changes at first order.
  domain-shift:
    kind: domain-shift
    inputs:
      synced: { from: sync, gather: [domain] }
    params:
      quantities: [acc_norm, horizontal_specific_force, imu_difference, radial_difference]

  # The conventional fusion baseline of the paper on each domain's test split.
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
