"""``sdhl.dbc``, generated: one spec per message kind, expanded for each follower; the E2E header from ``e2e``.

``python -m can_dbc.generate`` writes the file (``--check`` only compares); ``dbc_text()`` is the pure generator
that returns it as a string. The committed ``sdhl.dbc`` must be exactly ``dbc_text()`` (a test checks it), so a
hand edit of the DBC, or a spec change without regenerating it, fails the tests. The codec reads the committed
file, so the codec and any tool that decodes the traffic with cantools see the same layout by construction.

A message kind is its name, its frame ID (a follower's: base + k), its sender, its comment and its data signals.
The data signals are packed in order, little-endian, right after the E2E header (CRC in bits 0..15, then the
rolling counter); the generator checks that they fit in the 64 bits of a classic frame. Comments may name
``{who}`` ("the leader" or "follower k") and ``{k}``. Numbers are written as decimals (scale, offset, bounds), so
the DBC shows exactly the resolution the spec gives.

This module imports only the standard library and the package's own E2E constants and message enums: it must
work when the committed DBC is broken or stale (the codec, which loads that file, is never imported here).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path

from .e2e import COUNTER_BITS, COUNTER_MODULO, COUNTER_START_BIT, CRC_BYTES
from .messages import HEARTBEAT_COUNT_MAX, MAX_FOLLOWERS, PLAN_LENGTH, Fault, Mode, SolverStatus

DBC_FILE: Path = Path(__file__).with_name("sdhl.dbc")
FRAME_BITS = 64
DATA_START_BIT = COUNTER_START_BIT + COUNTER_BITS
"""The first bit after the E2E header: where a message's data signals start."""
DATA_ID_BASE = 0x4000
"""The E2E data ID of a message is ``DATA_ID_BASE + frame ID`` (DBC attribute ``E2EDataID``)."""

FAULT_SIGNALS: tuple[tuple[Fault, str], ...] = (
    (Fault.LEADER_LOST, "FaultLeaderLost"),
    (Fault.PREDECESSOR_LOST, "FaultPredecessorLost"),
    (Fault.EGO_LOST, "FaultEgoLost"),
    (Fault.SOLVER_FAULT, "FaultSolver"),
    (Fault.DEADLINE_MISS, "FaultDeadlineMiss"),
    (Fault.FRAME_REJECTED, "FaultFrameRejected"),
)
"""``ControllerStatus``'s fault flags and their 1-bit DBC signals, in bit order (the codec maps them too)."""
PLAN_COUNT_SIGNAL = "PlanCount"
PLAN_SIGNALS: tuple[str, ...] = tuple(f"PlanAccel{i}" for i in range(PLAN_LENGTH))


@dataclass(frozen=True)
class Sig:
    """One data signal: ``length`` bits, physical value = raw * scale + offset, in ``[minimum, maximum]``.

    Numbers are decimal strings, written to the DBC as given. ``minimum``/``maximum`` default to the full raw
    range.
    """

    name: str
    length: int
    signed: bool = False
    scale: str = "1"
    offset: str = "0"
    minimum: str | None = None
    maximum: str | None = None
    unit: str = ""
    comment: str = ""
    choices: tuple[tuple[int, str], ...] = ()


@dataclass(frozen=True)
class Kind:
    """One kind of message: the leader's (one frame) or a follower's (one frame per follower k = 1..8)."""

    name: str
    frame_id: int
    """The frame ID; for a per-follower kind the base, follower k's frame being ``frame_id + k``."""
    per_follower: bool
    sender: str
    """The sending node; ``_k`` is appended for a per-follower kind."""
    comment: str
    signals: tuple[Sig, ...] = field(default=())


# --- the spec ----------------------------------------------------------------------------------------------

_MODE = Sig("Mode", 4, maximum=str(max(Mode)), choices=tuple((int(m), m.name) for m in Mode),
            comment="Controller mode: 0 SDHL (scenario-tree MPC), 1 ACC (own radar, larger gap), 2 STOP "
                    "(controlled stop).")
# The heartbeat is the one message the 8-bit E2E counter left short of room (it needed 44 data bits, 40 remain):
# its mode takes the 2 bits three modes need, and its counts 11 bits (HEARTBEAT_COUNT_MAX) instead of 12.
_MODE_2BIT = dataclasses.replace(_MODE, length=2)
_SPEED = Sig("Speed", 13, scale="0.01", minimum="0", maximum="80", unit="m/s",
             comment="Longitudinal speed of {who}.")
