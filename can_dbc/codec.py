"""Encode typed messages into E2E-protected CAN frames and decode them back, strictly.

The codec reads the committed DBC (generated from the spec in ``can_dbc.generate``, the same file any tool
decodes the traffic with): at import, every message of ``sdhl.dbc`` is turned into a precomputed layout (shift,
mask, sign, scale, raw bounds per signal) cached by frame ID and by ``(message type, follower index)``, so the
hot path does integer arithmetic only -- no cantools call and no look-up by name. All signals are little-endian
(Intel), which the import checks.

``decode`` checks, in this order, and raises ``FrameError(reason, detail)`` on the first failure:
``error_frame``, ``remote_frame``, ``fd_frame`` (classic CAN only), ``extended_id`` (11-bit IDs only),
``unknown_id``, ``wrong_length`` (DLC and data length must both be 8), ``bad_crc``, ``out_of_range`` (a raw
value outside the DBC ``[min, max]``; cantools itself does not check this on decode). The counter is
returned, not judged: feed it to a ``CounterMonitor``, which adds ``repeated_counter``, ``counter_jump`` and
``old_counter``.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools
from cantools.database.can import Database

from .e2e import (
    COUNTER_BITS,
    COUNTER_MODULO,
    COUNTER_REJECT_REASONS,
    COUNTER_START_BIT,
    CRC_BYTES,
    e2e_crc,
)
from .errors import DbcError, FrameError
from .generate import DBC_FILE, FAULT_SIGNALS, PLAN_COUNT_SIGNAL, PLAN_SIGNALS
from .messages import (
    MAX_FOLLOWERS,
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

DBC_PATH: Path = DBC_FILE
FRAME_LENGTH = 8
DATA_ID_ATTRIBUTE = "E2EDataID"
CRC_SIGNAL = "CRC"
COUNTER_SIGNAL = "Counter"

DECODE_REJECT_REASONS: tuple[str, ...] = (
    "error_frame", "remote_frame", "fd_frame", "extended_id", "unknown_id", "wrong_length", "bad_crc",
    "out_of_range",
)
REJECT_REASONS: tuple[str, ...] = DECODE_REJECT_REASONS + COUNTER_REJECT_REASONS
"""Every reason a receiver can reject a frame for: ``decode``'s, then ``CounterMonitor``'s."""

_FAULT_SIGNALS = FAULT_SIGNALS
# A plain int: ``~`` on an IntFlag complements only the defined bits, which would hide undefined ones.
_ALL_FAULTS: int = sum(int(flag) for flag, _ in _FAULT_SIGNALS)
_PLAN_COUNT_SIGNAL = PLAN_COUNT_SIGNAL
_PLAN_SIGNALS = PLAN_SIGNALS

SignalValues = dict[str, float]


@dataclass(frozen=True, slots=True)
class Decoded:
    """One accepted frame: the DBC message name, its frame ID, its E2E counter and the typed message."""

    name: str
    frame_id: int
    counter: int
    message: PlatoonMessage


# --- signal <-> dataclass mapping, one pair of functions per message type -----------------------------------

def _pack_motion(msg: LeaderState | VehicleState) -> SignalValues:
    return {"Speed": msg.speed, "Accel": msg.accel}


def _pack_position(msg: LeaderPosition | VehiclePosition) -> SignalValues:
    return {"Position": msg.position}


def _pack_radar(msg: LeaderRadar) -> SignalValues:
    return {"RadarGap": msg.radar_gap, "RadarRangeRate": msg.radar_range_rate}


def _pack_plan(msg: VehiclePlan) -> SignalValues:
    n = len(msg.accels)
    if n > PLAN_LENGTH:
        raise FrameError("out_of_range", f"VehiclePlan.accels has {n} values, at most {PLAN_LENGTH} fit")
    values: SignalValues = {_PLAN_COUNT_SIGNAL: n}
    for i, name in enumerate(_PLAN_SIGNALS):
        values[name] = msg.accels[i] if i < n else 0.0
    return values


def _pack_ego(msg: EgoSensors) -> SignalValues:
    return {"Speed": msg.speed, "Accel": msg.accel, "RadarGap": msg.radar_gap}


def _pack_range_rate(msg: EgoRangeRate) -> SignalValues:
    return {"RadarRangeRate": msg.radar_range_rate}


def _pack_command(msg: AccelCommand) -> SignalValues:
    return {"Mode": msg.mode, "AccelDesired": msg.accel}


def _pack_status(msg: ControllerStatus) -> SignalValues:
    faults = int(msg.faults)
    if faults & ~_ALL_FAULTS:
        raise FrameError("out_of_range", f"ControllerStatus.faults has undefined bits {faults & ~_ALL_FAULTS:#x}")
    values: SignalValues = {"Mode": msg.mode, "SolveTime": msg.solve_time_us}
    for flag, name in _FAULT_SIGNALS:
        values[name] = 1 if faults & flag else 0
    return values


def _pack_heartbeat(msg: NodeHeartbeat) -> SignalValues:
    return {"Mode": msg.mode, "SolverStatus": msg.solver_status, "DeadlineMisses": msg.deadline_misses,
            "RejectedFrames": msg.rejected_frames, "BusErrors": msg.bus_errors,
            "RealtimeScheduling": 1 if msg.realtime else 0, "MemoryLocked": 1 if msg.memory_locked else 0}


def _unpack_leader_state(index: int | None, v: Mapping[str, float]) -> LeaderState:
    return LeaderState(speed=v["Speed"], accel=v["Accel"])


def _unpack_leader_position(index: int | None, v: Mapping[str, float]) -> LeaderPosition:
    return LeaderPosition(position=v["Position"])


def _unpack_leader_radar(index: int | None, v: Mapping[str, float]) -> LeaderRadar:
    return LeaderRadar(radar_gap=v["RadarGap"], radar_range_rate=v["RadarRangeRate"])


def _unpack_vehicle_state(index: int, v: Mapping[str, float]) -> VehicleState:
    return VehicleState(index=index, speed=v["Speed"], accel=v["Accel"])


def _unpack_vehicle_position(index: int, v: Mapping[str, float]) -> VehiclePosition:
    return VehiclePosition(index=index, position=v["Position"])


def _unpack_plan(index: int, v: Mapping[str, float]) -> VehiclePlan:
    # Slots at or beyond PlanCount are don't-care (the sender writes 0); the CRC already vouches for them.
    n = int(v[_PLAN_COUNT_SIGNAL])
    return VehiclePlan(index=index, accels=tuple(v[name] for name in _PLAN_SIGNALS[:n]))


def _unpack_ego(index: int, v: Mapping[str, float]) -> EgoSensors:
    return EgoSensors(index=index, speed=v["Speed"], accel=v["Accel"], radar_gap=v["RadarGap"])


def _unpack_range_rate(index: int, v: Mapping[str, float]) -> EgoRangeRate:
    return EgoRangeRate(index=index, radar_range_rate=v["RadarRangeRate"])


def _unpack_command(index: int, v: Mapping[str, float]) -> AccelCommand:
    return AccelCommand(index=index, accel=v["AccelDesired"], mode=Mode(v["Mode"]))


def _unpack_status(index: int, v: Mapping[str, float]) -> ControllerStatus:
    faults = Fault.NONE
    for flag, name in _FAULT_SIGNALS:
        if v[name]:
            faults |= flag
    return ControllerStatus(index=index, mode=Mode(v["Mode"]), faults=faults, solve_time_us=int(v["SolveTime"]))


def _unpack_heartbeat(index: int, v: Mapping[str, float]) -> NodeHeartbeat:
    return NodeHeartbeat(index=index, mode=Mode(v["Mode"]), solver_status=SolverStatus(v["SolverStatus"]),
                         deadline_misses=int(v["DeadlineMisses"]), rejected_frames=int(v["RejectedFrames"]),
                         bus_errors=int(v["BusErrors"]), realtime=bool(v["RealtimeScheduling"]),
                         memory_locked=bool(v["MemoryLocked"]))


@dataclass(frozen=True)
class _Kind:
    """How one message type maps to the DBC: its base name, and its signal packing."""

    dbc_name: str
    per_follower: bool
    # Any: each function takes its own message type, which a Callable over the union cannot express.
    pack: Callable[[Any], SignalValues]
    unpack: Callable[[Any, Mapping[str, float]], PlatoonMessage]


_KINDS: dict[type, _Kind] = {
    LeaderState: _Kind("LeaderState", False, _pack_motion, _unpack_leader_state),
    LeaderPosition: _Kind("LeaderPosition", False, _pack_position, _unpack_leader_position),
    LeaderRadar: _Kind("LeaderRadar", False, _pack_radar, _unpack_leader_radar),
    VehicleState: _Kind("VehicleState", True, _pack_motion, _unpack_vehicle_state),
    VehiclePosition: _Kind("VehiclePosition", True, _pack_position, _unpack_vehicle_position),
    VehiclePlan: _Kind("VehiclePlan", True, _pack_plan, _unpack_plan),
    EgoSensors: _Kind("EgoSensors", True, _pack_ego, _unpack_ego),
    EgoRangeRate: _Kind("EgoRangeRate", True, _pack_range_rate, _unpack_range_rate),
    AccelCommand: _Kind("AccelCommand", True, _pack_command, _unpack_command),
    ControllerStatus: _Kind("ControllerStatus", True, _pack_status, _unpack_status),
    NodeHeartbeat: _Kind("NodeHeartbeat", True, _pack_heartbeat, _unpack_heartbeat),
}


# --- layouts precomputed from the DBC ----------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class _Signal:
    name: str
    start: int
    mask: int
    sign_bit: int  # 0 for unsigned signals
    scale: float
    offset: float
    minimum: float
    maximum: float
    raw_min: int
    raw_max: int
    integer: bool  # scale 1, offset 0: the physical value is the raw integer
    unit: str


@dataclass(frozen=True, slots=True)
class _Layout:
    name: str
    frame_id: int
    data_id: int
    index: int | None
    kind: _Kind
    signals: tuple[_Signal, ...]  # data signals, without CRC and counter


def _signal_layout(message_name: str, sig: cantools.database.can.Signal) -> _Signal:
    if sig.byte_order != "little_endian":
        raise DbcError(f"{DBC_PATH.name}: {message_name}.{sig.name} is not little-endian")
    if sig.minimum is None or sig.maximum is None:
        raise DbcError(f"{DBC_PATH.name}: {message_name}.{sig.name} has no [min|max]")
    scale, offset = float(sig.scale), float(sig.offset)
    raw_min = round((sig.minimum - offset) / scale)
    raw_max = round((sig.maximum - offset) / scale)
    lowest, highest = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed \
        else (0, (1 << sig.length) - 1)
    if not lowest <= raw_min <= raw_max <= highest:
        raise DbcError(f"{DBC_PATH.name}: {message_name}.{sig.name} [min|max] does not fit its bits")
    return _Signal(
        name=sig.name, start=sig.start, mask=(1 << sig.length) - 1,
        sign_bit=(1 << (sig.length - 1)) if sig.is_signed else 0,
        scale=scale, offset=offset, minimum=float(sig.minimum), maximum=float(sig.maximum),
        raw_min=raw_min, raw_max=raw_max, integer=(scale == 1.0 and offset == 0.0), unit=sig.unit or "",
    )


_NAME_RE = re.compile(r"^(?P<base>[A-Za-z]+)(?:_(?P<index>[0-9]+))?$")


def _build_layouts(db: Database) -> tuple[dict[int, _Layout], dict[tuple[type, int | None], _Layout]]:
    kinds_by_name = {kind.dbc_name: (msg_type, kind) for msg_type, kind in _KINDS.items()}
    by_id: dict[int, _Layout] = {}
    by_key: dict[tuple[type, int | None], _Layout] = {}
    for message in db.messages:
        where = f"{DBC_PATH.name}: {message.name}"
        match = _NAME_RE.match(message.name)
        if match is None or match["base"] not in kinds_by_name:
            raise DbcError(f"{where}: no message type for this name")
        msg_type, kind = kinds_by_name[match["base"]]
        index = int(match["index"]) if match["index"] is not None else None
        if kind.per_follower != (index is not None) or (index is not None and not 1 <= index <= MAX_FOLLOWERS):
            raise DbcError(f"{where}: follower index does not match the message type")
        if message.length != FRAME_LENGTH or message.is_extended_frame or message.is_fd:
            raise DbcError(f"{where}: must be a classic 8-byte frame with an 11-bit ID")
        attribute = message.dbc.attributes.get(DATA_ID_ATTRIBUTE) if message.dbc is not None else None
        if attribute is None:
            raise DbcError(f"{where}: no {DATA_ID_ATTRIBUTE} attribute")
        crc = message.get_signal_by_name(CRC_SIGNAL)
        counter = message.get_signal_by_name(COUNTER_SIGNAL)
        if (crc.start, crc.length, crc.byte_order) != (0, 8 * CRC_BYTES, "little_endian") or \
                (counter.start, counter.length) != (COUNTER_START_BIT, COUNTER_BITS):
            raise DbcError(f"{where}: CRC or Counter is not where the E2E layout puts them")
        signals = tuple(_signal_layout(message.name, s) for s in message.signals
                        if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL))
        layout = _Layout(name=message.name, frame_id=message.frame_id, data_id=int(attribute.value),
                         index=index, kind=kind, signals=signals)
        by_id[message.frame_id] = layout
        by_key[(msg_type, index)] = layout
    for msg_type, kind in _KINDS.items():
        for index in (range(1, MAX_FOLLOWERS + 1) if kind.per_follower else (None,)):
            layout = by_key.get((msg_type, index))
            if layout is None:
                raise DbcError(f"{DBC_PATH.name}: missing {kind.dbc_name} for index {index}")
    return by_id, by_key


def load_database() -> Database:
    """A fresh cantools database of ``sdhl.dbc``, loaded strictly (for tools and tests; the codec has its own)."""
    return cantools.database.load_file(DBC_PATH, strict=True)  # type: ignore[return-value]


_BY_ID, _BY_KEY = _build_layouts(load_database())


# --- public API --------------------------------------------------------------------------------------------

def frame_id(msg_type: type, index: int | None = None) -> int:
    """The CAN ID of ``msg_type`` (for follower ``index`` when per-follower, else ``index`` must be None)."""
    layout = _BY_KEY.get((msg_type, index))
    if layout is None:
        raise KeyError(f"no frame for {getattr(msg_type, '__name__', msg_type)} with index {index!r}")
    return layout.frame_id


def message_name(frame_id: int) -> str:
    """The DBC message name of ``frame_id`` (``KeyError`` if unknown)."""
    return _BY_ID[frame_id].name


def frame_ids() -> tuple[int, ...]:
    """Every CAN ID defined by the DBC, ascending (for receive filters)."""
    return tuple(sorted(_BY_ID))


def encode(msg: PlatoonMessage, counter: int) -> can.Message:
    """Pack ``msg`` with E2E ``counter`` (0..255) into an 8-byte classic CAN frame.

    Raises ``FrameError("out_of_range", detail)`` for a value outside its DBC ``[min, max]`` (NaN and inf
    included), an unknown follower index, a too long plan or a bad counter; values are rounded to the
    signal's resolution, never clipped. ``TypeError`` for an object that is not one of the message types.
    """
    kind = _KINDS.get(type(msg))
    if kind is None:
        raise TypeError(f"not an SDHL message: {type(msg).__name__}")
    index = msg.index if kind.per_follower else None  # type: ignore[union-attr]
    layout = _BY_KEY.get((type(msg), index))
    if layout is None:
        raise FrameError("out_of_range", f"{kind.dbc_name}.index={index!r} not in 1..{MAX_FOLLOWERS}")
    if type(counter) is not int or not 0 <= counter < COUNTER_MODULO:  # bool is not a counter either
        raise FrameError("out_of_range", f"{layout.name}: counter={counter!r} not in 0..{COUNTER_MODULO - 1}")
    values = kind.pack(msg)
    word = counter << COUNTER_START_BIT
    for sig in layout.signals:
        value = values[sig.name]
        if not sig.minimum <= value <= sig.maximum:  # also false for NaN
            raise FrameError("out_of_range",
                             f"{layout.name}.{sig.name}={value!r} not in [{sig.minimum}, {sig.maximum}] {sig.unit}")
        raw = round((value - sig.offset) / sig.scale)
        if not sig.raw_min <= raw <= sig.raw_max:  # only reachable through float rounding at the bounds
            raise FrameError("out_of_range", f"{layout.name}.{sig.name}={value!r} rounds outside its range")
        word |= (raw & sig.mask) << sig.start
    data = bytearray(word.to_bytes(FRAME_LENGTH, "little"))
    data[0:CRC_BYTES] = e2e_crc(data, layout.data_id).to_bytes(CRC_BYTES, "little")
    return can.Message(arbitration_id=layout.frame_id, data=data, is_extended_id=False, dlc=FRAME_LENGTH)


def decode(frame: can.Message) -> Decoded:
    """Check and unpack one received frame; ``FrameError(reason, detail)`` if it must be rejected.

    ``reason`` is one of ``DECODE_REJECT_REASONS`` (see the module docstring for the order of the checks).
    The counter is returned in ``Decoded.counter``, for the caller's ``CounterMonitor``.
    """
    if frame.is_error_frame:
        raise FrameError("error_frame")
    if frame.is_remote_frame:
        raise FrameError("remote_frame", f"id {frame.arbitration_id:#x}")
    if frame.is_fd:
        raise FrameError("fd_frame", f"id {frame.arbitration_id:#x}")
    if frame.is_extended_id:
        raise FrameError("extended_id", f"id {frame.arbitration_id:#x}")
    layout = _BY_ID.get(frame.arbitration_id)
    if layout is None:
        raise FrameError("unknown_id", f"id {frame.arbitration_id:#x}")
    data = frame.data
    if len(data) != FRAME_LENGTH or frame.dlc != FRAME_LENGTH:
        raise FrameError("wrong_length", f"{layout.name}: {len(data)} bytes, dlc {frame.dlc}, need {FRAME_LENGTH}")
    sent_crc = data[0] | (data[1] << 8)
    crc = e2e_crc(data, layout.data_id)
    if crc != sent_crc:
        raise FrameError("bad_crc", f"{layout.name}: got {sent_crc:#06x}, computed {crc:#06x}")
    word = int.from_bytes(data, "little")
    values: dict[str, float] = {}
    for sig in layout.signals:
        raw = (word >> sig.start) & sig.mask
        if raw & sig.sign_bit:
            raw -= sig.mask + 1
        if not sig.raw_min <= raw <= sig.raw_max:
            raise FrameError("out_of_range", f"{layout.name}.{sig.name}: raw {raw} not in "
                                             f"[{sig.raw_min}, {sig.raw_max}]")
        values[sig.name] = raw if sig.integer else raw * sig.scale + sig.offset
    counter = (word >> COUNTER_START_BIT) & (COUNTER_MODULO - 1)
    return Decoded(name=layout.name, frame_id=layout.frame_id, counter=counter,
                   message=layout.kind.unpack(layout.index, values))


class Encoder:
    """Sender helper: one rolling E2E counter per frame ID, starting at ``start`` and advancing +1 mod 256 per
    frame actually encoded (a message rejected by ``encode`` does not consume a counter value, so the receiver
    does not see a jump)."""

    def __init__(self, start: int = 0) -> None:
        if not 0 <= start < COUNTER_MODULO:
            raise FrameError("out_of_range", f"start counter {start!r} not in 0..{COUNTER_MODULO - 1}")
        self._start = start
        self._next: dict[int, int] = {}

    def encode(self, msg: PlatoonMessage) -> can.Message:
        """``encode(msg, counter)`` with this message ID's next counter."""
        kind = _KINDS.get(type(msg))
        if kind is None:
            raise TypeError(f"not an SDHL message: {type(msg).__name__}")
        layout = _BY_KEY.get((type(msg), msg.index if kind.per_follower else None))  # type: ignore[union-attr]
        key = layout.frame_id if layout is not None else -1  # an unknown index fails in encode() below
        counter = self._next.get(key, self._start)
        frame = encode(msg, counter)
        self._next[key] = (counter + 1) % COUNTER_MODULO
        return frame

    def reset(self) -> None:
        """Restart every counter at ``start``."""
        self._next.clear()

