# Validation run: the same cell as calibration_kr210.yaml (same robot, same errors seed,
# so the same true robot), 60 poses drawn with another seed and never used for
# calibration: `exclude` rejects any draw within exclude_min_deg (on every joint) of a
# calibration pose, so held-out figures are measured on poses the calibration never saw.
name: validation_kr210
description: 60 held-out poses of the KR 210 R2700 cell of calibration_kr210.yaml.
robot: kuka_kr210_r2700
seed: 12                     # run noise: a new run of the same cell
errors:
  seed: 210                  # must equal calibration_kr210.yaml's
  sources: {}
tool: {xyz_mm: [60, 40, 100], rpy_deg: [0, 0, 0]}
poses:
  kind: random
  n: 60
  seed: 2002                 # not calibration_kr210.yaml's 1001
  joint_margin_deg: 5
  exclude: [calibration_kr210.yaml]
  exclude_min_deg: 2.0
program:
  dwell_s: 1.0
  settle_s: 0.5
  speed: 0.5
# the realistic cell (issue 13, docs/realistic_cell.md): every effect of REFERENCE_CELL.md "What a real cell adds"
cell:
  preset: realistic
