"""Property tests of the SDHL CAN layer: DBC, codec, E2E CRC and counters.

The references here are independent of the package: a bitwise CRC, cantools' own decoder and encoder, and the
physical ranges the platoon needs (written down below, not read from the DBC).
"""

from __future__ import annotations

import binascii
import math
from collections.abc import Callable
from dataclasses import fields, replace

import can
import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import can_dbc
from can_dbc import (
    DBC_PATH,
    MAX_FOLLOWERS,
    PLAN_LENGTH,
    REJECT_REASONS,
    AccelCommand,
    ControllerStatus,
    CounterMonitor,
    EgoRangeRate,
    EgoSensors,
    Encoder,
    Fault,
    FrameError,
    LeaderPosition,
    LeaderRadar,
    LeaderState,
    Mode,
    NodeHeartbeat,
    SolverStatus,
    VehiclePlan,
    VehiclePosition,
    VehicleState,
    decode,
    encode,
)
from can_dbc.errors import ConfigError

DB = cantools.database.load_file(DBC_PATH, strict=True)
FOLLOWERS = range(1, MAX_FOLLOWERS + 1)
PROPERTY = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Field -> DBC signal, written out here so the test does not trust the codec's own mapping.
FIELD_SIGNALS: dict[type, dict[str, str]] = {
    LeaderState: {"speed": "Speed", "accel": "Accel"},
    LeaderPosition: {"position": "Position"},
    LeaderRadar: {"radar_gap": "RadarGap", "radar_range_rate": "RadarRangeRate"},
    VehicleState: {"speed": "Speed", "accel": "Accel"},
    VehiclePosition: {"position": "Position"},
    EgoSensors: {"speed": "Speed", "accel": "Accel", "radar_gap": "RadarGap"},
    EgoRangeRate: {"radar_range_rate": "RadarRangeRate"},
    AccelCommand: {"accel": "AccelDesired", "mode": "Mode"},
    ControllerStatus: {"mode": "Mode", "solve_time_us": "SolveTime"},
    NodeHeartbeat: {"mode": "Mode", "solver_status": "SolverStatus", "deadline_misses": "DeadlineMisses",
                    "rejected_frames": "RejectedFrames", "bus_errors": "BusErrors",
                    "realtime": "RealtimeScheduling", "memory_locked": "MemoryLocked"},
}
NOT_NUMERIC = ("mode", "solver_status", "realtime", "memory_locked")  # enums and flags, not range-spoilable
FAULT_SIGNALS = {
    Fault.LEADER_LOST: "FaultLeaderLost", Fault.PREDECESSOR_LOST: "FaultPredecessorLost",
    Fault.EGO_LOST: "FaultEgoLost", Fault.SOLVER_FAULT: "FaultSolver", Fault.DEADLINE_MISS: "FaultDeadlineMiss",
    Fault.FRAME_REJECTED: "FaultFrameRejected",
}
ID_BASES = {
    AccelCommand: 0x0A0, EgoSensors: 0x110, EgoRangeRate: 0x120, VehicleState: 0x130, VehiclePosition: 0x140,
    VehiclePlan: 0x150, ControllerStatus: 0x160, NodeHeartbeat: 0x170,
}
LEADER_IDS = {LeaderState: 0x100, LeaderRadar: 0x101, LeaderPosition: 0x102}
DATA_ID_TAG = 0x4000


def dbc_name(msg_type: type, index: int | None) -> str:
    return msg_type.__name__ if index is None else f"{msg_type.__name__}_{index}"


def expected_id(msg_type: type, index: int | None) -> int:
    return LEADER_IDS[msg_type] if index is None else ID_BASES[msg_type] + index


def signal(msg_type: type, name: str, index: int | None = 1):
    return DB.get_message_by_name(dbc_name(msg_type, None if msg_type in LEADER_IDS else index)) \
        .get_signal_by_name(name)


def to_signals(msg) -> dict[str, float]:
    """Physical signal values a message should put on the bus (CRC and counter excluded)."""
    if isinstance(msg, VehiclePlan):
        values: dict[str, float] = {"PlanCount": len(msg.accels)}
        for i in range(PLAN_LENGTH):
            values[f"PlanAccel{i}"] = msg.accels[i] if i < len(msg.accels) else 0.0
        return values
    values = {sig: getattr(msg, field) for field, sig in FIELD_SIGNALS[type(msg)].items()}
    if isinstance(msg, ControllerStatus):
        values.update({sig: 1 if msg.faults & flag else 0 for flag, sig in FAULT_SIGNALS.items()})
    return {k: float(v) for k, v in values.items()}


# --- independent references ---------------------------------------------------------------------------------

