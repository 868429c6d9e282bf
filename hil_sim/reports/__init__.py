"""Reports: the evaluation's markdown and figures, the calibration's plots (matplotlib imported lazily).
"""
