# The paper's fragility matrix (Fig. inertial_dl_fragility): one Cartesian tracker per slider
# domain, trained on that domain's training split alone, then tested on the test split of every
# domain: 8 x 8 cells, each averaged over 8 seeds by `xslider report fragility`. The model's
# `domain` axis is renamed `source` where it meets the test data, which crosses the two sweeps
# instead of joining them. The data stages are those of paper.yaml. `latent-shift` is the
# paper's latent Wasserstein matrix over the same models. The `-6dof` stages repeat
# the matrix without the magnetometer channels, which carry the stepper motor's field, a
# domain label (docs/simulator.md).
experiment: fragility
description: Per-domain trackers tested on all 8 domains (the 8x8 fragility matrix), 8 seeds, with and without the magnetometer channels.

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

  tracker:
    kind: train-tracker
    inputs: { segments: segments }
    seeds: 8

  predict:
    kind: predict
    inputs:
      model: { from: tracker, rename: { domain: source } }
      segments: segments

  evaluate:
    kind: evaluate
    inputs: { predictions: predict, segments: segments }

  tracker-6dof:
    kind: train-tracker
    inputs: { segments: segments }
    params: { channels: [acc_x, acc_y, acc_z, gyr_x, gyr_y, gyr_z] }
    seeds: 8

  predict-6dof:
    kind: predict
    inputs:
      model: { from: tracker-6dof, rename: { domain: source } }
      segments: segments

  evaluate-6dof:
    kind: evaluate
    inputs: { predictions: predict-6dof, segments: segments }

  # The paper's latent Wasserstein matrix: under each domain's tracker, the debiased Sinkhorn
  # divergence between its own domain's test latents and every other domain's.
  latent-shift:
    kind: latent-shift
    inputs:
      models: { from: tracker, gather: [domain] }
      segments: { from: segments, gather: [domain] }

report:
  title: Fragility of a deep inertial tracker to the slider position
  matrices:
    - name: fragility
      label: fig:inertial_dl_fragility
      caption: 90th-percentile final distance error (m) of a tracker trained on one domain (rows) and tested on another (columns), with all nine channels and without the magnetometer, on one colour scale.
      stages: [evaluate, evaluate-6dof]
      metric: final_distance_m.p90
      rows: source
      columns: domain
    - name: latent-wasserstein
      label: fig:latent_wasserstein
      caption: Debiased Sinkhorn divergence between the test latents of the model's own domain (rows) and another domain (columns), under that model (epsilon 0.05 x each pair's mean cost, 512 states per domain).
      stages: [latent-shift]
      metric: "latent_w.{model}_{data}"
      rows: model
      columns: data
  tables:
    - name: training-time
      caption: Training time of one per-domain tracker (mean over seeds, 95% interval).
      stages: [tracker, tracker-6dof]
      metrics: [run.wall_time_s, epochs_run, best_epoch]
  curves:
    - name: training
      stage: tracker
      series: [validation_loss]
    - name: training-6dof
      stage: tracker-6dof
      series: [validation_loss]