def crc16_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE, bit by bit: poly 0x1021, init 0xFFFF, MSB first, no reflection, xorout 0."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def reference_e2e_crc(frame_data: bytes, frame_id: int) -> int:
    data_id = DATA_ID_TAG + frame_id
    return crc16_bitwise(bytes(frame_data[2:]) + bytes([data_id & 0xFF, data_id >> 8]))


# --- strategies ---------------------------------------------------------------------------------------------

def in_range(msg_type: type, sig: str) -> st.SearchStrategy[float]:
    s = signal(msg_type, sig)
    return st.floats(min_value=s.minimum, max_value=s.maximum, allow_nan=False, allow_infinity=False)


def plan_accels() -> st.SearchStrategy[tuple[float, ...]]:
    return st.lists(in_range(VehiclePlan, "PlanAccel0"), max_size=PLAN_LENGTH).map(tuple)


faults = st.sets(st.sampled_from(list(FAULT_SIGNALS))).map(lambda fs: Fault(sum(fs)))
modes = st.sampled_from(list(Mode))
index = st.sampled_from(list(FOLLOWERS))

MESSAGES: dict[type, st.SearchStrategy] = {
    LeaderState: st.builds(LeaderState, speed=in_range(LeaderState, "Speed"), accel=in_range(LeaderState, "Accel")),
    LeaderPosition: st.builds(LeaderPosition, position=in_range(LeaderPosition, "Position")),
    LeaderRadar: st.builds(LeaderRadar, radar_gap=in_range(LeaderRadar, "RadarGap"),
                           radar_range_rate=in_range(LeaderRadar, "RadarRangeRate")),
    VehicleState: st.builds(VehicleState, index=index, speed=in_range(VehicleState, "Speed"),
                            accel=in_range(VehicleState, "Accel")),
    VehiclePosition: st.builds(VehiclePosition, index=index, position=in_range(VehiclePosition, "Position")),
    VehiclePlan: st.builds(VehiclePlan, index=index, accels=plan_accels()),
    EgoSensors: st.builds(EgoSensors, index=index, speed=in_range(EgoSensors, "Speed"),
                          accel=in_range(EgoSensors, "Accel"), radar_gap=in_range(EgoSensors, "RadarGap")),
    EgoRangeRate: st.builds(EgoRangeRate, index=index, radar_range_rate=in_range(EgoRangeRate, "RadarRangeRate")),
    AccelCommand: st.builds(AccelCommand, index=index, accel=in_range(AccelCommand, "AccelDesired"), mode=modes),
    ControllerStatus: st.builds(ControllerStatus, index=index, mode=modes, faults=faults,
                                solve_time_us=st.integers(0, int(signal(ControllerStatus, "SolveTime").maximum))),
    NodeHeartbeat: st.builds(NodeHeartbeat, index=index, mode=modes, solver_status=st.sampled_from(list(SolverStatus)),
                             deadline_misses=st.integers(0, 2047), rejected_frames=st.integers(0, 2047),
                             bus_errors=st.integers(0, 2047), realtime=st.booleans(), memory_locked=st.booleans()),
}
any_message = st.one_of(*MESSAGES.values())
counters = st.integers(0, 255)


def index_of(msg) -> int | None:
    return getattr(msg, "index", None)


def resolution(msg_type: type, sig: str) -> float:
    return float(signal(msg_type, sig).scale)


def assert_close_within_resolution(original, decoded) -> None:
    assert type(decoded) is type(original)
    assert index_of(decoded) == index_of(original)
    want, got = to_signals(original), to_signals(decoded)
    assert want.keys() == got.keys()
    for sig, value in want.items():
        tolerance = resolution(type(original), sig) / 2 + 1e-9 * max(1.0, abs(value))
        assert abs(got[sig] - value) <= tolerance, (sig, value, got[sig])


# --- the DBC ------------------------------------------------------------------------------------------------

def test_dbc_loads_strictly_with_the_documented_layout() -> None:
    db = can_dbc.load_database()
    assert {m.frame_id for m in db.messages} == set(can_dbc.frame_ids())
    expected = {expected_id(t, None): dbc_name(t, None) for t in LEADER_IDS}
    expected |= {expected_id(t, k): dbc_name(t, k) for t in ID_BASES for k in FOLLOWERS}
    assert {m.frame_id: m.name for m in db.messages} == expected
    for m in db.messages:
        assert m.length == 8 and not m.is_extended_frame and not m.is_fd
        crc, counter = m.get_signal_by_name("CRC"), m.get_signal_by_name("Counter")
        assert (crc.start, crc.length, crc.byte_order, crc.is_signed) == (0, 16, "little_endian", False)
        assert (counter.start, counter.length, counter.is_signed) == (16, 8, False)  # byte 2, as in profile 5
        assert m.dbc.attributes["E2EDataID"].value == DATA_ID_TAG + m.frame_id
        assert m.comment and all(s.comment for s in m.signals)
        assert sum(s.length for s in m.signals) <= 64
    for msg_type in ID_BASES:  # every follower's copy has the same signals
        first = DB.get_message_by_name(dbc_name(msg_type, 1))
        layout = [(s.name, s.start, s.length, s.is_signed, s.scale, s.offset, s.minimum, s.maximum)
                  for s in first.signals]
        for k in FOLLOWERS:
            other = DB.get_message_by_name(dbc_name(msg_type, k))
            assert [(s.name, s.start, s.length, s.is_signed, s.scale, s.offset, s.minimum, s.maximum)
                    for s in other.signals] == layout
    assert dict(signal(AccelCommand, "Mode").choices) == {0: "SDHL", 1: "ACC", 2: "STOP"}
    assert dict(signal(ControllerStatus, "Mode").choices) == {int(m): m.name for m in Mode}


