# Mapping of the Fraunhofer IPA UR10 exports (../shared/data/ipa-robot-accuracy, Series B-D)
# onto our measurements table: `compensate import --mapping docs/mappings/ipa_ur10.yaml ...`.
# Series A has no measurement_std_* columns: drop the std lines for it.
format: {separator: ";", decimal: ","}
columns:
  q1_rad: shoulder_pan_joint
  q2_rad: shoulder_lift_joint
  q3_rad: elbow_joint
  q4_rad: wrist_1_joint
  q5_rad: wrist_2_joint
  q6_rad: wrist_3_joint
  x_mm: measurement_x
  y_mm: measurement_y
  z_mm: measurement_z
  x_std_mm: measurement_std_x
  y_std_mm: measurement_std_y
  z_std_mm: measurement_std_z
  temperature_c: measurement_temperature
orientation:
  euler: {sequence: XYZ, unit: deg, columns: [measurement_rx, measurement_ry, measurement_rz]}
  std: {unit: deg, columns: [measurement_std_rx, measurement_std_ry, measurement_std_rz]}
