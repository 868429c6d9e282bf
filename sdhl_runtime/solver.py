"""Load a compiled solver (ctypes, no casadi) and run the control step: one C call per step.

``Controller(config).step(state) -> StepResult``. The library is refused when its manifest's spec hash does not
match the configuration (or the hash compiled into the library does not match its manifest). If the solver
fails or returns a non-finite value, the step returns the own-radar ACC command (inside the bounds) and says so
in ``status`` (``"fallback:<reason>"``).
"""

from __future__ import annotations

import ctypes
import json
import math
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

from .config import DRIVER_SCHEMA, SdhlConfig, driver_from_mapping, spec_hash
from .adapt import AdaptOptions, OnlineEstimator
from .errors import ConfigError, SolverError
from .fallback import AccLaw
from .state import ControllerInput

DEFAULT_BUILD_DIR = Path("build") / "solvers"

# The call interface: codegen/abi.py emits these into the generated <prefix>_abi.h the C includes.
# IN_A_HV: the background HV's measured acceleration (driver.tau_hv; the step ignores it when that is 0)
IN_FOLLOWER, IN_V, IN_A, IN_VL, IN_AL, IN_GAP_L, IN_RADAR_GAP, IN_RANGE_RATE, IN_A_HV, IN_VP, IN_AP, IN_GAP_P, \
    IN_NPLAN, IN_V0, IN_BETA, IN_SC, IN_ALPHA, IN_SIGMA0, IN_LAMBDA, IN_TAU_R, IN_PLAN = range(21)
# the leader model's parameters in the input vector, in[IN_V0 + k] for DRIVER_PARAMS[k] (DriverModel's names)
DRIVER_PARAMS = tuple(name for name, _ in DRIVER_SCHEMA)
DRV_V0, DRV_BETA, DRV_SC, DRV_ALPHA, DRV_SIGMA0, DRV_LAMBDA, DRV_TAU_R, DRV_LEN = range(8)
(INFO_U0, INFO_OBJECTIVE, INFO_STATUS, INFO_ITERS, INFO_NODES, INFO_DEPTH, INFO_T_TREE, INFO_T_CONDENSE,
 INFO_T_SOLVE, INFO_T_TOTAL, INFO_X0) = range(11)
INFO_KKT, INFO_SOLVER, INFO_PRIMARY_STATUS = INFO_X0 + 5, INFO_X0 + 6, INFO_X0 + 7
# the tree's prediction of the leader PRED_HORIZON_S ahead: mean and standard deviation of its speed and radar gap
# (the residual-mass mixture of hil_sim.metrics.tree_prediction, moment-matched)
INFO_PRED_V, INFO_PRED_SD_V, INFO_PRED_GAP, INFO_PRED_SD_GAP = INFO_X0 + 8, INFO_X0 + 9, INFO_X0 + 10, INFO_X0 + 11
INFO_LEN = INFO_X0 + 12
PRED_HORIZON_S = 1.0
SOLVER_NAMES = {0: "ipm", 1: "daqp"}
STATUS_NAMES = {0: "ok", 1: "max_iter", 2: "numerical", 3: "bad_input"}
_ST_BAD_INPUT = next(code for code, name in STATUS_NAMES.items() if name == "bad_input")
TREE_FIELDS = ("parent", "depth", "prob", "a_leader", "a_pred", "v_leader", "radar_gap", "p_branch")

_DP = ctypes.POINTER(ctypes.c_double)


class StepResult(NamedTuple):
    """One control step. ``u0`` is always inside ``[a_min, a_max]``; ``status`` is ``"ok"`` or says why not.

    Immutable. A named tuple, not a frozen dataclass: it is built on every step, and a frozen dataclass's
    ``__init__`` took 2.2 µs of the step's Python side against 0.4 µs (docs/performance.md). ``_replace`` makes a
    changed copy."""

    u0: float
    U: tuple[float, ...]
    objective: float
    status: str
    iterations: int
    nodes: int
    depth: int
    time_us: float  # compiled step, measured inside C
    tree_us: float
    condense_us: float
    solve_us: float
    x0: tuple[float, ...]
    # the largest scaled KKT residual of the returned QP solution (stationarity, primal, complementarity)
    kkt_residual: float = math.nan
    solver: str = "ipm"  # the QP solver whose solution was returned: "ipm", or "daqp" (the backup)
    # the tree's leader PRED_HORIZON_S ahead: (mean speed, its sd, mean radar gap, its sd)
    prediction: tuple[float, float, float, float] = (math.nan,) * 4

    @property
    def ok(self) -> bool:
        return self.status == "ok"


