"""Typed SDHL messages in SI units, one frozen dataclass per CAN frame.

``index`` is the follower number k = 1..``MAX_FOLLOWERS`` of the per-follower messages; the leader's
messages have none. The E2E counter is not part of a message: it belongs to the frame (see ``Decoded``).
Ranges and resolutions are those of ``sdhl.dbc``; ``encode`` rejects anything outside them.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import TypeAlias

MAX_FOLLOWERS = 8
PLAN_LENGTH = 4
"""Planned accelerations that fit in one ``VehiclePlan`` frame (9 bits each at 0.05 m/s^2)."""


class Mode(enum.IntEnum):
    """Controller mode (DBC value table of the ``Mode`` signals)."""

    SDHL = 0
    """Scenario-tree stochastic MPC with leader and predecessor data."""
    ACC = 1
    """Own-radar ACC with a larger gap (leader or predecessor data lost)."""
    STOP = 2
    """Controlled stop (ego sensors lost or solver failing)."""


class Fault(enum.IntFlag):
    """Fault flags of ``ControllerStatus``; each is one 1-bit ``Fault*`` signal in the DBC."""

    NONE = 0
    LEADER_LOST = 1 << 0
    PREDECESSOR_LOST = 1 << 1
    EGO_LOST = 1 << 2
    SOLVER_FAULT = 1 << 3
    DEADLINE_MISS = 1 << 4
    FRAME_REJECTED = 1 << 5
    """At least one received frame was rejected since the previous status."""


class SolverStatus(enum.IntEnum):
    """What the last control step's solver did (DBC value table of ``NodeHeartbeat.SolverStatus``)."""

    OK = 0
    """The compiled step ran and its plan was applied (or is being returned to)."""
    FAILED = 1
    """The step ran and failed, was too slow, or returned an unusable plan (``Fault.SOLVER_FAULT``)."""
    NOT_RUN = 2
    """No solve this step: a fallback mode (ACC or STOP) that does not need one."""


@dataclass(frozen=True, slots=True)
class LeaderState:
    """Human-driven leader: speed [m/s], 0..80 at 0.01; acceleration [m/s^2], -20..20 at 0.01."""

    speed: float
    accel: float


@dataclass(frozen=True, slots=True)
class LeaderPosition:
    """Leader front-bumper along-road position [m], signed 32 bit at 0.01 m (about +-21 475 km, no wrap)."""

    position: float


@dataclass(frozen=True, slots=True)
class LeaderRadar:
    """Leader's radar to the background vehicle ahead: gap [m] 0..300, range rate [m/s] -40..40, both at 0.01.

    The range rate is positive when the gap opens.
    """

    radar_gap: float
    radar_range_rate: float


@dataclass(frozen=True, slots=True)
class VehicleState:
    """Follower ``index``'s speed and acceleration as broadcast to the platoon (ranges as ``LeaderState``)."""

    index: int
    speed: float
    accel: float


@dataclass(frozen=True, slots=True)
class VehiclePosition:
    """Follower ``index``'s front-bumper along-road position [m] (range as ``LeaderPosition``)."""

    index: int
    position: float


@dataclass(frozen=True, slots=True)
class VehiclePlan:
    """Follower ``index``'s planned accelerations [m/s^2] from its last solve, -10..10 at 0.05.

    ``accels[i]`` is planned for control step t + i, t being the step the frame is sent in (``accels[0]`` is
    the command applied now). 0..``PLAN_LENGTH`` values; a longer plan must be cut by the sender.
    """

    index: int
    accels: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class EgoSensors:
    """Follower ``index``'s own sensors: speed, acceleration (as ``LeaderState``), radar gap [m] to its
    predecessor, 0..300 at 0.01. The radar range rate does not fit and travels in ``EgoRangeRate``."""

    index: int
    speed: float
    accel: float
    radar_gap: float


@dataclass(frozen=True, slots=True)
class EgoRangeRate:
    """Follower ``index``'s radar range rate to its predecessor [m/s], -40..40 at 0.01, positive when opening."""

    index: int
    radar_range_rate: float


@dataclass(frozen=True, slots=True)
class AccelCommand:
    """Controller -> actuator of follower ``index``: desired acceleration [m/s^2], -10..10 at 0.01, and mode."""

    index: int
    accel: float
    mode: Mode


@dataclass(frozen=True, slots=True)
class ControllerStatus:
    """Controller status of follower ``index``: mode, fault flags, solve time [us] 0..1 000 000 (integer)."""

    index: int
    mode: Mode
    faults: Fault
    solve_time_us: int


HEARTBEAT_COUNT_MAX = 2047
"""The heartbeat's counters are 11 bits (12 before the E2E counter grew to 8 bits): a sender saturates them there
(``encode`` rejects anything larger)."""


@dataclass(frozen=True, slots=True)
class NodeHeartbeat:
    """Controller process of follower ``index``, once per period: its mode, what the solver did, whether it got
    real-time scheduling and locked memory, and its running counts (each 0..``HEARTBEAT_COUNT_MAX``,
    saturating): periods whose command was late, frames it rejected, bus errors (failed sends or receives,
    interface down) since it started."""

    index: int
    mode: Mode
    solver_status: SolverStatus
    deadline_misses: int
    rejected_frames: int
    bus_errors: int
    realtime: bool = False
    memory_locked: bool = False


PlatoonMessage: TypeAlias = (
    LeaderState | LeaderPosition | LeaderRadar | VehicleState | VehiclePosition | VehiclePlan
    | EgoSensors | EgoRangeRate | AccelCommand | ControllerStatus | NodeHeartbeat
)
"""Any message ``encode`` accepts and ``decode`` returns."""

LEADER_MESSAGE_TYPES: tuple[type, ...] = (LeaderState, LeaderPosition, LeaderRadar)
FOLLOWER_MESSAGE_TYPES: tuple[type, ...] = (
    VehicleState, VehiclePosition, VehiclePlan, EgoSensors, EgoRangeRate, AccelCommand, ControllerStatus,
    NodeHeartbeat,
)
MESSAGE_TYPES: tuple[type, ...] = LEADER_MESSAGE_TYPES + FOLLOWER_MESSAGE_TYPES
