"""Alias of :mod:`hil_sim.reports.calib_plots` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.reports import calib_plots as _module

sys.modules[__name__] = _module
