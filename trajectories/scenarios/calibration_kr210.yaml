# Calibration run of the machining robot: 120 poses spread over the workspace of a
# KUKA KR 210 R2700 (random joint angles inside the limits, collision-free with the cell,
# tool point above the table and on the tracker's side of the robot), measured by the
# laser tracker at every dwell. validation_kr210.yaml is the held-out run of the same
# cell (same errors seed: the same true robot) on poses never used here.
name: calibration_kr210
description: 120 workspace poses for calibrating the KR 210 R2700 of the reference cell.
robot: kuka_kr210_r2700
seed: 11                     # run noise
errors:
  seed: 210                  # the true robot of the cell (shared with validation_kr210.yaml)
  sources: {}                # the full cell: every error source on
tool: {xyz_mm: [60, 40, 100], rpy_deg: [0, 0, 0]}   # tracker reflector, 72 mm off the flange axis
poses:
  kind: random
  n: 120
  seed: 1001
  joint_margin_deg: 5
program:
  dwell_s: 1.0
  settle_s: 0.5
  speed: 0.5
# the realistic cell (issue 13, docs/realistic_cell.md): every effect of REFERENCE_CELL.md "What a real cell adds"
cell:
  preset: realistic
