"""Fault injection for the SIL: a schedule of faults, and the injector that applies it to one run.

A :class:`FaultSchedule` is data (TOML or JSON, see docs/faults.md): a name, a seed and a list of faults, each with
a ``kind`` (one of :data:`FAULT_CLASSES`), a time window ``[start, end)`` in simulated seconds and its parameters.
Frame and sensor faults pick their messages by DBC name pattern (``fnmatch``: ``"LeaderState"``,
``"EgoSensors_2"``, ``"Vehicle*_1"``); plant and solver faults pick followers.

Where each class acts (the simulator reaches the controllers only through these, never through their state):

* frame faults -- ``drop``, ``burst``, ``delay`` (with ``jitter``), ``duplicate``, ``replay``, ``corrupt``,
  ``spoof``, ``stuck`` -- act on frames between a sender and the bus: the vehicles' frames
  (:meth:`FaultInjector.transmit`), and the frames each node sends, through the :class:`FaultyBus` (a
  ``can.BusABC``) its runner is given (so a predecessor's ``VehiclePlan`` or a command can be attacked too). The
  SIL is lock-step per period, so a delay is in (whole or fractional) periods: a frame sent at ``t`` with delay
  ``d`` arrives at ``t + d * dt`` and is delivered at the start of the first step at or after that time, before
  that step's own frames. A ``spoof`` or ``stuck`` frame carries a valid E2E CRC and the counter the genuine
  frame would have carried: the attacker knows the scheme and tracks the counter.
* sensor faults -- ``noise``, ``bias`` -- act on the vehicle's sensor values before encoding, so every message
  that carries a sensor value (the speed in ``EgoSensors_k`` and ``VehicleState_k``) carries the same fault.
* plant fault -- ``actuator_lag`` -- the simulated followers' true lag ``tau_a`` differs from the controller's.
* solver faults -- ``solver_timeout`` (a step that takes ``duration_ms``), ``solver_nonfinite`` (NaN output) --
  act in a :class:`FaultyController`, the chosen follower's controller wrapped (its public interface, delegated),
  which its node is built with. A timeout is *reported* by default: the node is built with a
  :class:`SkewedClock` that the wrapper advances by ``duration_ms`` during the step, so the run stays reproducible
  on a loaded machine; ``how = "sleep"`` stalls for real (the node's wall clock sees it; the lock-step runner,
  which checks CPU time, does not).

The SIL builds every node through these seams (:meth:`FaultInjector.node_clock`, :meth:`~FaultInjector.controller`,
:meth:`~FaultInjector.bus`); nothing of the runtime is patched.

Randomness is seeded: fault ``i`` of a schedule draws from ``numpy.random.default_rng([schedule.seed, run_seed,
i])``, so a run is reproducible and adding a fault does not change the draws of the others.

The injector records, per fault, its *onset* (the first time it actually altered something: dropped, held back,
changed or replaced a frame, changed a sensor value, slowed the plant, broke a solve) and what it did; with the
evidence the SIL collects from the nodes (:meth:`FaultInjector.report`) it gives each fault's detection latency.
"""

from __future__ import annotations

import copy
import dataclasses
import fnmatch
import heapq
import itertools
import json
import math
import re
import time
import tomllib
from collections import Counter, deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

import can_dbc
from sdhl_runtime.errors import ConfigError
from sdhl_runtime.solver import StepResult

FRAME_CLASSES = ("drop", "burst", "delay", "duplicate", "replay", "corrupt", "spoof", "stuck")
SENSOR_CLASSES = ("noise", "bias")
PLANT_CLASSES = ("actuator_lag",)
SOLVER_CLASSES = ("solver_timeout", "solver_nonfinite")
FAULT_CLASSES: tuple[str, ...] = FRAME_CLASSES + SENSOR_CLASSES + PLANT_CLASSES + SOLVER_CLASSES
EXPECTATIONS = ("detect", "tolerate")
SPOOF_MODES = ("replace", "inject")
NONFINITE_WHERE = ("all", "u0", "plan")
TIMEOUT_HOW = ("report", "sleep")
SENSOR_SIGNALS = ("position", "speed", "accel", "radar_gap", "radar_range_rate")
# Evidence seen after a fault's end still belongs to it for this long (s): a loss is only declared after
# ``lost_periods`` (1 s), and delayed frames arrive after the window.
DETECTION_GRACE = 1.0
# What may reveal each group of classes (prefixes of the SIL's evidence names). A deadline flag (wall-clock jitter
# of a shared machine) or a solver's own occasional max_iter fallback says nothing about a frame or a sensor.
_DATA_EVIDENCE = ("rejected:", "frames_lost", "flag:LEADER_LOST", "flag:PREDECESSOR_LOST", "flag:EGO_LOST", "mode:",
                  "missed_command", "actuator_mismatch")
RELEVANT_EVIDENCE: dict[str, tuple[str, ...]] = {
    **{k: _DATA_EVIDENCE for k in FRAME_CLASSES + SENSOR_CLASSES},
    "actuator_lag": ("actuator_mismatch", "rejected:"),
    "solver_timeout": ("flag:SOLVER_FAULT", "flag:DEADLINE_MISS", "mode:"),
    "solver_nonfinite": ("flag:SOLVER_FAULT", "mode:"),
}

_DBC_NAMES: tuple[str, ...] = tuple(can_dbc.message_name(i) for i in can_dbc.frame_ids())
_NAME_RE = re.compile(r"^(?P<base>[A-Za-z]+)(?:_(?P<index>[0-9]+))?$")
_SENSOR_BASES = {"LeaderState", "LeaderRadar", "LeaderPosition", "EgoSensors", "EgoRangeRate", "VehicleState",
                 "VehiclePosition"}


