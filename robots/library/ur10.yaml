# Universal Robots UR10 (CB3).
#
# Geometry: Universal Robots' published standard DH parameters of the UR10 (CB3), as quoted
# in ../shared/data/ipa-robot-accuracy/README.md: d1 127.3, a2 -612, a3 -572.3, d4 163.941,
# d5 115.7, d6 92.2 mm; alpha 90, 0, 0, 90, -90, 0 deg; theta offsets 0. The controller's
# joint angles (shoulder_pan ... wrist_3, as the pendant and ROS show them) are the DH angles
# (joint_map identity). Every joint turns +-360 deg.
# At all-zero joints the arm is stretched along -x: the flange at
# x = a2 + a3 = -1184.3 mm, y = -(d4 + d6) = -256.141 mm, z = d1 - d5 = 11.6 mm.
#
# Link masses (kg) and centres of mass (mm, in the DH frame after each joint) from the
# same published table: 7.1, 12.7, 4.27, 2.0, 2.0, 0.365. They sum to 28.4 kg; the data
# sheet gives 28.9 kg for the whole robot.
name: ur10
vendor: Universal Robots
model: UR10 (CB3)
source: >-
  Universal Robots, "DH parameters for calculations of kinematics and dynamics" (UR10 CB3:
  a, d, alpha, link masses and centres of mass); UR10 technical specifications (reach
  1300 mm, repeatability +-0.1 mm, joint ranges +-360 deg, speeds 120 deg/s base and
  shoulder, 180 deg/s elbow and wrists).
convention: dh
units: {length: mm, angle: deg}
joints:
  - {a: 0,      alpha: 90,  d: 127.3,   theta_offset: 0, min: -360, max: 360, max_velocity: 120, mass: 7.1,   com: [21, 0, 27]}
  - {a: -612,   alpha: 0,   d: 0,       theta_offset: 0, min: -360, max: 360, max_velocity: 120, mass: 12.7,  com: [380, 0, 158]}
  - {a: -572.3, alpha: 0,   d: 0,       theta_offset: 0, min: -360, max: 360, max_velocity: 180, mass: 4.27,  com: [240, 0, 68]}
  - {a: 0,      alpha: 90,  d: 163.941, theta_offset: 0, min: -360, max: 360, max_velocity: 180, mass: 2.0,   com: [0, 7, 18]}
  - {a: 0,      alpha: -90, d: 115.7,   theta_offset: 0, min: -360, max: 360, max_velocity: 180, mass: 2.0,   com: [0, 7, 18]}
  - {a: 0,      alpha: 0,   d: 92.2,    theta_offset: 0, min: -360, max: 360, max_velocity: 180, mass: 0.365, com: [0, 0, -26]}
joint_map: identity
base: {xyz: [0, 0, 0], rpy: [0, 0, 0]}   # base frame on the mounting face, on the axis 1 line
tool: {xyz: [0, 0, 0], rpy: [0, 0, 0]}   # the flange
repeatability_mm: 0.1
max_reach_mm: 1300
notes: "All joints 0: arm stretched along -x, flange at x -1184.3, y -256.141, z 11.6 mm."
