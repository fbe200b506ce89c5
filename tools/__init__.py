"""Sweeps and analyses of trained runs and evaluations, each run as ``python tools/<name>.py``."""