_ACCEL = Sig("Accel", 12, signed=True, scale="0.01", minimum="-20", maximum="20", unit="m/s^2",
             comment="Measured longitudinal acceleration of {who}.")
_POSITION = Sig("Position", 32, signed=True, scale="0.01", unit="m",
                comment="Along-road position of the front bumper of {who}, in the common road frame; signed 32 bit "
                        "at 0.01 m, no wrap.")


def _gap(comment: str) -> Sig:
    return Sig("RadarGap", 15, scale="0.01", minimum="0", maximum="300", unit="m", comment=comment)


def _range_rate(comment: str) -> Sig:
    return Sig("RadarRangeRate", 13, signed=True, scale="0.01", minimum="-40", maximum="40", unit="m/s",
               comment=comment)


def _count(name: str, comment: str) -> Sig:
    return Sig(name, HEARTBEAT_COUNT_MAX.bit_length(), maximum=str(HEARTBEAT_COUNT_MAX), comment=comment)


def _flag(name: str, comment: str) -> Sig:
    return Sig(name, 1, comment=comment)


_FAULT_COMMENTS: dict[Fault, str] = {
    Fault.LEADER_LOST: "Leader data lost.",
    Fault.PREDECESSOR_LOST: "Predecessor data lost.",
    Fault.EGO_LOST: "Own sensor data lost.",
    Fault.SOLVER_FAULT: "Solver failed or returned an unusable solution.",
    Fault.DEADLINE_MISS: "The last control step missed its deadline.",
    Fault.FRAME_REJECTED: "At least one received frame was rejected since the last status.",
}

KINDS: tuple[Kind, ...] = (
    Kind("AccelCommand", 0xA0, True, "CTRL",
         "Controller -> actuator of follower {k}: desired acceleration and the mode that produced it. Sent once per "
         "completed control step.",
         (_MODE, Sig("AccelDesired", 11, signed=True, scale="0.01", minimum="-10", maximum="10", unit="m/s^2",
                     comment="Desired acceleration (controller output)."))),
    Kind("LeaderState", 0x100, False, "LEADER", "Leader (human-driven) speed and acceleration.", (_SPEED, _ACCEL)),
    Kind("LeaderRadar", 0x101, False, "LEADER", "Leader's radar to the background vehicle ahead of it.",
         (_gap("Radar gap (bumper to bumper) from the leader to the background vehicle ahead of it."),
          _range_rate("Radar range rate from the leader to the background vehicle ahead of it; positive when the "
                      "gap opens."))),
    Kind("LeaderPosition", 0x102, False, "LEADER", "Leader's along-road position (front bumper).", (_POSITION,)),
    Kind("EgoSensors", 0x110, True, "VEH",
         "Own sensors of follower {k}: speed, acceleration, radar gap to its predecessor (range rate in "
         "EgoRangeRate_{k}).",
         (_SPEED, _ACCEL, _gap("Radar gap (bumper to bumper) from follower {k} to its predecessor."))),
    Kind("EgoRangeRate", 0x120, True, "VEH",
         "Radar range rate of follower {k} to its predecessor (does not fit beside EgoSensors_{k}).",
         (_range_rate("Radar range rate from follower {k} to its predecessor; positive when the gap opens."),)),
    Kind("VehicleState", 0x130, True, "CTRL", "Follower {k} speed and acceleration, broadcast to the platoon.",
         (_SPEED, _ACCEL)),
    Kind("VehiclePosition", 0x140, True, "CTRL",
         "Follower {k} along-road position (front bumper), broadcast to the platoon.", (_POSITION,)),
    Kind("VehiclePlan", 0x150, True, "CTRL",
         "Follower {k} planned accelerations from its last solve, broadcast to the platoon.",
         (Sig(PLAN_COUNT_SIGNAL, PLAN_LENGTH.bit_length(), maximum=str(PLAN_LENGTH),
              comment=f"Number of valid PlanAccel values (0..{PLAN_LENGTH}); slots at or beyond it are sent as 0 "
                      "and ignored."),
          *(Sig(name, 9, signed=True, scale="0.05", minimum="-10", maximum="10", unit="m/s^2",
                comment=f"Planned acceleration for control step t+{i} (t = the step this frame is sent in; "
                        "PlanAccel0 is the command applied now).") for i, name in enumerate(PLAN_SIGNALS)))),
    Kind("ControllerStatus", 0x160, True, "CTRL", "Controller status of follower {k}.",
         (_MODE, *(_flag(name, _FAULT_COMMENTS[flag]) for flag, name in FAULT_SIGNALS),
          Sig("SolveTime", 20, maximum="1000000", unit="us",
              comment="Wall time of the last control step's solve."))),
    Kind("NodeHeartbeat", 0x170, True, "CTRL",
         "Heartbeat of follower {k}'s controller process (sdhl node), once per control period after its command: "
         "mode, solver status, scheduling and running counts since the process started (counts saturate at "
         f"{HEARTBEAT_COUNT_MAX}).",
         (_MODE_2BIT,
          Sig("SolverStatus", 2, maximum=str(max(SolverStatus)), choices=tuple((int(s), s.name) for s in SolverStatus),
              comment="Last step's solver: 0 OK, 1 FAILED (failed, too slow or unusable plan), 2 NOT_RUN (a "
                      "fallback mode that needs no solve)."),
          _flag("RealtimeScheduling", "1 when the process runs under SCHED_FIFO (sdhl node --rt-priority was "
                                      "granted)."),
          _flag("MemoryLocked", "1 when the process memory is locked (mlockall succeeded)."),
          _count("DeadlineMisses", "Control periods whose command went out late since the process started "
                                   "(saturating)."),
          _count("RejectedFrames", "Received frames rejected (E2E, range, plausibility) since the process started "
                                   "(saturating)."),
          _count("BusErrors", "Failed sends or receives and bus reopenings (interface down) since the process "
                              "started (saturating)."))),
)

