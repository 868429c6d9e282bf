"""Conservative fallback laws used when the SMPC cannot be trusted (solver fault, lost V2V data).

Both laws need only the ego's own sensors (speed, radar gap and range rate to the predecessor) and always
return a command inside ``[a_min, a_max]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class AccLaw:
    """Constant-time-gap ACC on own radar (the degraded mode): a larger gap than the platoon's.

    ``u = k_gap * (gap - (standstill + time_gap * v)) + k_rate * range_rate``; the gains are those of the
    classic linear CTG controller, with the gap term's authority capped so that a large gap does not make the
    car lunge forward.
    """

    standstill: float = 5.0  # m
    time_gap: float = 1.8  # s: larger than the platoon's 15 m at 17 m/s (0.9 s)
    k_gap: float = 0.23  # 1/s^2
    k_rate: float = 0.7  # 1/s
    max_gap_accel: float = 1.0  # m/s^2

    def command(self, v: float, gap: float, range_rate: float, a_min: float, a_max: float) -> float:
        if not (math.isfinite(v) and math.isfinite(gap) and math.isfinite(range_rate)):
            return a_min  # nothing sensible to follow: brake as hard as allowed
        gap_term = self.k_gap * (gap - (self.standstill + self.time_gap * max(v, 0.0)))
        u = min(gap_term, self.max_gap_accel) + self.k_rate * range_rate
        return min(max(u, a_min), a_max)


@dataclass(frozen=True)
class ControlledStop:
    """Brake to standstill at a comfortable, bounded deceleration (the last-resort mode)."""

    decel: float = -3.0  # m/s^2

    def command(self, v: float, a_min: float, a_max: float) -> float:
        if math.isfinite(v) and v <= 0.05:
            return min(max(0.0, a_min), a_max)
        return min(max(self.decel, a_min), a_max)
