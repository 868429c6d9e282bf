"""``sdhl evaluate --grid hard`` (issue 13): the scenarios that break controllers, with the safety layer on and off.

Every scenario starts from the usual equilibrium (followers 15 m apart at the initial speed), cruises for the settle
time and then does one hard thing:

* ``hv_stop_v{17,30}_a{8,9}`` -- the background HV's emergency stop at -8 / -9 m/s^2 from 17 / 30 m/s. The platoon
  leader is a *scripted* human (the stochastic driver model cannot cruise at 30 m/s: its speed is bounded by
  ``v0/2 (1 + tanh alpha)`` = 19.6 m/s with the paper's parameters): it brakes to a stop at the same deceleration
  after a reaction time of 0.6-1.0 s (drawn from the seed), from a gap that leaves it 6 m short of the HV.
* ``late_brake_r{1,1.5}`` -- the HV brakes at -4 m/s^2 from 17 m/s to a stop; the (scripted) leader notices
  1.0 / 1.5 s late (+ 0-0.2 s from the seed) and makes up for it with a full -8 m/s^2 stop.
* ``cutin_f1_g{5,10}`` / ``cutin_f2_g7`` -- a slower car (4-6 m/s slower, from the seed) appears 5 / 10 m ahead of
  follower 1, or 7 m ahead of follower 2, and stays. The car is not one of the world's vehicles: it replaces the
  follower's radar target (gap and range rate) from the cut-in on, as a real radar would see it; V2V still says
  what the leader / predecessor does (the node's plausibility checks see the disagreement). Its gap, contacts and
  TTC are tracked here and merged into the run's ``min_gap``, ``collisions``, ``min_ps`` and ``max_inverse_ttc``.
* ``frame_loss_d{1,3}`` -- the HV brakes at -6 m/s^2 by 10 m/s; every leader frame is dropped for 1 / 3 s from
  1 s into the brake (a ``drop`` fault of :mod:`hil_sim.faults`). The leader is the stochastic human.
* ``stop_and_go`` -- the HV brakes at -3 m/s^2 to a standstill, stands for 8 s, and pulls away at 1.5 m/s^2 to
  12 m/s; the scripted leader repeats it after 0.8-1.2 s. Passes when every follower stands >= d0 behind its
  predecessor (``final_standstill_gap``) and restarts.
* ``lag08_case2`` / ``lag08_hv_stop_v17_a8`` -- the followers' actuator lags 0.8 s where every model (the MPC's
  and the safety layer's) assumes 0.4 s: the paper's Case 2 cell (-6 m/s^2 by 5 m/s) with the stochastic leader,
  and the 17 m/s emergency stop at -8 m/s^2. Outside the layer's assumptions: it shows what a wrong lag costs.

Each scenario is two cells, ``hard_<name>_on`` and ``hard_<name>_off`` (the layer on / off); ``--seeds`` draws the
reaction times and the cut-in speed (and the stochastic leader's noise where there is one).

Beyond the SIL's metrics each run records ``min_ttc`` (s, per follower, None when the gap never closes),
``peak_decel`` (m/s^2, per follower), ``final_standstill_gap`` (m, per follower, when the platoon stands at the end
of a stop) and the safety layer's counters (``safety_interventions``, ``safety_min_slack``, ...).
:func:`write_hard_report` writes ``report.md``: every cell with the layer on and off, and which cells collide
with it off.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sdhl_runtime.errors import ConfigError

from ..jobs import fmt_cell, write_text_atomic
from .evaluate import Cell
from .run_metrics import MIN_TTC
from ..traffic.profiles import CRUISE_SPEED, PiecewiseAccelProfile
from ..traffic.vehicles import ovm_equilibrium_gap
from ..traffic.world import simulated_human

# bump when a scenario's definition changes (it is in every run's fingerprint); 2: the node's layer assumes an
# identified lag, the warm-up scenario; 3: the lag identified from the first hard step, the layer's quantisation
# cushion (a record of an earlier layer is not reused); 4: the scripted leader reports the mean acceleration of
# its last step (a brake starting between samples was reported one step late)
HARD_VERSION = 4
STANDSTILL_SPEED = 0.05  # m/s: a follower slower than this counts as standing


@dataclass(frozen=True)
class HardScenario:
    """One hard scenario: the HV's profile, the leader (scripted or stochastic) and what else acts."""

    name: str
    label: str
    kind: str  # "hv_stop", "late_brake", "cutin", "frame_loss", "stop_and_go", "lag"
    speed: float = CRUISE_SPEED
    accel: float = -6.0  # the HV's braking (m/s^2)
    range: float | None = None  # speed reduction (m/s); None: to a stop
    reaction: float = 0.0  # the scripted leader's reaction time (s) before the seed's jitter
    jitter: float = 0.0  # s: the seed adds U(0, jitter) to the reaction
    leader_accel: float | None = None  # the scripted leader's braking; None: the HV's
    cutin_follower: int = 0
    cutin_gap: float = 0.0
    loss: float = 0.0  # s of lost leader frames
    plant_tau_a: float | None = None
    after: float = 15.0  # s simulated after the manoeuvre starts braking
    warmup: bool = False  # HV and leader slow by 2 m/s and back during the settle: the actuator is seen working


