"""Robot calibration from positions (laser tracker) or poses: the layered error model's
identification with identifiability analysis, robust fitting and layer selection
(``identification``), and the choice of calibration poses (``pose_planning``)."""