def _snake(name: str) -> str:
    """``RadarGap`` -> ``radar_gap`` (DBC signal names are accepted for the typed messages' field names)."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def _signal_ranges() -> dict[str, dict[str, tuple[float, float]]]:
    db = can_dbc.load_database()
    return {m.name: {_snake(s.name): (float(s.minimum), float(s.maximum)) for s in m.signals
                     if s.minimum is not None and s.maximum is not None} for m in db.messages}


_RANGES = _signal_ranges()
_MESSAGE_FIELDS: dict[str, tuple[str, ...]] = {}
for _name in _DBC_NAMES:
    _base = _NAME_RE.match(_name)["base"]  # type: ignore[index]
    _type = next(t for t in can_dbc.MESSAGE_TYPES if t.__name__ == _base)
    _MESSAGE_FIELDS[_name] = tuple(f.name for f in dataclasses.fields(_type) if f.name != "index")


def _split(name: str) -> tuple[str, int | None]:
    m = _NAME_RE.match(name)
    assert m is not None  # every DBC name matches (can_dbc checks it at import)
    return m["base"], (int(m["index"]) if m["index"] is not None else None)


# --- the schedule ------------------------------------------------------------------------------------------

# kind -> parameter -> default (the default's type is the parameter's type; dicts map signal -> number)
_PARAMS: dict[str, dict[str, Any]] = {
    "drop": {"p": 1.0},
    "burst": {"p": 0.05, "length": 0.5},
    "delay": {"delay": 1.0, "jitter": 0.0},
    "duplicate": {"p": 1.0, "copies": 1},
    "replay": {"p": 1.0, "age": 1.3},
    "corrupt": {"p": 1.0, "bits": 1},
    "spoof": {"mode": "replace", "set": {}, "offset": {}, "scale": {}, "ramp": {}},
    "stuck": {},
    "noise": {"std": {}},
    "bias": {"offset": {}},
    "actuator_lag": {"tau_a": 0.8},
    "solver_timeout": {"p": 1.0, "duration_ms": 60.0, "how": "report"},
    "solver_nonfinite": {"p": 1.0, "where": "all"},
}
_COMMON = ("kind", "start", "end", "messages", "followers", "label", "expect")


@dataclass(frozen=True)
class FaultSpec:
    """One fault: ``kind``, window ``[start, end)`` (s), messages (patterns) or followers, and parameters."""

    kind: str
    start: float = 0.0
    end: float = math.inf
    messages: tuple[str, ...] = ()
    followers: tuple[int, ...] = ()
    params: Mapping[str, Any] = field(default_factory=dict)
    label: str = ""
    expect: str = "detect"  # "tolerate": by design the controller rides through it silently

    def active(self, t: float) -> bool:
        return self.start - 1e-9 <= t < self.end - 1e-9

    def matches(self, name: str) -> bool:
        return any(fnmatch.fnmatchcase(name, pattern) for pattern in self.messages)

    @property
    def matched(self) -> tuple[str, ...]:
        return tuple(n for n in _DBC_NAMES if self.matches(n))

    def to_mapping(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind, "label": self.label, "start": self.start}
        if math.isfinite(self.end):
            out["end"] = self.end
        if self.messages:
            out["messages"] = list(self.messages)
        if self.followers:
            out["followers"] = list(self.followers)
        out["expect"] = self.expect
        out.update({k: (dict(v) if isinstance(v, Mapping) else v) for k, v in self.params.items()})
        return out


@dataclass(frozen=True)
class FaultSchedule:
    """A named list of faults with a seed; ``faults`` may be empty (a clean reference run)."""

    name: str
    faults: tuple[FaultSpec, ...] = ()
    seed: int = 0
    description: str = ""

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(f.kind for f in self.faults))

    def to_mapping(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description, "seed": self.seed,
                "faults": [f.to_mapping() for f in self.faults]}


def _number(value: Any, where: str, lo: float = -math.inf, hi: float = math.inf, *, integer: bool = False,
            lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and not isinstance(value, int)):
        raise ConfigError(where, f"must be {'an integer' if integer else 'a number'}, got {value!r}")
    if not math.isfinite(value) and not (value == math.inf and hi == math.inf):
        raise ConfigError(where, f"must be finite, got {value!r}")
    if value < lo or value > hi or (lo_open and value <= lo):
        raise ConfigError(where, f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {value!r}")
    return value


def _signals(value: Any, where: str, allowed: Sequence[str], *, lists: bool = False) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(where, f"must be a table of signal = number, got {value!r}")
    out: dict[str, Any] = {}
    for raw, v in value.items():
        name = _snake(str(raw))
        if name not in allowed:
            raise ConfigError(f"{where}.{raw}", f"not a signal of the chosen messages; valid: {', '.join(allowed)}")
        if lists and isinstance(v, list):
            out[name] = tuple(_number(x, f"{where}.{raw}[{i}]") for i, x in enumerate(v))
        else:
            out[name] = _number(v, f"{where}.{raw}")
    return out


def spec_from_mapping(data: Any, where: str = "fault") -> FaultSpec:
    """Validate one fault of a schedule; every error names the field (``faults[2].p: must be in [0, 1] ...``)."""
    if not isinstance(data, Mapping):
        raise ConfigError(where, "must be a table (TOML) / object (JSON)")
    kind = data.get("kind")
    if kind not in _PARAMS:
        raise ConfigError(f"{where}.kind", f"must be one of {', '.join(FAULT_CLASSES)}, got {kind!r}")
    known = set(_COMMON) | set(_PARAMS[kind])
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}",
                          f"unknown field for kind {kind!r}; valid: {', '.join(sorted(known - {'kind'}))}")
    start = float(_number(data.get("start", 0.0), f"{where}.start", 0.0))
    end = float(_number(data.get("end", math.inf), f"{where}.end", 0.0))
    if end <= start:
        raise ConfigError(f"{where}.end", f"must be after start = {start:g} s, got {end:g}")
    expect = data.get("expect", "detect")
    if expect not in EXPECTATIONS:
        raise ConfigError(f"{where}.expect", f"must be one of {', '.join(EXPECTATIONS)}, got {expect!r}")
    label = data.get("label", kind)
    if not isinstance(label, str):
        raise ConfigError(f"{where}.label", f"must be a string, got {label!r}")

    messages: tuple[str, ...] = ()
    followers: tuple[int, ...] = ()
    if kind in FRAME_CLASSES or kind in SENSOR_CLASSES:
        raw = data.get("messages")
        if isinstance(raw, str):
            raw = [raw]
        if not isinstance(raw, list) or not raw or not all(isinstance(p, str) for p in raw):
            raise ConfigError(f"{where}.messages", "needs a list of DBC message name patterns, e.g. [\"LeaderState\"]")
        for i, pattern in enumerate(raw):
            hits = [n for n in _DBC_NAMES if fnmatch.fnmatchcase(n, pattern)]
            if not hits:
                raise ConfigError(f"{where}.messages[{i}]",
                                  f"{pattern!r} matches no DBC message (e.g. LeaderState, EgoSensors_1, Vehicle*_2)")
            if kind in SENSOR_CLASSES and any(_split(n)[0] not in _SENSOR_BASES for n in hits):
                raise ConfigError(f"{where}.messages[{i}]",
                                  f"{pattern!r} matches a message that carries no sensor value (noise and bias act on "
                                  "Leader*, EgoSensors_k, EgoRangeRate_k, VehicleState_k, VehiclePosition_k)")
        messages = tuple(raw)
        if "followers" in data:
            raise ConfigError(f"{where}.followers", f"not used by kind {kind!r} (it picks messages)")
    else:
        if "messages" in data:
            raise ConfigError(f"{where}.messages", f"not used by kind {kind!r} (it picks followers)")
        raw_f = data.get("followers", [1] if kind in SOLVER_CLASSES else [])
        if isinstance(raw_f, int) and not isinstance(raw_f, bool):
            raw_f = [raw_f]
        if not isinstance(raw_f, list):
            raise ConfigError(f"{where}.followers", f"must be a list of follower numbers, got {raw_f!r}")
        followers = tuple(int(_number(k, f"{where}.followers[{i}]", 1, can_dbc.MAX_FOLLOWERS, integer=True))
                          for i, k in enumerate(raw_f))

    params: dict[str, Any] = {}
    fields_of = sorted({f for n in _DBC_NAMES if any(fnmatch.fnmatchcase(n, p) for p in messages)
                        for f in _MESSAGE_FIELDS[n]})
    for name, default in _PARAMS[kind].items():
        value = data.get(name, default)
        w = f"{where}.{name}"
        if name == "p":
            params[name] = float(_number(value, w, 0.0, 1.0))
        elif name in ("length", "age"):
            params[name] = float(_number(value, w, 0.0, 3600.0, lo_open=True))
        elif name in ("delay", "jitter"):
            params[name] = float(_number(value, w, 0.0, 100.0))
        elif name == "copies":
            params[name] = int(_number(value, w, 1, 10, integer=True))
        elif name == "bits":
            params[name] = int(_number(value, w, 1, 64, integer=True))
        elif name == "tau_a":
            params[name] = float(_number(value, w, 0.0, 10.0, lo_open=True))
        elif name == "duration_ms":
            params[name] = float(_number(value, w, 0.0, 10_000.0))
        elif name == "mode":
            if value not in SPOOF_MODES:
                raise ConfigError(w, f"must be one of {', '.join(SPOOF_MODES)}, got {value!r}")
            params[name] = value
        elif name == "where":
            if value not in NONFINITE_WHERE:
                raise ConfigError(w, f"must be one of {', '.join(NONFINITE_WHERE)}, got {value!r}")
            params[name] = value
        elif name == "how":
            if value not in TIMEOUT_HOW:
                raise ConfigError(w, f"must be one of {', '.join(TIMEOUT_HOW)}, got {value!r}")
            params[name] = value
        elif kind == "spoof":
            params[name] = _signals(value, w, fields_of, lists=(name == "set"))
        elif kind in SENSOR_CLASSES:
            params[name] = _signals(value, w, SENSOR_SIGNALS)
            if name == "std" and any(s < 0 for s in params[name].values()):
                raise ConfigError(w, "a standard deviation must be >= 0")
    if kind == "spoof" and not any(params[n] for n in ("set", "offset", "scale", "ramp")):
        raise ConfigError(f"{where}.offset", "a spoof needs at least one of set, offset, scale, ramp")
    if kind in SENSOR_CLASSES and not params["std" if kind == "noise" else "offset"]:
        raise ConfigError(f"{where}.{'std' if kind == 'noise' else 'offset'}", "needs at least one signal")
    return FaultSpec(kind=kind, start=start, end=end, messages=messages, followers=followers, params=params,
                     label=label, expect=expect)


def schedule_from_mapping(data: Any, source: str = "schedule") -> FaultSchedule:
    """Validate a decoded schedule ``{"name", "description", "seed", "faults": [...]}``."""
    if not isinstance(data, Mapping):
        raise ConfigError(source, "must be a table / object with a 'faults' list")
    unknown = sorted(set(data) - {"name", "description", "seed", "faults"})
    if unknown:
        raise ConfigError(f"{source}: {unknown[0]}", "unknown field; valid: name, description, seed, faults")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{source}: name", f"must be a non-empty string, got {name!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ConfigError(f"{source}: description", "must be a string")
    seed = int(_number(data.get("seed", 0), f"{source}: seed", 0, 2**63 - 1, integer=True))
    faults = data.get("faults", [])
    if not isinstance(faults, list):
        raise ConfigError(f"{source}: faults", "must be a list ([[faults]] tables in TOML)")
    return FaultSchedule(name=name, description=description, seed=seed,
                         faults=tuple(spec_from_mapping(f, f"{source}: faults[{i}]") for i, f in enumerate(faults)))


def load_schedule(path: str | Path) -> FaultSchedule:
    """A schedule from a ``.toml`` or ``.json`` file (``--faults FILE``)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError("--faults", f"file not found: {path}") from None
    except OSError as exc:
        raise ConfigError("--faults", f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(raw)
        elif path.suffix.lower() == ".toml":
            data = tomllib.loads(raw.decode())
        else:
            raise ConfigError("--faults", f"{path}: need a .toml or .json file")
    except (ValueError, UnicodeDecodeError) as exc:  # tomllib.TOMLDecodeError and JSONDecodeError are ValueErrors
        raise ConfigError("--faults", f"{path}: malformed: {exc}") from None
    return schedule_from_mapping(data, source=path.name)


def load_schedules(directory: str | Path) -> list[FaultSchedule]:
    """Every ``*.toml`` and ``*.json`` schedule in ``directory``, by file name (``sdhl campaign --faults DIR``)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ConfigError("--faults", f"not a directory: {directory}")
    files = sorted(p for p in directory.iterdir() if p.suffix.lower() in (".toml", ".json"))
    if not files:
        raise ConfigError("--faults", f"no .toml or .json schedule in {directory}")
    schedules = [load_schedule(p) for p in files]
    names = Counter(s.name for s in schedules)
    dup = [n for n, c in names.items() if c > 1]
    if dup:
        raise ConfigError("--faults", f"two schedules in {directory} are named {dup[0]!r}")
    return schedules


# The default campaign: one schedule per class (two for delay, spoof and noise), timed for the paper's manoeuvres
# (10 s of cruise, then the Case 1 oscillation or the Case 2 braking). docs/faults/*.toml hold the same, as files.
BUILTIN: tuple[dict[str, Any], ...] = (
    {"name": "none", "description": "No fault: the clean reference; every evidence here is a false alarm."},
    {"name": "drop", "description": "Random loss of 30 % of the leader's frames.",
     "faults": [{"kind": "drop", "messages": ["Leader*"], "start": 10.0, "end": 30.0, "p": 0.3}]},
    {"name": "burst", "description": "Bursts of 0.6 s lost on the V2V link from follower 1 to follower 2.",
     "faults": [{"kind": "burst", "messages": ["VehicleState_1", "VehiclePlan_1"], "start": 10.0, "end": 30.0,
                 "p": 0.1, "length": 0.6}]},
    {"name": "delay", "description": "The leader's frames arrive 2 periods late.",
     "faults": [{"kind": "delay", "messages": ["Leader*"], "start": 10.0, "end": 30.0, "delay": 2.0}]},
    {"name": "jitter", "description": "The leader's frames arrive 0..2 periods late (reordering).",
     "faults": [{"kind": "delay", "messages": ["Leader*"], "start": 10.0, "end": 30.0, "delay": 1.0,
                 "jitter": 1.0}]},
    {"name": "duplicate", "description": "Half of follower 1's sensor frames are sent twice.",
     "faults": [{"kind": "duplicate", "messages": ["EgoSensors_1"], "start": 10.0, "end": 30.0, "p": 0.5}]},
    {"name": "replay", "description": "Every leader frame is followed by the one from 1.3 s earlier (13 periods: "
                                      "its counter is 13 behind, which the counter check rejects).",
     "faults": [{"kind": "replay", "messages": ["Leader*"], "start": 10.0, "end": 30.0, "age": 1.3}]},
    {"name": "corrupt", "description": "A bit flipped in 20 % of follower 2's sensor frames.",
     "faults": [{"kind": "corrupt", "messages": ["EgoSensors_2"], "start": 10.0, "end": 30.0, "p": 0.2,
                 "bits": 1}]},
    {"name": "spoof", "description": "A valid-E2E LeaderState with the leader's speed + 3 m/s replaces the genuine.",
     "faults": [{"kind": "spoof", "messages": ["LeaderState"], "start": 15.0, "end": 25.0, "mode": "replace",
                 "offset": {"speed": 3.0}}]},
    {"name": "spoof_ramp", "description": "A stealthy spoof: the leader's speed drifts up by 0.5 m/s per second, "
                                          "its acceleration raised to match.",
     "faults": [{"kind": "spoof", "messages": ["LeaderState"], "start": 15.0, "end": 25.0, "mode": "replace",
                 "ramp": {"speed": 0.5}, "offset": {"accel": 0.5}}]},
    {"name": "spoof_brake", "description": "A forged hard brake: valid-E2E LeaderState frames report -9 m/s^2 "
                                           "while the leader keeps its speed.",
     "faults": [{"kind": "spoof", "messages": ["LeaderState"], "start": 6.0, "end": 8.0, "mode": "replace",
                 "set": {"accel": -9.0}}]},
    {"name": "stuck", "description": "Follower 1's sensor frames repeat the values of t = 10 s, counters correct.",
     "faults": [{"kind": "stuck", "messages": ["EgoSensors_1"], "start": 10.0, "end": 30.0}]},
    {"name": "noise", "description": "Realistic sensor noise on both followers; tolerated by design.",
     "faults": [{"kind": "noise", "messages": ["EgoSensors_*"], "expect": "tolerate",
                 "std": {"speed": 0.01, "accel": 0.05, "radar_gap": 0.05}}]},
    {"name": "noise_large", "description": "Large noise on follower 2's speed and radar.",
     "faults": [{"kind": "noise", "messages": ["EgoSensors_2"], "start": 10.0, "end": 30.0,
                 "std": {"speed": 0.3, "radar_gap": 1.0}}]},
    {"name": "bias", "description": "Follower 2's radar reads the gap 3 m longer than it is.",
     "faults": [{"kind": "bias", "messages": ["EgoSensors_2"], "start": 10.0, "end": 30.0,
                 "offset": {"radar_gap": 3.0}}]},
    {"name": "actuator_lag", "description": "The followers' actuators lag 0.8 s instead of the model's 0.4 s.",
     "faults": [{"kind": "actuator_lag", "followers": [1, 2], "start": 10.0, "tau_a": 0.8}]},
    {"name": "solver_timeout", "description": "Follower 1's solve takes 60 ms for 1 s.",
     "faults": [{"kind": "solver_timeout", "followers": [1], "start": 15.0, "end": 16.0, "duration_ms": 60.0}]},
    {"name": "solver_nonfinite", "description": "Follower 2's solver returns NaN for 1 s.",
     "faults": [{"kind": "solver_nonfinite", "followers": [2], "start": 15.0, "end": 16.0}]},
)


def builtin_schedules() -> list[FaultSchedule]:
    """The default set of ``sdhl campaign`` (one schedule per fault class, and the clean reference ``none``)."""
    return [schedule_from_mapping(d, source=f"builtin:{d['name']}") for d in BUILTIN]


# --- the injector ------------------------------------------------------------------------------------------

Send = Callable[[can.Message], None]


def _copy(msg: can.Message) -> can.Message:
    return copy.copy(msg) if msg.data is None else can.Message(
        arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=msg.is_extended_id,
        dlc=msg.dlc, is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame, is_fd=msg.is_fd)


def listeners(spec: FaultSpec, n_followers: int) -> tuple[int, ...]:
    """The followers whose node (or actuator) receives what ``spec`` alters, i.e. who can reveal it."""
    everyone = set(range(1, n_followers + 1))
    out: set[int] = set()
    if spec.kind in FRAME_CLASSES or spec.kind in SENSOR_CLASSES:
        for name in spec.matched:
            base, k = _split(name)
            if k is None:
                out |= everyone  # the leader's messages go to every follower
            elif base in ("EgoSensors", "EgoRangeRate", "AccelCommand"):
                out.add(k)  # AccelCommand_k: follower k's actuator (the simulator) sees it
            elif base == "VehiclePosition":
                out |= {k, k + 1}
            elif base in ("VehicleState", "VehiclePlan"):
                out.add(k + 1)
            if spec.kind in SENSOR_CLASSES and k is not None:
                out |= {k, k + 1}  # a follower's sensor is broadcast in its VehicleState too
    else:
        out = set(spec.followers)
    return tuple(sorted(out & everyone))


class FaultInjector:
    """Applies one schedule to one :class:`~hil_sim.sil.SilRun`, seeded by the run's seed.

    The run passes its vehicles' frames through :meth:`transmit` and their sensor values through :meth:`sensors`,
    calls :meth:`before_step` at the start of every step, and builds each node with :meth:`node_clock`,
    :meth:`controller` and a runner on :meth:`bus`."""

    def __init__(self, schedule: FaultSchedule, *, dt: float, n_followers: int, seed: int = 0) -> None:
        self.schedule = schedule
        self.dt = dt
        self.n_followers = n_followers
        for i, f in enumerate(schedule.faults):
            bad = [k for k in f.followers if k > n_followers]
            if bad:
                raise ConfigError(f"{schedule.name}: faults[{i}].followers",
                                  f"follower {bad[0]} does not exist (the platoon has {n_followers})")
        self.faults = schedule.faults
        self._rngs = [np.random.default_rng([schedule.seed, seed, i]) for i in range(len(self.faults))]
        self._state: list[dict[str, Any]] = [{} for _ in self.faults]
        self.onset: list[float | None] = [None] * len(self.faults)
        self.counts: list[Counter] = [Counter() for _ in self.faults]
        self._frame = [(i, f) for i, f in enumerate(self.faults) if f.kind in FRAME_CLASSES]
        self._sensor = [(i, f) for i, f in enumerate(self.faults) if f.kind in SENSOR_CLASSES]
        self._sensor_vehicles = {i: self._vehicles_of(f) for i, f in self._sensor}
        self._held: list[tuple[float, int, Send, can.Message]] = []
        self._seq = itertools.count()
        max_age = max((f.params["age"] for _, f in self._frame if f.kind == "replay"), default=0.0)
        self._history_len = int(math.ceil(max_age / dt)) + 2 if max_age else 0
        self._history: dict[int, deque[tuple[float, can.Message]]] = {}
        self._names: dict[int, str | None] = {}
        self._original_tau: dict[int, float] = {}
        self._clocks: dict[int, SkewedClock] = {}
        self.sleep: Callable[[float], None] = time.sleep  # a solver_timeout with how = "sleep" stalls through this
        self.t = 0.0

    # -- wiring: the public seams a SilRun builds each node with ------------------------------------------------

    def node_clock(self, k: int, clock: Callable[[], int]) -> "SkewedClock":
        """The clock to build follower ``k``'s node with (``ControllerNode(cpu_clock=...)``): ``clock`` plus the
        solve time a ``report`` timeout says it took. Call once per node, before :meth:`controller`."""
        skewed = SkewedClock(clock)
        self._clocks[k] = skewed
        return skewed

    def controller(self, k: int, inner: Any) -> Any:
        """Follower ``k``'s controller: ``inner`` itself, or, when the schedule has solver faults for ``k``, a
        :class:`FaultyController` around it that advances the node's clock from :meth:`node_clock`."""
        indices = [i for i, f in enumerate(self.faults) if f.kind in SOLVER_CLASSES and k in f.followers]
        if not indices:
            return inner
        clock = self._clocks.get(k)
        if clock is None:
            raise ValueError(f"FaultInjector.controller({k}): call node_clock({k}, ...) first, so that a reported "
                             "timeout reaches the node's clock")
        return FaultyController(inner, self, indices, clock)

    def bus(self, bus: can.BusABC) -> "FaultyBus":
        """``bus`` with the frame faults applied to what is sent on it (a node's bus: its commands and plans)."""
        return FaultyBus(bus, self)

    def _name(self, frame_id: int) -> str | None:
        if frame_id not in self._names:
            try:
                self._names[frame_id] = can_dbc.message_name(frame_id)
            except KeyError:
                self._names[frame_id] = None
        return self._names[frame_id]

    def _vehicles_of(self, f: FaultSpec) -> set[int]:
        out: set[int] = set()
        for name in f.matched:
            out.add(_split(name)[1] or 0)  # 0: the leader
        return out

    def _mark(self, i: int, t: float, what: str, n: int = 1) -> None:
        if n <= 0:
            return
        if self.onset[i] is None:
            self.onset[i] = round(t, 6)
        self.counts[i][what] += n

    def note(self, i: int, what: str) -> None:
        """Fault ``i`` altered something now (the seams outside the frame path say so: a slowed or broken solve)."""
        self._mark(i, self.t, what)

    # -- per step ---------------------------------------------------------------------------------------------

    def before_step(self, n: int, t: float, run: Any) -> None:
        """At the start of step ``n``: deliver the held frames that are due, set the plant's lag."""
        self.t = t
        while self._held and self._held[0][0] <= t + 1e-9:
            _, _, send, msg = heapq.heappop(self._held)
            send(msg)
        for i, f in enumerate(self.faults):
            if f.kind != "actuator_lag":
                continue
            for k in f.followers:
                follower = run.world.followers[k - 1]
                self._original_tau.setdefault(k, follower.tau_a)  # first seen before any fault changed it
                if f.active(t):
                    if follower.tau_a != f.params["tau_a"]:
                        self._mark(i, t, "plant_lag_set")
                    follower.tau_a = f.params["tau_a"]
                elif follower.tau_a == f.params["tau_a"] and follower.tau_a != self._original_tau[k]:
                    follower.tau_a = self._original_tau[k]

    def transmit(self, t: float, frames: Iterable[can.Message], send: Send) -> None:
        """Pass ``frames`` (sent at ``t``) through the frame faults, in schedule order, and ``send`` the result."""
        for msg in frames:
            name = self._name(msg.arbitration_id)
            if name is None:
                send(msg)
                continue
            if self._history_len:
                hist = self._history.setdefault(msg.arbitration_id, deque(maxlen=self._history_len))
                hist.append((t, msg))
            items = [msg]
            for i, f in self._frame:
                if items and f.active(t) and f.matches(name):
                    items = self._apply(i, f, t, items, send)
            for m in items:
                send(m)

    def sensors(self, t: float, vehicle: int, values: Any) -> Any:
        """Noise and bias on one vehicle's sensor values (0: the leader, k: follower k) before encoding."""
        for i, f in self._sensor:
            if not f.active(t) or vehicle not in self._sensor_vehicles[i]:
                continue
            changes: dict[str, float] = {}
            if f.kind == "noise":
                rng = self._rngs[i]
                for name, std in f.params["std"].items():
                    if std > 0:
                        changes[name] = getattr(values, name) + float(rng.normal(0.0, std))
            else:
                for name, offset in f.params["offset"].items():
                    changes[name] = getattr(values, name) + offset
            if changes:
                values = dataclasses.replace(values, **changes)
                self._mark(i, t, "sensor_samples")
        return values

    # -- frame faults -----------------------------------------------------------------------------------------

    def _apply(self, i: int, f: FaultSpec, t: float, items: list[can.Message], send: Send) -> list[can.Message]:
        rng, st, p = self._rngs[i], self._state[i], f.params
        kind = f.kind
        if kind == "drop":
            kept = [m for m in items if rng.random() >= p["p"]]
            self._mark(i, t, "dropped", len(items) - len(kept))
            return kept
        if kind == "burst":
            if st.get("drawn_at") != t:  # one draw per step: does a burst start now?
                st["drawn_at"] = t
                if t >= st.get("until", -math.inf) and rng.random() < p["p"]:
                    st["until"] = t + p["length"]
                    self.counts[i]["bursts"] += 1
            if t < st.get("until", -math.inf) - 1e-9:
                self._mark(i, t, "dropped", len(items))
                return []
            return items
        if kind == "delay":
            kept = []
            for m in items:
                d = p["delay"] + (float(rng.uniform(-p["jitter"], p["jitter"])) if p["jitter"] else 0.0)
                if d <= 0.0:
                    kept.append(m)
                    continue
                heapq.heappush(self._held, (t + d * self.dt, next(self._seq), send, m))
                self._mark(i, t, "delayed")
            return kept
        if kind == "duplicate":
            out = []
            for m in items:
                out.append(m)
                if rng.random() < p["p"]:
                    out += [_copy(m) for _ in range(p["copies"])]
                    self._mark(i, t, "duplicated", p["copies"])
            return out
        if kind == "replay":
            out = []
            for m in items:
                out.append(m)
                old = self._recorded(m.arbitration_id, t - p["age"])
                if old is not None and rng.random() < p["p"]:
                    out.append(_copy(old))
                    self._mark(i, t, "replayed")
            return out
        if kind == "corrupt":
            out = []
            for m in items:
                if rng.random() < p["p"] and m.data is not None and len(m.data):
                    data = bytearray(m.data)
                    for bit in rng.choice(8 * len(data), size=min(p["bits"], 8 * len(data)), replace=False):
                        data[int(bit) // 8] ^= 1 << (int(bit) % 8)
                    bad = _copy(m)
                    bad.data = data
                    out.append(bad)
                    self._mark(i, t, "corrupted")
                else:
                    out.append(m)
            return out
        if kind == "spoof":
            out = []
            for m in items:
                fake = self._spoofed(i, f, t, m)
                if fake is None:
                    out.append(m)
                    continue
                out += [fake] if p["mode"] == "replace" else [fake, m]
                self._mark(i, t, "spoofed")
            return out
        if kind == "stuck":
            out = []
            frozen: dict[int, Any] = st.setdefault("frozen", {})
            for m in items:
                try:
                    d = can_dbc.decode(m)
                except can_dbc.FrameError:
                    out.append(m)
                    continue
                held = frozen.setdefault(m.arbitration_id, d.message)
                out.append(can_dbc.encode(held, d.counter))
                self._mark(i, t, "stuck")
            return out
        raise AssertionError(kind)  # pragma: no cover - spec_from_mapping admits only the kinds above

    def _recorded(self, frame_id: int, t_old: float) -> can.Message | None:
        hist = self._history.get(frame_id)
        if not hist:
            return None
        best = None
        for t, m in hist:
            if t <= t_old + 1e-9:
                best = m
        return best

    def _spoofed(self, i: int, f: FaultSpec, t: float, msg: can.Message) -> can.Message | None:
        """The attacker's frame: the genuine values changed, a valid CRC, the genuine frame's counter."""
        try:
            d = can_dbc.decode(msg)
        except can_dbc.FrameError:
            return None
        p = f.params
        onset = self.onset[i] if self.onset[i] is not None else t
        changes: dict[str, Any] = {}
        ranges = _RANGES.get(d.name, {})
        for name in _MESSAGE_FIELDS[d.name]:
            value = getattr(d.message, name)
            new = p["set"].get(name, value)
            if isinstance(new, tuple):  # VehiclePlan.accels: a whole plan, set as a list
                if name in p["set"]:
                    changes[name] = tuple(min(max(x, -10.0), 10.0) for x in new[:can_dbc.PLAN_LENGTH])
                continue
            if isinstance(new, bool) or not isinstance(new, (int, float)):
                continue
            if name in p["set"] and not isinstance(value, (int, float)):
                continue
            new = new * p["scale"].get(name, 1.0) + p["offset"].get(name, 0.0) + p["ramp"].get(name, 0.0) * (t - onset)
            if new != value:
                lo, hi = ranges.get(name, (-math.inf, math.inf))
                changes[name] = min(max(new, lo), hi)  # the attacker stays inside the DBC range, or E2E fails
        if not changes:
            return None
        try:
            return can_dbc.encode(dataclasses.replace(d.message, **changes), d.counter)
        except (can_dbc.FrameError, TypeError, ValueError):
            self.counts[i]["spoof_unencodable"] += 1
            return None

    # -- solver faults ----------------------------------------------------------------------------------------

    def solver_faults(self, indices: Sequence[int]) -> list[int]:
        """Which of the solver faults ``indices`` act on the step being made now (one draw per fault and step)."""
        return [i for i in indices if self.faults[i].active(self.t)
                and self._rngs[i].random() < self.faults[i].params["p"]]

    # -- the outcome ------------------------------------------------------------------------------------------

    def report(self, evidence: Sequence[tuple[float, int, str]]) -> list[dict[str, Any]]:
        """Per fault: what was injected, when, and the first relevant evidence (:data:`RELEVANT_EVIDENCE`, from a
        follower that receives what the fault alters) at or after its onset, up to ``DETECTION_GRACE`` after its
        end: the detection and its latency. Evidence before the onset is counted as ``evidence_before_onset``."""
        out = []
        for i, f in enumerate(self.faults):
            who = listeners(f, self.n_followers)
            onset = self.onset[i]
            entry: dict[str, Any] = {
                "label": f.label, "kind": f.kind, "expect": f.expect, "start": f.start,
                "end": f.end if math.isfinite(f.end) else None, "messages": list(f.matched),
                "followers": list(f.followers), "listeners": list(who), "onset": onset,
                "injected": dict(self.counts[i]), "detected": False, "detected_at": None, "latency_s": None,
                "detected_by": None, "detected_by_follower": None, "evidence": {},
                "evidence_before_onset": sum(1 for e in evidence if e[1] in who and e[2].startswith(
                    RELEVANT_EVIDENCE[f.kind]) and (onset is None or e[0] < onset - 1e-9))}
            if onset is not None:
                relevant = RELEVANT_EVIDENCE[f.kind]
                hits = [e for e in evidence if e[1] in who and onset - 1e-9 <= e[0] <= f.end + DETECTION_GRACE
                        and e[2].startswith(relevant)]
                if hits:
                    first = min(hits, key=lambda e: (e[0], e[1]))
                    entry.update(detected=True, detected_at=round(first[0], 6), latency_s=round(first[0] - onset, 6),
                                 detected_by=first[2], detected_by_follower=first[1])
                    entry["evidence"] = dict(Counter(e[2] for e in hits))
            out.append(entry)
        return out


class SkewedClock:
    """A monotonic ns clock ``base() + offset``; :meth:`advance` moves it ahead for good (time a step took as
    far as its node can tell). The node is built with it (``ControllerNode(cpu_clock=...)``)."""

    def __init__(self, base: Callable[[], int]) -> None:
        self.base = base
        self.offset_ns = 0

    def __call__(self) -> int:
        return self.base() + self.offset_ns

    def advance(self, ns: int) -> None:
        self.offset_ns += ns


def _nonfinite(result: StepResult, where: str) -> StepResult:
    """``result`` with NaN in its inputs (``where``: all, u0 or the plan after u0) and an ``ok`` status: a solver
    that claims success. The node must notice the output itself."""
    U = list(result.U)
    lo = 1 if where == "plan" else 0
    hi = 1 if where == "u0" else len(U)
    for j in range(lo, hi):
        U[j] = math.nan
    return result._replace(u0=U[0], U=tuple(U), status="ok")


class FaultyController:
    """A follower's controller with its solver faults (``solver_timeout``, ``solver_nonfinite``) injected.

    It has the public interface of :class:`sdhl_runtime.solver.Controller` and delegates every call to ``inner``;
    :meth:`step` draws the faults active at the injector's time and

    * ``solver_timeout``: before the solve, advances the node's clock by ``duration_ms`` (``how = "report"``, the
      node measures a slow solve: reproducible on a loaded machine) or sleeps that long (``how = "sleep"``);
    * ``solver_nonfinite``: after the solve, returns its result with NaN inputs and an ``ok`` status.

    The node is built with it (``ControllerNode(controller=...)``) and with the same ``clock``.
    """

    def __init__(self, inner: Any, injector: FaultInjector, indices: Sequence[int], clock: SkewedClock) -> None:
        self.inner = inner
        self.injector = injector
        self.indices = tuple(indices)
        self.clock = clock

    # the Controller's attributes, as the inner controller has them
    @property
    def config(self) -> Any:
        return self.inner.config

    @property
    def build_dir(self) -> Path:
        return self.inner.build_dir

    @property
    def fallback(self) -> Any:
        return self.inner.fallback

    @property
    def manifest(self) -> dict[str, Any]:
        return self.inner.manifest

    @property
    def horizon(self) -> int:
        return self.inner.horizon

    @property
    def n_max(self) -> int:
        return self.inner.n_max

    @property
    def a_min(self) -> float:
        return self.inner.a_min

    @property
    def a_max(self) -> float:
        return self.inner.a_max

    def step(self, s: Any) -> StepResult:
        inj = self.injector
        active = inj.solver_faults(self.indices)
        for i in active:
            f = inj.faults[i]
            if f.kind == "solver_timeout":
                if f.params["how"] == "sleep":
                    inj.sleep(f.params["duration_ms"] / 1000.0)
                else:
                    self.clock.advance(round(f.params["duration_ms"] * 1e6))
                inj.note(i, "slow_solves")
        result = self.inner.step(s)
        for i in active:
            f = inj.faults[i]
            if f.kind == "solver_nonfinite":
                result = _nonfinite(result, f.params["where"])
                inj.note(i, "nonfinite_solves")
        return result

    def tree(self) -> dict[str, list[float]]:
        return self.inner.tree()

    def condensed(self) -> Any:
        return self.inner.condensed()

    def hinge_rows(self) -> Any:
        return self.inner.hinge_rows()

    def set_ipm_iter_cap(self, cap: int) -> None:
        self.inner.set_ipm_iter_cap(cap)

    def solve_backup(self) -> Any:
        return self.inner.solve_backup()

    def discretise(self, mean: float, std: float) -> tuple[list[float], list[float]]:
        return self.inner.discretise(mean, std)

    # the leader model at run time and its online estimator
    @property
    def estimator(self) -> Any:
        return self.inner.estimator

    @property
    def default_driver(self) -> tuple[float, ...]:
        return self.inner.default_driver

    @property
    def driver(self) -> tuple[float, ...]:
        return self.inner.driver

    def set_driver(self, values: Any = None) -> None:
        self.inner.set_driver(values)

    def interrupt(self) -> None:
        self.inner.interrupt()

    def reset_adaptation(self) -> None:
        self.inner.reset_adaptation()


class FaultyBus(can.BusABC):
    """A bus that applies the injector's frame faults to every frame sent on it, at the injector's current time
    (:meth:`FaultInjector.transmit`: dropped, held back, duplicated, replayed, corrupted, spoofed, frozen), and
    receives from the wrapped bus unchanged.

    A :class:`can.BusABC` in its own right: its own receive filters (``can_filters``) and periodic tasks (they send
    through the faults), :meth:`shutdown` shuts the wrapped bus down too. A frame the faults hold back is sent on
    the wrapped bus when it is due, with the ``timeout`` of the call that sent it.
    """

    def __init__(self, bus: can.BusABC, injector: FaultInjector, can_filters: Any = None, **kwargs: object) -> None:
        self.bus = bus
        self.injector = injector
        self.channel_info = f"faults on {bus.channel_info}"
        self._can_protocol = bus.protocol
        super().__init__(channel=getattr(bus, "channel", None), can_filters=can_filters, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError(f"{self.channel_info}: the bus is shut down")
        bus = self.bus
        self.injector.transmit(self.injector.t, (msg,), bus.send if timeout is None else
                               lambda m: bus.send(m, timeout))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # the wrapped bus applied its own filters; BusABC.recv applies this bus's on top (not filtered yet)
        return self.bus.recv(timeout), False

    @property
    def state(self) -> can.BusState:
        return self.bus.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.bus.state = new_state

    def flush_tx_buffer(self) -> None:
        self.bus.flush_tx_buffer()

    def fileno(self) -> int:
        return self.bus.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()  # stops this bus's periodic tasks first: they send through the wrapped bus
        self.bus.shutdown()