def _scenarios() -> tuple[HardScenario, ...]:
    out: list[HardScenario] = []
    for v in (17.0, 30.0):
        for a in (-8.0, -9.0):
            out.append(HardScenario(f"hv_stop_v{v:g}_a{-a:g}", f"HV emergency stop {a:g} m/s² from {v:g} m/s",
                                    "hv_stop", speed=v, accel=a, reaction=0.6, jitter=0.4))
    for r in (1.0, 1.5):
        out.append(HardScenario(f"late_brake_r{r:g}", f"leader brakes {r:g} s late, at −8 m/s² (HV −4 to a stop)",
                                "late_brake", accel=-4.0, reaction=r, jitter=0.2, leader_accel=-8.0))
    for k, g in ((1, 5.0), (1, 10.0), (2, 7.0)):
        out.append(HardScenario(f"cutin_f{k}_g{g:g}", f"slower car cuts in {g:g} m ahead of follower {k}", "cutin",
                                cutin_follower=k, cutin_gap=g, after=20.0))
    for d in (1.0, 3.0):
        out.append(HardScenario(f"frame_loss_d{d:g}", f"leader frames lost {d:g} s during a −6 m/s² brake",
                                "frame_loss", accel=-6.0, range=10.0, loss=d))
    out.append(HardScenario("stop_and_go", "stop (−3 m/s²) and go (+1.5 m/s²) to standstill and back",
                            "stop_and_go", accel=-3.0, reaction=0.8, jitter=0.4, after=30.0))
    out.append(HardScenario("lag08_case2", "actuator lag 0.8 s (model 0.4 s), Case 2 −6 m/s² by 5 m/s", "lag",
                            accel=-6.0, range=5.0, plant_tau_a=0.8))
    out.append(HardScenario("lag08_hv_stop_v17_a8", "actuator lag 0.8 s (model 0.4 s), HV stop −8 m/s² from 17 m/s",
                            "hv_stop", speed=17.0, accel=-8.0, reaction=0.6, jitter=0.4, plant_tau_a=0.8))
    out.append(HardScenario("lag08_seen_hv_stop_v17_a8", "actuator lag 0.8 s (model 0.4 s) seen in a ±1 m/s² "
                            "slow-down before the HV stop −8 m/s² from 17 m/s", "hv_stop", speed=17.0, accel=-8.0,
                            reaction=0.6, jitter=0.4, plant_tau_a=0.8, warmup=True))
    return tuple(out)


SCENARIOS: tuple[HardScenario, ...] = _scenarios()
BY_NAME: dict[str, HardScenario] = {s.name: s for s in SCENARIOS}


# -- profiles ----------------------------------------------------------------------------------------------------


WARMUP = ((2.0, -1.0), (4.0, 1.0), (6.0, 0.0))  # (from t, accel): slow by 2 m/s and back, done by t = 6 s