@pytest.mark.parametrize(("msg_type", "sig", "low", "high", "worst_step"), [
    (LeaderState, "Speed", 0, 50, 0.01), (VehicleState, "Speed", 0, 50, 0.01), (EgoSensors, "Speed", 0, 50, 0.01),
    (LeaderState, "Accel", -10, 10, 0.01), (VehicleState, "Accel", -10, 10, 0.01),
    (EgoSensors, "Accel", -10, 10, 0.01), (AccelCommand, "AccelDesired", -10, 10, 0.01),
    (VehiclePlan, "PlanAccel0", -10, 10, 0.05),
    (LeaderRadar, "RadarGap", 0, 250, 0.01), (EgoSensors, "RadarGap", 0, 250, 0.01),
    (LeaderRadar, "RadarRangeRate", -30, 30, 0.01), (EgoRangeRate, "RadarRangeRate", -30, 30, 0.01),
    (LeaderPosition, "Position", 0, 100_000, 0.01), (VehiclePosition, "Position", 0, 100_000, 0.01),
    (ControllerStatus, "SolveTime", 0, 65_000, 1),
])
def test_ranges_cover_the_physics(msg_type: type, sig: str, low: float, high: float, worst_step: float) -> None:
    s = signal(msg_type, sig)
    assert s.minimum <= low and s.maximum >= high
    assert s.scale <= worst_step


# --- codec --------------------------------------------------------------------------------------------------

@PROPERTY
@given(msg=any_message, counter=counters)
def test_round_trip_within_resolution(msg, counter: int) -> None:
    frame = encode(msg, counter)
    assert frame.dlc == 8 and len(frame.data) == 8 and not frame.is_extended_id
    assert frame.arbitration_id == expected_id(type(msg), index_of(msg))
    decoded = decode(frame)
    assert decoded.counter == counter
    assert decoded.name == dbc_name(type(msg), index_of(msg))
    assert decoded.frame_id == frame.arbitration_id
    assert_close_within_resolution(msg, decoded.message)
    assert encode(decoded.message, counter).data == frame.data  # decoded values are exactly representable


@PROPERTY
@given(msg=any_message, counter=counters)
def test_cantools_agrees_with_our_codec(msg, counter: int) -> None:
    frame = encode(msg, counter)
    theirs = DB.decode_message(frame.arbitration_id, frame.data, decode_choices=False)
    assert theirs["Counter"] == counter
    assert theirs["CRC"] == reference_e2e_crc(frame.data, frame.arbitration_id)
    ours = to_signals(decode(frame).message)
    assert theirs.keys() - {"CRC", "Counter"} == ours.keys()
    for sig, value in ours.items():
        assert math.isclose(theirs[sig], value, rel_tol=1e-12, abs_tol=1e-9), sig
    # and cantools' strict encoder puts the same physical values in the same bits
    again = DB.encode_message(frame.arbitration_id, {**ours, "CRC": theirs["CRC"], "Counter": counter}, strict=True)
    assert bytes(again) == bytes(frame.data)


def test_known_frame_bytes() -> None:
    # One frame worked out by hand: counter 201 in byte 2, speed 25.3 m/s -> raw 2530 at bit 24, accel -1.23 ->
    # raw -123 (12 bit) at bit 37, gap 17.5 m -> raw 1750 at bit 49 (the largest payload: it ends at bit 63).
    frame = encode(EgoSensors(index=8, speed=25.3, accel=-1.23, radar_gap=17.5), 201)
    word = (201 << 16) | (2530 << 24) | (((-123) & 0xFFF) << 37) | (1750 << 49)
    assert frame.data[2] == 201
    body = word.to_bytes(8, "little")[2:]
    assert frame.arbitration_id == 0x118
    assert bytes(frame.data[2:]) == body
    assert int.from_bytes(frame.data[:2], "little") == reference_e2e_crc(b"\0\0" + body, 0x118)


