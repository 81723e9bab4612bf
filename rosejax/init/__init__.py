"""Start-up: self-calibration and the two-view initialisation."""
