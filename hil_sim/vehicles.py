"""Alias of :mod:`hil_sim.traffic.vehicles` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.traffic import vehicles as _module

sys.modules[__name__] = _module
