"""Calibration engine (chapters 5-6): pure, no I/O."""
