"""Alias of :mod:`hil_sim.calib.calibration` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.calib import calibration as _module

sys.modules[__name__] = _module
