"""Alias of :mod:`hil_sim.reports.report` (the module moved; this name stays, the same module object)."""

import sys

from hil_sim.reports import report as _module

sys.modules[__name__] = _module
