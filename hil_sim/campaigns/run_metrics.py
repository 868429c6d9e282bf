"""Typed scalar views of one run's ``metrics.json`` (the JSON keys such as ``"accel_range.f1"`` stay the contract).

A :class:`MetricKey` names a metrics field and which part of it: a follower (``f1``, ``f2``...), a combination over
the followers (``min``, ``max``, ``mean``, ``total``), a sub-field (``median``, ``p99``, ``rmse_1s.v_leader``), or
nothing (a scalar already). ``str(key)`` is the JSON key. A :class:`Metric` is a per-follower field, so tables say
``ACCEL_RANGE.f(1)`` or ``MIN_GAP.min`` instead of typing the string. :data:`RUN_SCALARS` is the table of every
scalar a campaign aggregates (unit and description), :class:`RunMetrics` one run's values of them.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

_FOLLOWER = re.compile(r"f(\d+)")
COMBINATIONS = ("min", "max", "mean", "total")  # over the followers of a per-follower list


@dataclass(frozen=True)
class MetricKey:
    name: str  # the metrics.json field
    part: str = ""  # "fK", a combination, a sub-field, or "" (a scalar)

    def __str__(self) -> str:
        return f"{self.name}.{self.part}" if self.part else self.name

    @classmethod
    def parse(cls, text: str) -> MetricKey:
        name, _, part = text.partition(".")
        return cls(name, part)

    @property
    def follower(self) -> int | None:
        """K for a per-follower key ``fK``, else None."""
        m = _FOLLOWER.fullmatch(self.part)
        return int(m.group(1)) if m else None

    def value(self, metrics: Mapping[str, Any]) -> float | None:
        """This key's value in one run's metrics (None where it is missing or not finite)."""
        name, part = self.name, self.part
        if name == "prediction":  # nested: prediction.<score>.<variable>
            score, _, var = part.partition(".")
            return finite_number(((metrics.get("prediction") or {}).get(score) or {}).get(var))
        if name == "oscillation_transfer":
            ot = metrics.get("oscillation_transfer") or []
            return finite_number(ot[0]) if ot else None
        if name == "string_stability_gain":
            return finite_number((metrics.get("string_stability") or {}).get("peak_gain"))
        if name == "collisions":
            return finite_number(metrics.get("follower_collisions_whole_run"))
        if self == MIN_TTC.min:  # a missing TTC is an infinite one: it cannot be the minimum
            ttcs = [v for v in map(finite_number, metrics.get("min_ttc") or []) if v is not None]
            return min(ttcs) if ttcs else None
        value = metrics.get(name)
        if isinstance(value, dict):
            return finite_number(value.get(part))
        if not isinstance(value, list):
            return finite_number(value)
        k = self.follower
        if k is not None:
            return finite_number(value[k - 1]) if k <= len(value) else None
        nums = [finite_number(v) for v in value]
        if not nums or any(v is None for v in nums):
            return None  # a follower's missing value (an infinite 1/TTC at contact, say) may be the min or max
        finite = [v for v in nums if v is not None]
        if part == "min":
            return float(min(finite))
        if part == "max":
            return float(max(finite))
        if part == "mean":
            return float(sum(finite) / len(finite))
        if part == "total":
            return float(sum(finite))
        raise KeyError(f"{self}: {part!r} is neither a follower fK nor one of {', '.join(COMBINATIONS)}")


@dataclass(frozen=True)
class Metric:
    """A per-follower metrics field (a list, one entry per follower) and its keys."""

    name: str

    def f(self, k: int) -> MetricKey:
        """Follower ``k`` (1-based)."""
        return MetricKey(self.name, f"f{k}")

    # the combinations over the followers (COMBINATIONS): MIN_GAP.min, SOLVER_FAILURES.total, ...
    min = property(lambda self: MetricKey(self.name, "min"))
    max = property(lambda self: MetricKey(self.name, "max"))
    mean = property(lambda self: MetricKey(self.name, "mean"))
    total = property(lambda self: MetricKey(self.name, "total"))


def finite_number(x: Any) -> float | None:
    """``x`` as a float, or None if it is missing, a bool, not a number or not finite."""
    if x is None or isinstance(x, bool):
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


ACCEL_RANGE = Metric("accel_range")
FFT_MEAN_MAGNITUDE = Metric("fft_mean_magnitude")
FFT_MEAN_FREQUENCY = Metric("fft_mean_frequency")
MIN_PS = Metric("min_ps")
MEAN_PS = Metric("mean_ps")
MAX_INVERSE_TTC = Metric("max_inverse_ttc")
MIN_TTC = Metric("min_ttc")
SOLVER_FAILURES = Metric("solver_failures")
MIN_GAP = Metric("min_gap")
RMS_JERK = Metric("rms_jerk")
TIME_BELOW_SAFETY_GAP = Metric("time_below_safety_gap")
COLLISIONS = Metric("collisions")  # the whole run's follower contacts (``follower_collisions_whole_run``)
OSCILLATION_TRANSFER = MetricKey("oscillation_transfer")  # O_t of the first follower pair
STRING_STABILITY_GAIN = MetricKey("string_stability_gain")  # ``string_stability.peak_gain``
COMPUTE_TIME_MEDIAN = MetricKey("compute_time_us", "median")
COMPUTE_TIME_P99 = MetricKey("compute_time_us", "p99")
TREE_DEPTH_MEDIAN = MetricKey("tree_depth", "median")
DEADLINE_MISSES = MetricKey("deadline_misses")


def prediction(score: str, variable: str) -> MetricKey:
    """The leader model's online 1 s-ahead quality: ``prediction.<score>.<variable>``."""
    return MetricKey("prediction", f"{score}.{variable}")


