"""Alias of :mod:`hil_sim.calib.calib_family` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.calib import calib_family as _module

sys.modules[__name__] = _module
