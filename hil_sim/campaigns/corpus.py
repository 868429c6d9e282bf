"""A corpus of controller states and the check that keeps the compiled step fixed on it (issue 12, item 2).

The corpus is a fixed set of :class:`~sdhl_runtime.state.ControllerInput` values, stored as one array per field
(``build/corpus/corpus.npz``, never in git, with ``manifest.json``), from two kinds of source:

* closed-loop streams, gathered with the compiled controllers in the loop (SDHL and the baseline, 50 nodes), so
  that they are the states the step really sees: the paper grid (Table 1, Monte Carlo seeds of the stochastic
  leader, :func:`hil_sim.state_stream.run_closed_loop`); the human grid (DESIGN.md: the platoon leader replays a
  recorded NGSIM / AstaZero *follower* exactly, the pair's recorded *leader* is the background HV); the replay
  grid (``sdhl evaluate --grid replay``: the recorded front car drives the background HV, the stochastic leader
  follows it); and the fault campaign (``sdhl campaign``'s built-in schedules in the SIL, over CAN, recording
  every state a node hands to its step);
* dense sweeps across every kink of the step: the hinge of the predecessor gap error (gap through
  ``desired_gap - e`` +- 0.5 m in 1 mm steps, crossed with speeds 0-35 m/s, relative speeds +-5 m/s and
  accelerations at their bounds, both followers); the command bounds ``a_min``/``a_max`` (relative speed swept
  finely at gaps from 3 to 50 m, so the optimum runs into and out of the bounds); the leader-acceleration
  interval edges (the driver model's mean placed on every edge +- 0.1 m/s^2); standstill (the spread
  ``sigma0 sqrt(v dt)`` vanishing at ``v_L = 0``); and near-zero branch probabilities (a branch mass swept
  through the tree's ``PROB_FLOOR``). The known failing states of the issue are a source of their own.

Building is deterministic: the sweeps are seeded (``CorpusSpec.seed``), the streams are seeded runs of a given
compiled controller; the manifest names the solver libraries (spec hash and SHA-256) the streams were gathered
with. Exact duplicate states are dropped (first occurrence kept) and counted.

The check (:func:`check_corpus`) runs the compiled step over every state with the 50-node SDHL solver, and over
a stratified subset with 10-, 200- and 1000-node trees and the baseline; it counts statuses and iterations,
checks the C's own KKT residual of every solution (``StepResult.kkt_residual``, the largest scaled residual of
stationarity, primal feasibility and complementarity, and ``StepResult.solver``, ``"ipm"`` or the backup
``"daqp"``, once the solver reports them), and compares a stratified sample of >= 10^4 states against the
independent reference (:mod:`codegen.reference`: numpy tree, node-by-node QP, Clarabel) to 1e-6 on ``u0`` and
the objective, with an independent KKT certificate of the compiled ``U`` on the reference's QP. Every failure is
reported with its state in the ``sdhl solve --state`` format.

``python -m hil_sim.corpus build|check [--out build/corpus] [--sample N] [--json]``; exit status 1 when any
state fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sdhl_runtime.config import SdhlConfig, spec_hash
from sdhl_runtime.driver_model import acceleration_std, interval_edges
from sdhl_runtime.errors import PROJECT_ERRORS, ConfigError, SdhlError, exit_status
from sdhl_runtime.state import MAX_ABS_ACCEL, MAX_GAP, MAX_SPEED, ControllerInput

from ..jobs import ProcessPool, atomic_open, progress_bar
from ..harness.state_stream import PLAN_LENGTH, run_closed_loop, run_world

FORMAT_VERSION = 1
DEFAULT_OUT = Path("build") / "corpus"
DEFAULT_BUILD_DIR = Path("build") / "solvers"

# One array per ControllerInput field (pred_plan is stored as ``plan`` + ``n_plan``).
FIELDS: tuple[str, ...] = ("follower_index", "v", "a", "v_leader", "a_leader", "gap_to_leader", "leader_radar_gap",
                           "leader_range_rate", "v_pred", "a_pred", "gap_pred")
PLAN_MAX = PLAN_LENGTH  # the planned accelerations one VehiclePlan frame carries

# Tolerances of the check (issue 12): agreement with the reference, and the KKT residuals.
U0_TOL = 1e-6  # m/s^2, |u0 - u0_ref|
OBJECTIVE_RTOL = 1e-6  # |J - J_ref| <= OBJECTIVE_RTOL * max(1, |J_ref|)
KKT_TOL = 1e-6  # the C's scaled KKT residual of every solution
PY_KKT_TOL = 1e-6  # the independent KKT certificate of the sample
REFERENCE_SOLVED = ("Solved", "AlmostSolved")  # Clarabel at tolerance 1e-11: "almost" is still far below 1e-6
KINK_TOL = 1e-6  # m (hinge argument) and m/s^2 (bounds): within it a constraint counts as active / at its kink

# Kinks a state sits near, as bits (computed from the state alone, for counting failures by kink).
KINK_HINGE = 1  # predecessor gap within 0.5 m of desired_gap - e
KINK_LEADER_EDGE = 2  # the driver model's mean within 0.1 m/s^2 of an interval edge
KINK_STANDSTILL = 4  # leader, predecessor or ego below 0.1 m/s
KINK_PROB_FLOOR = 8  # a root branch probability within [1e-13, 1e-11] (around the tree's PROB_FLOOR 1e-12)
KINKS: dict[str, int] = {"hinge": KINK_HINGE, "leader_edge": KINK_LEADER_EDGE, "standstill": KINK_STANDSTILL,
                         "prob_floor": KINK_PROB_FLOOR}

# The failing states: predecessor gap just inside the hinge kink at low speed.
KNOWN_FAILING: tuple[Mapping[str, Any], ...] = (
    {"follower_index": 1, "ego": {"v": 2.64, "a": -0.45},
     "leader": {"v": 2.35, "a": 0.81, "gap_to_ego": 12.9, "radar_gap": 16.26, "radar_range_rate": 3.26},
     "predecessor": {"v": 2.35, "a": 0.81, "gap": 12.9}},
)

# The fault campaign's manoeuvres (`sdhl campaign`'s CASES): case -> (accel, range).
FAULT_CASES = {1: (2.0, 2.0), 2: (-6.0, 5.0)}

# Data files of the human grid (human followers only: the ZalaZone followers drove on ACC).
HUMAN_FILES = {"ngsim": "ngsim_i80_precise_pairs.csv", "astazero": "openacc_astazero_human_pairs.csv"}


class CorpusError(SdhlError):
    """The corpus is missing, unreadable or of another format."""

    exit_code = 2


# -- the corpus ------------------------------------------------------------------------------------------------


@dataclass
class Corpus:
    """States as arrays: ``fields[name]`` per :data:`FIELDS`, ``plan`` (n x PLAN_MAX, NaN-padded) and ``n_plan``;
    ``source``/``origin`` index :attr:`sources` (e.g. ``"sweep:hinge"``) and :attr:`origins` (the run or sweep
    each state came from, e.g. ``"paper:case2_a-6_r5_seed3:sdhl"``)."""

    fields: dict[str, np.ndarray]
    plan: np.ndarray
    n_plan: np.ndarray
    source: np.ndarray
    origin: np.ndarray
    sources: tuple[str, ...]
    origins: tuple[str, ...]
    manifest: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.source.size)

    def state(self, i: int) -> ControllerInput:
        f = self.fields
        n = int(self.n_plan[i])
        return ControllerInput(int(f["follower_index"][i]), *(float(f[name][i]) for name in FIELDS[1:]),
                               pred_plan=tuple(float(p) for p in self.plan[i, :n]))

    def states(self, idx: Sequence[int] | np.ndarray | None = None) -> Iterator[ControllerInput]:
        """The states at ``idx`` (default: all), in that order; built column-wise (fast)."""
        idx = np.arange(len(self)) if idx is None else np.asarray(idx, dtype=np.int64)
        cols = [self.fields[name][idx].tolist() for name in FIELDS]
        cols[0] = [int(k) for k in cols[0]]
        n_plan = self.n_plan[idx].tolist()
        plans = self.plan[idx].tolist()
        for row in zip(*cols, n_plan, plans):
            n = row[11]
            yield ControllerInput(*row[:11], pred_plan=tuple(row[12][:n]) if n else ())

    def state_json(self, i: int) -> dict[str, Any]:
        """State ``i`` as ``sdhl solve --state`` takes it (floats round-trip exactly through JSON)."""
        return state_to_json(self.state(i))

    def source_of(self, i: int) -> str:
        return self.sources[int(self.source[i])]

    def origin_of(self, i: int) -> str:
        return self.origins[int(self.origin[i])]

    def counts_by_source(self) -> dict[str, int]:
        counts = np.bincount(self.source, minlength=len(self.sources))
        return {name: int(c) for name, c in zip(self.sources, counts)}

    def kinks(self, config: SdhlConfig | None = None) -> np.ndarray:
        """Per state, the :data:`KINKS` bits it sits near."""
        return kink_bits(self, config or SdhlConfig())

    def select(self, idx: Sequence[int] | np.ndarray) -> Corpus:
        idx = np.asarray(idx, dtype=np.int64)
        return Corpus({k: v[idx] for k, v in self.fields.items()}, self.plan[idx], self.n_plan[idx],
                      self.source[idx], self.origin[idx], self.sources, self.origins, dict(self.manifest))

    def save(self, out: Path) -> Path:
        """``out/corpus.npz`` (compressed) and ``out/manifest.json``; returns the npz path."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        path = out / "corpus.npz"
        with atomic_open(path, "wb") as fh:  # a file object: numpy appends no ``.npz`` to the temporary name
            np.savez_compressed(fh, **{f"f_{k}": v for k, v in self.fields.items()}, plan=self.plan,
                                n_plan=self.n_plan, source=self.source, origin=self.origin,
                                sources=np.array(self.sources), origins=np.array(self.origins),
                                format_version=np.array(FORMAT_VERSION))
        (out / "manifest.json").write_text(json.dumps(self.manifest, indent=2, sort_keys=False) + "\n")
        return path

    @classmethod
    def load(cls, out: Path) -> Corpus:
        out = Path(out)
        path = out / "corpus.npz" if out.is_dir() else out
        if not path.exists():
            raise CorpusError(f"no corpus at {path}; run `python -m hil_sim.corpus build --out {path.parent}`")
        try:
            with np.load(path, allow_pickle=False) as z:
                if int(z["format_version"]) != FORMAT_VERSION:
                    raise CorpusError(f"{path} has format {int(z['format_version'])}, this code reads "
                                      f"{FORMAT_VERSION}; rebuild it")
                fields = {k: z[f"f_{k}"] for k in FIELDS}
                corpus = cls(fields, z["plan"], z["n_plan"], z["source"], z["origin"],
                             tuple(str(s) for s in z["sources"]), tuple(str(s) for s in z["origins"]))
        except (OSError, ValueError, KeyError) as exc:
            raise CorpusError(f"cannot read {path}: {exc}; rebuild it") from None
        manifest_path = path.with_name("manifest.json")
        if manifest_path.exists():
            corpus.manifest = json.loads(manifest_path.read_text())
        return corpus


