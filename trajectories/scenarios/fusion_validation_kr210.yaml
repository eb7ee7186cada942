# Held-out validation of the camera-calibrated KR 210 (issue 6): the same cell as
# fusion_calibration_kr210.yaml (errors seed 210), 70 poses drawn from the same viewpoint
# distribution as the calibration views (compensation.board_poses.view_poses, another seed,
# no selection, >= 2 deg from every calibration pose on some joint): poses where the robot
# works, over the boards' work area. Measured by the laser tracker only (no camera).
# Regenerate: python -m compensation.studies.fusion_kr210 --write-scenarios
name: fusion_validation_kr210
description: 70 held-out poses over the boards' work area, measured by the tracker.
robot: kuka_kr210_r2700
seed: 22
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
  path: fusion_validation_kr210_poses.csv
program:
  dwell_s: 1.0
  settle_s: 0.5
  speed: 0.5
# the realistic cell (issue 13, docs/realistic_cell.md): every effect of REFERENCE_CELL.md "What a real cell adds"
cell:
  preset: realistic