def _brake_profile(v: float, accel: float, start: float, duration: float, range_: float | None = None,
                   name: str = "hard", warmup: bool = False) -> PiecewiseAccelProfile:
    """Cruise at ``v`` until ``start``, brake at ``accel`` by ``range_`` (None: to a stop), then hold. With
    ``warmup``, first slow by 2 m/s at -1 m/s^2 and speed back up (:data:`WARMUP`, before ``start``)."""
    dv = v if range_ is None else min(range_, v)
    times, accels = [0.0], [0.0]
    if warmup:
        if start <= WARMUP[-1][0]:
            raise ValueError(f"a warm-up needs the brake after t = {WARMUP[-1][0]} s, got {start}")
        times += [t for t, _ in WARMUP]
        accels += [a for _, a in WARMUP]
    return PiecewiseAccelProfile(v, times + [start, start + dv / -accel], accels + [accel, 0.0], duration,
                                 name=name)


def _stop_and_go_profile(v: float, start: float, delay: float, duration: float) -> PiecewiseAccelProfile:
    brake, stand, go, v_go = -3.0, 8.0, 1.5, 12.0
    t1 = start + delay
    t2 = t1 + v / -brake
    t3 = t2 + stand
    t4 = t3 + v_go / go
    return PiecewiseAccelProfile(v, [0.0, t1, t2, t3, t4], [0.0, brake, 0.0, go, 0.0], duration, name="stop_and_go")


class ScriptedLeader:
    """A leader that drives a given profile exactly (the attributes :class:`hil_sim.world.World` reads of its
    :class:`~hil_sim.vehicles.HumanLeader`): a replayed human, not the driver model."""

    __slots__ = ("_dt", "_n", "_v", "_x", "accel", "drawn_accel", "position", "speed")

    def __init__(self, profile: PiecewiseAccelProfile, dt: float, n_steps: int) -> None:
        s = profile.sample(dt, n_steps)
        self._x, self._v, self._dt = s.distance.tolist(), s.speed.tolist(), dt
        self._n = 0
        self.position, self.speed, self.accel = self._x[0], self._v[0], 0.0
        self.drawn_accel = 0.0

    def step(self, radar_gap: float) -> None:
        n = min(self._n + 1, len(self._x) - 1)
        self._n = n
        self.position, self.speed = self._x[n], self._v[n]
        # what the leader's IMU reports at t_n: the acceleration over the last step (0 once it stands), its mean, so
        # a brake that starts between two samples is reported in the step it starts (the profile's value at t_n-1
        # was the acceleration before it: 0 while the speed had dropped by 0.5 m/s, which the followers' plausibility
        # check rejected)
        self.accel = (self._v[n] - self._v[n - 1]) / self._dt if self.speed > 0.0 and n > 0 else 0.0
        self.drawn_accel = self.accel


@dataclass
class CutIn:
    """The cut-in car as follower ``k``'s radar target from ``t_c`` on (a ``SilOptions.sensor_filter``).

    It appears ``gap`` m ahead of the follower's front bumper at ``speed``, holds that speed for ``hold`` s and then
    accelerates at 1 m/s^2 back to the cruise speed. Its gap to the follower is recorded each step.
    """

    k: int
    t_c: float
    gap: float
    speed: float
    length: float
    cruise: float = CRUISE_SPEED
    hold: float = 5.0
    x0: float | None = None
    times: list[float] = field(default_factory=list)
    gaps: list[float] = field(default_factory=list)
    rates: list[float] = field(default_factory=list)
    v_rear: list[float] = field(default_factory=list)

    def state(self, t: float) -> tuple[float, float]:
        """(position, speed) of the car at ``t >= t_c``."""
        assert self.x0 is not None
        s = t - self.t_c
        if s <= self.hold:
            return self.x0 + self.speed * s, self.speed
        ramp = max(self.cruise - self.speed, 0.0)
        s2 = min(s - self.hold, ramp)
        x = self.x0 + self.speed * self.hold + self.speed * s2 + 0.5 * s2 * s2
        v = self.speed + s2
        rest = s - self.hold - s2
        return x + v * max(rest, 0.0), v

    def __call__(self, t: float, vehicle: int, values: Any) -> Any:
        if vehicle != self.k or t < self.t_c - 1e-9:
            return values
        if self.x0 is None:
            self.x0 = values.position + self.gap + self.length
        x, v = self.state(t)
        gap = x - self.length - values.position
        if not self.times or t > self.times[-1] + 1e-9:
            self.times.append(t)
            self.gaps.append(gap)
            self.rates.append(v - values.speed)
            self.v_rear.append(values.speed)
        if gap >= values.radar_gap:
            return values  # the car has fallen behind the real predecessor's range (it does not, here)
        return dataclasses.replace(values, radar_gap=max(gap, 0.0), radar_range_rate=v - values.speed)


