"""Alias of :mod:`hil_sim.campaigns.adaptation` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.campaigns import adaptation as _module

sys.modules[__name__] = _module
