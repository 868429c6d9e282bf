"""The evaluation campaign of ``sdhl evaluate``: the paper's test grid (or real-data replays) for both
controllers, many seeds of the human leader per cell, run in parallel, stored run by run, then aggregated.

A campaign is a list of :class:`RunSpec` (cell x controller x seed). Each run is one closed loop over CAN
(:class:`hil_sim.sil.SilRun`, public API only) on its own virtual bus channel; its result is a plain JSON record
written atomically to ``out/runs/<run id>.json`` as soon as it finishes. A record carries a fingerprint of
everything that determines the run (cell, seed, controller, duration, settle time, the solver's spec hash, this
module's record version), so a rerun of the same command skips every finished run and redoes only the missing
or stale ones: an interrupted campaign resumes and loses nothing that had finished.

Runs go to a local process pool (``spawn``ed workers that ignore Ctrl-C, so the coordinator decides what
happens to runs in flight) or to an existing Dask cluster (``distributed`` is imported only then). Given its
seed a run is deterministic -- the leader's noise is the only randomness and the lock-step loop does not depend
on timing -- so every field except the measured compute and wall times is the same wherever it ran.

The metrics of a run are those of ``sdhl sil`` (``hil_sim.metrics.summarize`` after the settle time) plus, from
the world's trajectories: the time-mean ``P_s``, the peak ``1/TTC`` and the frequency-domain string-stability
gain of follower 2 over follower 1. One seed per cell (the first) also keeps its time series for the figures,
and the SDHL run of :data:`TREE_CELL` records the scenario tree at :data:`TREE_TIME_AFTER_SETTLE` seconds into
the manoeuvre.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from can_dbc import Mode
from sdhl_runtime.adapt import AdaptOptions
from sdhl_runtime.config import SdhlConfig, spec_hash
from sdhl_runtime.errors import ConfigError, SdhlError
from sdhl_runtime.state import ControllerInput

from ..jobs import ProcessPool, RunStore, progress_bar
from .run_metrics import (
    ACCEL_RANGE,
    FFT_MEAN_FREQUENCY,
    FFT_MEAN_MAGNITUDE,
    MAX_INVERSE_TTC,
    MEAN_PS,
    MIN_GAP,
    MIN_PS,
    MIN_TTC,
    OSCILLATION_TRANSFER,
    RMS_JERK,
    RUN_SCALARS,
    STRING_STABILITY_GAIN,
    RunMetrics,
)
from .run_metrics import finite_number as _num
from .eval_stats import mean_ci, paired_difference, pooled_relative_change
from .replay import LEAD_IN_VERSION
from ..traffic.metrics import PREDICTION_HORIZON_S, binned_scores, gaussian_scores, gaussian_terms
from ..traffic.profiles import DEFAULT_SETTLE, PAPER_GRID, PiecewiseAccelProfile, ReplayProfile, Scenario

GRIDS = ("paper", "replay", "human", "hard")  # hard: hil_sim.hard (issue 13)
CONTROLLERS = ("sdhl", "baseline")
# 18 cells x 2 controllers x 20 seeds = 720 runs of 60 s: about 10 min on 2 cores at ~1.2 runs/s (docs/evaluation.md)
DEFAULT_SEEDS = 20
DEFAULT_DURATION = 60.0
DEFAULT_WORKERS = 2
RECORD_VERSION = 2  # bump when a record's content changes, so old run files are redone, not mixed in
RECORD_SCHEMA = "sdhl-evaluate-run/1"
# the representative cells of the trajectory figures, and where the scenario tree is drawn
CASE1_CELL = (1, 2.0, 2.0)
CASE2_CELL = (2, -6.0, 5.0)
TREE_CELL = CASE2_CELL
TREE_TIME_AFTER_SETTLE = 1.0  # s: the leader is braking hard, the background HV has just stopped braking
SERIES_DECIMALS = 4
PREDICTION_BIN_S = 10.0  # s: the human grid's prediction scores over time since the start, per bin
NEGLIGIBLE_PCT = 0.5  # a relative change whose whole 95 % interval is inside +-0.5 % is called negligible


# -- the plan --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cell:
    """One cell of a grid: a paper scenario (case 1 or 2, accel, range) or a replay window of a real pair."""

    case: int | str  # 1, 2, "replay" or "human"
    accel: float | None = None
    range: float | None = None
    pair: int | None = None
    window: tuple[float, float] | None = None  # replay: seconds into the record
    speeds: tuple[float, ...] = field(default=(), compare=False, repr=False)  # replay: the front car's speed
    dt: float = 0.1
    note: str = ""
    source: str = ""  # human: the CSV file's stem (groups the statistics by data set)
    # human: the recorded pair window (hil_sim.replay.HumanWindow) the leader and background HV replay
    human: Any = field(default=None, compare=False, repr=False)

    @property
    def splice(self) -> tuple[int, float] | None:
        """human: (the pair whose driver takes over, seconds into the window) of a spliced record."""
        return None if self.human is None else self.human.splice

    @property
    def id(self) -> str:
        if self.case == "human":
            assert self.window is not None  # set by human_cells
            if self.splice is not None:
                return f"human_p{self.pair}x{self.splice[0]}_t{self.window[0]:g}"
            return f"human_p{self.pair}_t{self.window[0]:g}"
        if self.case == "replay":
            assert self.window is not None  # set by replay_cells
            return f"replay_p{self.pair}_t{self.window[0]:g}"
        return f"case{self.case}_a{self.accel:g}_r{self.range:g}"

    @property
    def label(self) -> str:
        if self.case in ("replay", "human"):
            assert self.window is not None
            if self.splice is not None:
                return f"pair {self.pair} then {self.splice[0]} at {self.splice[1]:g} s"
            return f"pair {self.pair} ({self.window[0]:g}-{self.window[1]:g} s)"
        if self.case == 1:
            return f"C1 ±{self.accel:g} m/s², ±{self.range:g} m/s"
        return f"C2 {self.accel:g} m/s², −{self.range:g} m/s"

    def describe(self) -> dict[str, Any]:
        out = {"case": self.case, "accel": self.accel, "range": self.range, "pair": self.pair,
               "window": list(self.window) if self.window else None}
        if self.source:
            out["source"] = self.source
        if self.splice is not None:
            out["splice"] = {"pair": self.splice[0], "t": self.splice[1]}
        return out

    def natural_duration(self, settle: float) -> float | None:
        """A replay lasts its window plus the settle time; paper cells have no length of their own."""
        if self.case == "human":
            return settle + self.human.duration
        if self.case == "replay":
            return settle + (len(self.speeds) - 1) * self.dt
        return None

    def profile(self, duration: float, settle: float) -> PiecewiseAccelProfile:
        if self.case == "human":
            speeds = self.human.background_speeds(settle)
            return ReplayProfile(speeds[:max(round(duration / self.dt) + 1, 2)], self.dt, name=self.id)
        if self.case == "replay":
            hold = [self.speeds[0]] * round(settle / self.dt)
            n = round(duration / self.dt) + 1 - len(hold)
            return ReplayProfile(hold + list(self.speeds[:max(n, 2)]), self.dt, name=self.id)
        assert isinstance(self.case, int) and self.accel is not None and self.range is not None
        return Scenario(self.case, self.accel, self.range, duration=duration, settle=settle).profile()

    def fingerprint_data(self) -> dict[str, Any]:
        out = self.describe()
        if self.speeds:
            out["speeds_sha"] = hashlib.sha256(json.dumps(self.speeds).encode()).hexdigest()[:16]
        if self.human is not None:
            h = self.human
            out["record_sha"] = hashlib.sha256(json.dumps([h.v_front, h.v_lead, h.a_lead, h.gap, h.dt]).encode()
                                               ).hexdigest()[:16]
            out["lead_in"] = LEAD_IN_VERSION
        return out


@dataclass(frozen=True)
class RunSpec:
    cell: Cell
    controller: str
    seed: int
    detail: bool = False  # keep the time series (and the tree, in the tree cell) for the figures

    @property
    def id(self) -> str:
        return f"{self.cell.id}__{self.controller}__s{self.seed:04d}"


@dataclass(frozen=True)
class Settings:
    """What every run of a campaign shares. ``config`` is the base configuration (driver parameters applied);
    the controller is set per run. ``build_dir`` must hold both solvers of ``config``."""

    config: SdhlConfig
    build_dir: str
    duration: float | None = None  # paper cells: DEFAULT_DURATION; replay: a cap on the window
    settle: float = DEFAULT_SETTLE
    n_followers: int = 2
    tree_cell: str | None = None
    tree_time: float = DEFAULT_SETTLE + TREE_TIME_AFTER_SETTLE
    # controller -> SHA-256 of its compiled library. The spec hash does not change when the generator's C changes
    # and a solver is rebuilt in place; the digest does, so such runs are neither mixed nor reused.
    solver_digests: tuple[tuple[str, str], ...] = ()
    safety: bool = True  # the nodes' safety layer (--safety); a hard cell sets its own

    def solver_digest(self, controller: str) -> str | None:
        return dict(self.solver_digests).get(controller)

    def run_duration(self, cell: Cell) -> float:
        natural = cell.natural_duration(self.settle)
        if natural is None:
            return DEFAULT_DURATION if self.duration is None else self.duration
        return natural if self.duration is None else min(natural, self.duration)

    def fingerprint(self, spec: RunSpec) -> str:
        config = self.config.with_controller(spec.controller)
        data = {
            "version": RECORD_VERSION,
            "cell": spec.cell.fingerprint_data(),
            "controller": spec.controller,
            "seed": spec.seed,
            "duration": self.run_duration(spec.cell),
            "settle": self.settle,
            "n_followers": self.n_followers,
            "spec_hash": spec_hash(config),
            "solver_sha256": self.solver_digest(spec.controller),
            # off: earlier fingerprints hold
            **({"adapt": True, "adapt_options": plain(asdict(config.adapt_options or AdaptOptions()))}
               if config.adapt and spec.controller == "sdhl" else {}),
            "detail": spec.detail,
            "tree_time": self.tree_time if self._records_tree(spec) else None,
            **({} if self.safety else {"safety": False}),  # the default leaves earlier fingerprints valid
        }
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:20]

    def _records_tree(self, spec: RunSpec) -> bool:
        return spec.detail and spec.controller == "sdhl" and spec.cell.id == self.tree_cell


def ensure_solver(config: SdhlConfig, build_dir: Path, allow_generate: bool = True) -> Path:
    """The library of ``config``, (re)built when missing or stale (see ``codegen.generate.ensure_built``)."""
    from codegen.generate import ensure_built

    return ensure_built(config, build_dir, allow_generate, who="sdhl evaluate")


def file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def solver_digests(config: SdhlConfig, build_dir: Path) -> tuple[tuple[str, str], ...]:
    """SHA-256 of each controller's compiled library (for :attr:`Settings.solver_digests`)."""
    from sdhl_runtime.solver import library_path

    return tuple((c, file_digest(library_path(config.with_controller(c), build_dir))) for c in CONTROLLERS)


