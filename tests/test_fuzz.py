"""Fuzzing (hypothesis): the frame decoder, the controller node, and the ``sdhl solve`` JSON input.

Budgets (issue 7): 100 000 fuzzed frames (60 000 through the decoder, 40 000 through nodes) and 10 000 fuzzed JSON
states (through ``state.from_mapping`` / ``from_json``, a few dozen also through ``sdhl solve`` in-process). Each
example is a batch, so hypothesis's per-example overhead stays small; every batch still shrinks.

Properties: nothing crashes; every rejection is a named, counted reason; for a node
``received == accepted + ignored + sum(rejected)`` and every command it sends is inside the bounds; a state is
either valid (finite, in range) or a ``ConfigError`` that names its field.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import can_dbc
from can_dbc import (
    AccelCommand,
    ControllerStatus,
    EgoRangeRate,
    EgoSensors,
    Fault,
    LeaderPosition,
    LeaderRadar,
    LeaderState,
    Mode,
    VehiclePlan,
    VehiclePosition,
    VehicleState,
)
from can_dbc.e2e import e2e_crc
from sdhl_runtime import ControllerNode
from sdhl_runtime.cli import main
from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.errors import ConfigError
from sdhl_runtime.plausibility import PLAUSIBILITY_REJECT_REASONS
from sdhl_runtime.state import ControllerInput, from_json, from_mapping

from _solvers import ensure

FUZZ = settings(deadline=None, derandomize=False, print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.large_base_example, HealthCheck.function_scoped_fixture])


def fuzz(examples: int) -> settings:
    return settings(FUZZ, max_examples=examples)
IDS = can_dbc.frame_ids()
DATA_IDS = {fid: 0x4000 + fid for fid in IDS}
NODE_REASONS = set(can_dbc.REJECT_REASONS) | set(PLAUSIBILITY_REJECT_REASONS) | {"decode_error"}
A_MIN, A_MAX = SdhlConfig().vehicle.a_min, SdhlConfig().vehicle.a_max


@pytest.fixture(scope="module")
def build_dir():
    return ensure(SdhlConfig())


# --- strategies --------------------------------------------------------------------------------------------

def _val(lo: float, hi: float, step: float) -> st.SearchStrategy[float]:
    return st.integers(round(lo / step), round(hi / step)).map(lambda r: round(r * step, 6))


speed = _val(0.0, 80.0, 0.01)
accel = _val(-20.0, 20.0, 0.01)
gap = _val(0.0, 300.0, 0.01)
rate = _val(-40.0, 40.0, 0.01)
position = _val(-1e6, 1e6, 0.01)
index = st.integers(1, can_dbc.MAX_FOLLOWERS)

messages = st.one_of(
    st.builds(LeaderState, speed, accel),
    st.builds(LeaderRadar, gap, rate),
    st.builds(LeaderPosition, position),
    st.builds(VehicleState, index, speed, accel),
    st.builds(VehiclePosition, index, position),
    st.builds(VehiclePlan, index, st.lists(_val(-10.0, 10.0, 0.05), max_size=can_dbc.PLAN_LENGTH).map(tuple)),
    st.builds(EgoSensors, index, speed, accel, gap),
    st.builds(EgoRangeRate, index, rate),
    st.builds(AccelCommand, index, _val(-10.0, 10.0, 0.01), st.sampled_from(list(Mode))),
    st.builds(ControllerStatus, index, st.sampled_from(list(Mode)), st.integers(0, 63).map(Fault),
              st.integers(0, 1_000_000)),
)


def _with_crc(fid: int, payload: bytes) -> can.Message:
    data = bytearray(2) + bytearray(payload)
    data[0:2] = e2e_crc(data, DATA_IDS[fid]).to_bytes(2, "little")
    return can.Message(arbitration_id=fid, data=data, is_extended_id=False, dlc=8)


@st.composite
def frames(draw: st.DrawFn) -> can.Message:
    kind = draw(st.integers(0, 5))
    if kind == 0:  # anything a bus can carry
        ext = draw(st.booleans())
        fd = draw(st.integers(0, 9)) == 0
        n = draw(st.integers(0, 64 if fd else 8))
        return can.Message(arbitration_id=draw(st.integers(0, (1 << (29 if ext else 11)) - 1)), is_extended_id=ext,
                           is_remote_frame=draw(st.integers(0, 19)) == 0, is_error_frame=draw(st.integers(0, 19)) == 0,
                           is_fd=fd, data=draw(st.binary(min_size=n, max_size=n)), check=False)
    if kind == 1:  # a known ID, random bytes (wrong length too)
        n = draw(st.sampled_from([8, 8, 8, 0, 3, 7]))
        return can.Message(arbitration_id=draw(st.sampled_from(IDS)), is_extended_id=False,
                           data=draw(st.binary(min_size=n, max_size=n)))
    if kind == 2:  # a known ID, random payload with a valid CRC: the range checks see raw garbage
        return _with_crc(draw(st.sampled_from(IDS)), draw(st.binary(min_size=6, max_size=6)))
    msg = can_dbc.encode(draw(messages), draw(st.integers(0, 15)))
    if kind == 3:  # a valid frame with bits flipped
        data = bytearray(msg.data)
        for bit in draw(st.lists(st.integers(0, 63), min_size=1, max_size=4, unique=True)):
            data[bit // 8] ^= 1 << (bit % 8)
        msg.data = data
    return msg  # kinds 4, 5: valid frames


# --- the decoder -------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_decoder_fuzz_sixty_thousand_frames():
    seen = {"frames": 0, "accepted": 0, "rejected": 0}

    @fuzz(300)
    @given(st.lists(frames(), min_size=200, max_size=200))
    def batch(fs: list[can.Message]) -> None:
        for f in fs:
            seen["frames"] += 1
            try:
                d = can_dbc.decode(f)
            except can_dbc.FrameError as exc:
                assert exc.reason in can_dbc.DECODE_REJECT_REASONS
                seen["rejected"] += 1
                continue
            seen["accepted"] += 1
            again = can_dbc.decode(can_dbc.encode(d.message, d.counter))  # a fixed point: nothing lost or made up
            assert again.message == d.message and again.counter == d.counter and again.frame_id == d.frame_id

    batch()
    assert seen["frames"] >= 60_000, seen
    assert seen["accepted"] > 1000 and seen["rejected"] > 1000, seen


# --- the node ----------------------------------------------------------------------------------------------

class _Stream:
    """A physically consistent platoon (follower 2's view) whose frames the fuzzer perturbs."""

    def __init__(self) -> None:
        self.enc = can_dbc.Encoder()

    def frames(self, n: int, v: float) -> list[can.Message]:
        x_l = 1000.0 + v * 0.1 * n
        x = [x_l - 19.5 * k for k in (1, 2)]
        e = self.enc
        return [e.encode(LeaderState(v, 0.0)), e.encode(LeaderRadar(19.42, 0.0)),
                e.encode(LeaderPosition(round(x_l, 2))),
                e.encode(VehicleState(1, v, 0.0)), e.encode(VehiclePosition(1, round(x[0], 2))),
                e.encode(VehiclePlan(1, (0.0,) * 4)), e.encode(ControllerStatus(1, Mode.SDHL, Fault.NONE, 100)),
                e.encode(EgoSensors(2, v, 0.0, 15.0)), e.encode(EgoRangeRate(2, 0.0)),
                e.encode(VehiclePosition(2, round(x[1], 2)))]


@st.composite
def node_batches(draw: st.DrawFn) -> list[tuple[str, object]]:
    """~400 frames in 20 control periods: genuine frames, implausible ones with a valid CRC and the next counter,
    replays, corrupted and random frames; a tick at the end of each period."""
    out: list[tuple[str, object]] = []
    for _ in range(20):
        out.append(("genuine", draw(st.floats(0.0, 40.0, allow_nan=False))))
        for _ in range(draw(st.integers(7, 17))):
            choice = draw(st.integers(0, 3))
            if choice == 0:
                out.append(("implausible", draw(messages)))  # valid E2E, values from anywhere in the DBC range
            elif choice == 1:
                out.append(("replay", draw(st.integers(0, 200))))
            else:
                out.append(("frame", draw(frames())))
        out.append(("tick", None))
    return out


@pytest.mark.slow
def test_node_fuzz_forty_thousand_frames(build_dir):
    seen = {"frames": 0, "ticks": 0}
    node = ControllerNode(follower_index=2, build_dir=build_dir)
    stream = _Stream()
    clock = {"n": 0}
    history: list[can.Message] = []
    enc = can_dbc.Encoder()
    next_counter: dict[int, int] = {}

    def feed(f: can.Message) -> None:
        node.on_frame(f, clock["n"] * 100_000_000 + seen["frames"] % 1000)
        seen["frames"] += 1
        history.append(f)
        if f.arbitration_id in IDS and len(f.data) == 8:
            next_counter[f.arbitration_id] = (f.data[2] + 1) % can_dbc.COUNTER_MODULO  # the counter is byte 2

    @fuzz(100)
    @given(node_batches())
    def batch(events: list[tuple[str, object]]) -> None:
        for what, payload in events:
            if what == "genuine":
                for f in stream.frames(clock["n"], round(float(payload), 2)):  # type: ignore[arg-type]
                    feed(f)
            elif what == "implausible":
                fid = can_dbc.frame_id(type(payload), getattr(payload, "index", None))
                feed(can_dbc.encode(payload, next_counter.get(fid, 0)))  # type: ignore[arg-type]
            elif what == "replay":
                if history:
                    feed(history[-1 - min(int(payload), len(history) - 1)])  # type: ignore[call-overload]
            elif what == "frame":
                feed(payload)  # type: ignore[arg-type]
            else:
                emergency_before = node.stats.safety_emergency
                for out in node.tick(clock["n"] * 100_000_000):
                    d = can_dbc.decode(out)  # the node's own frames are always valid
                    if isinstance(d.message, AccelCommand):
                        # below the comfort bound only when the safety layer commanded it, down to its capacity
                        low = node.a_emergency if node.stats.safety_emergency > emergency_before else A_MIN
                        assert low <= d.message.accel <= A_MAX and math.isfinite(d.message.accel)
                clock["n"] += 1
                seen["ticks"] += 1
        st_ = node.stats
        assert st_.received == st_.accepted + st_.ignored + sum(st_.rejected.values())
        assert set(st_.rejected) <= NODE_REASONS, st_.rejected
        del history[:-300]

    batch()
    del enc
    assert seen["frames"] >= 40_000, seen
    rejected = node.stats.rejected
    assert any(r.startswith("implausible_") for r in rejected) and rejected.get("bad_crc", 0) > 0, rejected
    assert node.stats.accepted > 1000


# --- the JSON state ----------------------------------------------------------------------------------------

odd = st.one_of(st.none(), st.booleans(), st.text(max_size=5), st.lists(st.integers(), max_size=2),
                st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))
number = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-100.0, 100.0),
                   st.integers(-10**20, 10**20), st.floats(0.0, 40.0))
value = st.one_of(number, number, number, odd)


def _obj(keys: tuple[str, ...]) -> st.SearchStrategy[dict]:
    base = st.fixed_dictionaries({}, optional={k: value for k in keys})
    extra = st.dictionaries(st.text(max_size=6), value, max_size=2)
    return st.builds(lambda a, b: {**b, **a}, base, extra)


state_objects = st.fixed_dictionaries({}, optional={
    "follower_index": st.one_of(st.integers(-2, 70), st.floats(), st.booleans(), st.text(max_size=2)),
    "ego": st.one_of(_obj(("v", "a")), odd),
    "leader": st.one_of(_obj(("v", "a", "gap_to_ego", "radar_gap", "radar_range_rate")), odd),
    "predecessor": st.one_of(st.builds(lambda d, plan: {**d, **({"plan": plan} if plan is not None else {})},
                                       _obj(("v", "a", "gap")),
                                       st.one_of(st.none(), st.lists(value, max_size=12), odd)), odd),
})


def _valid_state(k: int = 2) -> dict:
    return {"follower_index": k, "ego": {"v": 17.0, "a": 0.0},
            "leader": {"v": 17.0, "a": 0.0, "gap_to_ego": 34.5, "radar_gap": 19.42, "radar_range_rate": 0.0},
            "predecessor": {"v": 17.0, "a": 0.0, "gap": 15.0, "plan": [0.0, 0.1]}}