@PROPERTY
@given(msg=any_message, counter=counters, bit=st.integers(0, 63))
def test_any_single_bit_flip_is_rejected(msg, counter: int, bit: int) -> None:
    frame = encode(msg, counter)
    data = bytearray(frame.data)
    data[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(FrameError) as info:
        decode(can.Message(arbitration_id=frame.arbitration_id, data=data, is_extended_id=False))
    assert info.value.reason in REJECT_REASONS


@PROPERTY
@given(msg=any_message, counter=counters, bit=st.integers(0, 10))
def test_a_frame_under_another_id_is_rejected(msg, counter: int, bit: int) -> None:
    frame = encode(msg, counter)
    moved = can.Message(arbitration_id=frame.arbitration_id ^ (1 << bit), data=frame.data, is_extended_id=False)
    with pytest.raises(FrameError) as info:
        decode(moved)
    assert info.value.reason in ("unknown_id", "bad_crc")


frames = st.builds(
    can.Message,
    arbitration_id=st.one_of(st.sampled_from(can_dbc.frame_ids()), st.integers(0, 0x1FFFFFFF)),
    is_extended_id=st.booleans(), is_remote_frame=st.booleans(), is_error_frame=st.booleans(),
    is_fd=st.booleans(), data=st.binary(max_size=64),
)


@PROPERTY
@given(frame=frames)
def test_random_frames_raise_only_frame_error(frame: can.Message) -> None:
    try:
        decoded = decode(frame)
    except FrameError as exc:
        assert exc.reason in REJECT_REASONS
    else:  # only possible if the random frame happens to be valid
        assert reference_e2e_crc(frame.data, frame.arbitration_id) == int.from_bytes(frame.data[:2], "little")
        assert decoded.frame_id == frame.arbitration_id


@PROPERTY
@given(frame_id=st.sampled_from(can_dbc.frame_ids()), body=st.binary(min_size=6, max_size=6))
def test_random_payload_with_valid_crc_is_decoded_or_out_of_range(frame_id: int, body: bytes) -> None:
    crc = reference_e2e_crc(b"\0\0" + body, frame_id)
    frame = can.Message(arbitration_id=frame_id, data=crc.to_bytes(2, "little") + body, is_extended_id=False)
    try:
        decoded = decode(frame)
    except FrameError as exc:
        assert exc.reason == "out_of_range"
        raw = DB.decode_message(frame_id, frame.data, decode_choices=False, scaling=False)
        message = DB.get_message_by_frame_id(frame_id)
        assert any(not (round((s.minimum - s.offset) / s.scale) <= raw[s.name]
                        <= round((s.maximum - s.offset) / s.scale)) for s in message.signals)
    else:
        assert decoded.counter == body[0]
        assert DB.get_message_by_frame_id(frame_id).name == decoded.name


def frame_with(msg_type: type, index: int | None, raw: dict[str, int]) -> can.Message:
    """A correctly protected frame with raw signal values chosen by hand (possibly out of range)."""
    m = DB.get_message_by_name(dbc_name(msg_type, index))
    word = 0
    for s in m.signals:
        word |= (raw.get(s.name, 0) & ((1 << s.length) - 1)) << s.start
    data = word.to_bytes(8, "little")
    crc = reference_e2e_crc(data, m.frame_id)
    return can.Message(arbitration_id=m.frame_id, data=crc.to_bytes(2, "little") + data[2:], is_extended_id=False)


@pytest.mark.parametrize(("msg_type", "index", "raw"), [
    (AccelCommand, 3, {"Mode": 3}),
    (ControllerStatus, 1, {"Mode": 15}),
    (VehiclePlan, 2, {"PlanCount": 5}),
    (LeaderState, None, {"Speed": 8191}),
    (VehicleState, 4, {"Accel": 2001}),
    (EgoSensors, 8, {"RadarGap": 30001}),
    (EgoRangeRate, 5, {"RadarRangeRate": -4001}),
    (AccelCommand, 1, {"AccelDesired": 1001}),
    (ControllerStatus, 7, {"SolveTime": 1_000_001}),
    (NodeHeartbeat, 2, {"SolverStatus": 3}),
    (NodeHeartbeat, 5, {"Mode": 3}),
])
def test_decode_range_checks_raw_values(msg_type: type, index: int | None, raw: dict[str, int]) -> None:
    with pytest.raises(FrameError) as info:
        decode(frame_with(msg_type, index, raw))
    assert info.value.reason == "out_of_range"


def test_plan_slots_beyond_the_count_are_ignored() -> None:
    decoded = decode(frame_with(VehiclePlan, 1, {"PlanCount": 2, "PlanAccel0": 20, "PlanAccel1": -4,
                                                 "PlanAccel2": 7}))
    assert decoded.message == VehiclePlan(index=1, accels=(1.0, -0.2))


@pytest.mark.parametrize(("frame", "reason"), [
    (can.Message(is_error_frame=True), "error_frame"),
    (can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=8, is_extended_id=False), "remote_frame"),
    (can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=True), "extended_id"),
    (can.Message(arbitration_id=0x100, data=bytes(8), is_fd=True, is_extended_id=False), "fd_frame"),
    (can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False), "unknown_id"),
    (can.Message(arbitration_id=0x100, data=bytes(7), is_extended_id=False), "wrong_length"),
    (can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False, dlc=7), "wrong_length"),
    (can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False), "bad_crc"),
])
def test_each_decode_reason(frame: can.Message, reason: str) -> None:
    with pytest.raises(FrameError) as info:
        decode(frame)
    assert info.value.reason == reason
    assert reason in can_dbc.DECODE_REJECT_REASONS


