"""Alias of :mod:`hil_sim.harness.state_stream` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.harness import state_stream as _module

sys.modules[__name__] = _module