def state_to_json(s: ControllerInput) -> dict[str, Any]:
    """The ``sdhl solve --state`` object of ``s`` (DESIGN.md, CLI contract)."""
    return {
        "follower_index": s.follower_index,
        "ego": {"v": s.v, "a": s.a},
        "leader": {"v": s.v_leader, "a": s.a_leader, "gap_to_ego": s.gap_to_leader,
                   "radar_gap": s.leader_radar_gap, "radar_range_rate": s.leader_range_rate},
        "predecessor": {"v": s.v_pred, "a": s.a_pred, "gap": s.gap_pred, "plan": list(s.pred_plan)},
    }


# -- blocks: states of one source as arrays ------------------------------------------------------------------


@dataclass
class _Block:
    x: np.ndarray  # (n, len(FIELDS))
    plan: np.ndarray  # (n, PLAN_MAX)
    n_plan: np.ndarray  # (n,)
    source: str
    origin: str

    @property
    def n(self) -> int:
        return int(self.x.shape[0])


def _block_from_states(states: Sequence[ControllerInput], source: str, origin: str) -> _Block:
    n = len(states)
    x = np.array([(s.follower_index, s.v, s.a, s.v_leader, s.a_leader, s.gap_to_leader, s.leader_radar_gap,
                   s.leader_range_rate, s.v_pred, s.a_pred, s.gap_pred) for s in states],
                 dtype=float).reshape(n, len(FIELDS))
    plan = np.full((n, PLAN_MAX), np.nan)
    n_plan = np.zeros(n, dtype=np.int8)
    for i, s in enumerate(states):
        m = min(len(s.pred_plan), PLAN_MAX)
        if m:
            plan[i, :m] = s.pred_plan[:m]
            n_plan[i] = m
    return _Block(x, plan, n_plan, source, origin)


def _block_from_columns(cols: Mapping[str, np.ndarray], plan: np.ndarray, n_plan: np.ndarray, source: str,
                        origin: str) -> _Block:
    x = np.column_stack([np.asarray(cols[name], dtype=float) for name in FIELDS])
    return _Block(x, np.asarray(plan, dtype=float), np.asarray(n_plan, dtype=np.int8), source, origin)


def _valid_rows(b: _Block) -> np.ndarray:
    """Rows that pass ``ControllerInput.validate`` (the same limits, vectorised)."""
    x = b.x
    c = {name: x[:, j] for j, name in enumerate(FIELDS)}
    ok = np.all(np.isfinite(x), axis=1)
    ok &= (c["follower_index"] >= 1) & (c["follower_index"] <= 64)
    for name in ("v", "v_leader", "v_pred"):
        ok &= (c[name] >= 0.0) & (c[name] <= MAX_SPEED)
    for name in ("a", "a_leader", "a_pred"):
        ok &= np.abs(c[name]) <= MAX_ABS_ACCEL
    for name in ("gap_to_leader", "leader_radar_gap", "gap_pred"):
        ok &= (c[name] >= 0.0) & (c[name] <= MAX_GAP)
    ok &= np.abs(c["leader_range_rate"]) <= MAX_SPEED
    planned = np.arange(PLAN_MAX)[None, :] < b.n_plan[:, None]
    ok &= ~np.any(planned & ~(np.abs(np.nan_to_num(b.plan, nan=0.0)) <= MAX_ABS_ACCEL), axis=1)
    return ok