def set_field_strategy(msg_type: type) -> st.SearchStrategy:
    """A valid message of ``msg_type`` with one numeric field pushed out of its range (or to NaN / inf)."""
    def spoil(msg, field: str, how: str):
        s = signal(msg_type, FIELD_SIGNALS[msg_type][field])
        bad = {"above": s.maximum + s.scale, "below": s.minimum - s.scale, "nan": math.nan,
               "inf": math.inf, "-inf": -math.inf}[how]
        return replace(msg, **{field: bad})

    numeric = [f for f in FIELD_SIGNALS[msg_type] if f not in NOT_NUMERIC]
    return st.builds(spoil, MESSAGES[msg_type], st.sampled_from(numeric),
                     st.sampled_from(["above", "below", "nan", "inf", "-inf"]))


bad_messages = st.one_of(*(set_field_strategy(t) for t in FIELD_SIGNALS))


@PROPERTY
@given(msg=bad_messages, counter=counters)
def test_encode_rejects_out_of_range_values(msg, counter: int) -> None:
    with pytest.raises(FrameError) as info:
        encode(msg, counter)
    assert info.value.reason == "out_of_range"


@pytest.mark.parametrize("make", [
    lambda: encode(VehicleState(index=0, speed=1.0, accel=0.0), 0),
    lambda: encode(VehicleState(index=MAX_FOLLOWERS + 1, speed=1.0, accel=0.0), 0),
    lambda: encode(LeaderState(speed=1.0, accel=0.0), 256),
    lambda: encode(LeaderState(speed=1.0, accel=0.0), -1),
    lambda: encode(VehiclePlan(index=1, accels=(0.0,) * (PLAN_LENGTH + 1)), 0),
    lambda: encode(VehiclePlan(index=1, accels=(0.0, math.nan)), 0),
    lambda: encode(VehiclePlan(index=1, accels=(10.05,)), 0),
    lambda: encode(AccelCommand(index=1, accel=0.0, mode=3), 0),  # type: ignore[arg-type]
    lambda: encode(ControllerStatus(index=1, mode=Mode.SDHL, faults=Fault(1 << 7), solve_time_us=0), 0),
    lambda: encode(ControllerStatus(index=1, mode=Mode.SDHL, faults=Fault.NONE, solve_time_us=-1), 0),
])
def test_encode_rejects_bad_messages(make: Callable[[], can.Message]) -> None:
    with pytest.raises(FrameError) as info:
        make()
    assert info.value.reason == "out_of_range"


def test_heartbeat_known_bits_and_cantools_names() -> None:
    # Worked out by hand: counter 9 in byte 2, mode STOP (2, 2 bits) at bit 24, solver FAILED (1) at 26, realtime
    # at 28, 17 misses at 30, 300 rejections at 41, 2047 bus errors at 52 (11 bits each; bit 63 is spare).
    frame = encode(NodeHeartbeat(index=2, mode=Mode.STOP, solver_status=SolverStatus.FAILED, deadline_misses=17,
                                 rejected_frames=300, bus_errors=2047, realtime=True, memory_locked=False), 9)
    word = (9 << 16) | (2 << 24) | (1 << 26) | (1 << 28) | (17 << 30) | (300 << 41) | (2047 << 52)
    assert can_dbc.HEARTBEAT_COUNT_MAX == 2047
    assert frame.arbitration_id == 0x172
    assert bytes(frame.data[2:]) == word.to_bytes(8, "little")[2:]
    named = DB.decode_message(0x172, frame.data)  # cantools alone gives the value tables' names
    assert (named["Mode"], named["SolverStatus"]) == ("STOP", "FAILED")
    assert dict(signal(NodeHeartbeat, "SolverStatus").choices) == {int(s): s.name for s in SolverStatus}
    # a sender must saturate its counts: one past the 11-bit maximum is refused, not wrapped
    with pytest.raises(FrameError) as info:
        encode(NodeHeartbeat(index=1, mode=Mode.SDHL, solver_status=SolverStatus.OK, deadline_misses=2048,
                             rejected_frames=0, bus_errors=0), 0)
    assert info.value.reason == "out_of_range"


