"""Alias of :mod:`hil_sim.traffic.metrics` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.traffic import metrics as _module

sys.modules[__name__] = _module