# library path -> digest of the file when this process first used it: dlopen keeps the first library loaded from a
# path for the life of the process, so a rebuild on disk after that is not what this process runs
_FIRST_SEEN: dict[str, str] = {}


def check_solver(config: SdhlConfig, build_dir: Path, expected: str | None) -> str:
    """The library's digest; SolverError if it is not the campaign's or not what this process loaded first."""
    from sdhl_runtime.errors import SolverError
    from sdhl_runtime.solver import library_path

    path = library_path(config, build_dir)
    try:
        now = file_digest(path)
    except OSError as exc:
        raise SolverError(f"cannot read {path}: {exc.strerror or exc}") from None
    first = _FIRST_SEEN.setdefault(str(path.resolve()), now)
    if expected is not None and now != expected:
        raise SolverError(f"{path} was rebuilt after the campaign started (digest {now[:12]}, campaign "
                          f"{expected[:12]}); rerun the command to redo the runs with the new solver")
    if first != now:
        raise SolverError(f"{path} changed on disk while this worker ({os.uname().nodename}, pid {os.getpid()}) "
                          "had the old one loaded; restart the workers")
    return now


def paper_cells() -> list[Cell]:
    """Table 1 of the paper: Case 1 (9 cells), Case 2 (9 cells)."""
    return [Cell(case, accel, rng) for case, accel, rng in PAPER_GRID]


def replay_cells(traces: Sequence[Any]) -> list[Cell]:
    """One cell per :class:`hil_sim.eval_replay.ReplayTrace`."""
    cells = []
    for tr in traces:
        w = tr.window
        cells.append(Cell("replay", pair=w.pair, window=(w.start, round(w.start + tr.duration + tr.dt, 6)),
                          speeds=tr.speeds, dt=tr.dt, note=w.why))
    return cells


def human_cells(windows: Sequence[Any]) -> list[Cell]:
    """One cell per :class:`hil_sim.replay.HumanWindow` (a pair, or a window of a long pair)."""
    return [Cell("human", pair=w.pair, window=(w.start, round(w.start + w.duration, 6)), dt=w.dt, source=w.source,
                 human=w, note=f"{w.source} pair {w.pair}") for w in windows]


def select_cells(cells: Sequence[Cell], ids: Sequence[str] | None, grid: str) -> list[Cell]:
    """The cells named in ``ids`` (``--cells``), in grid order; all of them when ``ids`` is None."""
    if ids is None:
        return list(cells)
    known = {c.id: c for c in cells}
    unknown = [i for i in ids if i not in known]
    if unknown:
        raise ConfigError("--cells", f"unknown cell {unknown[0]!r}; the {grid} grid has {', '.join(known)}")
    if not ids:
        raise ConfigError("--cells", "no cell given")
    return [c for c in cells if c.id in ids]


def tree_cell_id(cells: Sequence[Cell]) -> str | None:
    """The cell whose SDHL detail run records the scenario tree: :data:`TREE_CELL`, else the first cell."""
    wanted = Cell(*TREE_CELL).id
    ids = [c.id for c in cells]
    return wanted if wanted in ids else (ids[0] if ids else None)