def _rng(seed: int, scenario: HardScenario) -> np.random.Generator:
    return np.random.default_rng([seed, sum(map(ord, scenario.name))])


# -- cells -------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HardCell(Cell):
    """A hard scenario with the safety layer on or off (``case = "hard"``)."""

    scenario: str = ""
    safety: bool = True

    @property
    def spec(self) -> HardScenario:
        try:
            return BY_NAME[self.scenario]
        except KeyError:
            raise ConfigError("--cells", f"unknown hard scenario {self.scenario!r}; known: {', '.join(BY_NAME)}") \
                from None

    @property
    def id(self) -> str:
        return f"hard_{self.scenario}_{'on' if self.safety else 'off'}"

    @property
    def label(self) -> str:
        return f"{self.spec.label} (layer {'on' if self.safety else 'off'})"

    def describe(self) -> dict[str, Any]:
        s = self.spec
        return {"case": "hard", "accel": s.accel, "range": s.range, "pair": None, "window": None,
                "scenario": s.name, "safety": "on" if self.safety else "off"}

    def natural_duration(self, settle: float) -> float:
        s = self.spec
        brake = s.speed / -s.accel if s.range is None else s.range / -s.accel
        return round(settle + s.reaction + s.jitter + brake + s.after, 1)

    def fingerprint_data(self) -> dict[str, Any]:
        return {**self.describe(), "hard_version": HARD_VERSION, "definition": dataclasses.asdict(self.spec)}

    def profile(self, duration: float, settle: float) -> PiecewiseAccelProfile:
        s = self.spec
        if s.kind == "stop_and_go":
            return _stop_and_go_profile(s.speed, settle, 0.0, duration)
        if s.kind == "cutin":
            return PiecewiseAccelProfile(s.speed, [0.0], [0.0], duration, name=s.name)
        return _brake_profile(s.speed, s.accel, settle, duration, s.range, name=s.name, warmup=s.warmup)

    def sil_extras(self, seed: int, settle: float, duration: float, config: Any) -> dict[str, Any]:
        """The SilOptions beyond the common ones: the layer, the leader, faults, the cut-in car, the plant lag."""
        from ..harness.faults import schedule_from_mapping

        s = self.spec
        rng = _rng(seed, s)
        dt = config.vehicle.dt
        n_steps = round(duration / dt)
        out: dict[str, Any] = {"safety": self.safety}
        if s.plant_tau_a is not None:
            out["plant_tau_a"] = s.plant_tau_a
        if s.kind in ("hv_stop", "late_brake", "stop_and_go"):
            reaction = s.reaction + s.jitter * float(rng.random())
            if s.kind == "stop_and_go":
                leader = _stop_and_go_profile(s.speed, settle, reaction, duration)
                gap0 = s.speed * (s.reaction + s.jitter) + 6.0
            else:
                a_lead = s.accel if s.leader_accel is None else s.leader_accel
                leader = _brake_profile(s.speed, a_lead, settle + reaction, duration, s.range, name="leader",
                                        warmup=s.warmup)
                if s.kind == "late_brake":
                    gap0 = ovm_equilibrium_gap(simulated_human(config), s.speed)
                else:
                    gap0 = s.speed * (s.reaction + s.jitter) + 6.0

            def hook(world: Any, profile: PiecewiseAccelProfile = leader) -> None:
                world.leader = ScriptedLeader(profile, dt, n_steps)

            out["world_hook"] = hook
            out["leader_gap"] = gap0
        if s.kind == "cutin":
            slower = 4.0 + 2.0 * float(rng.random())
            out["sensor_filter"] = CutIn(s.cutin_follower, settle, s.cutin_gap, s.speed - slower,
                                         config.vehicle.vehicle_length, cruise=s.speed)
        if s.kind == "frame_loss":
            start = settle + 1.0
            out["faults"] = schedule_from_mapping({"name": s.name, "faults": [
                {"kind": "drop", "start": start, "end": start + s.loss, "messages": ["Leader*"],
                 "label": f"leader frames lost {s.loss:g} s", "expect": "detect"}]}, source=s.name)
        return out

    def finish(self, metrics: dict[str, Any], sil: Any, settle: float) -> None:
        """Hard-grid metrics: min TTC, the cut-in car merged in, the final standstill gaps."""
        traj = sil.world.trajectories()
        nf = traj.n_followers
        cut = sil.options.sensor_filter
        if isinstance(cut, CutIn) and cut.gaps:
            _merge_cutin(metrics, cut, settle)
        metrics["min_ttc"] = [None if not v else 1.0 / v for v in
                              (metrics.get("max_inverse_ttc") or [None] * nf)]
        final = []
        for k in range(1, nf + 1):
            i = traj.follower(k)
            standing = traj.v[-1, i] < STANDSTILL_SPEED and traj.v[-1, i - 1] < STANDSTILL_SPEED
            final.append(float(traj.gap[-1, i]) if standing else None)
        metrics["final_standstill_gap"] = final
        metrics["min_standstill_gap"] = _min_standstill_gap(traj)
        # the largest actuator lag each node's layer assumed (the model's unless the monitor identified a slower one)
        metrics["safety_assumed_lag"] = [None if n.safety is None else float(n.stats.safety_assumed_lag)
                                         for n in sil.nodes]
        # the steps whose command the unverified lag lowered (a hard brake before the actuator's lag was seen)
        metrics["safety_unverified_lag_steps"] = [n.stats.safety_unverified_lag for n in sil.nodes]