@dataclass(frozen=True)
class Scalar:
    key: MetricKey
    unit: str
    description: str


# Every scalar a campaign aggregates, in table order.
RUN_SCALARS: tuple[Scalar, ...] = (
    Scalar(ACCEL_RANGE.f(1), "m/s²", "acceleration range, follower 1"),
    Scalar(ACCEL_RANGE.f(2), "m/s²", "acceleration range, follower 2"),
    Scalar(FFT_MEAN_MAGNITUDE.f(1), "m/s²", "mean FFT magnitude of acceleration, follower 1"),
    Scalar(FFT_MEAN_MAGNITUDE.f(2), "m/s²", "mean FFT magnitude of acceleration, follower 2"),
    Scalar(FFT_MEAN_MAGNITUDE.mean, "m/s²", "mean FFT magnitude, mean of the followers"),
    Scalar(FFT_MEAN_FREQUENCY.f(1), "Hz", "magnitude-weighted mean frequency, follower 1"),
    Scalar(FFT_MEAN_FREQUENCY.f(2), "Hz", "magnitude-weighted mean frequency, follower 2"),
    Scalar(FFT_MEAN_FREQUENCY.mean, "Hz", "magnitude-weighted mean frequency, mean of the followers"),
    Scalar(MIN_PS.f(1), "", "minimum P_s, follower 1"),
    Scalar(MIN_PS.f(2), "", "minimum P_s, follower 2"),
    Scalar(MIN_PS.min, "", "minimum P_s, lower of the followers"),
    Scalar(MEAN_PS.mean, "", "time-mean P_s, mean of the followers"),
    Scalar(MAX_INVERSE_TTC.max, "1/s", "peak 1/TTC, higher of the followers"),
    Scalar(MIN_TTC.f(1), "s", "minimum TTC, follower 1 (runs whose gap never closed left out)"),
    Scalar(MIN_TTC.f(2), "s", "minimum TTC, follower 2 (runs whose gap never closed left out)"),
    Scalar(MIN_TTC.min, "s",
           "minimum TTC, lower of the followers (a follower whose gap never closed does not count)"),
    Scalar(SOLVER_FAILURES.total, "", "steps whose compiled solve failed, both followers"),
    Scalar(MIN_GAP.f(1), "m", "minimum following distance, follower 1"),
    Scalar(MIN_GAP.f(2), "m", "minimum following distance, follower 2"),
    Scalar(MIN_GAP.min, "m", "minimum following distance, lower of the followers"),
    Scalar(OSCILLATION_TRANSFER, "", "O_t = accel range follower 2 / follower 1"),
    Scalar(STRING_STABILITY_GAIN, "", "peak |A2(f)/A1(f)| (Welch H1)"),
    Scalar(RMS_JERK.f(1), "m/s³", "RMS jerk, follower 1"),
    Scalar(RMS_JERK.f(2), "m/s³", "RMS jerk, follower 2"),
    Scalar(TIME_BELOW_SAFETY_GAP.total, "s", "time with a gap below the safety gap, both followers"),
    Scalar(COLLISIONS.total, "", "follower contacts over the whole run"),
    Scalar(COMPUTE_TIME_MEDIAN, "µs", "node step time (Python node + compiled step), median"),
    Scalar(COMPUTE_TIME_P99, "µs", "node step time, 99th percentile"),
    Scalar(TREE_DEPTH_MEDIAN, "steps", "scenario-tree depth, median over steps"),
    Scalar(DEADLINE_MISSES, "", "steps over the compute budget"),
    Scalar(prediction("rmse_1s", "v_leader"), "m/s", "leader speed 1 s ahead: RMSE of the tree's mean"),
    Scalar(prediction("rmse_1s", "radar_gap"), "m", "leader radar gap 1 s ahead: RMSE of the tree's mean"),
    Scalar(prediction("nll_1s", "v_leader"), "nats", "leader speed 1 s ahead: mean NLL (SDHL)"),
    Scalar(prediction("nll_1s", "radar_gap"), "nats", "leader radar gap 1 s ahead: mean NLL (SDHL)"),
    Scalar(prediction("coverage90_1s", "v_leader"), "", "leader speed 1 s ahead: inside the central 90 % (SDHL)"),
    Scalar(prediction("coverage90_1s", "radar_gap"), "",
           "leader radar gap 1 s ahead: inside the central 90 % (SDHL)"),
)


@dataclass(frozen=True)
class RunMetrics:
    """One run's values of :data:`RUN_SCALARS`, by typed key; :meth:`as_dict` is the JSON form."""

    values: Mapping[MetricKey, float | None]

    @classmethod
    def of(cls, metrics: Mapping[str, Any]) -> RunMetrics:
        return cls({s.key: s.key.value(metrics) for s in RUN_SCALARS})

    def __getitem__(self, key: MetricKey) -> float | None:
        return self.values[key]

    def as_dict(self) -> dict[str, float | None]:
        return {str(k): v for k, v in self.values.items()}
