"""What runs on a real cell: readers (``io``), the camera as an instrument (``vision``),
tracker calibration (``calibration``), visual-inertial estimation (``vio``), camera + IMU
calibration in a Drake MathematicalProgram (``fusion``), correction, tables and robot
programs (``correction``), attribution and reports, and the `compensate` CLI (``cli``,
one thin module per command in ``commands``). Apart: the simulated reference cell
(``cell``), which only the studies (``studies``) and the simulate / demo / study commands
import. The top layer: it may import every other package."""