def plan(cells: Sequence[Cell], seeds: Sequence[int], controllers: Sequence[str] = CONTROLLERS) -> list[RunSpec]:
    """Every cell x controller x seed; the first seed of each cell keeps its time series."""
    if not seeds:
        raise ConfigError("--seeds", "need at least one seed")
    return [RunSpec(cell, ctrl, int(seed), detail=(i == 0))
            for cell in cells for i, seed in enumerate(seeds) for ctrl in controllers]


# -- one run -----------------------------------------------------------------------------------------------------


class RunInterrupted(SdhlError):
    """A run stopped before its end (its record is not stored, so a resumed campaign redoes it)."""

    exit_code = 1


def follower_input(world: Any, k: int) -> ControllerInput:
    """The measured state of follower ``k`` as the node would assemble it, from the world's sensor views."""
    ls = world.leader_sensors()
    fs = world.follower_sensors(k)
    pred = (ls.speed, ls.accel) if k == 1 else (world.follower_sensors(k - 1).speed,
                                                world.follower_sensors(k - 1).accel)
    return ControllerInput(k, fs.speed, fs.accel, ls.speed, ls.accel, max(world.gap_to_leader(k), 0.0),
                           ls.radar_gap, ls.radar_range_rate, pred[0], pred[1], fs.radar_gap)


def inputs_from_series(series: dict[str, Any], k: int, vehicle_length: float) -> list[ControllerInput]:
    """Follower ``k``'s measured states along a stored time series (no predecessor plan)."""
    v = np.array(series["v"], dtype=float)
    a = np.array(series["a"], dtype=float)
    gap = np.array([[np.nan if g is None else g for g in row] for row in series["gap"]], dtype=float)
    i = k + 1
    out = []
    for n in range(v.shape[0]):
        gap_l = float(np.sum(gap[n, 2:i + 1]) + (k - 1) * vehicle_length)
        state = ControllerInput(k, max(v[n, i], 0.0), a[n, i], max(v[n, 1], 0.0), a[n, 1], max(gap_l, 0.0),
                                max(gap[n, 1], 0.0), v[n, 0] - v[n, 1], max(v[n, i - 1], 0.0), a[n, i - 1],
                                max(gap[n, i], 0.0))
        try:
            out.append(state.validate())
        except ConfigError:
            continue  # a state past contact or beyond the sensors' ranges is not a control step
    return out


def _round_list(x: np.ndarray) -> list[Any]:
    return [None if not math.isfinite(float(v)) else round(float(v), SERIES_DECIMALS) for v in x]


def _series(traj: Any) -> dict[str, Any]:
    return {
        "dt": float(traj.t[1] - traj.t[0]) if traj.t.size > 1 else None,
        "roles": list(traj.roles),
        "v": [_round_list(row) for row in traj.v],
        "a": [_round_list(row) for row in traj.a],
        "gap": [_round_list(row) for row in traj.gap],
        "u": [_round_list(row[2:]) for row in traj.u],
    }


def extra_metrics(traj: Any, t_start: float) -> dict[str, Any]:
    """MOEs that ``summarize`` does not give: time-mean ``P_s``, peak ``1/TTC``, string-stability gain."""
    from ..traffic.metrics import max_inverse_ttc, mean_perceived_safety, min_ttc, string_stability_gain

    rows = traj.t >= t_start - 1e-9
    dt = float(traj.t[1] - traj.t[0])
    mean_ps, inv_ttc, ttc = [], [], []
    for k in range(1, traj.n_followers + 1):
        i = traj.follower(k)
        g, vr, vf = traj.gap[rows, i], traj.v[rows, i], traj.v[rows, i - 1]
        mean_ps.append(mean_perceived_safety(g, vr, vf))
        inv_ttc.append(max_inverse_ttc(g, vr, vf))
        ttc.append(min_ttc(g, vr, vf))  # inf (JSON null) when the gap never closed
    out: dict[str, Any] = {"mean_ps": mean_ps, "max_inverse_ttc": inv_ttc, "min_ttc": ttc}
    if traj.n_followers >= 2:
        try:
            est = string_stability_gain(traj.a[rows, traj.follower(1)], traj.a[rows, traj.follower(2)], dt)
        except ConfigError as exc:
            out["string_stability"] = {"peak_gain": None, "peak_frequency": None, "coherence_at_peak": None,
                                       "note": str(exc)}
        else:
            j = int(np.argmax(est.gain))
            out["string_stability"] = {"peak_gain": est.peak_gain, "peak_frequency": est.peak_frequency,
                                       "coherence_at_peak": float(est.coherence[j])}
    follower_hits = [c for c in traj_collisions(traj) if c["rear"] >= 2]
    out["follower_collisions_whole_run"] = len(follower_hits)
    return out


def traj_collisions(traj: Any) -> list[dict[str, Any]]:
    """Contacts over the whole run (settle included), from the gaps: first sample of each contact."""
    out = []
    for i in range(1, len(traj.roles)):
        touching = traj.gap[:, i] <= 0.0
        starts = np.flatnonzero(touching & ~np.concatenate(([False], touching[:-1])))
        out += [{"t": float(traj.t[n]), "front": i - 1, "rear": i} for n in starts]
    return out


def scenario_tree(config: SdhlConfig, build_dir: Path, state: ControllerInput, t: float) -> dict[str, Any]:
    """One SDHL step on ``state`` through the public Controller API, and the tree it built."""
    from sdhl_runtime.solver import Controller

    ctrl = Controller(config.with_controller("sdhl"), build_dir=build_dir)
    res = ctrl.step(state.validate())
    tree = ctrl.tree()
    return {"t": t, "follower": state.follower_index, "input": asdict(state), "u0": res.u0, "U": list(res.U),
            "status": res.status, "depth": res.depth, "nodes": res.nodes, "dt": config.vehicle.dt, **tree}