@st.composite
def valid_states(draw: st.DrawFn) -> dict:
    """A state inside every range, with numbers from anywhere in them (ints too, plans of any length)."""
    def num(lo: float, hi: float) -> float | int:
        return draw(st.one_of(st.floats(lo, hi), st.integers(math.ceil(lo), math.floor(hi))))

    s = {"follower_index": draw(st.integers(1, 8)), "ego": {"v": num(0, 70), "a": num(-20, 20)},
         "leader": {"v": num(0, 70), "a": num(-20, 20), "gap_to_ego": num(0, 1000), "radar_gap": num(0, 1000),
                    "radar_range_rate": num(-70, 70)},
         "predecessor": {"v": num(0, 70), "a": num(-20, 20), "gap": num(0, 1000),
                         "plan": [num(-20, 20) for _ in range(draw(st.integers(0, 12)))]}}
    if s["follower_index"] == 1 and draw(st.booleans()):
        del s["predecessor"]
    return s


@st.composite
def near_valid(draw: st.DrawFn) -> dict:
    """A valid state with one or two fields replaced (by garbage, or by a number from anywhere)."""
    s = _valid_state(draw(st.integers(1, 3)))
    for _ in range(draw(st.integers(1, 2))):
        part = draw(st.sampled_from(["ego", "leader", "predecessor"]))
        key = draw(st.sampled_from(sorted(s[part])))
        if draw(st.booleans()):
            s[part][key] = draw(value)
        else:
            del s[part][key]
    return s


