"""Estimation building blocks shared by the calibration, the VIO and the fusion: robust
losses and the robust scale (``robust``)."""
