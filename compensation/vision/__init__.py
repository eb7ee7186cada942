"""The camera as a measuring instrument: camera model and AprilTag detection (``camera``),
tag boards and calibration targets (``boards``), the detection front end of a log
(``frontend``), intrinsic calibration (``intrinsics``) and camera-to-flange hand-eye
(``handeye``). Math takes arrays; images and logs are read by ``compensation.io``."""