_CRC_COMMENT = ("E2E CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0) over bytes "
                f"{CRC_BYTES}..7 followed by the E2EDataID attribute of this message, low byte then high byte; stored "
                f"little-endian in bytes 0..{CRC_BYTES - 1}.")
_COUNTER_COMMENT = f"E2E rolling counter, +1 mod {COUNTER_MODULO} per frame sent on this ID."


# --- expansion ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Placed:
    sig: Sig
    start: int
    comment: str


@dataclass(frozen=True)
class _Message:
    frame_id: int
    name: str
    sender: str
    comment: str
    signals: tuple[_Placed, ...]


def _num(text: str) -> str:
    return f"{Decimal(text).normalize():f}"


def _bounds(sig: Sig) -> tuple[str, str]:
    scale, offset = Decimal(sig.scale), Decimal(sig.offset)
    lo, hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.signed else (0, (1 << sig.length) - 1)
    minimum = sig.minimum if sig.minimum is not None else str(lo * scale + offset)
    maximum = sig.maximum if sig.maximum is not None else str(hi * scale + offset)
    return _num(minimum), _num(maximum)


def _expand(kind: Kind, k: int | None) -> _Message:
    who = "the leader" if k is None else f"follower {k}"

    def text(s: str) -> str:
        return s.format(who=who, k=k)

    name = kind.name if k is None else f"{kind.name}_{k}"
    header = (_Placed(Sig("CRC", 8 * CRC_BYTES), 0, _CRC_COMMENT),
              _Placed(Sig("Counter", COUNTER_BITS, maximum=str(COUNTER_MODULO - 1)), COUNTER_START_BIT,
                      _COUNTER_COMMENT))
    placed, bit = [], DATA_START_BIT
    for sig in kind.signals:
        start, bit = bit, bit + sig.length
        if bit > FRAME_BITS:
            raise ValueError(f"{name}.{sig.name}: ends at bit {bit}, past the {FRAME_BITS} bits of a classic frame")
        placed.append(_Placed(sig, start, text(sig.comment)))
    if any('"' in t for t in (text(kind.comment), *(p.comment for p in placed))):
        raise ValueError(f"{name}: a DBC comment cannot contain a double quote")
    return _Message(frame_id=kind.frame_id + (k or 0), name=name,
                    sender=kind.sender if k is None else f"{kind.sender}_{k}", comment=text(kind.comment),
                    signals=header + tuple(placed))


def messages() -> tuple[_Message, ...]:
    """Every message of the bus, ascending by frame ID."""
    out = [_expand(kind, k) for kind in KINDS
           for k in (range(1, MAX_FOLLOWERS + 1) if kind.per_follower else (None,))]
    ids = [m.frame_id for m in out]
    if len(set(ids)) != len(ids) or max(ids) >= 1 << 11:
        raise ValueError("frame IDs must be distinct 11-bit IDs")
    return tuple(sorted(out, key=lambda m: m.frame_id))