class LeaderPredictions:
    """The leader model's online 1 s-ahead prediction, as follower 1's compiled tree represents it after each of
    its steps (:func:`hil_sim.metrics.tree_prediction`), scored against what the (recorded) leader did 1 s later.

    Called once per SIL step (``SilOptions.on_step``), after the nodes stepped and outside their timed call: when
    follower 1's node solved the SMPC this step, it keeps that step's ``StepResult.prediction`` (the mixture,
    computed in C) and depth. Follower 1's tree is the leader's: the driver model sees only the leader's state, so every
    follower's tree predicts the same leader.
    """

    def __init__(self, dt: float, horizon_s: float = PREDICTION_HORIZON_S) -> None:
        from sdhl_runtime.solver import PRED_HORIZON_S

        if abs(horizon_s - PRED_HORIZON_S) > 1e-12:
            raise ValueError(f"the compiled step predicts {PRED_HORIZON_S:g} s ahead, not {horizon_s:g} s")
        self.dt = dt
        self.steps = round(horizon_s / self.dt)
        self.horizon_s = horizon_s
        self.rows: list[tuple[int, float, float, float, float, int]] = []
        # with adaptation on: the leader model follower 1's tree was grown with, once per second
        self.params: list[tuple[int, tuple[float, ...]]] = []
        self._every = max(round(1.0 / dt), 1)

    def observe(self, n: int, sil: Any) -> None:
        node = sil.nodes[0]
        result, state = node.last_result, node.last_input
        if node.mode != Mode.SDHL or result is None or not result.ok or state is None:
            return  # no SMPC step applied this period (ACC, STOP, a failed or discarded solve)
        # the step's own INFO_PRED_* (the mixture of hil_sim.metrics.tree_prediction, computed in C; a test holds
        # the two equal), at the step's horizon
        self.rows.append((n, *result.prediction, result.depth))
        if n % self._every == 0 and getattr(node.controller, "estimator", None) is not None:
            self.params.append((n, node.controller.driver))

    def scores(self, traj: Any, t_start: float, controller: str) -> dict[str, Any]:
        """``{"nll_1s", "coverage50_1s", "coverage90_1s"}`` (each ``{"v_leader", "radar_gap"}``; None for the
        baseline, whose one-branch tree is a point, not a distribution), ``rmse_1s`` of the mean (both), and counts.
        Steps from ``t_start`` whose truth 1 s later is inside the run are scored."""
        from ..traffic.world import LEADER

        n0 = round(t_start / self.dt)
        last = traj.t.size - 1
        rows = np.array([r for r in self.rows if r[0] >= n0 and r[0] + self.steps <= last], dtype=float)
        out: dict[str, Any] = {"horizon_s": self.horizon_s, "scored_steps": int(rows.shape[0]),
                               "distribution": "point (one-branch tree): not scored" if controller == "baseline"
                               else "tree residual-mass mixture, moment-matched Gaussian, the HV moving as "
                               "forecast (driver.tau_hv), the gap's spread with the HV's motion around it "
                               "(driver.sigma_hv)"}
        names = ("v_leader", "radar_gap")
        if rows.shape[0] == 0:
            return {**out, **{k: None for k in ("nll_1s", "coverage50_1s", "coverage90_1s", "rmse_1s")}}
        idx = rows[:, 0].astype(int) + self.steps
        truth = {"v_leader": traj.v[idx, LEADER], "radar_gap": traj.gap[idx, LEADER]}
        sc = {"v_leader": gaussian_scores(rows[:, 1], rows[:, 2], truth["v_leader"]),
              "radar_gap": gaussian_scores(rows[:, 3], rows[:, 4], truth["radar_gap"])}
        out["rmse_1s"] = {k: sc[k]["rmse"] for k in names}
        out["reached_horizon"] = float(np.mean(rows[:, 5] >= self.steps))
        if self.params:
            from sdhl_runtime.solver import DRIVER_PARAMS

            keep = [(k, p) for k, p in self.params if k >= n0]
            out["adaptation_series"] = {"t": [round((k - n0) * self.dt, 6) for k, _ in keep],
                                        **{name: [p[i] for _, p in keep] for i, name in enumerate(DRIVER_PARAMS)}}
        if controller != "baseline":
            # the scores over time since the start of the record, in bins (sums: they add up over runs)
            since = (rows[:, 0] - n0) * self.dt
            out["over_time"] = {"bin_s": PREDICTION_BIN_S, **{k: binned_scores(since, *gaussian_terms(
                rows[:, 1 + 2 * i], rows[:, 2 + 2 * i], truth[k]), PREDICTION_BIN_S) for i, k in enumerate(names)}}
        if controller == "baseline":
            out.update({k: None for k in ("nll_1s", "nll_median_1s", "coverage50_1s", "coverage90_1s")})
        else:
            out["nll_1s"] = {k: sc[k]["nll"] for k in names}
            out["nll_median_1s"] = {k: sc[k]["nll_median"] for k in names}
            out["coverage50_1s"] = {k: sc[k]["coverage50"] for k in names}
            out["coverage90_1s"] = {k: sc[k]["coverage90"] for k in names}
            out["degenerate"] = {k: sc[k]["degenerate"] for k in names}
        return out


def _recorded_leader_hook(cell: Cell, settle: float) -> Callable[[Any], None]:
    """SilOptions.world_hook of a human cell: the leader replays the window's recorded follower."""

    def hook(world: Any) -> None:
        v, a, g = cell.human.leader_samples(settle, world.n_steps + 1)
        world.use_recorded_leader(v, a, g)

    return hook


def execute_run(spec: RunSpec, settings: Settings) -> dict[str, Any]:
    """Run one closed loop and return its JSON record (picklable in and out: local pool and Dask workers)."""
    from ..harness.sil import SilOptions, SilRun

    cell = spec.cell
    duration = settings.run_duration(cell)
    profile = cell.profile(duration, settings.settle)
    build_dir = Path(settings.build_dir)
    digest = check_solver(settings.config.with_controller(spec.controller), build_dir,
                          settings.solver_digest(spec.controller))
    captured: dict[str, Any] = {}
    hooks: list[Callable[[int, Any], None]] = []  # called after each SIL step: the world is at step n + 1
    if settings._records_tree(spec):
        n_tree = round(settings.tree_time / settings.config.vehicle.dt)

        def capture_tree_input(n: int, sil: Any) -> None:
            if n + 1 == n_tree:
                captured["input"] = follower_input(sil.world, 1)
                captured["t"] = sil.world.t

        hooks.append(capture_tree_input)
    human = cell.case == "human"
    predictions = LeaderPredictions(settings.config.vehicle.dt) if human else None
    if predictions is not None:
        hooks.append(predictions.observe)

    def on_step(n: int, sil: Any) -> None:
        for hook in hooks:
            hook(n, sil)

    sil_kwargs: dict[str, Any] = {"safety": settings.safety,
                                  "world_hook": _recorded_leader_hook(cell, settings.settle) if human else None}
    if human:  # the world places the followers from the leader: start it at the first recorded gap
        sil_kwargs["leader_gap"] = cell.human.initial_gap(settings.settle)
    if hasattr(cell, "sil_extras"):  # hil_sim.hard: the scenario's layer, leader, faults, cut-in car, plant lag
        sil_kwargs.update(cell.sil_extras(spec.seed, settings.settle, duration, settings.config))
    options = SilOptions(profile=profile, n_followers=settings.n_followers, controller=spec.controller,
                         seed=spec.seed, duration=duration, config=settings.config, build_dir=build_dir,
                         metrics_t_start=settings.settle, on_step=on_step if hooks else None, **sil_kwargs)
    sil = SilRun(options)
    result = sil.run()
    if result.partial:
        raise RunInterrupted(f"run {spec.id} stopped at step {result.metrics.get('steps')}")
    traj = sil.world.trajectories()
    metrics = dict(result.metrics)
    metrics.update(extra_metrics(traj, settings.settle))
    metrics["solver_failures"] = [int(ns.get("solver_failures") or 0) for ns in metrics.get("node_stats", [])]
    if predictions is not None:
        metrics["prediction"] = predictions.scores(traj, settings.settle, spec.controller)
    if hasattr(cell, "finish"):  # hil_sim.hard: the cut-in car's gap and TTC, standstill gaps
        cell.finish(metrics, sil, settings.settle)
    record: dict[str, Any] = {
        "schema": RECORD_SCHEMA,
        "id": spec.id,
        "fingerprint": settings.fingerprint(spec),
        "cell": cell.id,
        **cell.describe(),
        "controller": spec.controller,
        "seed": spec.seed,
        "duration": duration,
        "solver_sha256": digest,
        "metrics": metrics,
        "host": os.uname().nodename,
    }
    if spec.detail:
        record["series"] = _series(traj)
    if "input" in captured:
        record["tree"] = scenario_tree(settings.config, build_dir, captured["input"], captured["t"])
    return plain(record)