# The measured head of the input vector, IN_FOLLOWER .. IN_NPLAN (contiguous), written with one pack_into: 13
# ctypes item stores cost about as much again (docs/performance.md, "Call overhead").
_IN_HEAD = struct.Struct(f"={IN_NPLAN + 1}d")
assert (IN_FOLLOWER, IN_V, IN_A, IN_VL, IN_AL, IN_GAP_L, IN_RADAR_GAP, IN_RANGE_RATE, IN_A_HV, IN_VP, IN_AP, IN_GAP_P,
        IN_NPLAN) == tuple(range(IN_NPLAN + 1))
_INFO = struct.Struct(f"={INFO_LEN}d")


def write_input(buf: Any, s: ControllerInput, horizon: int) -> None:
    """Fill the measured part of the compiled step's input vector (``IN_*`` layout, ``IN_PLAN + horizon``
    doubles) from ``s``; plan entries beyond the predecessor's plan keep their old values (the step reads only
    ``n_plan`` of them). The leader model's block (``write_driver``) is left as it is."""
    plan = s.pred_plan
    n_plan = min(len(plan), horizon)
    _IN_HEAD.pack_into(buf, 0, s.follower_index, s.v, s.a, s.v_leader, s.a_leader, s.gap_to_leader,
                       s.leader_radar_gap, s.leader_range_rate, s.hv_accel, s.v_pred, s.a_pred, s.gap_pred, n_plan)
    if n_plan:
        buf[IN_PLAN:IN_PLAN + n_plan] = plan[:n_plan]


def driver_vector(driver: Any) -> tuple[float, ...]:
    """The leader model's parameters as the step's input block (``DRIVER_PARAMS`` order) from a DriverModel."""
    return tuple(float(getattr(driver, name)) for name in DRIVER_PARAMS)


def write_driver(buf: Any, values: tuple[float, ...]) -> None:
    """Write the leader model's parameters (``DRIVER_PARAMS`` order) into the step's input vector."""
    buf[IN_V0:IN_V0 + DRV_LEN] = values


def library_path(config: SdhlConfig, build_dir: Path = DEFAULT_BUILD_DIR) -> Path:
    return Path(build_dir) / config.solver_name / f"lib{config.solver_name}.so"


def _regen_hint(config: SdhlConfig, build_dir: Path) -> str:
    cmd = f"sdhl generate --controller {config.controller} --nodes {config.tree.n_max}"
    if Path(build_dir) != DEFAULT_BUILD_DIR:
        cmd += f" --build-dir {build_dir}"
    return f"run `{cmd}` to build it"


