"""Files at the edges of the product: the measurements table (``measurements``), the
controller's joint stream (``joint_stream``), EuRoC camera + IMU logs (``euroc``) and TUM
pose files (``tum``). Readers check units and name the file, row and column of bad input."""