def plain(obj: Any) -> Any:
    """JSON-ready: numpy scalars to Python, NaN and inf to None."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [plain(v) for v in obj.tolist()]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# -- storage -----------------------------------------------------------------------------------------------------


# -- executors ---------------------------------------------------------------------------------------------------


class LocalPool(ProcessPool):
    """The shared spawn pool (:class:`hil_sim.jobs.ProcessPool`), running :func:`execute_run`."""

    kind = "local"

    def describe(self) -> str:
        return f"local process pool, {self.workers} workers"

    def submit(self, spec: RunSpec, settings: Settings) -> Future:  # type: ignore[override]
        return super().submit(execute_run, spec, settings)

    def stop(self, futures: Iterable[Any], announce: str | None = "sdhl evaluate") -> list[Any]:
        """Cancel what has not started; wait for the runs in flight (a second Ctrl-C abandons them)."""
        return super().stop(futures, announce)


class DaskPool:
    """Runs on an existing ``distributed`` cluster. Workers need this checkout importable and ``build_dir``
    holding the solvers at the same path (a shared file system, or ``sdhl generate`` on each host)."""

    kind = "dask"

    def __init__(self, address: str, connect_timeout: float = 5.0) -> None:
        check_scheduler_address(address)
        try:
            import logging

            from distributed import Client
        except ImportError:
            raise ConfigError("--scheduler", "needs the 'distributed' package: pip install 'dask[distributed]'") \
                from None
        quiet = [logging.getLogger(n) for n in ("distributed", "distributed.client", "distributed.comm")]
        levels = [lg.level for lg in quiet]
        for lg in quiet:
            lg.setLevel(logging.CRITICAL)  # the connection failure becomes our one line, not a log burst
        try:
            self.client = Client(address, timeout=f"{connect_timeout}s", set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise ConfigError("--scheduler", f"cannot reach {address} within {connect_timeout:g} s "
                                             f"({type(exc).__name__})") from None
        finally:
            for lg, lv in zip(quiet, levels):
                lg.setLevel(lv)
        self.address = address

    def describe(self) -> str:
        n = len(self.client.scheduler_info().get("workers", {}))
        return f"Dask cluster {self.address}, {n} workers"

    def submit(self, spec: RunSpec, settings: Settings) -> Any:
        return self.client.submit(execute_run, spec, settings, pure=False, key=f"sdhl-evaluate-{spec.id}-"
                                  f"{settings.fingerprint(spec)[:8]}-{os.getpid()}-{time.monotonic_ns()}")

    def as_completed(self, futures: Iterable[Any]) -> Iterable[Any]:
        from distributed import as_completed

        return as_completed(list(futures), loop=self.client.loop)  # this client, not a process-wide default

    def stop(self, futures: Iterable[Any]) -> list[Any]:
        futures = list(futures)
        done = [f for f in futures if f.done()]
        self.client.cancel([f for f in futures if not f.done()])
        return done

    def close(self) -> None:
        self.client.close()


def check_scheduler_address(address: str) -> None:
    """``tcp://HOST:PORT`` (or ``tls://``, ``inproc://``), else a one-line ConfigError."""
    scheme, sep, rest = address.partition("://")
    if not sep or scheme not in ("tcp", "tls", "inproc", "ucx", "ws", "wss") or not rest:
        raise ConfigError("--scheduler", f"expected tcp://HOST:PORT, got {address!r}")
    if scheme in ("tcp", "tls"):
        host, colon, port = rest.rpartition(":")
        if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError("--scheduler", f"expected tcp://HOST:PORT with a port in 1..65535, got {address!r}")


# -- the campaign ------------------------------------------------------------------------------------------------


@dataclass
class CampaignOutcome:
    records: dict[str, dict[str, Any]]  # run id -> record, every finished run of the plan
    executed: int = 0  # finished in this invocation
    reused: int = 0  # found finished in the store
    failed: list[tuple[str, str]] = field(default_factory=list)
    interrupted: bool = False
    wall_s: float = 0.0
    executor: str = ""

    @property
    def runs_per_s(self) -> float | None:
        return self.executed / self.wall_s if self.executed and self.wall_s > 0 else None


def run_campaign(
    specs: Sequence[RunSpec],
    settings: Settings,
    store: RunStore,
    pool: LocalPool | DaskPool,
    progress: bool = True,
) -> CampaignOutcome:
    """Run every spec that has no valid record in ``store``; save each record as it arrives."""
    outcome = CampaignOutcome(records={}, executor=pool.describe())
    todo: list[RunSpec] = []
    for spec in specs:
        record = store.load(spec, settings.fingerprint(spec))
        if record is None:
            todo.append(spec)
        else:
            outcome.records[spec.id] = record
    outcome.reused = len(outcome.records)
    bar = progress_bar(len(specs), "evaluate", enabled=progress, initial=outcome.reused, unit="run",
                       smoothing=0.05, dynamic_ncols=True, mininterval=1.0)
    t0 = time.perf_counter()
    futures: dict[Any, RunSpec] = {}

    def take(fut: Any) -> None:
        spec = futures.pop(fut)
        try:
            record = fut.result()
        except (SdhlError, Exception) as exc:  # noqa: BLE001 - reported per run below; the rest goes on
            outcome.failed.append((spec.id, f"{type(exc).__name__}: {exc}"))
        else:
            store.save(record)
            outcome.records[spec.id] = record
            outcome.executed += 1
        bar.update(1)
        if outcome.executed:
            bar.set_postfix(runs_s=f"{outcome.executed / (time.perf_counter() - t0):.2f}", failed=len(outcome.failed))

    try:
        for spec in todo:
            futures[pool.submit(spec, settings)] = spec
        for fut in pool.as_completed(list(futures)):
            take(fut)
    except KeyboardInterrupt:
        outcome.interrupted = True
        for fut in pool.stop(list(futures)):
            take(fut)
    finally:
        outcome.wall_s = time.perf_counter() - t0
        bar.close()
    return outcome


# -- aggregation -------------------------------------------------------------------------------------------------

# Scalar views of a run's metrics: (key, unit, description), the JSON form of the typed table
# :data:`hil_sim.campaigns.run_metrics.RUN_SCALARS`. ``.fK`` is follower K; ``.min``/``.max``/``.mean`` combine the
# followers; the others are scalars already.
SCALARS: tuple[tuple[str, str, str], ...] = tuple((str(s.key), s.unit, s.description) for s in RUN_SCALARS)
SCALAR_KEYS = tuple(k for k, _, _ in SCALARS)


