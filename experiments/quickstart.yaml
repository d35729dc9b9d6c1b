# The quickstart: runs on a fresh machine in seconds, on real recordings (an F1/10 car's IMU,
# see ../../shared/data/f1tenth-frictionmaps/README.md). Until the simulator lands it imports the
# IMU log, converts the accelerometer (logged in g) to m/s^2, describes every channel and
# bootstraps the mean acceleration norm with 8 seeds, summarised over the seed group.
experiment: quickstart
description: Import a real IMU log, describe it, bootstrap its mean acceleration norm over 8 seeds.

data:
  imu:
    path: ../../shared/data/f1tenth-frictionmaps/DS1/imuData.csv
    description: F1/10 car, run DS1, IMU at about 33 Hz (acceleration in g, rate in deg/s)

stages:
  import:
    kind: csv-import
    inputs:
      source: data.imu

  acceleration-norm:
    kind: vector-norm
    inputs:
      table: import
    params:
      columns: [ax, ay, az]
      scale: 9.80665
      output: acc_norm_ms2

  describe:
    kind: describe
    inputs:
      table: acceleration-norm

  bootstrap:
    kind: bootstrap-mean
    inputs:
      table: acceleration-norm
    params:
      column: acc_norm_ms2
      resamples: 2000
    seeds: 8

  seed-summary:
    kind: seed-summary
    inputs:
      estimates: { from: bootstrap, gather: [seed] }
    params:
      expected_seeds: 8
