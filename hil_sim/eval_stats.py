"""Alias of :mod:`hil_sim.campaigns.eval_stats` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.campaigns import eval_stats as _module

sys.modules[__name__] = _module
