"""Training, metrics and offline evaluation of the TFM and the CLM."""