def scalars(metrics: dict[str, Any]) -> dict[str, float | None]:
    """The :data:`SCALARS` of one run's metrics (None where a value is missing or not finite), by JSON key."""
    return RunMetrics.of(metrics).as_dict()


# The paper's headline figures (DESIGN.md, "What the paper reports") and our metric for each.
# ``paper_pct`` is the paper's change of that same metric (SDHL vs baseline); None where the paper's aggregate is
# not defined well enough to put on our scale, but ``better`` still says which direction is a gain.
HEADLINE: tuple[dict[str, Any], ...] = (
    {"key": str(ACCEL_RANGE.f(1)), "label": "Acceleration range, follower 1", "paper": "−58.82 %", "paper_pct": -58.82,
     "better": "lower"},
    {"key": str(ACCEL_RANGE.f(2)), "label": "Acceleration range, follower 2", "paper": "−49.68 %", "paper_pct": -49.68,
     "better": "lower"},
    {"key": str(FFT_MEAN_MAGNITUDE.mean), "label": "Oscillation magnitude (mean FFT magnitude)", "paper": "−53.30 %",
     "paper_pct": -53.30, "better": "lower"},
    {"key": str(FFT_MEAN_FREQUENCY.mean), "label": "Oscillation frequency (magnitude-weighted)", "paper": "−66.55 %",
     "paper_pct": -66.55, "better": "lower"},
    {"key": str(MIN_PS.min), "label": "Minimum P_s", "paper": "+22.12 %", "paper_pct": 22.12, "better": "higher"},
    {"key": str(MIN_GAP.min), "label": "Minimum following distance", "paper": "+5.49 %", "paper_pct": 5.49,
     "better": "higher"},
    {"key": str(MEAN_PS.mean), "label": "Perceived safety (our proxy: time-mean P_s)", "paper": "+19.17 %",
     "paper_pct": 19.17, "better": "higher"},
    {"key": str(MAX_INVERSE_TTC.max), "label": "Actual safety (our proxy: peak 1/TTC, a drop is a gain)",
     "paper": "+7.76 % safety", "paper_pct": None, "better": "lower"},
    {"key": str(OSCILLATION_TRANSFER), "label": "Oscillation transfer O_t (paper: < 1 in every case)",
     "paper": "< 1", "paper_pct": None, "better": "lower"},
    {"key": str(RMS_JERK.f(1)), "label": "RMS jerk, follower 1 (ours; not in the paper)", "paper": "–",
     "paper_pct": None, "better": "lower"},
    {"key": str(STRING_STABILITY_GAIN), "label": "Peak spectral gain F2/F1 (ours; not in the paper)", "paper": "–",
     "paper_pct": None, "better": "lower"},
)


# The human grid's figures (issue 11): the recorded humans are not the paper's grid, so there is no paper figure.
HUMAN_HEADLINE: tuple[dict[str, Any], ...] = tuple(
    {"key": key, "label": label, "paper": "–", "paper_pct": None, "better": better}
    for key, label, better in (
        (str(MIN_GAP.f(1)), "Minimum gap, follower 1", "higher"),
        (str(MIN_GAP.f(2)), "Minimum gap, follower 2", "higher"),
        (str(MIN_TTC.f(1)), "Minimum TTC, follower 1", "higher"),
        (str(MIN_TTC.f(2)), "Minimum TTC, follower 2", "higher"),
        (str(ACCEL_RANGE.f(1)), "Acceleration range, follower 1", "lower"),
        (str(ACCEL_RANGE.f(2)), "Acceleration range, follower 2", "lower"),
        (str(RMS_JERK.f(1)), "RMS jerk, follower 1", "lower"),
        (str(RMS_JERK.f(2)), "RMS jerk, follower 2", "lower"),
        (str(OSCILLATION_TRANSFER), "Oscillation transfer O_t", "lower"),
    ))


def _cell_runs(records: dict[str, dict[str, Any]], specs: Sequence[RunSpec]) -> dict[str, dict[str, list[Any]]]:
    """cell id -> controller -> [(seed, scalars)] in plan order (only finished runs)."""
    out: dict[str, dict[str, list[Any]]] = {}
    for spec in specs:
        rec = records.get(spec.id)
        if rec is None:
            continue
        out.setdefault(spec.cell.id, {}).setdefault(spec.controller, []).append((spec.seed, scalars(rec["metrics"])))
    return out


def _paired(by_ctrl: dict[str, list[Any]], key: str) -> tuple[list[float | None], list[float | None]]:
    s = {seed: sc[key] for seed, sc in by_ctrl.get("sdhl", [])}
    b = {seed: sc[key] for seed, sc in by_ctrl.get("baseline", [])}
    seeds = [seed for seed in s if seed in b]
    return [s[x] for x in seeds], [b[x] for x in seeds]


