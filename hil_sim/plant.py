"""Alias of :mod:`hil_sim.harness.plant` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.harness import plant as _module

sys.modules[__name__] = _module
