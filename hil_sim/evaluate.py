"""Alias of :mod:`hil_sim.campaigns.evaluate` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.campaigns import evaluate as _module

sys.modules[__name__] = _module