class Controller:
    """The compiled SDHL (or baseline) step for one configuration; one instance per follower."""

    def __init__(self, config: SdhlConfig | None = None, build_dir: Path | str = DEFAULT_BUILD_DIR,
                 fallback: AccLaw | None = None, adapt_options: AdaptOptions | None = None) -> None:
        self.config = config or SdhlConfig()
        self.build_dir = Path(build_dir)
        self.fallback = fallback or AccLaw()
        lib_path = library_path(self.config, self.build_dir)
        manifest_path = lib_path.with_name("manifest.json")
        if not lib_path.exists() or not manifest_path.exists():
            raise SolverError(f"solver library not found at {lib_path}; {_regen_hint(self.config, self.build_dir)}")
        try:
            manifest = json.loads(manifest_path.read_text())
        except (OSError, ValueError) as exc:
            raise SolverError(f"cannot read {manifest_path} ({exc}); {_regen_hint(self.config, self.build_dir)}") \
                from None
        wanted = spec_hash(self.config)
        if manifest.get("spec_hash") != wanted:
            raise SolverError(
                f"solver {lib_path.parent} was built for spec {manifest.get('spec_hash')} but the configuration is "
                f"spec {wanted}; {_regen_hint(self.config, self.build_dir)}")
        self.manifest: dict[str, Any] = manifest
        try:
            lib = ctypes.CDLL(str(lib_path.resolve()))
        except OSError as exc:
            raise SolverError(f"cannot load {lib_path}: {exc}; {_regen_hint(self.config, self.build_dir)}") from None
        prefix = self.config.solver_name
        try:
            fn = {name: getattr(lib, f"{prefix}_{name}") for name in
                  ("step", "tree", "condensed", "workspace_size", "spec_hash", "horizon", "n_max", "info_len",
                   "discretise", "set_ipm_iter_cap", "solve_backup", "hinge_rows", "gap_rows", "default_driver")}
        except AttributeError as exc:
            raise SolverError(f"{lib_path} lacks symbol {exc}; {_regen_hint(self.config, self.build_dir)}") from None
        fn["spec_hash"].restype = ctypes.c_char_p
        compiled_hash = fn["spec_hash"]().decode()
        if compiled_hash != wanted:
            raise SolverError(f"{lib_path} contains spec {compiled_hash}, its manifest and configuration say {wanted}; "
                              f"{_regen_hint(self.config, self.build_dir)}")
        self._lib = lib
        self.horizon = int(fn["horizon"]())
        self.n_max = int(fn["n_max"]())
        self._ws = ctypes.create_string_buffer(int(fn["workspace_size"]()))
        self._in = (ctypes.c_double * (IN_PLAN + self.horizon))()
        # the leader model the library was generated for; the configuration's, by the spec hash
        fn["default_driver"].argtypes = (ctypes.c_void_p,)
        fn["default_driver"](ctypes.addressof(self._in))
        self.default_driver: tuple[float, ...] = tuple(self._in[IN_V0:IN_V0 + DRV_LEN])
        if self.default_driver != driver_vector(self.config.driver):
            raise SolverError(f"{lib_path} was generated for the leader model {self.default_driver}, the "
                              f"configuration says {driver_vector(self.config.driver)}; "
                              f"{_regen_hint(self.config, self.build_dir)}")
        self._U = (ctypes.c_double * self.horizon)()
        self._u_struct = struct.Struct(f"={self.horizon}d")
        if int(fn["info_len"]()) != INFO_LEN:
            raise SolverError(f"{lib_path} has an info vector of {int(fn['info_len']())} entries, this runtime "
                              f"reads {INFO_LEN}; {_regen_hint(self.config, self.build_dir)}")
        self._info = (ctypes.c_double * INFO_LEN)()
        self._step = fn["step"]
        self._step.argtypes = (ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p)
        self._step.restype = ctypes.c_int
        self._tree_fn = fn["tree"]
        self._tree_fn.argtypes = (ctypes.c_void_p, ctypes.c_void_p)
        self._condensed_fn = fn["condensed"]
        self._condensed_fn.argtypes = (ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p)
        self._set_cap_fn = fn["set_ipm_iter_cap"]
        self._set_cap_fn.argtypes = (ctypes.c_void_p, ctypes.c_int)
        self._backup_fn = fn["solve_backup"]
        self._backup_fn.argtypes = (ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p)
        self._hinge_rows_fn = fn["hinge_rows"]
        self._hinge_rows_fn.argtypes = (ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p)
        self._gap_rows_fn = fn["gap_rows"]
        self._gap_rows_fn.argtypes = (ctypes.c_void_p,)
        self._discretise_fn = fn["discretise"]
        self._discretise_fn.argtypes = (ctypes.c_double, ctypes.c_double, ctypes.c_void_p, ctypes.c_void_p)
        self._args = (ctypes.addressof(self._in), ctypes.addressof(self._U), ctypes.addressof(self._info),
                      ctypes.addressof(self._ws))
        # the widest command bounds (the limits profile's envelope): every command the step returns is inside
        self.a_min, self.a_max = self.config.vehicle.command_envelope
        # the online estimator of the leader model (config.adapt; the baseline has no leader model to adapt)
        self.estimator: OnlineEstimator | None = None
        if self.config.adapt and self.config.controller == "sdhl":
            self.estimator = OnlineEstimator(lib, prefix, self._in, self._info,
                                             adapt_options or self.config.adapt_options)
        self._info_valid = False  # the info buffer holds a step on the sample before this one

    # -- the hot path ---------------------------------------------------------------------------------------

    def step(self, s: ControllerInput) -> StepResult:
        """One control step. ``s`` must already be validated (``state.from_mapping`` or ``validate()``)."""
        write_input(self._in, s, self.horizon)
        if self.estimator is not None:  # the leader sample just written in, the parameters written back
            self.estimator.update(self._info_valid)
        code = self._step(*self._args)
        self._info_valid = code != _ST_BAD_INPUT  # (a refused input leaves the info's prediction as it was)
        info = _INFO.unpack_from(self._info)
        u = self._u_struct.unpack_from(self._U)
        if code != 0 or not math.isfinite(u[0]):
            reason = "non_finite" if code == 0 else STATUS_NAMES.get(code, f"code_{code}")
            return self._fallback_result(s, reason, info)
        # info and u are tuples (unpack_from): their slices are the result's tuples as they are
        return StepResult(u[0], u, info[INFO_OBJECTIVE], "ok", int(info[INFO_ITERS]), int(info[INFO_NODES]),
                          int(info[INFO_DEPTH]), info[INFO_T_TOTAL], info[INFO_T_TREE], info[INFO_T_CONDENSE],
                          info[INFO_T_SOLVE], info[INFO_X0:INFO_X0 + 5], info[INFO_KKT],
                          SOLVER_NAMES[int(info[INFO_SOLVER])], info[INFO_PRED_V:INFO_PRED_SD_GAP + 1])

    def _fallback_result(self, s: ControllerInput, reason: str, info: Any) -> StepResult:
        # The ACC law of fallback.py without a history: as on entering ACC (the reference is the current gap, so
        # steady platoon following asks for no braking), the predecessor's reported acceleration fed forward. Not
        # rate limited: this object does not know the command the car applied. The node applies the same law
        # with its history (last command, reference gap) and the jerk limit, through fallback.FallbackShaper.
        u0 = self.fallback.command(s.v, s.gap_pred, s.v_pred - s.v, self.a_min, self.a_max, lead_accel=s.a_pred)
        return StepResult(u0, (u0,) * self.horizon, math.nan, f"fallback:{reason}", int(info[INFO_ITERS]),
                          int(info[INFO_NODES]), int(info[INFO_DEPTH]), info[INFO_T_TOTAL], info[INFO_T_TREE],
                          info[INFO_T_CONDENSE], info[INFO_T_SOLVE], info[INFO_X0:INFO_X0 + 5])

    # -- the leader model at run time -------------------------------------------------------------------------

    @property
    def driver(self) -> tuple[float, ...]:
        """The leader model's parameters the next step uses (``DRIVER_PARAMS`` order)."""
        return tuple(self._in[IN_V0:IN_V0 + DRV_LEN])

    def interrupt(self) -> None:
        """Say that the next step does not follow the last one (no step ran for a period): the estimator, if any,
        pairs no samples across the gap."""
        self._info_valid = False
        if self.estimator is not None:
            self.estimator.interrupt()

    def reset_adaptation(self) -> None:
        """A new leader: the estimator, if any, goes back to the generated leader model."""
        if self.estimator is not None:
            self.estimator.reset()
            write_driver(self._in, self.default_driver)

    def set_driver(self, values: Any = None) -> None:
        """Use these leader-model parameters from the next step on, without a rebuild: a mapping of
        ``DRIVER_PARAMS`` names (missing ones keep the generated value) or a sequence in that order; ``None``
        restores the generated ones. The model kind and the branching are the library's. ``ConfigError`` (one
        line naming the field) for a value the step would refuse."""
        if values is None:
            write_driver(self._in, self.default_driver)
            return
        if not isinstance(values, Mapping):
            values = tuple(values)
            if len(values) != DRV_LEN:
                raise ConfigError("driver", f"needs {DRV_LEN} values ({', '.join(DRIVER_PARAMS)}), got {len(values)}")
            values = dict(zip(DRIVER_PARAMS, values))
        unknown = sorted(set(values) - set(DRIVER_PARAMS))
        if unknown:
            raise ConfigError(f"driver.{unknown[0]}", f"not a run-time parameter; valid: {', '.join(DRIVER_PARAMS)}")
        # DriverModel's own checks (one line naming the field), on the generated model with these values
        write_driver(self._in, driver_vector(driver_from_mapping(values, self.config.driver)))

    # -- inspection (not in the hot path) ---------------------------------------------------------------------

    def tree(self) -> dict[str, list[float]]:
        """The scenario tree of the last step (``sdhl solve`` contract plus ``p_branch``)."""
        out = (ctypes.c_double * (len(TREE_FIELDS) * self.n_max))()
        n = self._tree_fn(ctypes.addressof(self._ws), ctypes.addressof(out))
        tree: dict[str, list[Any]] = {}
        for i, name in enumerate(TREE_FIELDS):
            values = list(out[i * self.n_max:i * self.n_max + n])
            tree[name] = [int(v) for v in values] if name in ("parent", "depth") else values
        return tree

    def condensed(self) -> tuple[list[list[float]], list[float], float, float]:
        """H (N x N), g, and the quadratic and hinge constants of the last step's condensed QP."""
        N = self.horizon
        H = (ctypes.c_double * (N * N))()
        g = (ctypes.c_double * N)()
        c = (ctypes.c_double * 2)()
        self._condensed_fn(ctypes.addressof(self._ws), ctypes.addressof(H), ctypes.addressof(g), ctypes.addressof(c))
        return [list(H[r * N:(r + 1) * N]) for r in range(N)], list(g), c[0], c[1]

    def hinge_rows(self) -> tuple[list[int], list[float], list[float], list[list[float]]]:
        """The last step's merged hinge rows: depth, offset and weight of each (the row stands for
        weight * max(gap_rows[depth - 1] . U + offset, 0)), and the gap rows of every depth (N x N)."""
        N, n = self.horizon, self.n_max
        depth, off, cost = ((ctypes.c_double * n)() for _ in range(3))
        nh = self._hinge_rows_fn(ctypes.addressof(self._ws), ctypes.addressof(depth), ctypes.addressof(off),
                                 ctypes.addressof(cost))
        rows = (ctypes.c_double * (N * N))()
        self._gap_rows_fn(ctypes.addressof(rows))
        return ([int(d) for d in depth[:nh]], list(off[:nh]), list(cost[:nh]),
                [list(rows[r * N:(r + 1) * N]) for r in range(N)])

    def set_ipm_iter_cap(self, cap: int) -> None:
        """Cap the compiled interior-point iterations (0: the default), so that tests can make the primary QP
        solver fail on ordinary states and exercise the backup."""
        self._set_cap_fn(ctypes.addressof(self._ws), int(cap))

    def solve_backup(self) -> tuple[str, int, float, list[float]]:
        """The last step's condensed QP solved by the compiled backup (DAQP) alone: (status, iterations, QP time
        in us measured in C, inputs at the depths the tree reaches)."""
        U = (ctypes.c_double * self.horizon)()
        out = (ctypes.c_double * 3)()
        self._backup_fn(ctypes.addressof(self._ws), ctypes.addressof(U), ctypes.addressof(out))
        depth = int(self._info[INFO_DEPTH])
        return ("ok" if out[0] > 0 else f"daqp_exit_{int(out[0])}"), int(out[1]), out[2], list(U[:depth])

    def discretise(self, mean: float, std: float) -> tuple[list[float], list[float]]:
        """The compiled interval discretisation (eq. 13-14), for checking against the reference."""
        m = self.config.driver.n_branches
        p = (ctypes.c_double * m)()
        a = (ctypes.c_double * m)()
        self._discretise_fn(mean, std, ctypes.addressof(p), ctypes.addressof(a))
        return list(p), list(a)
