"""From a calibrated model to what the controller runs: joint-space correction of targets
(``targets``: the two models in ``models``, the solvers in ``solve`` with the calibrated model's
evaluations near their start in ``near``, the checks and refusals in ``checks``, backlash states
in ``backlash``), LIN moves between corrected points
(``lin``), planned jobs (``jobs``), offline compensation tables (``table``) and robot
programs (``export``: KUKA KRL, ABB RAPID, CSV)."""
