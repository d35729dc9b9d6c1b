# The paper's latent-shift analysis (section "Domain shift", Fig. latent_wasserstein): under the
# tracker trained on each slider domain, the debiased Sinkhorn divergence between its own
# domain's test latents and every other domain's, beside the raw acceleration-norm Wasserstein
# matrix (Fig. raw_wasserstein) and the fragility matrix (Fig. inertial_dl_fragility), with the
# Spearman rank correlation of every two of them over their off-diagonal cells (all together,
# and within each row, since each row of the latent matrix is a model's own scale): the paper's
# claim is that the latent shifts "follow broadly" the raw shifts and the performance loss.
# The data stages are those of paper.yaml and the models those of fragility.yaml (the same
# node keys), so one store serves all three files and nothing trains twice.
experiment: latent-shift
description: Latent Wasserstein matrix of the per-domain trackers, its raw and fragility counterparts, and their rank correlations.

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

  domain-shift:
    kind: domain-shift
    inputs:
      synced: { from: sync, gather: [domain] }
    params:
      quantities: [acc_norm, horizontal_specific_force, imu_difference, radial_difference]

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

  latent-shift:
    kind: latent-shift
    inputs:
      models: { from: tracker, gather: [domain] }
      segments: { from: segments, gather: [domain] }

report:
  title: Latent shift against raw shift and fragility
  matrices:
    - name: latent-wasserstein
      label: fig:latent_wasserstein
      caption: Debiased Sinkhorn divergence between the test latents of the model's own domain (rows) and another domain (columns), under that model (mean over 8 seeds, 95% interval).
      stages: [latent-shift]
      metric: "latent_w.{model}_{data}"
      rows: model
      columns: data
    - name: raw-wasserstein
      label: fig:raw_wasserstein
      caption: Wasserstein distance (m/s^2) between the acceleration-norm distributions of every two domains.
      stages: [domain-shift]
      metric: "w1.acc_norm.{domain_a}_{domain_b}"
      rows: domain_a
      columns: domain_b
      symmetric: true
    - name: fragility
      label: fig:inertial_dl_fragility
      caption: 90th-percentile final distance error (m) of a tracker trained on one domain (rows) and tested on another (columns).
      stages: [evaluate]
      metric: final_distance_m.p90
      rows: source
      columns: domain
  correlations:
    - name: shift-rank-correlations
      caption: Spearman's rank correlation over the off-diagonal cells (model or source domain, other domain) of every two matrices, all cells ranked together.
      matrices: [latent-wasserstein, raw-wasserstein, fragility]
    # Each row of the latent matrix is one model's latent space, on a scale of its own: ranked
    # within each row, the question is whether, under one model, the domains whose latents lie
    # further are those whose raw signals differ more and on which the model fails more.
    - name: shift-rank-correlations-within-rows
      caption: The same, ranked within each row (one model, or one source domain) and averaged over the rows.
      matrices: [latent-wasserstein, raw-wasserstein, fragility]
      within_rows: true
