"""Estimation building blocks shared by the calibration, the VIO and the fusion: robust
losses and the robust scale (``robust``), k-fold layer selection (``selection``: folds by
whole poses or stops, spatial blocks, backward elimination with the caller's rule), the
Levenberg-Marquardt step acceptance (``damped``)."""
