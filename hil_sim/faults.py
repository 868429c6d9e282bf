"""Alias of :mod:`hil_sim.harness.faults` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.harness import faults as _module

sys.modules[__name__] = _module
