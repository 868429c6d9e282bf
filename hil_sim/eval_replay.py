"""Alias of :mod:`hil_sim.campaigns.eval_replay` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.campaigns import eval_replay as _module

sys.modules[__name__] = _module
