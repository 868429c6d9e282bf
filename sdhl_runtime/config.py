"""The single source of the controller's parameters (paper defaults) and of the distance convention.

Everything that depends on a number of the paper reads it from here: ``codegen`` bakes the values into the
generated C, the runtime checks the compiled library against :func:`spec_hash`, and the simulator uses the
same vehicle length and desired gaps.

Paper: Hu, Wang, Zhang, Wang, Liu, Cao, "Safety-Aware Human-Lead Vehicle Platooning by Proactively Reacting to
Uncertain Human Behaving" (sections 3.2-3.5, Table 2). The paper leaves three values open; our choices:

* ``tau_a = 0.4 s`` -- first-order actuator lag. Passenger-car longitudinal lags identified in the platooning
  literature lie between 0.2 and 0.6 s; 0.4 s keeps the Euler-discretised lag pole (1 - dt/tau_a = 0.75) well
  inside the unit circle at dt = 0.1 s.
* ``intervals = 7`` -- the leader-acceleration range [a_min, a_max] = [-5, 3] m/s^2 is cut into 7 intervals of
  8/7 m/s^2. With 8 intervals (1 m/s^2, edges on the integers) the equilibrium mean 0 sits on an edge, splits
  the mass evenly and the best-first tree grows wide and shallow; with 7 the mean lies inside the interval
  [-0.43, 0.71], which holds about 80 % of the mass at 17 m/s, so 50 nodes reach the full 1 s horizon.
  It is a design parameter: ``sdhl evaluate`` and ``sdhl profile`` report the tree depth.
* ``vehicle_length = 4.5 m`` -- a mid-size passenger car.

Distance convention (DESIGN.md): ``h_P`` is the ego's radar gap (bumper to bumper) to its predecessor, desired
``desired_gap``; ``h_L`` is the gap from the ego's front bumper to the leader's rear bumper, i.e. the sum of the
gaps and vehicle lengths in between, desired ``k * desired_gap + (k - 1) * vehicle_length`` for follower ``k``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from .errors import ConfigError

GENERATOR_VERSION = "1.3.0"


def finite_number(name: str, value: Any) -> float:
    """``value`` as a float, or a ConfigError naming ``name`` (bools, strings, NaN and inf are refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(name, f"must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(name, f"must be finite, got {value!r}")
    return value


def positive_number(name: str, value: Any) -> float:
    value = finite_number(name, value)
    if value <= 0.0:
        raise ConfigError(name, f"must be > 0, got {value!r}")
    return value


def non_negative_number(name: str, value: Any) -> float:
    value = finite_number(name, value)
    if value < 0.0:
        raise ConfigError(name, f"must be >= 0, got {value!r}")
    return value


def _check_int(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(name, f"must be an integer, got {value!r}")
    if not lo <= value <= hi:
        raise ConfigError(name, f"must be in [{lo}, {hi}], got {value}")
    return value


# Leader models (sdhl_runtime.driver_model has the equations): the paper's stochastic OVM (eq. 11); a full
# velocity difference model (FVDM: OVM plus a relative-speed term); and the FVDM target reached through
# acceleration persistence (an Ornstein-Uhlenbeck / AR(1) relaxation with time constant tau_r).
MODELS = ("paper", "fvdm", "ou_fvdm")
# Branching of the tree: the paper's fixed intervals over [a_min, a_max] (eq. 13-14), or Gauss-Hermite points of
# the predictive distribution itself (each branch carrying its quadrature weight), which stays informative at any
# noise level.
BRANCHINGS = ("paper", "gauss_hermite")
# The spread of the leader's next acceleration: the paper's ``sigma0 sqrt(v dt)`` ("sqrt_v"), or "flat",
# ``sigma0 sqrt(dt)`` whatever the speed, ramped down linearly below driver_model.SPREAD_RAMP_V so that a leader
# at standstill still has no diffusion.
SPREADS = ("sqrt_v", "flat")


# The leader model's parameters, in the order of the compiled step's input (sdhl_runtime.solver.DRIVER_PARAMS),
# each with the region where it is valid: "positive", "non_negative" or "finite". DriverModel checks them, and the
# step's check of its run-time parameters is generated from the same table (codegen/symbolic.py).
DRIVER_SCHEMA = (("v0", "positive"), ("beta", "positive"), ("s_c", "positive"), ("alpha", "finite"),
                 ("sigma0", "non_negative"), ("lam", "non_negative"), ("tau_r", "positive"))
_REGION_CHECKS = {"positive": positive_number, "non_negative": non_negative_number, "finite": finite_number}


@dataclass(frozen=True)
class DriverModel:
    """Stochastic model of the human leader: the paper's OVM (eq. 11-14, Table 2) and its relatives."""

    v0: float = 19.65  # m/s, free-flow speed scale of the optimal-velocity function
    beta: float = 1.92  # 1/s, sensitivity
    s_c: float = 5.38  # m, gap scale
    alpha: float = 2.66  # -, shape
    sigma0: float = 0.30  # sqrt(m)/s, noise intensity: a = ... + sigma0 * sqrt(v) * dW
    intervals: int = 7  # m in eq. 13: number of acceleration intervals per branching ("paper" branching)
    model: str = "paper"  # one of MODELS
    lam: float = 0.0  # 1/s, gain on the relative speed to the vehicle ahead (fvdm, ou_fvdm)
    tau_r: float = 1.0  # s, relaxation time of the acceleration towards its target (ou_fvdm)
    branching: str = "paper"  # one of BRANCHINGS
    branches: int = 3  # Gauss-Hermite points per branching ("gauss_hermite")
    # m/s^1.5: the background HV's own motion, a random walk of its speed (variance sigma_hv^2 t). The tree holds
    # the HV at its speed, so this enters only the spread of the leader's predicted radar gap (INFO_PRED_SD_GAP,
    # driver_model.hv_gap_variance) and the estimator's reading of it, never the plan; 0 (the paper) leaves both out
    sigma_hv: float = 0.0
    # s: the background HV's measured acceleration (the least-squares slope of its speed over the last
    # driver_model.HV_ACCEL_WINDOW_S, the step's input IN_A_HV) carried into the prediction, decaying with this time
    # constant: a_HV(k) = a_HV(0) exp(-k dt / tau_hv), the HV's speed stopping at 0 (driver_model.hv_speeds). The
    # leader's model then sees the HV slow down or speed up. 0 (the paper) holds the HV at its measured speed.
    tau_hv: float = 0.0
    spread: str = "sqrt_v"  # one of SPREADS

    def __post_init__(self) -> None:
        for name, region in DRIVER_SCHEMA:
            _REGION_CHECKS[region](f"driver.{name}", getattr(self, name))
        non_negative_number("driver.sigma_hv", self.sigma_hv)
        non_negative_number("driver.tau_hv", self.tau_hv)
        _check_int("driver.intervals", self.intervals, 1, 64)
        if self.model not in MODELS:
            raise ConfigError("driver.model", f"must be one of {', '.join(MODELS)}, got {self.model!r}")
        if self.branching not in BRANCHINGS:
            raise ConfigError("driver.branching", f"must be one of {', '.join(BRANCHINGS)}, got {self.branching!r}")
        _check_int("driver.branches", self.branches, 1, 9)
        if self.spread not in SPREADS:
            raise ConfigError("driver.spread", f"must be one of {', '.join(SPREADS)}, got {self.spread!r}")

    @property
    def n_branches(self) -> int:
        """Children per branching: the intervals of the paper, or the Gauss-Hermite points."""
        return self.intervals if self.branching == "paper" else self.branches


RISKS = ("hinge", "cvar")
# The node weights of the cost: "probability", each node's realisation probability (the paper's eq. 16), or
# "per_depth", that probability divided by the summed probability of its depth, so that a best-first tree whose
# deep levels hold little mass still weighs every stage of the horizon as a whole. Between the two, per_depth with
# ``depth_power`` g < 1 divides by the depth's mass to the power g (g = 0 is "probability", g = 1 "per_depth").
NODE_WEIGHTS = ("probability", "per_depth")


@dataclass(frozen=True)
class Weights:
    """Cost weights of eq. 16."""

    Q: tuple[float, float, float, float, float] = (15.0, 10.0, 15.0, 10.0, 1.0)
    R: float = 2.0
    e: float = 2.0  # m, hinge threshold on the predecessor gap error x(3)
    M: float = 1000.0  # hinge (CVaR-style) weight
    # the risk term: "hinge" (the paper's eq. 16) or "cvar", the Rockafellar-Uryasev CVaR at level cvar_alpha of
    # the gap shortfall x(3) - e over the tree's nodes, weighted M times their summed probability
    risk: str = "hinge"
    cvar_alpha: float = 0.9
    node_weight: str = "probability"  # one of NODE_WEIGHTS
    depth_power: float = 1.0  # per_depth only: a node's weight is pi / (its depth's mass) ** depth_power

    def __post_init__(self) -> None:
        if len(self.Q) != 5:
            raise ConfigError("weights.Q", f"must have 5 entries, got {len(self.Q)}")
        for i, q in enumerate(self.Q):
            if finite_number(f"weights.Q[{i}]", q) < 0:
                raise ConfigError(f"weights.Q[{i}]", f"must be >= 0, got {q}")
        positive_number("weights.R", self.R)
        finite_number("weights.e", self.e)
        if finite_number("weights.M", self.M) < 0:
            raise ConfigError("weights.M", f"must be >= 0, got {self.M}")
        if self.node_weight not in NODE_WEIGHTS:
            raise ConfigError("weights.node_weight",
                              f"must be one of {', '.join(NODE_WEIGHTS)}, got {self.node_weight!r}")
        if not 0.0 <= finite_number("weights.depth_power", self.depth_power) <= 1.0:
            raise ConfigError("weights.depth_power", f"must be in [0, 1], got {self.depth_power}")
        if self.depth_power != 1.0 and self.node_weight != "per_depth":
            raise ConfigError("weights.depth_power", "applies to node_weight per_depth only")
        if self.risk not in RISKS:
            raise ConfigError("weights.risk", f"must be one of {', '.join(RISKS)}, got {self.risk!r}")
        # at alpha = 0 CVaR is the mean, linear in eta below the smallest loss: eta would have no optimum
        if not 0.0 < finite_number("weights.cvar_alpha", self.cvar_alpha) < 1.0:
            raise ConfigError("weights.cvar_alpha", f"must be in (0, 1), got {self.cvar_alpha}")


@dataclass(frozen=True)
class TreeSpec:
    """Scenario-tree size (section 3.4)."""

    horizon: int = 10  # N, steps
    n_max: int = 50  # nodes including the root

    def __post_init__(self) -> None:
        _check_int("tree.horizon", self.horizon, 1, 40)
        _check_int("tree.n_max", self.n_max, 2, 5000)


LIMITS = ("paper", "iso15622")
# ISO 15622 (ACC) envelope: (speed m/s, lower m/s^2, upper m/s^2, jerk limit m/s^3) at the low- and high-speed ends,
# linear between
ISO15622_ENVELOPE = ((5.0, -5.0, 4.0, 5.0), (20.0, -3.5, 2.0, 2.5))


@dataclass(frozen=True)
class Vehicle:
    """Vehicle and actuator parameters shared by the controller and the simulator."""

    dt: float = 0.1  # s, control step
    tau_a: float = 0.4  # s, first-order actuator lag (not in the paper; see module docstring)
    a_min: float = -5.0  # m/s^2, command bounds
    a_max: float = 3.0
    desired_gap: float = 15.0  # m, bumper-to-bumper gap to the predecessor
    vehicle_length: float = 4.5  # m (not in the paper)
    # the command bounds: "paper" ([a_min, a_max] at every speed) or "iso15622" (ISO 15622's envelope: -5..4 m/s^2
    # below 5 m/s, -3.5..2 m/s^2 above 20 m/s, linear between; see command_bounds)
    limits: str = "paper"

    def __post_init__(self) -> None:
        positive_number("vehicle.dt", self.dt)
        positive_number("vehicle.tau_a", self.tau_a)
        a_min = finite_number("vehicle.a_min", self.a_min)
        a_max = finite_number("vehicle.a_max", self.a_max)
        if not a_min < 0.0 < a_max:
            raise ConfigError("vehicle.a_min", f"need a_min < 0 < a_max, got [{a_min}, {a_max}]")
        positive_number("vehicle.desired_gap", self.desired_gap)
        positive_number("vehicle.vehicle_length", self.vehicle_length)
        if self.limits not in LIMITS:
            raise ConfigError("vehicle.limits", f"must be one of {', '.join(LIMITS)}, got {self.limits!r}")

    def command_bounds(self, v: float) -> tuple[float, float]:
        """The command bounds at ego speed ``v`` under the limits profile (the compiled step has the same). The
        profile narrows [a_min, a_max], never widens it: with the default a_max = 3 m/s^2, ISO 15622's +4 m/s^2
        below 5 m/s is capped at the vehicle's 3."""
        if self.limits == "paper":
            return self.a_min, self.a_max
        f = self._iso_fraction(v)
        (_, lo_slow, hi_slow, _), (_, lo_fast, hi_fast, _) = ISO15622_ENVELOPE
        return max(lo_slow + f * (lo_fast - lo_slow), self.a_min), min(hi_slow + f * (hi_fast - hi_slow), self.a_max)

    def jerk_limit(self, v: float) -> float | None:
        """ISO 15622's jerk limit (m/s^3) at ego speed ``v`` for every command the node sends; None under "paper"."""
        if self.limits == "paper":
            return None
        f = self._iso_fraction(v)
        (_, _, _, j_slow), (_, _, _, j_fast) = ISO15622_ENVELOPE
        return j_slow + f * (j_fast - j_slow)

    @staticmethod
    def _iso_fraction(v: float) -> float:
        (v_slow, *_), (v_fast, *_) = ISO15622_ENVELOPE
        return min(max((v - v_slow) / (v_fast - v_slow), 0.0), 1.0)

    @property
    def command_envelope(self) -> tuple[float, float]:
        """The widest command bounds over all speeds: what a receiver may see (the profiles stay inside it)."""
        return self.a_min, self.a_max

    def desired_leader_gap(self, follower_index: int) -> float:
        """h_L* of follower k: k gaps plus the k-1 vehicles in between."""
        return follower_index * self.desired_gap + (follower_index - 1) * self.vehicle_length


CONTROLLERS = ("sdhl", "baseline")


@dataclass(frozen=True)
class SdhlConfig:
    """Everything the generated solver depends on. ``controller`` selects the tree SMPC or the baseline."""

    controller: str = "sdhl"
    driver: DriverModel = field(default_factory=DriverModel)
    weights: Weights = field(default_factory=Weights)
    tree: TreeSpec = field(default_factory=TreeSpec)
    vehicle: Vehicle = field(default_factory=Vehicle)
    # online adaptation of the leader model (sdhl_runtime.adapt): a run-time choice, not a property of the
    # generated library, so it is outside the spec hash (to_dict leaves it out)
    adapt: bool = False
    adapt_options: Any = None  # sdhl_runtime.adapt.AdaptOptions; None: its defaults

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ConfigError("controller", f"must be one of {', '.join(CONTROLLERS)}, got {self.controller!r}")
        if not isinstance(self.adapt, bool):
            raise ConfigError("adapt", f"must be on or off, got {self.adapt!r}")

    # The baseline HL-CACC has one deterministic branch: N + 1 nodes, no hinge.
    @property
    def n_nodes(self) -> int:
        return self.tree.horizon + 1 if self.controller == "baseline" else self.tree.n_max

    @property
    def hinge_weight(self) -> float:
        return 0.0 if self.controller == "baseline" else self.weights.M

    @property
    def solver_name(self) -> str:
        """Symbol prefix and directory name of the generated solver; unique per (controller, size)."""
        return f"{self.controller}_n{self.n_nodes}"

    def with_nodes(self, n_max: int) -> "SdhlConfig":
        return dataclasses.replace(self, tree=dataclasses.replace(self.tree, n_max=n_max))

    def with_controller(self, controller: str) -> "SdhlConfig":
        return dataclasses.replace(self, controller=controller)

    def with_driver(self, **driver: float) -> "SdhlConfig":
        return dataclasses.replace(self, driver=dataclasses.replace(self.driver, **driver))

    def with_adapt(self, adapt: bool) -> "SdhlConfig":
        return dataclasses.replace(self, adapt=adapt)

    def to_dict(self) -> dict[str, Any]:
        """What the generated library depends on (the spec hash's payload): everything but ``adapt``."""
        out = dataclasses.asdict(self)
        del out["adapt"], out["adapt_options"]
        for (group, name), default in HASH_OMITS_DEFAULT.items():  # earlier spec hashes stay valid
            if out[group][name] == default:
                del out[group][name]
        return out

    def params_json(self) -> dict[str, Any]:
        """The ``params`` object of ``sdhl solve`` (DESIGN.md, CLI contract)."""
        v, w, d = self.vehicle, self.weights, self.driver
        return {
            "controller": self.controller,
            "dt": v.dt,
            "horizon": self.tree.horizon,
            "n_max": self.n_nodes,
            "tau_a": v.tau_a,
            "Q": list(w.Q),
            "R": w.R,
            "e": w.e,
            "M": self.hinge_weight,
            "risk": w.risk,
            "cvar_alpha": w.cvar_alpha,
            "node_weight": w.node_weight,
            "depth_power": w.depth_power,
            "a_min": v.a_min,
            "a_max": v.a_max,
            "limits": v.limits,
            "desired_gap": v.desired_gap,
            "vehicle_length": v.vehicle_length,
            "driver": {
                "v0": d.v0,
                "beta": d.beta,
                "s_c": d.s_c,
                "alpha": d.alpha,
                "sigma0": d.sigma0,
                "intervals": d.intervals,
                "model": d.model,
                "lam": d.lam,
                "tau_r": d.tau_r,
                "branching": d.branching,
                "branches": d.branches,
                "sigma_hv": d.sigma_hv,
                "tau_hv": d.tau_hv,
                "spread": d.spread,
            },
        }


# Fields added after libraries were generated without them: at their default they are left out of the spec hash's
# payload (SdhlConfig.to_dict), so those libraries keep their hash.
HASH_OMITS_DEFAULT: dict[tuple[str, str], Any] = {("weights", "depth_power"): 1.0, ("driver", "spread"): "sqrt_v"}


def spec_hash(config: SdhlConfig) -> str:
    """Hash of everything the generated code depends on (acados-style reuse check)."""
    payload = {"generator": GENERATOR_VERSION, "config": config.to_dict()}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


_DRIVER_FIELDS = tuple(f.name for f in dataclasses.fields(DriverModel))


def known_fields(where: str, data: Any, valid: Sequence[str], what: str = "a JSON object") -> Mapping[str, Any]:
    """``data`` as a mapping whose keys are all in ``valid``: else a ConfigError naming ``where`` (not an
    object: "must be ``what``") or the first unknown key (``where.key``) and the valid ones."""
    if not isinstance(data, Mapping):
        raise ConfigError(where, f"must be {what}")
    unknown = sorted(set(data) - set(valid))
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}", f"unknown field; valid fields: {', '.join(valid)}")
    return data


def driver_from_mapping(data: Mapping[str, Any], base: DriverModel | None = None, where: str = "driver") -> DriverModel:
    """Build a driver model from a ``{"v0", "beta", ...}`` mapping; unknown keys are an error."""
    known_fields(where, data, _DRIVER_FIELDS)
    base = base or DriverModel()
    return dataclasses.replace(base, **dict(data))


# The driver parameters shipped with the package, fitted on ../shared/data (provenance and scores inside; the
# command that made it is in docs/calibration.md).
CALIBRATED_PARAMS = Path(__file__).with_name("params") / "calibrated.json"
PARAMS_NAMES = ("paper", "calibrated")


def load_driver_params(path: str | Path, config: SdhlConfig | None = None) -> SdhlConfig:
    """Apply a ``params.json`` from ``sdhl calibrate`` (``{"driver": {...}, ...}``) to a configuration. Two names
    are accepted as well: ``paper`` (Table 2, the default) and ``calibrated`` (:data:`CALIBRATED_PARAMS`)."""
    config = config or SdhlConfig()
    if str(path) == "paper":
        return dataclasses.replace(config, driver=DriverModel())
    path = CALIBRATED_PARAMS if str(path) == "calibrated" else Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError("--driver-params", f"file not found: {path}") from None
    except (OSError, ValueError) as exc:
        raise ConfigError("--driver-params", f"cannot read {path}: {exc}") from None
    if not isinstance(data, dict) or "driver" not in data:
        raise ConfigError("--driver-params", f"{path} must hold a JSON object with a 'driver' object")
    config = dataclasses.replace(config, driver=driver_from_mapping(data["driver"], config.driver))
    # the risk term of the cost, when the file sets it (a missing key keeps the configuration's)
    weights = known_fields("weights", data.get("weights", {}), ("Q", "R", "e", "M", "node_weight", "depth_power"),
                           "a JSON object of cost weights")
    risk = {**{k: (tuple(v) if k == "Q" and isinstance(v, list) else v) for k, v in weights.items()},
            **{k: data[k] for k in ("risk", "cvar_alpha") if k in data}}
    if risk:
        config = dataclasses.replace(config, weights=dataclasses.replace(config.weights, **risk))
    if "tree" in data:  # the scenario tree's horizon and size (a missing key keeps the configuration's)
        tree = known_fields("tree", data["tree"], ("horizon", "n_max"), "a JSON object with horizon and/or n_max")
        config = dataclasses.replace(config, tree=dataclasses.replace(config.tree, **dict(tree)))
    if "limits" in data:
        config = dataclasses.replace(config, vehicle=dataclasses.replace(config.vehicle, limits=data["limits"]))
    if "adapt" in data:
        value = data["adapt"]
        if isinstance(value, Mapping):  # {"mode": "on", <AdaptOptions fields>}
            from .adapt import AdaptOptions

            config = dataclasses.replace(config, adapt=parse_adapt(value.get("mode", "on"), "adapt.mode"),
                                         adapt_options=AdaptOptions.from_mapping(value))
        else:
            config = dataclasses.replace(config, adapt=parse_adapt(value, "adapt"))
    return config


def parse_adapt(value: Any, field_name: str = "--adapt") -> bool:
    """``"on"`` / ``"off"`` (or a JSON bool) as the ``adapt`` switch (a params file may give an object:
    ``{"mode": "on", "memory_s": 30, "adapt_mean": true, ...}``, the fields of ``AdaptOptions``)."""
    if isinstance(value, bool):
        return value
    if value in ("on", "off"):
        return value == "on"
    raise ConfigError(field_name, f"must be on or off, got {value!r}")