def _min_standstill_gap(traj: Any) -> list[float | None]:
    """Per follower: the smallest gap at any sample where it and its predecessor both stand (None: never)."""
    out: list[float | None] = []
    for k in range(1, traj.n_followers + 1):
        i = traj.follower(k)
        both = (traj.v[:, i] < STANDSTILL_SPEED) & (traj.v[:, i - 1] < STANDSTILL_SPEED)
        out.append(float(np.min(traj.gap[both, i])) if np.any(both) else None)
    return out


def _ps(ttc: float) -> float:
    return 1.0 / (1.0 + math.exp(2.2 - ttc))  # DESIGN.md: P_s = 1 / (1 + exp(-b - w TTC)), b = -2.2, w = 1


def _merge_cutin(metrics: dict[str, Any], cut: CutIn, settle: float) -> None:
    i = cut.k - 1
    gaps = np.array(cut.gaps)
    closing = -np.array(cut.rates)
    inv = np.where(closing > 0.0, closing / np.maximum(gaps, 1e-6), 0.0)
    inv_max = float(np.max(inv))
    ps_min = _ps(1.0 / inv_max) if inv_max > 0.0 else 1.0
    metrics["cutin"] = {"follower": cut.k, "t": cut.t_c, "gap": cut.gap, "speed": cut.speed,
                        "min_gap": float(np.min(gaps)), "max_inverse_ttc": inv_max, "min_ps": ps_min}
    for key, value, pick in (("min_gap", float(np.min(gaps)), min), ("min_ps", ps_min, min),
                             ("max_inverse_ttc", inv_max, max)):
        lst = metrics.get(key)
        if isinstance(lst, list) and i < len(lst):
            lst[i] = value if lst[i] is None else pick(lst[i], value)
    touching = gaps <= 0.0
    starts = np.flatnonzero(touching & ~np.concatenate(([False], touching[:-1])))
    hits = [{"t": float(cut.times[n]), "front": "cutin", "rear": cut.k + 1} for n in starts]
    if hits:
        metrics.setdefault("collisions_detail", []).extend(hits)
        if isinstance(metrics.get("collisions"), list) and i < len(metrics["collisions"]):
            metrics["collisions"][i] += len(hits)
        metrics["follower_collisions_whole_run"] = int(metrics.get("follower_collisions_whole_run") or 0) + len(hits)


def hard_cells(names: Sequence[str] | None = None) -> list[HardCell]:
    """Every scenario (or those named), each with the layer on, then off."""
    chosen = SCENARIOS if names is None else tuple(BY_NAME[n] for n in names)
    return [HardCell("hard", note=s.label, scenario=s.name, safety=on) for s in chosen for on in (True, False)]


# -- the report --------------------------------------------------------------------------------------------------