def aggregate(specs: Sequence[RunSpec], records: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Per cell: each controller's mean and 95 % CI of every scalar, then the paired SDHL-vs-baseline entry."""
    cells = list(dict.fromkeys(s.cell for s in specs))
    grouped = _cell_runs(records, specs)
    out: list[dict[str, Any]] = []
    for cell in cells:
        by_ctrl = grouped.get(cell.id, {})
        for ctrl in CONTROLLERS:
            runs = by_ctrl.get(ctrl, [])
            if not runs:
                continue
            out.append({"cell": cell.id, **cell.describe(), "controller": ctrl, "n": len(runs),
                        "metrics": {k: mean_ci([sc[k] for _, sc in runs]) for k in SCALAR_KEYS}})
        if by_ctrl.get("sdhl") and by_ctrl.get("baseline"):
            out.append({"cell": cell.id, **cell.describe(), "controller": "sdhl-baseline",
                        "paired": {k: paired_difference(*_paired(by_ctrl, k)) for k in SCALAR_KEYS}})
    return out


def _groups(cells: Sequence[Cell]) -> dict[str, list[Cell]]:
    groups: dict[str, list[Cell]] = {"all": list(cells)}
    for case, name in ((1, "case1"), (2, "case2")):
        sub = [c for c in cells if c.case == case]
        if sub and len(sub) < len(cells):
            groups[name] = sub
    return groups


def _human_groups(cells: Sequence[Cell]) -> dict[str, list[Cell]]:
    groups: dict[str, list[Cell]] = {"all": list(cells)}
    sources = list(dict.fromkeys(c.source for c in cells))
    if len(sources) > 1:
        for src in sources:
            groups[src] = [c for c in cells if c.source == src]
    return groups


def human_headline(specs: Sequence[RunSpec], records: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The human grid's figures, paired over windows: each window (one deterministic run per controller) is one
    pair; the relative change of the means over windows, with a paired bootstrap over windows
    (:func:`hil_sim.eval_stats.paired_difference`), for all windows and per data set."""
    cells = list(dict.fromkeys(s.cell for s in specs))
    grouped = _cell_runs(records, specs)
    out = []
    for item in HUMAN_HEADLINE:
        entry = dict(item)
        for name, sub in _human_groups(cells).items():
            s_vals, b_vals = [], []
            for c in sub:
                s1, b1 = _paired(grouped.get(c.id, {}), item["key"])
                s_vals += s1
                b_vals += b1
            pd = paired_difference(s_vals, b_vals)
            entry[name] = {"n_cells": pd["n_pairs"], "mean_pct": pd["rel_change_pct"], "ci95_pct": pd["rel_ci95_pct"],
                           "mean_diff": pd["mean_diff"], "ci95_diff": pd["ci95"],
                           "sdhl_mean": float(np.mean([v for v, w in zip(s_vals, b_vals)
                                                       if v is not None and w is not None]))
                           if pd["n_pairs"] else None,
                           "baseline_mean": float(np.mean([w for v, w in zip(s_vals, b_vals)
                                                           if v is not None and w is not None]))
                           if pd["n_pairs"] else None}
        entry["verdict"] = verdict(entry)
        out.append(entry)
    return out


def headline(specs: Sequence[RunSpec], records: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Each paper headline figure against ours: the mean over cells of the per-cell relative change (the human
    grid: :func:`human_headline`)."""
    cells = list(dict.fromkeys(s.cell for s in specs))
    if cells and all(c.case == "human" for c in cells):
        return human_headline(specs, records)
    grouped = _cell_runs(records, specs)
    out = []
    for item in HEADLINE:
        entry = dict(item)
        for name, sub in _groups(cells).items():
            pooled = pooled_relative_change([_paired(grouped.get(c.id, {}), item["key"]) for c in sub])
            entry[name] = pooled
        entry["verdict"] = verdict(entry)
        out.append(entry)
    return out


def verdict(entry: dict[str, Any]) -> dict[str, Any]:
    """Direction: does SDHL improve the metric with 95 % confidence (or is the change negligible, the whole interval
    inside +-NEGLIGIBLE_PCT)? Magnitude: is the paper's figure inside our interval?"""
    pooled = entry["all"]
    ci = pooled.get("ci95_pct")
    sign = -1.0 if entry["better"] == "lower" else 1.0
    if ci is None:
        direction = "unknown"
    elif max(abs(ci[0]), abs(ci[1])) < NEGLIGIBLE_PCT:
        direction = "negligible"
    elif sign * ci[0] > 0 and sign * ci[1] > 0:
        direction = "sdhl better"
    elif sign * ci[0] < 0 and sign * ci[1] < 0:
        direction = "sdhl worse"
    else:
        direction = "no significant difference"
    paper = entry.get("paper_pct")
    magnitude = None
    if paper is not None and ci is not None:
        magnitude = "within our CI" if ci[0] <= paper <= ci[1] else (
            "paper larger" if abs(paper) > max(abs(ci[0]), abs(ci[1])) else "paper smaller")
    return {"direction": direction, "magnitude": magnitude}


def _layer_counts(m: dict[str, Any]) -> tuple[int, int]:
    """A run's follower-steps whose command the safety layer changed, and all its follower-steps."""
    return int(sum(m.get("safety_interventions") or [])), int(m.get("steps") or 0) * int(m.get("n_followers") or 0)


def checks(specs: Sequence[RunSpec], records: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The paper's qualitative claims and our safety checks, per controller, over every run."""
    out: dict[str, Any] = {}
    for ctrl in CONTROLLERS:
        runs = [(s, records[s.id]) for s in specs if s.controller == ctrl and s.id in records]
        if not runs:
            continue
        sc = [(s, scalars(r["metrics"])) for s, r in runs]
        collisions = [{"cell": s.cell.id, "seed": s.seed, "t": c["t"], "front": c["front"], "rear": c["rear"]}
                      for s, r in runs for c in r["metrics"].get("collisions_detail", []) if c["rear"] >= 2]
        min_ps = [(v[str(MIN_PS.min)], s) for s, v in sc if v[str(MIN_PS.min)] is not None]
        ot = [(v["oscillation_transfer"], s) for s, v in sc if v["oscillation_transfer"] is not None]
        gaps = [(v[str(MIN_GAP.min)], s) for s, v in sc if v[str(MIN_GAP.min)] is not None]
        ss = [v["string_stability_gain"] for _, v in sc if v["string_stability_gain"] is not None]
        worst_ps = min(min_ps, key=lambda x: x[0]) if min_ps else None
        worst_gap = min(gaps, key=lambda x: x[0]) if gaps else None
        worst_ot = max(ot, key=lambda x: x[0]) if ot else None
        modes = sum(len(r["metrics"].get("mode_changes", [])) for _, r in runs)
        layer = [(s.cell.source, *_layer_counts(r["metrics"])) for s, r in runs]  # (data set, changed, all steps)
        out[ctrl] = {
            "runs": len(runs),
            "runs_with_collision": len({(c["cell"], c["seed"]) for c in collisions}),
            "collisions": collisions[:50],
            "min_ps_min": worst_ps[0] if worst_ps else None,
            "min_ps_min_at": {"cell": worst_ps[1].cell.id, "seed": worst_ps[1].seed} if worst_ps else None,
            "runs_min_ps_below_0.5": sum(1 for v, _ in min_ps if v <= 0.5),
            "min_gap_min": worst_gap[0] if worst_gap else None,
            "min_gap_min_at": {"cell": worst_gap[1].cell.id, "seed": worst_gap[1].seed} if worst_gap else None,
            "runs_ot_below_1": sum(1 for v, _ in ot if v < 1.0),
            "runs_with_ot": len(ot),
            "ot_max": worst_ot[0] if worst_ot else None,
            "ot_max_at": {"cell": worst_ot[1].cell.id, "seed": worst_ot[1].seed} if worst_ot else None,
            "runs_string_gain_above_1": sum(1 for v in ss if v > 1.0),
            "runs_with_string_gain": len(ss),
            "mode_changes": modes,
            "tree_depth_min": min((int(r["metrics"]["tree_depth"]["min"]) for _, r in runs
                                   if (r["metrics"].get("tree_depth") or {}).get("min") is not None), default=None),
            "deadline_misses": sum(int(r["metrics"].get("deadline_misses") or 0) for _, r in runs),
            "missed_commands": sum(int(r["metrics"].get("missed_commands") or 0) for _, r in runs),
            "solver_failures": sum(sum(r["metrics"].get("solver_failures") or []) for _, r in runs),
            "runs_with_solver_failures": sum(1 for _, r in runs if sum(r["metrics"].get("solver_failures") or [])),
            "runs_min_ttc_below_4s": sum(1 for _, r in runs
                                         if any(t is not None and t < 4.0 for t in r["metrics"].get("min_ttc") or [])),
            # the safety layer's changed commands (follower-steps) against every follower-step, and those below a_min
            "safety_interventions": sum(n for _, n, _ in layer),
            "runs_with_safety_interventions": sum(1 for _, n, _ in layer if n),
            "safety_emergency_steps": sum(sum(r["metrics"].get("safety_emergency_steps") or []) for _, r in runs),
            "follower_steps": sum(total for _, _, total in layer),
            # contacts of the leader with the background HV: a replayed record that itself touches
            "leader_contacts": sum(1 for _, r in runs for c in r["metrics"].get("collisions_detail", [])
                                   if c["rear"] == 1),
        }
        by_source: dict[str, dict[str, int]] = {}  # replayed records: the layer's share per data set (CSV stem)
        for source, n, total in layer:
            if source:
                entry = by_source.setdefault(source, {"safety_interventions": 0, "follower_steps": 0})
                entry["safety_interventions"] += n
                entry["follower_steps"] += total
        if by_source:
            out[ctrl]["safety_by_source"] = dict(sorted(by_source.items()))
        preds = [r["metrics"]["prediction"] for _, r in runs if r["metrics"].get("prediction")]
        if preds:
            out[ctrl]["prediction"] = prediction_summary(preds)
    return out


def prediction_summary(preds: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Step-weighted means over runs of each prediction score (``{"v_leader", "radar_gap"}``), and the share of
    steps whose tree reached the horizon."""
    out: dict[str, Any] = {"runs": len(preds), "scored_steps": sum(int(p.get("scored_steps") or 0) for p in preds)}
    for score in ("rmse_1s", "nll_1s", "nll_median_1s", "coverage50_1s", "coverage90_1s"):
        entry: dict[str, float | None] = {}
        for var in ("v_leader", "radar_gap"):
            vals = [(float(p[score][var]), int(p["scored_steps"])) for p in preds
                    if isinstance(p.get(score), dict) and _num(p[score].get(var)) is not None]
            w = sum(n for _, n in vals)
            if score == "rmse_1s":  # pool the squared errors, not the RMSEs
                entry[var] = math.sqrt(sum(v * v * n for v, n in vals) / w) if w else None
            else:
                entry[var] = sum(v * n for v, n in vals) / w if w else None
        out[score] = entry if any(v is not None for v in entry.values()) else None
    reached = [(float(p["reached_horizon"]), int(p["scored_steps"])) for p in preds
               if _num(p.get("reached_horizon")) is not None]
    w = sum(n for _, n in reached)
    out["reached_horizon"] = sum(v * n for v, n in reached) / w if w else None
    degenerate = [p.get("degenerate") for p in preds if isinstance(p.get("degenerate"), dict)]
    out["degenerate"] = {var: sum(int(d.get(var) or 0) for d in degenerate) for var in ("v_leader", "radar_gap")} \
        if degenerate else None
    return out


def runs_table(specs: Sequence[RunSpec], records: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The ``runs`` list of metrics.json (no time series)."""
    out = []
    for spec in specs:
        rec = records.get(spec.id)
        if rec is None:
            continue
        out.append({"id": spec.id, "cell": spec.cell.id, **spec.cell.describe(), "controller": spec.controller,
                    "seed": spec.seed, "metrics": rec["metrics"]})
    return out


def details(specs: Sequence[RunSpec], records: dict[str, dict[str, Any]]) -> dict[tuple[str, str], dict[str, Any]]:
    """(cell id, controller) -> the record that kept its time series."""
    return {(s.cell.id, s.controller): records[s.id] for s in specs if s.detail and s.id in records}


# -- computation time against tree size --------------------------------------------------------------------------

DEFAULT_TREE_SIZES = (10, 20, 50, 100, 150, 200)


def load_profile(path: Path) -> dict[str, Any]:
    """``sdhl profile --json`` output: ``{"results": [{"nodes", "median_us", ...}, ...], ...}``."""
    try:
        data = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError("--profile", f"cannot read {path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise ConfigError("--profile", f"{path} is not JSON: {exc}") from None
    results = data.get("results") if isinstance(data, dict) else None
    if not isinstance(results, list) or not results:
        raise ConfigError("--profile", f"{path} has no 'results' list (expected `sdhl profile --json` output)")
    for i, r in enumerate(results):
        if not isinstance(r, dict) or _num(r.get("nodes")) is None or _num(r.get("median_us")) is None:
            raise ConfigError("--profile", f"{path}: results[{i}] needs numeric 'nodes' and 'median_us'")
    return {"source": f"sdhl profile ({path})", "results": sorted(results, key=lambda r: r["nodes"])}


def measure_compute_time(
    config: SdhlConfig,
    build_dir: Path,
    sizes: Sequence[int],
    states: Sequence[ControllerInput],
    repeat: int = 3,
    allow_generate: bool = True,
) -> dict[str, Any]:
    """Per-step latency of the compiled SDHL step for each tree size, over recorded closed-loop states.

    Latencies are the solver's own (measured inside C) and the Python call around it; ``breakdown_us`` splits the
    median into tree, condensing and QP. Missing or stale solvers are generated (:func:`ensure_solver`).
    """
    from sdhl_runtime.solver import Controller

    if not states:
        raise ConfigError("states", "no recorded states to time the step on")
    results = []
    for n in sizes:
        cfg = config.with_controller("sdhl").with_nodes(int(n))
        ensure_solver(cfg, build_dir, allow_generate)
        ctrl = Controller(cfg, build_dir=build_dir)
        for s in states[:20]:
            ctrl.step(s)  # warm the caches
        total, tree, cond, solve, call, iters, depth = [], [], [], [], [], [], []
        for _ in range(repeat):
            for s in states:
                t0 = time.perf_counter_ns()
                r = ctrl.step(s)
                call.append((time.perf_counter_ns() - t0) / 1e3)
                total.append(r.time_us)
                tree.append(r.tree_us)
                cond.append(r.condense_us)
                solve.append(r.solve_us)
                iters.append(r.iterations)
                depth.append(r.depth)
        arr = np.array(total)
        results.append({
            "nodes": int(n), "median_us": float(np.median(arr)), "p90_us": float(np.percentile(arr, 90)),
            "p99_us": float(np.percentile(arr, 99)), "max_us": float(arr.max()),
            "breakdown_us": {"tree": float(np.median(tree)), "condense": float(np.median(cond)),
                             "solve": float(np.median(solve)), "call": float(np.median(call))},
            "qp_iterations_median": float(np.median(iters)), "depth_median": float(np.median(depth)),
            "depth_min": int(min(depth)), "depth_max": int(max(depth)), "samples": int(arr.size),
        })
    return {"source": f"measured here over {len(states)} closed-loop states x {repeat}", "results": results}


# -- the metrics.json document -----------------------------------------------------------------------------------


def document(
    specs: Sequence[RunSpec],
    outcome: CampaignOutcome,
    campaign: dict[str, Any],
    compute_time: dict[str, Any] | None,
) -> dict[str, Any]:
    """``{"campaign", "runs", "aggregate", "headline", "checks", "compute_time"}`` (DESIGN.md contract: runs and
    aggregate)."""
    records = outcome.records
    return plain({
        "campaign": {**campaign, "runs_planned": len(specs), "runs_finished": len(records),
                     "runs_executed_now": outcome.executed, "runs_reused": outcome.reused,
                     "runs_failed": [{"id": i, "error": e} for i, e in outcome.failed],
                     "wall_s": outcome.wall_s, "runs_per_s": outcome.runs_per_s,
                     "executor": outcome.executor, "interrupted": outcome.interrupted},
        "runs": runs_table(specs, records),
        "aggregate": aggregate(specs, records),
        "headline": headline(specs, records),
        "checks": checks(specs, records),
        "compute_time": compute_time,
    })
