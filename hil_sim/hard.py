"""Alias of :mod:`hil_sim.campaigns.hard` (the module moved; this name stays, the same module object);
``python -m hil_sim.hard`` still runs its command line."""

import sys

from hil_sim.campaigns import hard as _module

if __name__ == "__main__":
    raise SystemExit(_module.main())
sys.modules[__name__] = _module