def test_encode_rejects_non_messages() -> None:
    with pytest.raises(TypeError):
        encode(object(), 0)  # type: ignore[arg-type]


def test_frame_id_lookups() -> None:
    assert can_dbc.frame_id(LeaderState) == 0x100
    assert can_dbc.frame_id(AccelCommand, 3) == 0xA3
    assert can_dbc.message_name(0x163) == "ControllerStatus_3"
    with pytest.raises(KeyError):
        can_dbc.frame_id(VehicleState)
    with pytest.raises(KeyError):
        can_dbc.frame_id(LeaderState, 1)


def test_messages_are_frozen_dataclasses_in_si_units() -> None:
    for msg_type in can_dbc.MESSAGE_TYPES:
        assert msg_type.__dataclass_params__.frozen  # type: ignore[attr-defined]
        names = [f.name for f in fields(msg_type)]
        assert ("index" in names) == (msg_type in can_dbc.FOLLOWER_MESSAGE_TYPES)


# --- E2E: CRC -------------------------------------------------------------------------------------------------

def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


CRC_TABLE = _crc_table()


def crc16_table(data: bytes, crc: int = 0xFFFF) -> int:
    """The table-driven CRC-16/CCITT-FALSE the package used before ``binascii.crc_hqx`` (kept as a reference)."""
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ CRC_TABLE[(crc >> 8) ^ byte]
    return crc


def test_crc_check_value() -> None:
    """The catalogue's check value of CRC-16/CCITT-FALSE, from the three implementations."""
    assert crc16_bitwise(b"123456789") == 0x29B1
    assert crc16_table(b"123456789") == 0x29B1
    assert can_dbc.crc16_ccitt_false(b"123456789") == 0x29B1
    assert can_dbc.crc16_ccitt_false(b"") == 0xFFFF


@given(data=st.binary(max_size=64), start=st.integers(0, 0xFFFF))
def test_crc_hqx_equals_the_table_crc(data: bytes, start: int) -> None:
    """binascii.crc_hqx from 0xFFFF is CRC-16/CCITT-FALSE: the same as the table version, from any start value."""
    assert can_dbc.crc16_ccitt_false(data, start) == crc16_table(data, start) == binascii.crc_hqx(data, start)
    assert can_dbc.crc16_ccitt_false(bytearray(data)) == crc16_table(data)


@given(data=st.binary(max_size=64))
def test_table_crc_matches_bitwise_reference(data: bytes) -> None:
    assert can_dbc.crc16_ccitt_false(data) == crc16_bitwise(data)


@given(frame_data=st.binary(min_size=8, max_size=8), data_id=st.integers(0, 0xFFFF))
def test_e2e_crc_is_payload_after_crc_then_data_id_low_high(frame_data: bytes, data_id: int) -> None:
    expected = crc16_bitwise(frame_data[2:] + bytes([data_id & 0xFF, data_id >> 8]))
    assert can_dbc.e2e_crc(frame_data, data_id) == expected


# --- E2E: counters ------------------------------------------------------------------------------------------

def test_counter_monitor_basics() -> None:
    mon = CounterMonitor()
    assert mon.check(0x100, 7) is None          # first frame of an id: accepted whatever its counter
    assert mon.check(0x100, 8) is None
    assert mon.check(0x100, 8) == "repeated_counter"
    assert mon.check(0x100, 9) is None           # a repeat does not move the reference
    assert mon.check(0x100, 11) == "counter_jump"
    assert mon.check(0x100, 12) is None          # follows the rejected 11: re-synced to the sender
    assert mon.check(0x101, 3) is None           # ids are independent
    assert mon.check(0x101, 4) is None
    mon.reset(0x100)
    assert mon.check(0x100, 2) is None           # first frame after a reset
    mon.reset()
    assert mon.check(0x101, 0) is None


def test_counter_wraps_255_to_0() -> None:
    mon = CounterMonitor()
    for c in [253, 254, 255, 0, 1]:
        assert mon.check(0x1A1, c) is None
    assert mon.check(0x1A1, 0) == "old_counter"  # 1 -> 0 is one step behind: an old frame
    assert mon.check(0x1A1, 2) is None            # the stream goes on from 1, not from the old frame
    assert can_dbc.COUNTER_MODULO == 256


