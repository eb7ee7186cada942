# Camera + IMU calibration run of the KR 210 R2700 (issue 6, compensate fuse): the reference
# cell of calibration_kr210.yaml (errors seed 210: the same true robot), the tool camera and IMU,
# and eight 6 x 4 boards of 40 mm AprilTags around the work area (robot base frame, m):
#   table_near_left   centre 1.300, 0.720, -0.247 m, facing [0, 0, 1]
#   table_near_right  centre 1.300, -0.720, -0.247 m, facing [0, 0, 1]
#   table_far_left    centre 2.250, 0.720, -0.247 m, facing [0, 0, 1]
#   table_far_right   centre 2.250, -0.720, -0.247 m, facing [0, 0, 1]
#   fixture_top       centre 1.770, 0.000, 0.061 m, facing [0, 0, 1]
#   stand_left        centre 0.900, 1.550, 0.600 m, facing [0, -1, 0]
#   stand_right       centre 0.900, -1.550, 0.600 m, facing [0, 1, 0]
#   stand_back        centre 2.650, 0.000, 1.000 m, facing [-1, 0, 0]
# Four boards lie on the table, one on the fixture's top, three stand vertical (left, right,
# behind the table) so that the views span the joint space. The poses
# (fusion_calibration_kr210_poses.csv) are compensation.board_poses.plan_board_poses: the camera 0.35-0.8 m
# from a board, within 40 deg of its normal, any roll about the optical axis, collision-free,
# 12+ whole tags in view; greedy D-optimal on the fusion's camera-pose Jacobian; ordered by
# nearest neighbour + 2-opt. 120 stops, estimated robot time 4.4 min
# (paper: <= 10 min). Every frame is rendered (capture: all) so the moves observe the
# camera's time offset. The tracker measures the same stops.
# Regenerate: python -m compensation.studies.fusion_kr210 --write-scenarios
name: fusion_calibration_kr210
description: 120 board views for the camera + IMU calibration of the KR 210 R2700 (estimated robot time 4.4 min).
robot: kuka_kr210_r2700
seed: 21
errors:
  seed: 210
  sources: {}
tool:
  xyz_mm:
  - 60
  - 40
  - 100
  rpy_deg:
  - 0
  - 0
  - 0
poses:
  kind: file
  path: fusion_calibration_kr210_poses.csv
program:
  dwell_s: 0.5
  settle_s: 0.3
  speed: 0.5
  lead_in_s: 1.0
  tail_s: 1.0
camera:
  model: {}
  mount:
    xyz_mm:
    - 0.0
    - 80.0
    - 50.0
    rpy_deg:
    - 0
    - 0
    - 0
  capture: all
imu:
  model: {}
  mount:
    xyz_mm:
    - 0
    - 60
    - 20
    rpy_deg:
    - 0
    - 0
    - 0
boards:
- type: apriltag_grid
  family: tag36h11
  name: table_near_left
  cols: 6
  rows: 4
  first_id: 0
  tag_size_mm: 40.0
  spacing_mm: 10.0
  margin_mm: 10.0
  pose:
    xyz_mm:
    - 1205.0
    - 575.0
    - -246.79999999999998
    rpy_deg:
    - 180.0
    - 0.0
    - 90.0
- type: apriltag_grid
  family: tag36h11
  name: table_near_right
  cols: 6
  rows: 4
  first_id: 24
  tag_size_mm: 40.0
  spacing_mm: 10.0
  margin_mm: 10.0
  pose:
    xyz_mm:
    - 1205.0
    - -865.0
    - -246.79999999999998
    rpy_deg:
    - 180.0
    - 0.0
    - 90.0
- type: apriltag_grid
  family: tag36h11
  name: table_far_left
  cols: 6
  rows: 4
  first_id: 48
  tag_size_mm: 40.0
  spacing_mm: 10.0
  margin_mm: 10.0
  pose:
    xyz_mm:
    - 2155.0
    - 575.0
    - -246.79999999999998
    rpy_deg:
    - 180.0
    - 0.0
    - 90.0
- type: apriltag_grid
  family: tag36h11
  name: table_far_right
  cols: 6
  rows: 4
  first_id: 72
  tag_size_mm: 40.0
  spacing_mm: 10.0
  margin_mm: 10.0
  pose:
    xyz_mm:
    - 2155.0
    - -865.0
    - -246.79999999999998
    rpy_deg:
    - 180.0
    - 0.0
    - 90.0
- type: apriltag_grid
  family: tag36h11
  name: fixture_top
  cols: 6
  rows: 4
  first_id: 96
  tag_size_mm: 40.0
  spacing_mm: 10.0
  margin_mm: 10.0
  pose:
    xyz_mm:
    - 1675.0
    - -145.0
    - 61.400000000000006
    rpy_deg:
    - 180.0
    - 0.0
    - 90.0
- type: apriltag_grid
  family: tag36h11
  name: stand_left
  cols: 6
  rows: 4
  first_id: 120
  tag_size_mm: 40.0
  spacing_mm: 10.0
  margin_mm: 10.0
  pose:
    xyz_mm:
    - 1045.0
    - 1550.0
    - 505.0
    rpy_deg:
    - 90.0
    - 0.0
    - 180.0
- type: apriltag_grid
  family: tag36h11
  name: stand_right
  cols: 6
  rows: 4
  first_id: 144
  tag_size_mm: 40.0
  spacing_mm: 10.0
  margin_mm: 10.0
  pose:
    xyz_mm:
    - 755.0
    - -1550.0
    - 505.0
    rpy_deg:
    - 90.0
    - 0.0
    - 0.0
- type: apriltag_grid
  family: tag36h11
  name: stand_back
  cols: 6
  rows: 4
  first_id: 168
  tag_size_mm: 40.0
  spacing_mm: 10.0
  margin_mm: 10.0
  pose:
    xyz_mm:
    - 2650.0
    - -145.0
    - 905.0
    rpy_deg:
    - 90.0
    - 0.0
    - 90.0
# the realistic cell (issue 13, docs/realistic_cell.md): every effect of REFERENCE_CELL.md "What a real cell adds"
cell:
  preset: realistic
