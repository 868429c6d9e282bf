"""Alias of :mod:`hil_sim.campaigns.replay` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.campaigns import replay as _module

sys.modules[__name__] = _module