def _check_state(obj: object, parse) -> str:
    try:
        s = parse(obj)
    except ConfigError as exc:
        assert isinstance(exc.field, str) and exc.field and str(exc).startswith(exc.field)
        return "rejected"
    assert isinstance(s, ControllerInput)
    s.validate()  # what came through is in range and finite
    assert all(math.isfinite(x) for x in (s.v, s.a, s.v_leader, s.a_leader, s.gap_to_leader, s.gap_pred))
    return "accepted"


@pytest.mark.slow
def test_state_fuzz_ten_thousand_json_states():
    seen = {"states": 0, "accepted": 0, "rejected": 0}

    def count(outcome: str) -> None:
        seen["states"] += 1
        seen[outcome] += 1

    @fuzz(100)
    @given(st.lists(st.one_of(state_objects, near_valid(), valid_states()), min_size=50, max_size=50))
    def mappings(objs: list[dict]) -> None:
        for obj in objs:
            count(_check_state(obj, from_mapping))

    @fuzz(100)
    @given(st.lists(st.one_of(
        st.one_of(near_valid(), valid_states()).map(lambda d: json.dumps(d, allow_nan=True)),
        st.tuples(near_valid(), st.integers(0, 400), st.text(max_size=4)).map(
            lambda t: (lambda s: s[:t[1]] + t[2] + s[t[1]:])(json.dumps(t[0]))),  # broken JSON
        st.text(max_size=40),
        st.sampled_from(["", "[]", "null", "NaN", "{\"follower_index\": Infinity}", "{" * 50, "1e999"]),
    ), min_size=50, max_size=50))
    def texts(docs: list[str]) -> None:
        for doc in docs:
            count(_check_state(doc, from_json))

    mappings()
    texts()
    assert seen["states"] >= 10_000, seen
    assert seen["accepted"] > 500 and seen["rejected"] > 500, seen


def test_solve_cli_fuzz_in_process(build_dir, tmp_path, capsys):
    """A few dozen fuzzed states through ``sdhl solve`` (main, in-process): 0 with a result inside the bounds,
    1 when the solver itself fails (its fallback is still inside the bounds), 2 with one line naming the field."""
    path = tmp_path / "state.json"
    codes = []

    @fuzz(40)
    @given(st.one_of(valid_states(), near_valid(), state_objects))
    def one(obj: dict) -> None:
        path.write_text(json.dumps(obj, allow_nan=True))
        rc = main(["solve", "--state", str(path), "--json", "--build-dir", str(build_dir)])
        out, err = capsys.readouterr()
        codes.append(rc)
        assert rc in (0, 1, 2), (rc, err)
        if rc == 2:
            assert out == "" and len(err.strip().splitlines()) == 1 and "sdhl solve: error: " in err
        else:
            result = json.loads(out)
            assert A_MIN <= result["u0"] <= A_MAX
            assert (rc == 0) == (result["status"] == "ok")

    one()
    assert 0 in codes and 2 in codes, codes


def test_the_fuzz_budgets_add_up():
    """100 000 frames and 10 000 states in total: the budgets the harnesses above assert, written down once."""
    frames_total = 300 * 200 + 40_000
    states_total = 100 * 50 * 2
    assert frames_total >= 100_000 and states_total >= 10_000
    assert Path(__file__).read_text().count("@pytest.mark.slow") >= 3
