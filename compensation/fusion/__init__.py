"""Calibration of the robot from camera + IMU + encoders in one Drake MathematicalProgram
(``program``), and the choice of the board views to record (``board_poses``)."""
