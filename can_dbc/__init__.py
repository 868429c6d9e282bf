"""SDHL platoon CAN: the DBC file, typed messages, strict encode/decode and E2E protection.

This package knows frames, not control: it turns typed messages in SI units into 8-byte classic CAN frames
and back, and protects each frame AUTOSAR-E2E-profile-5 style (CRC-16/CCITT-FALSE over the payload and a
16-bit data ID, plus an 8-bit rolling counter in byte 2; exact definition in ``can_dbc.e2e``). The DBC is
generated from one spec per message kind (``python -m can_dbc.generate``).

Frame IDs (11 bit; follower k = 1..8; the DBC's global comment says the same)::

    AccelCommand_k      0x0A0 + k   controller -> actuator (highest priority)
    LeaderState         0x100       LeaderRadar 0x101, LeaderPosition 0x102
    EgoSensors_k        0x110 + k   EgoRangeRate_k   0x120 + k
    VehicleState_k      0x130 + k   VehiclePosition_k 0x140 + k   VehiclePlan_k 0x150 + k
    ControllerStatus_k  0x160 + k   NodeHeartbeat_k  0x170 + k   (the controller process's heartbeat)

E2E data ID of every message: ``0x4000 + frame ID`` (DBC attribute ``E2EDataID``).

Sender: ``Encoder().encode(msg) -> can.Message``. Receiver::

    decoded = decode(frame)                       # can_dbc.FrameError(reason) on a bad frame
    problem = monitor.check(decoded.frame_id, decoded.counter)   # None or one of COUNTER_REJECT_REASONS

Any tool can decode the traffic with cantools alone: ``cantools.database.load_file(DBC_PATH)``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .e2e import COUNTER_MODULO, COUNTER_REJECT_REASONS, CounterMonitor, crc16_ccitt_false, e2e_crc
from .errors import CanDbcError, DbcError, FrameError
from .messages import (
    FOLLOWER_MESSAGE_TYPES,
    HEARTBEAT_COUNT_MAX,
    LEADER_MESSAGE_TYPES,
    MAX_FOLLOWERS,
    MESSAGE_TYPES,
    PLAN_LENGTH,
    AccelCommand,
    ControllerStatus,
    EgoRangeRate,
    EgoSensors,
    Fault,
    LeaderPosition,
    LeaderRadar,
    LeaderState,
    Mode,
    NodeHeartbeat,
    PlatoonMessage,
    SolverStatus,
    VehiclePlan,
    VehiclePosition,
    VehicleState,
)

if TYPE_CHECKING:
    from .codec import (
        DBC_PATH,
        DECODE_REJECT_REASONS,
        FRAME_LENGTH,
        REJECT_REASONS,
        Decoded,
        Encoder,
        decode,
        encode,
        frame_id,
        frame_ids,
        load_database,
        message_name,
    )

# The codec loads and checks the DBC with cantools (and imports python-can): done on first use, so that the
# errors, the messages and the E2E helpers stay importable with the standard library alone (sdhl_runtime.errors
# imports can_dbc.errors, and a runtime module like sdhl_runtime.safety must not pull in python-can).
_CODEC_NAMES = frozenset({
    "DBC_PATH", "DECODE_REJECT_REASONS", "FRAME_LENGTH", "REJECT_REASONS", "Decoded", "Encoder", "decode", "encode",
    "frame_id", "frame_ids", "load_database", "message_name",
})


def __getattr__(name: str) -> Any:
    if name in _CODEC_NAMES:
        from . import codec

        return getattr(codec, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "COUNTER_MODULO",
    "COUNTER_REJECT_REASONS",
    "DBC_PATH",
    "DECODE_REJECT_REASONS",
    "FOLLOWER_MESSAGE_TYPES",
    "FRAME_LENGTH",
    "HEARTBEAT_COUNT_MAX",
    "LEADER_MESSAGE_TYPES",
    "MAX_FOLLOWERS",
    "MESSAGE_TYPES",
    "PLAN_LENGTH",
    "REJECT_REASONS",
    "AccelCommand",
    "CanDbcError",
    "ControllerStatus",
    "CounterMonitor",
    "DbcError",
    "Decoded",
    "EgoRangeRate",
    "EgoSensors",
    "Encoder",
    "Fault",
    "FrameError",
    "LeaderPosition",
    "LeaderRadar",
    "LeaderState",
    "Mode",
    "NodeHeartbeat",
    "PlatoonMessage",
    "SolverStatus",
    "VehiclePlan",
    "VehiclePosition",
    "VehicleState",
    "crc16_ccitt_false",
    "decode",
    "e2e_crc",
    "encode",
    "frame_id",
    "frame_ids",
    "load_database",
    "message_name",
]