def test_counter_max_delta() -> None:
    mon = CounterMonitor(max_delta=3)
    assert mon.check(1, 254) is None
    assert mon.check(1, 1) is None                # 254 -> 1 is +3 across the wrap
    assert mon.check(1, 5) == "counter_jump"      # +4
    assert mon.check(1, 5) == "counter_jump"      # still +4 from the last accepted 1 (a rejected frame is no
    assert mon.check(1, 6) is None                # reference, only a candidate: 6 follows it, so re-synced)
    assert mon.check(1, 6) == "repeated_counter"
    assert mon.check(1, 6 + 127) == "counter_jump"  # the farthest ahead
    assert mon.check(1, 7) is None                  # the genuine stream goes on from 6
    assert mon.check(1, 7 + 128) == "old_counter"   # half the circle: behind
    for bad in (0, 128, 255, 256):
        with pytest.raises(ConfigError):
            CounterMonitor(max_delta=bad)
    assert CounterMonitor(max_delta=127).max_delta == 127


@given(start=counters, steps=st.lists(st.integers(1, 127), min_size=1, max_size=60), max_delta=st.integers(1, 127))
def test_counter_monitor_property(start: int, steps: list[int], max_delta: int) -> None:
    """A sender that only loses frames: each frame is accepted or a jump, the frame right after a jump is
    accepted, and nothing is ever taken for an old frame."""
    mon = CounterMonitor(max_delta=max_delta)
    assert mon.check(9, start) is None
    counter = start
    for step in steps:
        counter = (counter + step) % 256
        assert mon.check(9, counter) == (None if step <= max_delta else "counter_jump")
        assert mon.check(9, counter) == ("repeated_counter" if step <= max_delta else "counter_jump")
        counter = (counter + 1) % 256
        assert mon.check(9, counter) is None  # after a jump: follows it, re-synced


@pytest.mark.parametrize("age", [1, 2, 3, 13, 14, 15, 16, 17, 100, 128, 129, 200, 252])
def test_replay_of_an_old_frame_within_256_periods_is_rejected(age: int) -> None:
    """Every genuine frame followed by the genuine frame of ``age`` periods earlier (the fault campaign's replay
    class, 1.3 s = 13 periods): each replay is rejected and each genuine frame accepted, with the node's
    ``max_delta = 3``. The 4-bit counter accepted 13..15 (its counter looked 1..3 ahead) and 29..31 etc."""
    enc, mon = Encoder(start=250), CounterMonitor(max_delta=3)  # the stream wraps during the test
    sent = [decode(enc.encode(LeaderState(speed=20.0, accel=0.0))) for _ in range(age + 300)]
    reasons = []
    for t in range(age, len(sent)):
        assert mon.check(sent[t].frame_id, sent[t].counter) is None, f"genuine frame {t} rejected"
        reasons.append(mon.check(sent[t].frame_id, sent[t - age].counter))
    assert None not in reasons
    assert set(reasons) == {"old_counter" if age <= 128 else "counter_jump"}


@pytest.mark.parametrize("age", [253, 254, 255, 256])
def test_what_the_8_bit_counter_cannot_tell(age: int) -> None:
    """The window that remains: a frame 253..255 periods old (25.3 to 25.5 s at 10 Hz) looks 1..3 frames ahead and
    is accepted (the plausibility checks have to catch it); 256 periods old, it repeats the counter."""
    enc, mon = Encoder(), CounterMonitor(max_delta=3)
    sent = [decode(enc.encode(LeaderState(speed=20.0, accel=0.0))) for _ in range(age + 1)]
    assert mon.check(sent[age].frame_id, sent[age].counter) is None
    assert mon.check(sent[0].frame_id, sent[0].counter) == (None if age < 256 else "repeated_counter")


def test_reordered_frames_cost_one_rejection_each() -> None:
    """Jitter: frame 2 overtakes frame 1. 1 is then old and rejected; 3 follows 2, so the stream is not lost."""
    mon = CounterMonitor(max_delta=3)
    assert [mon.check(5, c) for c in (0, 2, 1, 3, 4, 6, 5, 7)] == \
        [None, None, "old_counter", None, None, None, "old_counter", None]


def test_a_restarted_sender_is_followed_after_two_frames() -> None:
    """A sender that restarts from 0 looks old (or far ahead); its second frame follows the first: re-synced."""
    mon = CounterMonitor(max_delta=3)
    for c in range(40, 60):
        assert mon.check(7, c) is None
    assert mon.check(7, 0) == "old_counter"
    assert mon.check(7, 1) is None
    assert mon.check(7, 2) is None


def test_encoder_rolls_counters_per_id() -> None:
    enc = Encoder()
    mon = CounterMonitor()
    lead = LeaderState(speed=10.0, accel=0.0)
    seen = []
    for _ in range(600):
        d = decode(enc.encode(lead))
        assert mon.check(d.frame_id, d.counter) is None
        seen.append(d.counter)
    assert seen == [i % 256 for i in range(600)]  # wraps 255 -> 0 twice
    assert decode(enc.encode(VehicleState(index=2, speed=1.0, accel=0.0))).counter == 0  # its own counter
    assert decode(enc.encode(VehicleState(index=3, speed=1.0, accel=0.0))).counter == 0
    with pytest.raises(FrameError):
        enc.encode(LeaderState(speed=math.nan, accel=0.0))
    d = decode(enc.encode(lead))                    # the rejected message did not consume a counter value
    assert d.counter == 600 % 256 and mon.check(d.frame_id, d.counter) is None
    enc.reset()
    assert decode(enc.encode(lead)).counter == 0