# -- the specification -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CorpusSpec:
    """How many states come from where. :meth:`full` is the >= 10^6-state corpus, :meth:`sample` the
    representative ~30 k-state subset of the ordinary test suite (every source, every kink at a coarser step)."""

    name: str = "full"
    seed: int = 0
    loop_controllers: tuple[str, ...] = ("sdhl", "baseline")
    n_followers: int = 2
    # paper grid (Table 1): cells (None = all 18) x seeds 0..paper_seeds-1
    paper_cells: tuple[tuple[int, float, float], ...] | None = None
    paper_seeds: int = 6
    # without the recorded humans (no ../shared/data) the paper grid runs this many seeds instead, so that the
    # closed-loop streams keep their share of the corpus (None: paper_seeds)
    paper_seeds_without_data: int | None = 9
    paper_duration: float = 60.0
    # human grid: pairs of HUMAN_FILES (None = every pair), each cut to human_max_duration seconds
    human_pairs: tuple[int, ...] | None = None
    human_max_duration: float | None = None
    # replay grid: pairs of hil_sim.eval_replay.REPLAY_WINDOWS (None = all) x seeds
    replay_pairs: tuple[int, ...] | None = None
    replay_seeds: int = 2
    replay_settle: float = 5.0
    # fault campaign: built-in schedules (None = all) x cases x seeds, SIL over CAN
    fault_schedules: tuple[str, ...] | None = None
    fault_cases: tuple[int, ...] = (1, 2)
    fault_seeds: int = 3
    fault_duration: float = 40.0
    # sweeps
    hinge_step: float = 0.001
    hinge_halfwidth: float = 0.5
    hinge_speeds: tuple[float, ...] = (0.0, 1.0, 3.0, 6.0, 10.0, 17.0, 25.0, 35.0)
    hinge_rel_speeds: tuple[float, ...] = (-5.0, -2.5, 0.0, 2.5, 5.0)
    bounds_step: float = 0.02
    bounds_gaps: tuple[float, ...] = (3.0, 6.0, 10.0, 13.0, 15.0, 20.0, 30.0, 50.0)
    bounds_speeds: tuple[float, ...] = (2.0, 8.0, 17.0, 30.0)
    edge_step: float = 0.001
    edge_halfwidth: float = 0.1
    edge_speeds: tuple[float, ...] = (0.5, 2.0, 5.0, 10.0, 15.0, 19.0)
    edge_gaps: tuple[float, ...] = (12.9, 15.0, 20.0)
    standstill_gaps: int = 20
    standstill_leader_speeds: tuple[float, ...] = (0.0, 1e-9, 1e-6, 1e-4, 1e-3, 0.01, 0.05, 0.1, 0.3)
    standstill_speeds: tuple[float, ...] = (0.0, 0.01, 0.1, 0.5, 1.0, 2.0)
    standstill_radar_gaps: tuple[float, ...] = (0.5, 2.0, 5.0, 10.0, 20.0)
    prob_floor_speeds: int = 40
    prob_floor_z: int = 41

    @classmethod
    def full(cls) -> CorpusSpec:
        return cls()

    @classmethod
    def sample(cls) -> CorpusSpec:
        """~30 k states: two paper cells, one NGSIM and one AstaZero pair (cut), one replay window, three fault
        schedules, every sweep at a coarser step (the hinge at 1 cm), and the known failing states."""
        return cls(
            name="sample", loop_controllers=("sdhl",),
            paper_cells=((1, 2.0, 2.0), (2, -6.0, 5.0)), paper_seeds=1, paper_seeds_without_data=None,
            paper_duration=40.0,
            human_pairs=(95, 2), human_max_duration=90.0,
            replay_pairs=(72,), replay_seeds=1,
            fault_schedules=("spoof", "noise_large", "actuator_lag"), fault_cases=(2,), fault_seeds=1,
            fault_duration=30.0,
            hinge_step=0.01, hinge_speeds=(0.0, 2.5, 10.0, 25.0), hinge_rel_speeds=(-5.0, 0.0, 5.0),
            bounds_step=0.1, bounds_gaps=(3.0, 10.0, 13.0, 30.0), bounds_speeds=(2.0, 17.0),
            edge_step=0.005, edge_speeds=(0.5, 5.0, 15.0), edge_gaps=(12.9, 20.0),
            standstill_gaps=8, standstill_leader_speeds=(0.0, 1e-9, 1e-4, 0.01, 0.1),
            standstill_speeds=(0.0, 0.1, 1.0), standstill_radar_gaps=(0.5, 5.0, 20.0),
            prob_floor_speeds=16, prob_floor_z=17,
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# -- closed-loop streams (run in worker processes) -------------------------------------------------------------

_CONTROLLERS: dict[tuple[str, str], list[Any]] = {}


def _loop_controllers(controller: str, build_dir: str, n: int) -> list[Any]:
    """``n`` controllers of ``controller`` (50 nodes), cached per process: the step keeps no state between calls."""
    from sdhl_runtime.solver import Controller

    key = (controller, build_dir)
    have = _CONTROLLERS.setdefault(key, [])
    while len(have) < n:
        have.append(Controller(SdhlConfig(controller=controller), build_dir=Path(build_dir)))
    return have[:n]


def _run_job(job: Mapping[str, Any]) -> _Block:
    """One closed-loop run of a stream source, recorded (a worker's entry point)."""
    kind = job["kind"]
    build_dir = job["build_dir"]
    config = SdhlConfig(controller=job["controller"])
    states: list[ControllerInput] = []
    nf = job["n_followers"]
    if kind == "paper":
        from ..traffic.profiles import Scenario

        sc = Scenario(job["case"], job["accel"], job["range"], duration=job["duration"], seed=job["seed"],
                      n_followers=nf)
        run_closed_loop(sc, _loop_controllers(job["controller"], build_dir, nf), config=config,
                        on_state=states.append)
    elif kind == "human":
        from ..traffic.profiles import ReplayProfile
        from ..traffic.world import World

        v_bg, v_l, a_l, gap, dt = (job[k] for k in ("v_leader", "v_follower", "a_follower", "gap", "dt"))
        profile = ReplayProfile(v_bg, dt, name=job["origin"])
        world = World(profile, nf, config=config, leader_gap=float(gap[0]))
        # The leader is the recorded human follower, replayed exactly (World.use_recorded_leader); its broadcast
        # acceleration is clipped to the range a controller input accepts.
        world.use_recorded_leader(v_l, [min(max(float(a), -MAX_ABS_ACCEL), MAX_ABS_ACCEL) for a in a_l], gap)
        run_world(world, _loop_controllers(job["controller"], build_dir, nf), states.append)
    elif kind == "replay":
        from .evaluate import Cell
        from ..traffic.world import World

        cell = Cell("replay", pair=job["pair"], window=tuple(job["window"]), speeds=tuple(job["speeds"]),
                    dt=job["dt"])
        settle = job["settle"]
        duration = cell.natural_duration(settle)
        world = World(cell.profile(duration, settle), nf, config=config, seed=job["seed"], duration=duration)
        run_world(world, _loop_controllers(job["controller"], build_dir, nf), states.append)
    elif kind == "fault":
        from ..harness.faults import schedule_from_mapping
        from ..traffic.profiles import Scenario
        from ..harness.sil import SilOptions, SilRun

        sc = Scenario(job["case"], job["accel"], job["range"], duration=job["duration"], seed=job["seed"],
                      n_followers=nf)
        options = SilOptions(profile=sc.profile(), n_followers=nf, controller=job["controller"], seed=job["seed"],
                             duration=job["duration"], config=config, build_dir=Path(build_dir),
                             faults=schedule_from_mapping(job["schedule"], source=job["fault"]),
                             handle_signals=False, solve_timeout_ms=50.0)
        sil = SilRun(options)
        for node in sil.nodes:  # every state a node hands to its compiled step, as it hands it
            real = node.controller.step

            def recorded(s: ControllerInput, real: Callable[[ControllerInput], Any] = real) -> Any:
                states.append(s)
                return real(s)

            node.controller.step = recorded
        sil.run()
    else:  # pragma: no cover - the job list is built below
        raise ValueError(f"unknown job kind {kind!r}")
    return _block_from_states(states, job["source"], job["origin"])


def _cells(spec: CorpusSpec) -> tuple[tuple[int, float, float], ...]:
    from ..traffic.profiles import PAPER_GRID

    return spec.paper_cells if spec.paper_cells is not None else PAPER_GRID


def _stream_jobs(spec: CorpusSpec, build_dir: Path, data_dir: Path | None,
                 notes: list[str]) -> list[dict[str, Any]]:
    """Every closed-loop run, in a fixed order; ``weight`` is its expected number of states (progress bar)."""
    nf, dt = spec.n_followers, SdhlConfig().vehicle.dt
    base = {"build_dir": str(build_dir), "n_followers": nf}
    jobs: list[dict[str, Any]] = []
    have_data = data_dir is not None and data_dir.is_dir()
    seeds = spec.paper_seeds if have_data or spec.paper_seeds_without_data is None else spec.paper_seeds_without_data
    for controller in spec.loop_controllers:
        for case, accel, rng in _cells(spec):
            for seed in range(seeds):
                jobs.append({**base, "kind": "paper", "source": "paper_grid", "controller": controller,
                             "case": case, "accel": accel, "range": rng, "seed": seed,
                             "duration": spec.paper_duration,
                             "origin": f"paper:case{case}_a{accel:g}_r{rng:g}_seed{seed}:{controller}",
                             "weight": round(spec.paper_duration / dt) * nf})
    if not have_data:
        notes.append(f"human and replay grids skipped: no data folder at {data_dir} (the paper grid runs {seeds} "
                     f"seeds instead of {spec.paper_seeds})")
    else:
        from ..calib.calib_data import load_pairs

        for label, filename in HUMAN_FILES.items():
            path = data_dir / filename
            if not path.exists():
                notes.append(f"human grid {label} skipped: {path} missing")
                continue
            pairs = load_pairs([path])
            if spec.human_pairs is not None:
                pairs = [p for p in pairs if p.pair_id in spec.human_pairs]
            for p in pairs:
                n = p.n
                if spec.human_max_duration is not None:
                    n = min(n, round(spec.human_max_duration / p.dt) + 1)
                if n < 2 or not p.gap[:n].min() > 0.0:
                    notes.append(f"human pair {p.pair_id} skipped (too short or a recorded gap of 0)")
                    continue
                for controller in spec.loop_controllers:
                    jobs.append({**base, "kind": "human", "source": f"human_grid:{label}", "controller": controller,
                                 "v_leader": p.v_leader[:n].tolist(), "v_follower": p.v_follower[:n].tolist(),
                                 "a_follower": p.a_follower[:n].tolist(), "gap": p.gap[:n].tolist(), "dt": p.dt,
                                 "origin": f"human:{label}_pair{p.pair_id}:{controller}", "weight": (n - 2) * nf})
        from .eval_replay import REPLAY_WINDOWS, load_traces

        windows = [w for w in REPLAY_WINDOWS if spec.replay_pairs is None or w.pair in spec.replay_pairs]
        try:
            traces = load_traces([data_dir], windows)
        except ConfigError as exc:
            notes.append(f"replay grid skipped: {exc}")
            traces = []
        for tr in traces:
            w = tr.window
            for controller in spec.loop_controllers:
                for seed in range(spec.replay_seeds):
                    jobs.append({**base, "kind": "replay", "source": "replay_grid", "controller": controller,
                                 "pair": w.pair, "window": (w.start, round(w.start + tr.duration + tr.dt, 6)),
                                 "speeds": list(tr.speeds), "dt": tr.dt, "settle": spec.replay_settle,
                                 "seed": seed, "origin": f"replay:pair{w.pair}_t{w.start:g}_seed{seed}:{controller}",
                                 "weight": round((tr.duration + spec.replay_settle) / dt) * nf})
    from ..harness.faults import builtin_schedules

    schedules = builtin_schedules()
    if spec.fault_schedules is not None:
        names = {s.name for s in schedules}
        unknown = [n for n in spec.fault_schedules if n not in names]
        if unknown:
            raise ConfigError("fault_schedules", f"no built-in schedule {unknown[0]!r}; have {', '.join(names)}")
        schedules = [s for s in schedules if s.name in spec.fault_schedules]
    for sched in schedules:
        for controller in spec.loop_controllers:
            for case in spec.fault_cases:
                accel, rng = FAULT_CASES[case]
                for seed in range(spec.fault_seeds):
                    jobs.append({**base, "kind": "fault", "source": "fault_campaign", "controller": controller,
                                 "schedule": sched.to_mapping(), "fault": sched.name, "case": case, "accel": accel,
                                 "range": rng, "seed": seed, "duration": spec.fault_duration,
                                 "origin": f"fault:{sched.name}_case{case}_seed{seed}:{controller}",
                                 "weight": round(spec.fault_duration / dt) * nf})
    return jobs


# -- sweeps across the kinks (numpy, seeded) --------------------------------------------------------------------


def _grid(**axes: Sequence[float]) -> dict[str, np.ndarray]:
    """Cartesian product of the axes (the last one fastest), flattened."""
    mesh = np.meshgrid(*[np.asarray(a, dtype=float) for a in axes.values()], indexing="ij")
    return {name: m.ravel() for name, m in zip(axes, mesh)}


def _equilibrium_gap(config: SdhlConfig, v_op: np.ndarray) -> np.ndarray:
    """The radar gap s with v_op(s) = ``v_op`` (eq. 12 inverted); NaN where no gap gives that speed."""
    d = config.driver
    arg = 2.0 * np.asarray(v_op, dtype=float) / d.v0 - math.tanh(d.alpha)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = d.s_c * (d.alpha + np.arctanh(arg))
    return np.where((arg > -1.0) & (arg < 1.0) & np.isfinite(s), s, np.nan)


def _complete(config: SdhlConfig, rng: np.random.Generator, follower: np.ndarray, v: np.ndarray, a: np.ndarray,
              v_front: np.ndarray, a_front: np.ndarray, gap_pred: np.ndarray, radar_gap: np.ndarray | None = None,
              range_rate: np.ndarray | None = None) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Columns of a sweep: the swept ego/front values as given; the rest drawn (seeded) where not given.

    Follower 1's predecessor is the leader. Follower 2's leader is a few m/s off its predecessor, about one
    desired gap ahead of it, and its plan one of: none, the predecessor's acceleration held, full braking, full
    throttle, random (4 values, as one VehiclePlan frame carries).
    """
    veh = config.vehicle
    n = follower.size
    f2 = follower >= 2
    v_leader = np.where(f2, np.clip(v_front + rng.uniform(-2.0, 2.0, n), 0.0, None), v_front)
    a_leader = np.where(f2, rng.uniform(veh.a_min, veh.a_max, n), a_front)
    pred_to_leader = veh.desired_gap + rng.uniform(-5.0, 5.0, n)
    gap_to_leader = np.where(f2, gap_pred + veh.vehicle_length + pred_to_leader, gap_pred)
    if radar_gap is None:
        radar_gap = rng.uniform(2.0, 60.0, n)
    if range_rate is None:
        range_rate = rng.uniform(-3.0, 3.0, n)
    range_rate = np.maximum(range_rate, -v_leader)  # the background HV does not reverse
    choice = rng.integers(0, 5, n)
    plan = np.full((n, PLAN_MAX), np.nan)
    n_plan = np.where(f2 & (choice > 0), PLAN_MAX, 0).astype(np.int8)
    fill = {1: a_front[:, None], 2: np.full((n, 1), veh.a_min), 3: np.full((n, 1), veh.a_max),
            4: rng.uniform(veh.a_min, veh.a_max, (n, PLAN_MAX))}
    for c, values in fill.items():
        m = f2 & (choice == c)
        plan[m] = np.broadcast_to(values, (n, PLAN_MAX))[m]
    cols = {"follower_index": follower, "v": v, "a": a, "v_leader": v_leader, "a_leader": a_leader,
            "gap_to_leader": gap_to_leader, "leader_radar_gap": radar_gap, "leader_range_rate": range_rate,
            "v_pred": v_front, "a_pred": a_front, "gap_pred": gap_pred}
    return cols, plan, n_plan


def _accel_pairs(config: SdhlConfig) -> tuple[np.ndarray, np.ndarray]:
    """(ego, front) accelerations at the bounds, every combination, and both at rest."""
    lo, hi = config.vehicle.a_min, config.vehicle.a_max
    pairs = [(lo, lo), (lo, hi), (hi, lo), (hi, hi), (0.0, 0.0)]
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def sweep_hinge(spec: CorpusSpec, config: SdhlConfig) -> _Block:
    """Predecessor gap through the hinge kink desired_gap - e, in ``hinge_step`` steps over +-``hinge_halfwidth``,
    x both followers x speeds x relative speeds x accelerations at their bounds."""
    rng = np.random.default_rng([spec.seed, 1])
    kink = config.vehicle.desired_gap - config.weights.e
    half = round(spec.hinge_halfwidth / spec.hinge_step)
    gaps = np.round(kink + np.arange(-half, half + 1) * spec.hinge_step, 9)
    a_ego, a_front = _accel_pairs(config)
    g = _grid(follower=[1, 2], v=spec.hinge_speeds, dv=spec.hinge_rel_speeds, acc=range(a_ego.size), gap=gaps)
    acc = g["acc"].astype(int)
    v_front = np.maximum(g["v"] + g["dv"], 0.0)
    cols, plan, n_plan = _complete(config, rng, g["follower"], g["v"], a_ego[acc], v_front, a_front[acc], g["gap"])
    return _block_from_columns(cols, plan, n_plan, "sweep:hinge", "sweep:hinge")


def sweep_bounds(spec: CorpusSpec, config: SdhlConfig) -> _Block:
    """Relative speed swept from -10 to +8 m/s in ``bounds_step`` steps at fixed gaps and speeds, with the ego
    at either acceleration bound: the optimum runs into a_min (closing) and a_max (opening) and out again."""
    rng = np.random.default_rng([spec.seed, 2])
    lo, hi = config.vehicle.a_min, config.vehicle.a_max
    dvs = np.round(np.arange(-10.0, 8.0 + 1e-9, spec.bounds_step), 9)
    g = _grid(follower=[1, 2], v=spec.bounds_speeds, gap=spec.bounds_gaps, a=[lo, hi], dv=dvs)
    v_front = np.maximum(g["v"] + g["dv"], 0.0)
    a_front = rng.uniform(lo, hi, v_front.size)
    cols, plan, n_plan = _complete(config, rng, g["follower"], g["v"], g["a"], v_front, a_front, g["gap"])
    return _block_from_columns(cols, plan, n_plan, "sweep:bounds", "sweep:bounds")


def sweep_leader_edges(spec: CorpusSpec, config: SdhlConfig) -> _Block:
    """The driver model's mean acceleration (eq. 11) placed on every interval edge +- ``edge_halfwidth`` in
    ``edge_step`` steps (the leader's radar gap solved for it), where the branch probabilities split evenly and
    the best-first tree changes shape; at several leader speeds, both followers, a few ego gaps."""
    rng = np.random.default_rng([spec.seed, 3])
    veh, d = config.vehicle, config.driver
    edges = interval_edges(veh.a_min, veh.a_max, d.intervals)
    half = round(spec.edge_halfwidth / spec.edge_step)
    offsets = np.round(np.arange(-half, half + 1) * spec.edge_step, 12)
    g = _grid(follower=[1, 2], v_l=spec.edge_speeds, gap=spec.edge_gaps, edge=edges, off=offsets)
    mean = g["edge"] + g["off"]
    s = _equilibrium_gap(config, g["v_l"] + mean / d.beta)
    keep = np.isfinite(s) & (s >= 0.0) & (s <= MAX_GAP)
    g = {k: v[keep] for k, v in g.items()}
    s = s[keep]
    n = s.size
    v = np.clip(g["v_l"] + rng.uniform(-1.0, 1.0, n), 0.0, None)
    a = rng.uniform(veh.a_min, veh.a_max, n)
    cols, plan, n_plan = _complete(config, rng, g["follower"], v, a, g["v_l"], rng.uniform(-1.0, 1.0, n), g["gap"],
                                   radar_gap=s, range_rate=rng.uniform(-1.0, 1.0, n))
    # follower 1: the leader is the predecessor; follower 2: the leader's speed must be the one the mean was
    # placed for, so set it (and keep the drawn predecessor a little off it)
    cols["v_leader"] = g["v_l"]
    cols["leader_range_rate"] = np.maximum(cols["leader_range_rate"], -g["v_l"])
    return _block_from_columns(cols, plan, n_plan, "sweep:leader_edges", "sweep:leader_edges")


def sweep_standstill(spec: CorpusSpec, config: SdhlConfig) -> _Block:
    """Leader (and ego) at or near standstill, where the spread sigma0 sqrt(v dt) vanishes: leader speeds from
    exactly 0 up to 0.3 m/s, ego speeds 0-2 m/s, gaps 0.2-20 m (and the hinge kink), radar gaps 0.5-20 m,
    accelerations at their bounds."""
    rng = np.random.default_rng([spec.seed, 4])
    veh = config.vehicle
    kink = veh.desired_gap - config.weights.e
    gaps = np.unique(np.round(np.concatenate([np.linspace(0.2, 20.0, spec.standstill_gaps), [kink]]), 9))
    a_ego, a_front = _accel_pairs(config)
    g = _grid(follower=[1, 2], v_l=spec.standstill_leader_speeds, v=spec.standstill_speeds,
              s=spec.standstill_radar_gaps, acc=range(a_ego.size), gap=gaps)
    acc = g["acc"].astype(int)
    cols, plan, n_plan = _complete(config, rng, g["follower"], g["v"], a_ego[acc], g["v_l"], a_front[acc], g["gap"],
                                   radar_gap=g["s"], range_rate=rng.uniform(-0.5, 0.5, g["v"].size))
    cols["v_leader"] = np.where(g["follower"] >= 2, np.minimum(cols["v_leader"], 0.3), g["v_l"])
    cols["leader_range_rate"] = np.maximum(cols["leader_range_rate"], -cols["v_leader"])
    return _block_from_columns(cols, plan, n_plan, "sweep:standstill", "sweep:standstill")


def sweep_prob_floor(spec: CorpusSpec, config: SdhlConfig) -> _Block:
    """Near-zero branch probabilities: the mean placed z = 5..9 standard deviations inside an interval edge, so
    the mass beyond it runs from 3e-7 through the tree's PROB_FLOOR (1e-12) down to 1e-19, at leader speeds from
    1e-6 to 30 m/s (tiny and ordinary spreads)."""
    rng = np.random.default_rng([spec.seed, 5])
    veh, d = config.vehicle, config.driver
    edges = interval_edges(veh.a_min, veh.a_max, d.intervals)
    g = _grid(follower=[1, 2], v_l=np.geomspace(1e-6, 30.0, spec.prob_floor_speeds), edge=edges,
              side=[-1.0, 1.0], z=np.linspace(5.0, 9.0, spec.prob_floor_z))
    std = acceleration_std(d, g["v_l"], veh.dt)
    mean = g["edge"] + g["side"] * g["z"] * std
    s = _equilibrium_gap(config, g["v_l"] + mean / d.beta)
    keep = np.isfinite(s) & (s >= 0.0) & (s <= MAX_GAP)
    g = {k: v[keep] for k, v in g.items()}
    n = int(keep.sum())
    v = np.clip(g["v_l"] + rng.uniform(-1.0, 1.0, n), 0.0, None)
    a = rng.uniform(veh.a_min, veh.a_max, n)
    gap = rng.uniform(8.0, 25.0, n)
    cols, plan, n_plan = _complete(config, rng, g["follower"], v, a, g["v_l"], rng.uniform(-1.0, 1.0, n), gap,
                                   radar_gap=s[keep], range_rate=np.zeros(n))
    cols["v_leader"] = g["v_l"]
    return _block_from_columns(cols, plan, n_plan, "sweep:prob_floor", "sweep:prob_floor")


SWEEPS: dict[str, Callable[[CorpusSpec, SdhlConfig], _Block]] = {
    "hinge": sweep_hinge, "bounds": sweep_bounds, "leader_edges": sweep_leader_edges,
    "standstill": sweep_standstill, "prob_floor": sweep_prob_floor,
}


def _known_block() -> _Block:
    from sdhl_runtime.state import from_mapping

    return _block_from_states([from_mapping(m) for m in KNOWN_FAILING], "known", "issue12:known_failing")


# -- building ------------------------------------------------------------------------------------------------


def _library_digest(config: SdhlConfig, build_dir: Path) -> dict[str, str]:
    from sdhl_runtime.solver import library_path

    lib = library_path(config, build_dir)
    return {"solver": config.solver_name, "spec_hash": spec_hash(config),
            "sha256": hashlib.sha256(lib.read_bytes()).hexdigest()[:16] if lib.exists() else "missing"}


def _ensure_solvers(configs: Iterable[SdhlConfig], build_dir: Path, allow_generate: bool) -> None:
    from codegen.generate import ensure_built

    for c in configs:
        ensure_built(c, build_dir, allow_generate, who="hil_sim.corpus")


def build_corpus(spec: CorpusSpec | None = None, *, build_dir: Path = DEFAULT_BUILD_DIR,
                 data_dir: Path | None = None, workers: int = 2, progress: bool = True,
                 allow_generate: bool = True) -> Corpus:
    """Gather the streams (closed loop, ``workers`` processes) and the sweeps into one de-duplicated corpus."""
    from .eval_replay import default_data_dir

    spec = spec or CorpusSpec.full()
    config = SdhlConfig()
    build_dir = Path(build_dir)
    data_dir = default_data_dir() if data_dir is None else Path(data_dir)
    _ensure_solvers([SdhlConfig(controller=c) for c in spec.loop_controllers], build_dir, allow_generate)
    t0 = time.perf_counter()
    notes: list[str] = []
    jobs = _stream_jobs(spec, build_dir, data_dir, notes)
    blocks: list[_Block | None] = [None] * len(jobs)
    with progress_bar(sum(j["weight"] for j in jobs), "corpus: closed loop", enabled=progress, unit="state",
                      unit_scale=True, mininterval=1.0) as bar:
        if workers <= 1:
            for i, job in enumerate(jobs):
                blocks[i] = _run_job(job)
                bar.update(job["weight"])
        else:
            # heaviest first, so that the last long record does not run alone at the end
            order = sorted(range(len(jobs)), key=lambda i: -jobs[i]["weight"])
            with ProcessPool(workers) as pool:
                futures = {pool.submit(_run_job, jobs[i]): i for i in order}
                for fut in pool.as_completed(futures):
                    i = futures[fut]
                    blocks[i] = fut.result()
                    bar.update(jobs[i]["weight"])
    t_streams = time.perf_counter() - t0
    t1 = time.perf_counter()
    all_blocks = [b for b in blocks if b is not None]
    all_blocks += [fn(spec, config) for fn in SWEEPS.values()]
    all_blocks.append(_known_block())
    t_sweeps = time.perf_counter() - t1
    corpus, stats = _assemble(all_blocks)
    corpus.manifest = {
        "format_version": FORMAT_VERSION,
        "spec": spec.to_dict(),
        "states": len(corpus),
        "by_source": corpus.counts_by_source(),
        "dropped": stats,
        "origins": len(corpus.origins),
        "loop_solvers": [_library_digest(SdhlConfig(controller=c), build_dir) for c in spec.loop_controllers],
        "data_dir": str(data_dir),
        "notes": notes,
        "build_seconds": {"streams": round(t_streams, 1), "sweeps": round(t_sweeps, 1),
                          "total": round(time.perf_counter() - t0, 1)},
        "workers": workers,
        "kinks": {name: int(np.count_nonzero(corpus.kinks(config) & bit)) for name, bit in KINKS.items()},
    }
    return corpus


def _assemble(blocks: Sequence[_Block]) -> tuple[Corpus, dict[str, Any]]:
    sources = tuple(dict.fromkeys(b.source for b in blocks))
    origins = tuple(dict.fromkeys(b.origin for b in blocks))
    invalid: Counter = Counter()
    xs, plans, n_plans, src, org = [], [], [], [], []
    for b in blocks:
        ok = _valid_rows(b)
        invalid[b.source] += int(b.n - ok.sum())
        xs.append(b.x[ok])
        plans.append(b.plan[ok])
        n_plans.append(b.n_plan[ok])
        src.append(np.full(int(ok.sum()), sources.index(b.source), dtype=np.int16))
        org.append(np.full(int(ok.sum()), origins.index(b.origin), dtype=np.int32))
    x = np.concatenate(xs) if xs else np.zeros((0, len(FIELDS)))
    plan = np.concatenate(plans) if plans else np.zeros((0, PLAN_MAX))
    n_plan = np.concatenate(n_plans) if n_plans else np.zeros(0, np.int8)
    source = np.concatenate(src) if src else np.zeros(0, np.int16)
    origin = np.concatenate(org) if org else np.zeros(0, np.int32)
    # exact duplicates (a stream at rest, a sweep clipped at v = 0) are dropped, the first occurrence kept
    key = np.column_stack([x, np.nan_to_num(plan, nan=-999.0), n_plan])
    _, first = np.unique(np.ascontiguousarray(key).view(np.dtype((np.void, key.dtype.itemsize * key.shape[1]))),
                         return_index=True)
    keep = np.sort(first)
    dup = Counter({sources[i]: int(c) for i, c in enumerate(np.bincount(source, minlength=len(sources)))})
    dup.subtract({sources[i]: int(c) for i, c in enumerate(np.bincount(source[keep], minlength=len(sources)))})
    fields = {name: x[keep, j] for j, name in enumerate(FIELDS)}
    fields["follower_index"] = fields["follower_index"].astype(np.int16)
    corpus = Corpus(fields, plan[keep], n_plan[keep], source[keep], origin[keep], sources, origins)
    return corpus, {"invalid": {k: v for k, v in invalid.items() if v},
                    "duplicates": {k: v for k, v in dup.items() if v}}


def kink_bits(corpus: Corpus, config: SdhlConfig) -> np.ndarray:
    """Per state, which kinks (:data:`KINKS`) it sits near, from the state alone."""
    from scipy.special import ndtr

    f = corpus.fields
    veh, d = config.vehicle, config.driver
    bits = np.zeros(len(corpus), dtype=np.int8)
    bits |= np.where(np.abs(f["gap_pred"] - (veh.desired_gap - config.weights.e)) <= 0.5, KINK_HINGE, 0
                     ).astype(np.int8)
    v_op = d.v0 / 2.0 * (np.tanh(f["leader_radar_gap"] / d.s_c - d.alpha) + math.tanh(d.alpha))
    mean = d.beta * (v_op - f["v_leader"])
    edges = np.asarray(interval_edges(veh.a_min, veh.a_max, d.intervals))
    near_edge = np.min(np.abs(mean[:, None] - edges[None, :]), axis=1) <= 0.1
    bits |= np.where(near_edge, KINK_LEADER_EDGE, 0).astype(np.int8)
    still = (f["v_leader"] <= 0.1) | (f["v"] <= 0.1) | (f["v_pred"] <= 0.1)
    bits |= np.where(still, KINK_STANDSTILL, 0).astype(np.int8)
    std = acceleration_std(d, f["v_leader"], veh.dt)
    with np.errstate(divide="ignore", invalid="ignore"):
        cdf = ndtr((edges[None, 1:-1] - mean[:, None]) / std[:, None])
    cdf = np.column_stack([np.zeros(len(corpus)), cdf, np.ones(len(corpus))])
    p = np.diff(cdf, axis=1)
    tiny = np.any((p >= 1e-13) & (p <= 1e-11), axis=1) & (std > 0)
    bits |= np.where(tiny, KINK_PROB_FLOOR, 0).astype(np.int8)
    return bits


# -- checking --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CheckSpec:
    """What the check runs: every state on the 50-node SDHL solver; ``subsets`` states (stratified by source)
    on the other solvers; ``reference`` states against Clarabel."""

    reference: int = 10_000
    subsets: tuple[tuple[str, int, int], ...] = (("sdhl", 10, 100_000), ("sdhl", 200, 50_000),
                                                 ("sdhl", 1000, 10_000), ("baseline", 50, 100_000))
    seed: int = 0
    max_examples: int = 20
    diagnose: int = 2_000  # failures of the 50-node step whose reference optimum is examined (spread over them)

    @classmethod
    def sample(cls) -> CheckSpec:
        return cls(reference=1_000, subsets=(("sdhl", 10, 4_000), ("sdhl", 200, 2_000), ("sdhl", 1000, 600),
                                             ("baseline", 50, 4_000)))


def stratified(corpus: Corpus, n: int, seed: int = 0, always: Iterable[str] = ("known",)) -> np.ndarray:
    """``n`` state indices spread evenly over the sources (each gets an equal share, capped by its size; what a
    small source cannot use goes to the others), random within a source (seeded); sorted. States of the sources
    in ``always`` are all included."""
    rng = np.random.default_rng([seed, 12])
    groups = [np.flatnonzero(corpus.source == i) for i in range(len(corpus.sources))]
    chosen = [g for g, name in zip(groups, corpus.sources) if name in always]
    rest = [g for g, name in zip(groups, corpus.sources) if name not in always and g.size]
    budget = max(n - sum(g.size for g in chosen), 0)
    sizes = sorted(range(len(rest)), key=lambda i: rest[i].size)
    share = [0] * len(rest)
    for j, i in enumerate(sizes):
        share[i] = min(rest[i].size, budget // max(len(rest) - j, 1))
        budget -= share[i]
    for g, k in zip(rest, share):
        chosen.append(np.sort(rng.choice(g, size=k, replace=False)) if k < g.size else g)
    return np.sort(np.concatenate(chosen)) if chosen else np.zeros(0, np.int64)


@dataclass
class SolverRun:
    """Per-state outcome of one solver over a set of states."""

    solver: str
    config: SdhlConfig
    idx: np.ndarray
    status: list[str]
    iterations: np.ndarray
    u0: np.ndarray
    objective: np.ndarray
    U: np.ndarray
    depth: np.ndarray
    kkt: np.ndarray  # NaN where the result has no kkt_residual
    backup: np.ndarray  # bool: the backup QP solver's solution was returned
    has_kkt: bool
    has_solver: bool
    seconds: float

    def failed(self) -> np.ndarray:
        """Not ok, or (once the step reports it) a KKT residual that is not finite or above :data:`KKT_TOL`."""
        bad = np.array([s != "ok" for s in self.status], dtype=bool)
        if self.has_kkt:
            bad |= ~(self.kkt <= KKT_TOL)
        return bad


def run_solver(corpus: Corpus, idx: np.ndarray, config: SdhlConfig, build_dir: Path, progress: bool = True,
               controller: Any = None) -> SolverRun:
    """The compiled step of ``config`` over the states ``idx`` (``controller`` overrides the loaded one)."""
    if controller is None:
        from sdhl_runtime.solver import Controller

        controller = Controller(config, build_dir=build_dir)
    n = idx.size
    N = config.tree.horizon
    status: list[str] = []
    iters = np.zeros(n, dtype=np.int32)
    u0 = np.zeros(n)
    obj = np.zeros(n)
    U = np.zeros((n, N))
    depth = np.zeros(n, dtype=np.int16)
    kkt = np.full(n, np.nan)
    backup = np.zeros(n, dtype=bool)
    has_kkt = has_solver = False
    step = controller.step
    t0 = time.perf_counter()
    for j, s in enumerate(progress_bar(n, f"check: {config.solver_name}", enabled=progress,
                                       iterable=corpus.states(idx), unit="state", unit_scale=True, mininterval=1.0)):
        r = step(s)
        status.append(r.status)
        iters[j] = r.iterations
        u0[j] = r.u0
        obj[j] = r.objective
        U[j] = r.U
        depth[j] = r.depth
        k = getattr(r, "kkt_residual", None)
        if k is not None:
            has_kkt = True
            kkt[j] = k
        solver = getattr(r, "solver", None)
        if solver is not None:
            has_solver = True
            backup[j] = solver != "ipm"
    return SolverRun(config.solver_name, config, idx, status, iters, u0, obj, U, depth, kkt, backup, has_kkt,
                     has_solver, time.perf_counter() - t0)


def python_kkt_residual(qp: Any, U: Sequence[float], tol: float = KINK_TOL) -> float:
    """An independent optimality certificate of ``U`` on the reference's node-by-node QP (not the C's).

    The problem is min_U 1/2 U'HU + g'U + sum_i M pi_i max(r_i(U), 0) s.t. a_min <= U <= a_max, with
    r_i = x_i(3) - e the hinge argument of node i. At an optimum there are multipliers with
    0 = HU + g + sum_i M pi_i lambda_i dr_i/dU + mu, lambda_i = 1 where r_i > 0, 0 where r_i < 0, in [0, 1] at the
    kink, and mu_k >= 0 (<= 0) only where U_k is at a_max (a_min). The free multipliers (kinks within ``tol``,
    active bounds) are fitted by bounded least squares; the result is the remaining stationarity residual over
    max(1, |HU|, |g|, |hinge gradients|) (infinity norms), or the bound violation if larger.
    """
    from scipy.optimize import lsq_linear

    from codegen.model import GAP_ERR_PRED

    cfg, t = qp.config, qp.tree
    D = qp.n_inputs
    H, g, _ = qp.quadratic()
    H, g = H[:D, :D], g[:D]
    u = np.asarray(U[:D], dtype=float)
    grad = H @ u + g
    scale = max(1.0, float(np.max(np.abs(H @ u))), float(np.max(np.abs(g))))
    cols: list[np.ndarray] = []
    lo: list[float] = []
    hi: list[float] = []
    if cfg.hinge_weight > 0 and t.n > 1:
        rows = qp.G[1:, GAP_ERR_PRED, :D]
        r = rows @ u + qp.free[1:, GAP_ERR_PRED] - cfg.weights.e
        w = cfg.hinge_weight * np.asarray(t.prob[1:])
        moves = np.any(rows != 0.0, axis=1)  # depth 1-2 nodes do not depend on U (actuator lag)
        wr = w[:, None] * rows
        scale = max(scale, float(np.max(np.abs(wr))) if wr.size else 0.0)
        grad = grad + wr[moves & (r > tol)].sum(axis=0)
        for i in np.flatnonzero(moves & (np.abs(r) <= tol)):
            cols.append(wr[i])
            lo.append(0.0)
            hi.append(1.0)
    veh = cfg.vehicle
    for k in range(D):
        e_k = np.zeros(D)
        e_k[k] = 1.0
        if u[k] >= veh.a_max - tol:
            cols.append(e_k)
            lo.append(0.0)
            hi.append(np.inf)
        if u[k] <= veh.a_min + tol:
            cols.append(-e_k)
            lo.append(0.0)
            hi.append(np.inf)
    if cols:
        A = np.column_stack(cols)
        fit = lsq_linear(A, -grad, bounds=(np.array(lo), np.array(hi)), method="bvls", tol=1e-14)
        resid = grad + A @ fit.x
    else:
        resid = grad
    primal = max(0.0, float(np.max(u - veh.a_max)), float(np.max(veh.a_min - u)))
    return max(float(np.max(np.abs(resid))) / scale, primal)


@dataclass
class ReferenceCheck:
    idx: np.ndarray
    u0_err: np.ndarray
    objective_err: np.ndarray  # relative, as OBJECTIVE_RTOL
    py_kkt: np.ndarray
    ref_kkt: np.ndarray  # the same certificate for Clarabel's solution (computed where the two disagree)
    ref_status: list[str]
    compiled_ok: np.ndarray
    seconds: float

    def mismatched(self) -> np.ndarray:
        bad = ~(self.u0_err <= U0_TOL) | ~(self.objective_err <= OBJECTIVE_RTOL) | ~(self.py_kkt <= PY_KKT_TOL)
        bad |= np.array([s not in REFERENCE_SOLVED for s in self.ref_status], dtype=bool)
        return bad & self.compiled_ok  # a state the step failed on is already a failure


def reference_check(corpus: Corpus, run: SolverRun, idx: np.ndarray, progress: bool = True) -> ReferenceCheck:
    """The compiled solutions of ``run`` at ``idx`` against Clarabel on the reference QP."""
    from codegen.reference import node_qp, solve_reference

    pos = np.searchsorted(run.idx, idx)
    n = idx.size
    u0_err = np.full(n, np.nan)
    obj_err = np.full(n, np.nan)
    py_kkt = np.full(n, np.nan)
    ref_kkt = np.full(n, np.nan)
    ref_status: list[str] = []
    ok = np.array([run.status[p] == "ok" for p in pos], dtype=bool)
    t0 = time.perf_counter()
    for j, s in enumerate(progress_bar(n, "check: Clarabel", enabled=progress, iterable=corpus.states(idx),
                                       unit="state", mininterval=1.0)):
        qp = node_qp(run.config, s)
        ref = solve_reference(qp)
        ref_status.append(ref.status)
        if not ok[j]:
            continue
        p = pos[j]
        u0_err[j] = abs(run.u0[p] - ref.U[0])
        obj_err[j] = abs(run.objective[p] - ref.objective) / max(1.0, abs(ref.objective))
        py_kkt[j] = python_kkt_residual(qp, run.U[p])
        if not (u0_err[j] <= U0_TOL and obj_err[j] <= OBJECTIVE_RTOL and py_kkt[j] <= PY_KKT_TOL):
            # which of the two is off: the same certificate for Clarabel's solution
            ref_kkt[j] = python_kkt_residual(qp, ref.U)
    return ReferenceCheck(idx, u0_err, obj_err, py_kkt, ref_kkt, ref_status, ok, time.perf_counter() - t0)


def optimum_kinks(qp: Any, U: Sequence[float], tol: float = KINK_TOL) -> dict[str, int]:
    """Where the solution ``U`` of the reference QP ``qp`` sits: nodes whose hinge argument is at its kink (within
    ``tol``: the hinge's multiplier is between 0 and 1 there), nodes in the hinge, inputs at a bound."""
    from codegen.model import GAP_ERR_PRED

    cfg, t = qp.config, qp.tree
    D = qp.n_inputs
    u = np.asarray(U[:D], dtype=float)
    rows = qp.G[1:, GAP_ERR_PRED, :D]
    r = rows @ u + qp.free[1:, GAP_ERR_PRED] - cfg.weights.e
    moves = np.any(rows != 0.0, axis=1)
    veh = cfg.vehicle
    return {"hinge_at_kink": int(np.count_nonzero(moves & (np.abs(r) <= tol))) if cfg.hinge_weight > 0 else 0,
            "hinge_active": int(np.count_nonzero(r > tol)) if cfg.hinge_weight > 0 else 0,
            "at_a_min": int(np.count_nonzero(u <= veh.a_min + tol)),
            "at_a_max": int(np.count_nonzero(u >= veh.a_max - tol)), "nodes": t.n, "depth": D}


def diagnose_failures(corpus: Corpus, run: SolverRun, limit: int, progress: bool = True) -> dict[str, Any]:
    """For (up to ``limit``, spread over them) failing states: where the reference optimum sits. Counts of
    failures with some hinge node exactly at its kink, with an input at a bound, with both, with neither."""
    from codegen.reference import node_qp, solve_reference

    bad = _spread(np.flatnonzero(run.failed()), limit)
    counts: Counter = Counter()
    for j in bad:
        s = corpus.state(int(run.idx[j]))
        qp = node_qp(run.config, s)
        k = optimum_kinks(qp, solve_reference(qp).U)
        hinge, bound = k["hinge_at_kink"] > 0, k["at_a_min"] + k["at_a_max"] > 0
        counts["hinge_tie_and_bound" if hinge and bound else "hinge_tie" if hinge else "bound" if bound
               else "neither"] += 1
        counts["hinge_ties_ge_2"] += int(k["hinge_at_kink"] >= 2)
    return {"examined": len(bad), **dict(counts)}


def check_corpus(corpus: Corpus, *, build_dir: Path = DEFAULT_BUILD_DIR, spec: CheckSpec | None = None,
                 progress: bool = True, allow_generate: bool = True, out: Path | None = None) -> dict[str, Any]:
    """Run every check; the summary (JSON-ready). ``out``: also write ``failures.jsonl`` there."""
    spec = spec or CheckSpec()
    build_dir = Path(build_dir)
    t0 = time.perf_counter()
    main_cfg = SdhlConfig()
    configs = [main_cfg] + [SdhlConfig(controller=c).with_nodes(n) for c, n, _ in spec.subsets]
    _ensure_solvers(configs, build_dir, allow_generate)
    kinks = corpus.kinks(main_cfg)
    runs = [run_solver(corpus, np.arange(len(corpus)), main_cfg, build_dir, progress)]
    for (_controller, nodes, size), cfg in zip(spec.subsets, configs[1:]):
        runs.append(run_solver(corpus, stratified(corpus, size, spec.seed + nodes), cfg, build_dir, progress))
    ref_idx = stratified(corpus, spec.reference, spec.seed)
    ref = reference_check(corpus, runs[0], ref_idx, progress)
    summary = summarize(corpus, runs, ref, kinks, spec.max_examples)
    summary["solvers"][0]["failures_at_optimum"] = diagnose_failures(corpus, runs[0], spec.diagnose, progress)
    summary["check_seconds"] = round(time.perf_counter() - t0, 1)
    if out is not None:
        summary["failures_file"] = str(write_failures(corpus, runs, ref, Path(out) / "failures.jsonl"))
    return summary


def _pct(x: np.ndarray) -> dict[str, float | None]:
    if x.size == 0:
        return {"p50": None, "p90": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(x, 50)), "p90": float(np.percentile(x, 90)),
            "p99": float(np.percentile(x, 99)), "max": float(np.max(x))}


def _example(corpus: Corpus, i: int, run: SolverRun | None, why: str) -> dict[str, Any]:
    cfg = run.config if run is not None else SdhlConfig()
    cmd = "sdhl solve --state STATE.json --json"
    if cfg.controller != "sdhl":
        cmd += f" --controller {cfg.controller}"
    if cfg.controller == "sdhl" and cfg.tree.n_max != SdhlConfig().tree.n_max:
        cmd += f" --nodes {cfg.tree.n_max}"
    return {"index": int(i), "source": corpus.source_of(i), "origin": corpus.origin_of(i), "solver":
            cfg.solver_name, "why": why, "state": corpus.state_json(i), "reproduce": cmd}


def summarize(corpus: Corpus, runs: Sequence[SolverRun], ref: ReferenceCheck, kinks: np.ndarray,
              max_examples: int = 20) -> dict[str, Any]:
    sources = corpus.sources
    out: dict[str, Any] = {"corpus": {"states": len(corpus), "by_source": corpus.counts_by_source(),
                                      "kinks": {k: int(np.count_nonzero(kinks & b)) for k, b in KINKS.items()},
                                      "manifest": {k: corpus.manifest.get(k) for k in
                                                   ("spec", "build_seconds", "loop_solvers", "notes", "dropped")
                                                   if k in corpus.manifest}},
                           "solvers": []}
    total_failures = 0
    for run in runs:
        bad = run.failed()
        total_failures += int(bad.sum())
        src = corpus.source[run.idx]
        kb = kinks[run.idx]
        by_source = {}
        for i, name in enumerate(sources):
            m = src == i
            if m.any():
                by_source[name] = {"states": int(m.sum()), "failures": int((bad & m).sum())}
        by_kink = {}
        for name, bit in list(KINKS.items()) + [("none", 0)]:
            m = (kb & bit) != 0 if bit else kb == 0
            by_kink[name] = {"states": int(m.sum()), "failures": int((bad & m).sum())}
        ok = ~np.array([s != "ok" for s in run.status], dtype=bool)
        at_bound = np.zeros(run.idx.size, dtype=np.int16)
        veh = run.config.vehicle
        for d in range(run.U.shape[1]):
            live = ok & (run.depth > d)
            at_bound += (live & ((np.abs(run.U[:, d] - veh.a_min) <= KINK_TOL)
                                 | (np.abs(run.U[:, d] - veh.a_max) <= KINK_TOL))).astype(np.int16)
        examples = [_example(corpus, int(run.idx[j]), run,
                             run.status[j] if run.status[j] != "ok" else f"kkt_residual {run.kkt[j]:.3g}")
                    for j in _spread(np.flatnonzero(bad), max_examples)]
        kkt_ok = run.kkt[ok & np.isfinite(run.kkt)]
        out["solvers"].append({
            "solver": run.solver, "states": int(run.idx.size), "failures": int(bad.sum()),
            "status": dict(Counter(run.status).most_common()),
            "by_source": by_source, "by_kink": by_kink,
            "iterations": _pct(run.iterations[ok].astype(float)),
            "iterations_all": _pct(run.iterations.astype(float)),
            "kkt_residual": {"reported": run.has_kkt, "worst": float(kkt_ok.max()) if kkt_ok.size else None,
                             "over_tol": int((ok & ~(run.kkt <= KKT_TOL)).sum()) if run.has_kkt else None,
                             "tol": KKT_TOL},
            "backup_solver": {"reported": run.has_solver, "uses": int(run.backup.sum()) if run.has_solver else None},
            "bounds_active_steps": {"1+": int((at_bound >= 1).sum()), "3+": int((at_bound >= 3).sum()),
                                    "6+": int((at_bound >= 6).sum()), "max": int(at_bound.max(initial=0))},
            "depth": _pct(run.depth[ok].astype(float)),
            "seconds": round(run.seconds, 1), "us_per_state": round(1e6 * run.seconds / max(run.idx.size, 1), 1),
            "examples": examples,
        })
    mism = ref.mismatched()
    rsrc = corpus.source[ref.idx]
    out["reference"] = {
        "solver": runs[0].solver, "sampled": int(ref.idx.size), "compared": int(ref.compiled_ok.sum()),
        "mismatches": int(mism.sum()),
        "by_source": {name: {"sampled": int((rsrc == i).sum()), "mismatches": int((mism & (rsrc == i)).sum())}
                      for i, name in enumerate(sources) if (rsrc == i).any()},
        "worst_u0_error": _nanmax(ref.u0_err), "worst_objective_rel_error": _nanmax(ref.objective_err),
        "worst_python_kkt": _nanmax(ref.py_kkt),
        "reference_not_solved": int(sum(s not in REFERENCE_SOLVED for s in ref.ref_status)),
        "tolerances": {"u0": U0_TOL, "objective_rel": OBJECTIVE_RTOL, "python_kkt": PY_KKT_TOL},
        "seconds": round(ref.seconds, 1),
        "examples": [_example(corpus, int(ref.idx[j]), runs[0],
                              f"u0 err {ref.u0_err[j]:.3g}, objective rel err {ref.objective_err[j]:.3g}, "
                              f"independent KKT {ref.py_kkt[j]:.3g} (Clarabel's: {ref.ref_kkt[j]:.3g}), "
                              f"clarabel {ref.ref_status[j]}")
                     for j in _spread(np.flatnonzero(mism), max_examples)],
    }
    out["failures"] = total_failures
    out["ok"] = total_failures == 0 and int(mism.sum()) == 0
    return out


def _nanmax(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.max()) if x.size else None


def _spread(idx: np.ndarray, k: int) -> list[int]:
    """Up to ``k`` of ``idx`` spread over it (the first, the last and evenly between)."""
    if idx.size <= k:
        return idx.tolist()
    return idx[np.linspace(0, idx.size - 1, k).round().astype(int)].tolist()


def write_failures(corpus: Corpus, runs: Sequence[SolverRun], ref: ReferenceCheck, path: Path) -> Path:
    """Every failing state, one JSON object a line (``state`` is ``sdhl solve --state`` input)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as fh:
        for run in runs:
            for j in np.flatnonzero(run.failed()):
                why = run.status[j] if run.status[j] != "ok" else f"kkt_residual {run.kkt[j]:.3g}"
                fh.write(json.dumps(_example(corpus, int(run.idx[j]), run, why)) + "\n")
        for j in np.flatnonzero(ref.mismatched()):
            fh.write(json.dumps(_example(corpus, int(ref.idx[j]), runs[0], "reference mismatch")) + "\n")
    return path


def markdown(summary: Mapping[str, Any]) -> str:
    c = summary["corpus"]
    lines = [f"# State corpus check: {'PASS' if summary['ok'] else 'FAIL'}", "",
             f"{c['states']:,} states; checked in {summary.get('check_seconds', '?')} s.", "",
             "| source | states |", "|---|---:|"]
    lines += [f"| {k} | {v:,} |" for k, v in c["by_source"].items()]
    lines += ["", "| solver | states | failures | statuses | iterations p50/p99/max | worst KKT | backup uses |",
              "|---|---:|---:|---|---|---|---|"]
    for s in summary["solvers"]:
        it = s["iterations_all"]
        kkt = s["kkt_residual"]["worst"]
        lines.append(f"| {s['solver']} | {s['states']:,} | {s['failures']:,} | "
                     + ", ".join(f"{k}: {v:,}" for k, v in s["status"].items())
                     + f" | {it['p50']:.0f}/{it['p99']:.0f}/{it['max']:.0f} | "
                     + ("not reported" if kkt is None else f"{kkt:.2e}") + " | "
                     + ("not reported" if s["backup_solver"]["uses"] is None else str(s["backup_solver"]["uses"]))
                     + " |")
    for s in summary["solvers"]:
        if not s["failures"]:
            continue
        lines += ["", f"## {s['solver']}: failures by source and kink", ""]
        if "failures_at_optimum" in s:
            lines += ["Where the reference optimum of the failing states sits: "
                      + ", ".join(f"{k} {v:,}" for k, v in s["failures_at_optimum"].items()), ""]
        lines += ["| source | states | failures |", "|---|---:|---:|"]
        lines += [f"| {k} | {v['states']:,} | {v['failures']:,} |" for k, v in s["by_source"].items()]
        lines += ["", "| kink | states | failures |", "|---|---:|---:|"]
        lines += [f"| {k} | {v['states']:,} | {v['failures']:,} |" for k, v in s["by_kink"].items()]
        lines += ["", "Examples (`" + s["examples"][0]["reproduce"] + "`):", ""]
        lines += [f"- {e['why']} ({e['origin']}): `{json.dumps(e['state'])}`" for e in s["examples"][:3]]
    r = summary["reference"]
    lines += ["", f"Reference (Clarabel, {r['solver']}): {r['compared']:,} of {r['sampled']:,} sampled states "
                  f"compared, {r['mismatches']} mismatches; worst |du0| {_fmt(r['worst_u0_error'])}, worst "
                  f"objective rel. error {_fmt(r['worst_objective_rel_error'])}, worst independent KKT "
                  f"{_fmt(r['worst_python_kkt'])}; Clarabel not solved: {r['reference_not_solved']}."]
    lines += [f"- {e['why']} ({e['origin']}): `{json.dumps(e['state'])}`" for e in r["examples"][:3]]
    return "\n".join(lines) + "\n"


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2e}"


# -- command line ----------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil_sim.corpus", description=__doc__.split("\n\n")[0])
    p.add_argument("command", choices=("build", "check"),
                   help="build: gather the corpus into --out; check: run every check on it (builds it if missing)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"corpus folder (default {DEFAULT_OUT})")
    p.add_argument("--preset", choices=("full", "sample"), default="full",
                   help="full: the >= 10^6-state corpus; sample: the ordinary test suite's ~30 k states")
    p.add_argument("--sample", type=int, default=None, metavar="N",
                   help="check: only N states, stratified by source (default: all)")
    p.add_argument("--reference", type=int, default=None, metavar="N",
                   help="check: states compared with Clarabel (default 10000; 1000 with --preset sample)")
    p.add_argument("--workers", type=int, default=2, help="build: processes for the closed-loop runs (default 2)")
    p.add_argument("--data", type=Path, default=None, help="shared data folder (default ../shared/data)")
    p.add_argument("--build-dir", type=Path, default=DEFAULT_BUILD_DIR,
                   help=f"where the compiled solvers live (default {DEFAULT_BUILD_DIR})")
    p.add_argument("--rebuild", action="store_true", help="check: rebuild the corpus even if one exists")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--json", action="store_true", help="print the summary as JSON (default: markdown)")
    args = p.parse_args(argv)
    try:
        return _run(args)
    except PROJECT_ERRORS as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exit_status(exc)


def _run(args: argparse.Namespace) -> int:
    if args.workers < 1:
        raise ConfigError("--workers", f"must be >= 1, got {args.workers}")
    if args.sample is not None and args.sample < 1:
        raise ConfigError("--sample", f"must be >= 1, got {args.sample}")
    spec = CorpusSpec.sample() if args.preset == "sample" else CorpusSpec.full()
    progress = not args.no_progress
    path = args.out / "corpus.npz"
    if args.command == "build" or args.rebuild or not path.exists():
        corpus = build_corpus(spec, build_dir=args.build_dir, data_dir=args.data, workers=args.workers,
                              progress=progress)
        corpus.save(args.out)
        if args.command == "build":
            summary = {"corpus": str(path), "states": len(corpus), "by_source": corpus.counts_by_source(),
                       **{k: corpus.manifest[k] for k in ("dropped", "build_seconds", "kinks", "notes",
                                                          "loop_solvers")}}
            if args.json:
                print(json.dumps(summary, indent=2))
            else:
                print(f"{len(corpus):,} states in {path} ({summary['build_seconds']['total']} s)")
                for k, v in summary["by_source"].items():
                    print(f"  {k:24s} {v:>10,}")
                for note in summary["notes"]:
                    print(f"  note: {note}")
            return 0
    else:
        corpus = Corpus.load(args.out)
    check = CheckSpec.sample() if args.preset == "sample" else CheckSpec()
    if args.reference is not None:
        check = dataclasses.replace(check, reference=args.reference)
    if args.sample is not None:
        corpus = corpus.select(stratified(corpus, args.sample, check.seed))
    summary = check_corpus(corpus, build_dir=args.build_dir, spec=check, progress=progress, out=args.out)
    (args.out / "check.json").write_text(json.dumps(summary, indent=2) + "\n")
    (args.out / "check.md").write_text(markdown(summary))
    print(json.dumps(summary, indent=2) if args.json else markdown(summary), end="" if not args.json else "\n")
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
