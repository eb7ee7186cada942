"""From a calibrated model to what the controller runs: joint-space correction of targets
and jobs (``joint_space``), offline compensation tables (``table``) and robot programs
(``export``: KUKA KRL, ABB RAPID, CSV)."""