def test_reject_reasons_are_listed_once() -> None:
    assert len(set(REJECT_REASONS)) == len(REJECT_REASONS)
    assert set(REJECT_REASONS) == set(can_dbc.DECODE_REJECT_REASONS) | {"repeated_counter", "counter_jump",
                                                                         "old_counter"}


def test_decoded_message_keeps_enum_types() -> None:
    msg = ControllerStatus(index=5, mode=Mode.STOP, faults=Fault.EGO_LOST | Fault.SOLVER_FAULT, solve_time_us=65_535)
    decoded = decode(encode(msg, 4)).message
    assert decoded == msg
    assert isinstance(decoded.mode, Mode) and isinstance(decoded.faults, Fault)  # type: ignore[union-attr]


@pytest.mark.parametrize("accel", [-9.0, -8.53, -5.01])
def test_emergency_commands_and_plans_travel_and_decode_with_cantools_alone(accel: float) -> None:
    """Issue 13: the safety layer commands (and broadcasts in its plan) down to the emergency capacity -9 m/s^2,
    below the comfort bound; the AccelDesired and PlanAccel ranges carry it, and cantools decodes it from the DBC."""
    enc = can_dbc.Encoder()
    cmd = enc.encode(AccelCommand(1, accel, Mode.SDHL))
    assert can_dbc.decode(cmd).message.accel == pytest.approx(accel, abs=1e-9)
    assert DB.decode_message(cmd.arbitration_id, cmd.data)["AccelDesired"] == pytest.approx(accel, abs=1e-9)
    plan = enc.encode(VehiclePlan(1, (accel, -9.0)))
    assert can_dbc.decode(plan).message.accels[1] == pytest.approx(-9.0)
    assert DB.decode_message(plan.arbitration_id, plan.data)["PlanAccel1"] == pytest.approx(-9.0)
    for msg_type, sig in ((AccelCommand, "AccelDesired"), (VehiclePlan, "PlanAccel0")):
        assert signal(msg_type, sig).minimum <= -9.0


# --- the DBC is generated ------------------------------------------------------------------------------------

def test_committed_dbc_is_the_generated_one() -> None:
    """sdhl.dbc is generated from one spec per message kind (python -m can_dbc.generate): a hand edit, or a spec
    change without regenerating, fails here."""
    from can_dbc.generate import dbc_text

    assert DBC_PATH.read_bytes() == dbc_text().encode("utf-8"), "run: python -m can_dbc.generate"


def test_generate_check_and_write(tmp_path) -> None:
    from can_dbc.generate import main

    out = tmp_path / "sdhl.dbc"
    assert main(["--check", "--out", str(out)]) == 1  # missing
    assert main(["--out", str(out)]) == 0
    assert main(["--check", "--out", str(out)]) == 0 and out.read_bytes() == DBC_PATH.read_bytes()
    out.write_bytes(out.read_bytes().replace(b"[0|80]", b"[0|81]", 1))
    assert main(["--check", "--out", str(out)]) == 1


def test_generator_rejects_a_layout_that_does_not_fit() -> None:
    """Data signals are packed after the E2E header; 40 bits remain with the 8-bit counter."""
    from can_dbc import generate as g

    wide = g.Kind("Wide", 0x7F0, False, "LEADER", "too wide", (g.Sig("A", 32), g.Sig("B", 32)))
    with pytest.raises(ValueError, match="past the 64 bits"):
        g._expand(wide, None)
    with pytest.raises(ValueError, match="double quote"):
        g._expand(g.Kind("Quote", 0x7F0, False, "LEADER", 'a "quoted" word'), None)


def test_every_kind_expands_to_the_codecs_frames() -> None:
    """The spec and the codec agree on every frame: name, ID, sender and E2E data ID per follower."""
    from can_dbc.generate import KINDS, messages

    msgs = messages()
    assert [m.frame_id for m in msgs] == list(can_dbc.frame_ids())
    assert {m.name for m in msgs} == {can_dbc.message_name(i) for i in can_dbc.frame_ids()}
    assert len(msgs) == sum(MAX_FOLLOWERS if k.per_follower else 1 for k in KINDS)
    for m in DB.messages:
        assert m.dbc.attributes["E2EDataID"].value == 0x4000 + m.frame_id
        assert m.senders == [next(g.sender for g in msgs if g.name == m.name)]
