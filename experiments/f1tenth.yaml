# Real recordings: five runs of an F1/10 indoor car with an IMU and a lidar particle-filter pose,
# shipped with the repository (data/f1tenth-frictionmaps/README.md; MIT licence). The IMU logs
# acceleration in g and angular rate in deg/s (its upstream README's m/s^2 and rad/s are wrong),
# has no magnetometer, and samples irregularly at 19 to 33 Hz, so the time line is 30 Hz and
# windows are 6 samples (0.2 s). Conventions, measured on DS2: at rest az is +1 g and wz
# follows the pose's counter-clockwise yaw rate (correlation 0.93), so the axes are
# forward-left-up; the fused yaw `phi_y` turns the other way (correlation -0.93 with the pose's
# yaw rate), so it is declared clockwise.
experiment: f1tenth
description: Import the FrictionMaps runs and take them through sync, label translation and segmentation.

data:
  # One swept source: the runs are folders DS1 ... DS5, and every stage below has one node per
  # run (`import[run=3]`). `discover: true` in place of `sweep` would take the runs found on disk.
  runs:
    path: data/f1tenth-frictionmaps/DS{run}
    sweep: { run: [1, 2, 3, 4, 5] }

stages:
  import:
    kind: import-table
    inputs:
      recording: data.runs
    params:
      imu_file: imuData.csv
      pose_file: pfPoseData.csv
      imu_time_columns: [s, ns]
      imu_time_unit: s+ns
      acc_columns: [ax, ay, az]
      acc_unit: g
      gyr_columns: [wx, wy, wz]
      gyr_unit: deg/s
      fusion_heading_column: phi_y
      fusion_heading_unit: deg
      fusion_heading_convention: cw-from-x
      body_axes: flu
      pose_time_columns: [s, ns]
      pose_time_unit: s+ns
      pose_columns: [x, y]
      pose_quaternion_columns: [q.x, q.y, q.z, q.w]
      nominal_rate_hz: 25

  sync:
    kind: sync
    inputs: { streams: import }
    params: { rate_hz: 30, imu_max_gap_s: 0.25, slam_max_gap_s: 0.5 }

  labels:
    kind: label-translation
    inputs: { synced: sync }

  segments:
    kind: segmentation
    inputs: { synced: sync, labels: labels }
    params:
      imu: imu1
      channels: [acc_x, acc_y, acc_z, gyr_x, gyr_y, gyr_z]
      window_samples: 6
      sequence_s: 10
      block_sequences: 2
