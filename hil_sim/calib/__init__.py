"""Calibration of the driver model on recorded pairs: data loading, the one-step and trajectory objectives,
the model family comparison.
"""
