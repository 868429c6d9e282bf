"""The measured state of one follower at one control step, and its strict validation from JSON.

Field names follow the ``sdhl solve`` contract (DESIGN.md): ``ego {v, a}``, ``leader {v, a, gap_to_ego,
radar_gap, radar_range_rate}`` (and the optional ``hv_accel``, the background HV's measured acceleration, 0 when
absent), ``predecessor {v, a, gap, plan}``. For follower 1 the predecessor is the leader;
its object may then be omitted (the leader's speed, acceleration and gap are used).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Mapping

from .config import finite_number
from .errors import ConfigError

# Physical plausibility limits of the inputs (beyond them the input is rejected, not clipped).
MAX_SPEED = 70.0  # m/s
MAX_ABS_ACCEL = 20.0  # m/s^2
MAX_GAP = 1000.0  # m
MAX_FOLLOWERS = 64


@dataclass(frozen=True, slots=True)
class ControllerInput:
    follower_index: int
    v: float  # ego speed
    a: float  # ego acceleration
    v_leader: float
    a_leader: float
    gap_to_leader: float  # h_L: ego front bumper to leader rear bumper
    leader_radar_gap: float  # s: leader to background HV
    leader_range_rate: float  # ds/dt = v_HV - v_L
    v_pred: float
    a_pred: float
    gap_pred: float  # h_P: ego radar gap to its predecessor
    pred_plan: tuple[float, ...] = ()
    # the background HV's acceleration as measured (driver_model.WindowSlope of v_L + range rate); 0 when unknown
    hv_accel: float = 0.0

    def validate(self) -> "ControllerInput":
        """Range-check every field (used for values that did not come through :func:`from_json`)."""
        _index(self.follower_index, "follower_index")
        for name, value, lo, hi in (
            ("ego.v", self.v, 0.0, MAX_SPEED),
            ("ego.a", self.a, -MAX_ABS_ACCEL, MAX_ABS_ACCEL),
            ("leader.v", self.v_leader, 0.0, MAX_SPEED),
            ("leader.a", self.a_leader, -MAX_ABS_ACCEL, MAX_ABS_ACCEL),
            ("leader.gap_to_ego", self.gap_to_leader, 0.0, MAX_GAP),
            ("leader.radar_gap", self.leader_radar_gap, 0.0, MAX_GAP),
            ("leader.radar_range_rate", self.leader_range_rate, -MAX_SPEED, MAX_SPEED),
            ("leader.hv_accel", self.hv_accel, -MAX_ABS_ACCEL, MAX_ABS_ACCEL),
            ("predecessor.v", self.v_pred, 0.0, MAX_SPEED),
            ("predecessor.a", self.a_pred, -MAX_ABS_ACCEL, MAX_ABS_ACCEL),
            ("predecessor.gap", self.gap_pred, 0.0, MAX_GAP),
        ):
            _ranged(value, name, lo, hi)
        for i, p in enumerate(self.pred_plan):
            _ranged(p, f"predecessor.plan[{i}]", -MAX_ABS_ACCEL, MAX_ABS_ACCEL)
        return self


def _ranged(value: Any, field: str, lo: float, hi: float) -> float:
    value = finite_number(field, value)
    if not lo <= value <= hi:
        raise ConfigError(field, f"must be in [{lo:g}, {hi:g}], got {value:g}")
    return value


def _index(value: Any, field: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(field, f"must be an integer >= 1, got {value!r}")
    if not 1 <= value <= MAX_FOLLOWERS:
        raise ConfigError(field, f"must be in [1, {MAX_FOLLOWERS}], got {value}")
    return value


def _object(data: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    if key not in data:
        raise ConfigError(key, "missing")
    obj = data[key]
    if not isinstance(obj, Mapping):
        raise ConfigError(key, "must be a JSON object")
    return obj


def _field(obj: Mapping[str, Any], parent: str, key: str, lo: float, hi: float) -> float:
    name = f"{parent}.{key}"
    if key not in obj:
        raise ConfigError(name, "missing")
    return _ranged(obj[key], name, lo, hi)


def from_mapping(data: Any) -> ControllerInput:
    """Validate a decoded ``sdhl solve`` state; every error names the offending field."""
    if not isinstance(data, Mapping):
        raise ConfigError("state", "must be a JSON object")
    if "follower_index" not in data:
        raise ConfigError("follower_index", "missing")
    k = _index(data["follower_index"], "follower_index")
    ego = _object(data, "ego")
    v = _field(ego, "ego", "v", 0.0, MAX_SPEED)
    a = _field(ego, "ego", "a", -MAX_ABS_ACCEL, MAX_ABS_ACCEL)
    leader = _object(data, "leader")
    v_l = _field(leader, "leader", "v", 0.0, MAX_SPEED)
    a_l = _field(leader, "leader", "a", -MAX_ABS_ACCEL, MAX_ABS_ACCEL)
    gap_l = _field(leader, "leader", "gap_to_ego", 0.0, MAX_GAP)
    s = _field(leader, "leader", "radar_gap", 0.0, MAX_GAP)
    rr = _field(leader, "leader", "radar_range_rate", -MAX_SPEED, MAX_SPEED)
    a_hv = _field(leader, "leader", "hv_accel", -MAX_ABS_ACCEL, MAX_ABS_ACCEL) if "hv_accel" in leader else 0.0
    if "predecessor" in data or k > 1:
        pred = _object(data, "predecessor")
        v_p = _field(pred, "predecessor", "v", 0.0, MAX_SPEED)
        a_p = _field(pred, "predecessor", "a", -MAX_ABS_ACCEL, MAX_ABS_ACCEL)
        gap_p = _field(pred, "predecessor", "gap", 0.0, MAX_GAP)
        plan_raw = pred.get("plan", [])
        if plan_raw is None:
            plan_raw = []
        if not isinstance(plan_raw, list):
            raise ConfigError("predecessor.plan", "must be a list of numbers")
        plan = tuple(_ranged(p, f"predecessor.plan[{i}]", -MAX_ABS_ACCEL, MAX_ABS_ACCEL)
                     for i, p in enumerate(plan_raw))
    else:
        v_p, a_p, gap_p, plan = v_l, a_l, gap_l, ()
    return ControllerInput(k, v, a, v_l, a_l, gap_l, s, rr, v_p, a_p, gap_p, plan, a_hv)


def from_json(text: str) -> ControllerInput:
    try:
        data = json.loads(text, parse_constant=lambda c: float(c))
    except ValueError as exc:
        raise ConfigError("state", f"malformed JSON: {exc}") from None
    return from_mapping(data)
