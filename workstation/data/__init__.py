"""Recorded episodes, the calibration set, and training windows built from them."""