def _per_run(run: dict[str, Any]) -> dict[str, Any]:
    m = run["metrics"]

    def low(key: str) -> float | None:
        vals = [v for v in (m.get(key) or []) if v is not None]
        return min(vals) if vals else None

    def high(key: str) -> float | None:
        vals = [v for v in (m.get(key) or []) if v is not None]
        return max(vals) if vals else None

    hits = [c for c in m.get("collisions_detail", []) if c.get("rear", 0) >= 2]
    ttcs = [v for v in (m.get("min_ttc") or []) if v is not None]
    return {"collided": bool(hits), "min_gap": low("min_gap"), "min_ttc": min(ttcs) if ttcs else None,
            "min_ps": low("min_ps"), "peak_decel": high("peak_decel"),
            "interventions": sum(m.get("safety_interventions") or [0]),
            "emergency": sum(m.get("safety_emergency_steps") or [0]), "min_slack": low("safety_min_slack"),
            "matched": sum((r or {}).get("match", 0) for r in m.get("safety_reasons") or []),
            "final_gap": low("final_standstill_gap"), "accel_range": high("accel_range"), "rms_jerk": high("rms_jerk"),
            "out_of_bounds": int(m.get("commands_out_of_bounds") or 0)}


def summary(doc: dict[str, Any], case: str = "hard") -> list[dict[str, Any]]:
    """Per (scenario, controller, layer): runs, runs with a follower collision, and the worst of each MOE. For
    another grid (``case="human"``, say) every run of it is one scenario, ``all``."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for run in doc["runs"]:
        if run.get("case") != case:
            continue
        key = (run["scenario"] if case == "hard" else "all", run["controller"],
               run.get("safety") or (doc.get("campaign") or {}).get("safety") or "on")
        groups.setdefault(key, []).append(_per_run(run))
    out = []
    for (scenario, ctrl, safety), rows in groups.items():
        def worst(key: str, fn: Callable[..., Any], rows: list[dict[str, Any]] = rows) -> Any:
            vals = [r[key] for r in rows if r[key] is not None]
            return fn(vals) if vals else None

        out.append({"scenario": scenario, "controller": ctrl, "safety": safety, "runs": len(rows),
                    "collided": sum(r["collided"] for r in rows), "min_gap": worst("min_gap", min),
                    "min_ttc": worst("min_ttc", min), "min_ps": worst("min_ps", min),
                    "peak_decel": worst("peak_decel", max), "interventions": worst("interventions", sum),
                    "emergency_steps": worst("emergency", sum), "matched_steps": worst("matched", sum),
                    "min_slack": worst("min_slack", min),
                    "final_standstill_gap": worst("final_gap", min), "accel_range": worst("accel_range", max),
                    "rms_jerk": worst("rms_jerk", max),
                    "out_of_bounds": worst("out_of_bounds", sum)})
    order = {s.name: i for i, s in enumerate(SCENARIOS)}
    out.sort(key=lambda r: (order.get(r["scenario"], 99), r["controller"] != "sdhl", r["safety"] != "on"))
    return out


TTC_EQUAL = 1e-3  # s: a mean min-TTC difference below this is "equal" (both collide: 0 s; far below a 0.1 s step)


def paired_min_ttc(doc: dict[str, Any]) -> list[dict[str, Any]]:
    """Per hard cell (scenario and layer): SDHL minus baseline in the run's minimum TTC (lower follower), paired by
    seed, from the campaign's aggregate (``min_ttc.min``, :func:`hil_sim.eval_stats.paired_difference`: mean
    difference with a Student-t 95 % CI). ``verdict`` is ``below`` when the whole CI is below 0 (SDHL's min TTC is
    lower), ``above`` when it is above 0, ``equal`` when the mean difference is under :data:`TTC_EQUAL`, ``below
    (n.s.)`` / ``above (n.s.)`` otherwise."""
    means: dict[tuple[str, str], float | None] = {}
    for e in doc.get("aggregate", []):
        if e.get("case") == "hard" and e.get("controller") in ("sdhl", "baseline"):
            means[(e["cell"], e["controller"])] = ((e.get("metrics") or {}).get(str(MIN_TTC.min)) or {}).get("mean")
    out = []
    for e in doc.get("aggregate", []):
        if e.get("case") != "hard" or e.get("controller") != "sdhl-baseline":
            continue
        p = (e.get("paired") or {}).get(str(MIN_TTC.min)) or {}
        diff, ci = p.get("mean_diff"), p.get("ci95")
        if diff is None:
            verdict = "no pairs"
        elif abs(diff) < TTC_EQUAL:
            verdict = "equal"
        elif ci and ci[0] is not None and ci[1] is not None and ci[1] < 0.0:
            verdict = "below"
        elif ci and ci[0] is not None and ci[1] is not None and ci[0] > 0.0:
            verdict = "above"
        else:
            verdict = "below (n.s.)" if diff < 0.0 else "above (n.s.)"
        out.append({"cell": e["cell"], "scenario": e.get("scenario"), "safety": e.get("safety"),
                    "n_pairs": p.get("n_pairs", 0), "sdhl_mean": means.get((e["cell"], "sdhl")),
                    "baseline_mean": means.get((e["cell"], "baseline")), "mean_diff": diff, "ci95": ci,
                    "verdict": verdict})
    order = {s.name: i for i, s in enumerate(SCENARIOS)}
    out.sort(key=lambda r: (order.get(r["scenario"], 99), r["safety"] != "on"))
    return out


def _f(x: Any, d: int = 2) -> str:
    return fmt_cell(x, d)


def report_lines(doc: dict[str, Any]) -> list[str]:
    camp = doc.get("campaign", {})
    rows = summary(doc)
    L = ["# SDHL-CACC evaluation: hard grid", "",
         f"{camp.get('runs_finished', len(doc['runs']))} runs, {camp.get('seeds')} seed(s) per cell and controller; "
         f"driver: {camp.get('driver', '?')}. Every scenario with the safety layer on and off "
         "(hil_sim/hard.py defines them; docs/safety.md discusses the results).", "",
         "Worst over the seeds: *collided* counts runs with a follower contact; min TTC in s; P_s from TTC; peak "
         "deceleration in m/s² (the comfort bound is 5); *interventions* and *emergency* are safety-layer steps "
         "(all runs, both followers), *matched* those where it braked with a predecessor braking beyond the comfort "
         "bound; *slack* the smallest certified worst-case margin above d0 (m); *stand gap* "
         "the smallest gap at the end when the platoon stands.", "",
         "| scenario | controller | layer | runs | collided | min gap (m) | min TTC (s) | min P_s | peak decel | "
         "interventions | emergency | matched | slack (m) | stand gap (m) |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['scenario']} | {r['controller']} | {r['safety']} | {r['runs']} | "
                 f"{'**' + str(r['collided']) + '**' if r['collided'] else '0'} | {_f(r['min_gap'])} | "
                 f"{_f(r['min_ttc'])} | {_f(r['min_ps'], 3)} | "
                 + " | ".join(_f(r[k]) for k in ("peak_decel", "interventions", "emergency_steps", "matched_steps",
                                                 "min_slack", "final_standstill_gap")) + " |")
    off = sorted({(r["scenario"], r["controller"]) for r in rows if r["safety"] == "off" and r["collided"]})
    on = sorted({(r["scenario"], r["controller"]) for r in rows if r["safety"] == "on" and r["collided"]})
    L += ["", "## Collisions", "",
          "With the layer **off**: " + ("; ".join(f"{s} ({c})" for s, c in off) if off else "none") + ".",
          "",
          "With the layer **on**: " + ("; ".join(f"{s} ({c})" for s, c in on) if on else "none") + ".", ""]
    ttc = paired_min_ttc(doc)
    if ttc:
        L += ["## Min TTC: SDHL against the baseline, paired by seed", "",
              "The run's minimum TTC (lower follower; a cut-in car's included), SDHL minus baseline over the seeds "
              "both ran, mean with a Student-t 95 % CI (wide with few seeds: t quantile 12.7 at 2). *below*: the "
              "whole CI is below 0, SDHL's min TTC is lower; *(n.s.)*: the CI contains 0.", "",
              "| scenario | layer | pairs | SDHL mean (s) | baseline mean (s) | SDHL − baseline (s) | 95 % CI | "
              "verdict |", "|---|---|---|---|---|---|---|---|"]
        for r in ttc:
            ci = r["ci95"]
            ci_s = f"[{_f(ci[0], 3)}, {_f(ci[1], 3)}]" if ci and ci[0] is not None else "–"
            verdict = f"**{r['verdict']}**" if r["verdict"].startswith("below") else r["verdict"]
            L.append(f"| {r['scenario']} | {r['safety']} | {r['n_pairs']} | {_f(r['sdhl_mean'])} | "
                     f"{_f(r['baseline_mean'])} | {_f(r['mean_diff'], 3)} | {ci_s} | {verdict} |")
        below = [f"{r['scenario']} ({r['safety']}, {r['verdict']})" for r in ttc if r["verdict"].startswith("below")]
        L += ["", "SDHL's min TTC is below the baseline's in: " + ("; ".join(below) if below else "no cell") + ".",
              ""]
    oob = sum(r["out_of_bounds"] or 0 for r in rows)
    L += [f"Commands outside their bounds ([a_emergency, a_max] for layer commands, [a_min, a_max] otherwise): {oob}.",
          ""]
    return L


def comparison_lines(docs: dict[str, dict[str, Any]], case: str = "hard") -> list[str]:
    """A Markdown table of several hard-grid campaigns side by side (e.g. ``{"hinge": doc, "cvar": doc}``): per
    scenario, layer and controller, each campaign's collided runs, min gap, min TTC, peak deceleration, layer
    interventions, accel range and RMS jerk (worst over the seeds, as in :func:`summary`)."""
    labels = list(docs)
    rows: dict[tuple[str, str, str], dict[str, dict[str, Any]]] = {}
    for label, doc in docs.items():
        for r in summary(doc, case):
            rows.setdefault((r["scenario"], r["safety"], r["controller"]), {})[label] = r
    cols = (("collided", "collided", 0), ("min gap", "min_gap", 2), ("min TTC", "min_ttc", 2),
            ("peak decel", "peak_decel", 2), ("interv.", "interventions", 0), ("accel range", "accel_range", 2),
            ("RMS jerk", "rms_jerk", 2))
    head = "| scenario | layer | controller | " + " | ".join(f"{c} ({'/'.join(labels)})" for c, _, _ in cols) + " |"
    L = [head, "|---|---|---|" + "---|" * len(cols)]
    order = {s.name: i for i, s in enumerate(SCENARIOS)}
    for key in sorted(rows, key=lambda k: (order.get(k[0], 99), k[1] != "on", k[2] != "sdhl")):
        cells = []
        for _, name, d in cols:
            vals = [rows[key].get(label, {}).get(name) for label in labels]
            cells.append(" / ".join("–" if v is None else (f"{v:.{d}f}" if d else str(v)) for v in vals))
        L.append(f"| {key[0]} | {key[1]} | {key[2]} | " + " | ".join(cells) + " |")
    return L


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil_sim.hard compare LABEL=metrics.json ...``: :func:`comparison_lines` of the campaigns."""
    import argparse
    import json

    ap = argparse.ArgumentParser(prog="python -m hil_sim.hard")
    sub = ap.add_subparsers(dest="cmd", required=True)
    cp = sub.add_parser("compare", help="hard-grid campaigns side by side (Markdown)")
    cp.add_argument("campaigns", nargs="+", metavar="LABEL=METRICS_JSON")
    cp.add_argument("--case", default="hard", help="the runs' grid: hard (per scenario, default) or e.g. human "
                                                   "(all its runs as one row per controller and layer)")
    args = ap.parse_args(argv)
    docs: dict[str, dict[str, Any]] = {}
    for item in args.campaigns:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            ap.error(f"campaign {item!r}: expected LABEL=path/to/metrics.json")
        try:
            docs[label] = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            ap.error(f"campaign {label}: cannot read {path}: {exc}")
    print("\n".join(comparison_lines(docs, args.case)))
    return 0


def write_hard_report(doc: dict[str, Any], out: Path) -> dict[str, Any]:
    """``report.md`` of a hard-grid campaign (no figures)."""
    out = Path(out)
    report = write_text_atomic(out / "report.md", "\n".join(report_lines(doc)) + "\n")
    return {"report": str(report), "figures": []}


if __name__ == "__main__":
    raise SystemExit(main())
