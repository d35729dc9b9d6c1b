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

# The paper's raw-shift figures (Fig. inertial_shift a and b), beside the same for the
# quantities a lever arm changes at first order.
report:
  title: The xSlider data set and its domain shift
  cdfs:
    - name: raw-accel
      label: fig:raw_accel
      caption: CDFs of the L2 norm of IMU2's raw 3D acceleration in each slider domain.
      stages: [domain-shift]
      output: cdf
      column: value_ms2
      probability: probability
      split: domain
      where: { quantity: acc_norm }
      unit: m/s^2
      percentiles: [10, 50, 90]
      clip: 0.002
    - name: horizontal-specific-force
      caption: CDFs of IMU2's horizontal specific force, where the centripetal and tangential lever-arm terms act at first order.
      stages: [domain-shift]
      output: cdf
      column: value_ms2
      probability: probability
      split: domain
      where: { quantity: horizontal_specific_force }
      unit: m/s^2
      percentiles: [10, 50, 90]
      clip: 0.002
    - name: fusion-distance
      caption: The fusion baseline's final distance error on every test sequence, pooled over domains.
      stages: [evaluate-fusion]
      output: errors
      column: final_distance_m
      unit: m
      pool: [domain]
      paper: { evaluate-fusion: { p90: 2.0 } }
  matrices:
    - name: raw-wasserstein
      label: fig:raw_wasserstein
      caption: Wasserstein distance (m/s^2) between the acceleration-norm distributions of every two domains.
      stages: [domain-shift]
      metric: "w1.acc_norm.{domain_a}_{domain_b}"
      rows: domain_a
      columns: domain_b
      symmetric: true
    - name: wasserstein-imu-difference
      caption: The same for the difference of the two chips' specific forces, whose lever arm is their baseline.
      stages: [domain-shift]
      metric: "w1.imu_difference.{domain_a}_{domain_b}"
      rows: domain_a
      columns: domain_b
      symmetric: true
    - name: wasserstein-radial-difference
      caption: The same for the radial (centripetal) difference along the chips' baseline.
      stages: [domain-shift]
      metric: "w1.radial_difference.{domain_a}_{domain_b}"
      rows: domain_a
      columns: domain_b
      symmetric: true