def _global_comment() -> str:
    ids = []
    for kind in sorted(KINDS, key=lambda kind: kind.frame_id):
        ids.append(f"{kind.name}_k 0x{kind.frame_id:X}+k" if kind.per_follower else f"{kind.name} 0x{kind.frame_id:X}")
    counter_end = COUNTER_START_BIT + COUNTER_BITS - 1
    return (
        "SDHL-CACC platoon bus. Classic CAN, 11-bit IDs, every frame 8 bytes, all signals little-endian (Intel). "
        f"E2E (AUTOSAR profile 5 style): CRC signal in bytes 0..{CRC_BYTES - 1} (little-endian) and a "
        f"{COUNTER_BITS}-bit Counter in bits {COUNTER_START_BIT}..{counter_end}; CRC = CRC-16/CCITT-FALSE (poly "
        f"0x1021, init 0xFFFF, no reflection, xorout 0) over bytes {CRC_BYTES}..7 followed by the message's "
        f"E2EDataID attribute, low byte then high byte. E2EDataID = 0x{DATA_ID_BASE:X} + frame ID. "
        f"IDs: {', '.join(ids)}, for follower k = 1..{MAX_FOLLOWERS}. Bits not covered by a signal are sent as 0."
    )


def dbc_text() -> str:
    """The whole ``sdhl.dbc``, as it must be committed."""
    msgs = messages()
    nodes = ["LEADER", *(f"CTRL_{k}" for k in range(1, MAX_FOLLOWERS + 1)),
             *(f"VEH_{k}" for k in range(1, MAX_FOLLOWERS + 1))]
    lines = ['VERSION "sdhl-cacc 1"', "", "NS_ :", *(f"\t{ns}" for ns in ("CM_", "BA_DEF_", "BA_", "VAL_",
                                                                           "BA_DEF_DEF_")),
             "", "BS_:", "", f"BU_: {' '.join(nodes)}", ""]
    for m in msgs:
        lines.append(f"BO_ {m.frame_id} {m.name}: 8 {m.sender}")
        for p in m.signals:
            lo, hi = _bounds(p.sig)
            lines.append(f" SG_ {p.sig.name} : {p.start}|{p.sig.length}@1{'-' if p.sig.signed else '+'} "
                         f"({_num(p.sig.scale)},{_num(p.sig.offset)}) [{lo}|{hi}] \"{p.sig.unit}\" Vector__XXX")
        lines.append("")
    lines.append(f'CM_ "{_global_comment()}";')
    for m in msgs:
        lines.append(f'CM_ BO_ {m.frame_id} "{m.comment}";')
        lines += [f'CM_ SG_ {m.frame_id} {p.sig.name} "{p.comment}";' for p in m.signals if p.comment]
    lines += ['BA_DEF_ "BusType" STRING ;', 'BA_DEF_ BO_ "E2EDataID" INT 0 65535;', 'BA_DEF_DEF_ "BusType" "CAN";',
              'BA_DEF_DEF_ "E2EDataID" 0;', 'BA_ "BusType" "CAN";']
    lines += [f'BA_ "E2EDataID" BO_ {m.frame_id} {DATA_ID_BASE + m.frame_id};' for m in msgs]
    for m in msgs:
        for p in m.signals:
            if p.sig.choices:
                pairs = " ".join(f'{value} "{label}"' for value, label in p.sig.choices)
                lines.append(f"VAL_ {m.frame_id} {p.sig.name} {pairs} ;")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m can_dbc.generate", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=DBC_FILE, help=f"where to write (default {DBC_FILE})")
    parser.add_argument("--check", action="store_true", help="only compare: exit 1 if the file is not current")
    args = parser.parse_args(argv)
    text = dbc_text()
    if args.check:
        current = args.out.read_bytes() if args.out.exists() else None
        if current != text.encode("utf-8"):
            print(f"{args.out} is not what can_dbc.generate generates: run python -m can_dbc.generate",
                  file=sys.stderr)
            return 1
        return 0
    args.out.write_bytes(text.encode("utf-8"))  # bytes: "\n" line ends on every platform
    print(f"{args.out}: {len(messages())} messages")
    return 0


if __name__ == "__main__":
    sys.exit(main())
