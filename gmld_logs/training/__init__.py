"""What is made for and from training: data roots, weight export, run progress, calibration."""
