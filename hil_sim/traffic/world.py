"""The SIL world: background HV (vehicle 0), human leader (1) and N automated followers (k + 1 for follower k).

The world knows nothing about the controller: each step takes one acceleration command per follower (from CAN
frames or a callable, wired elsewhere) and exposes what the vehicles' sensors would measure. Positions are
front-bumper positions along the road; the radar gap of vehicle i is ``x[i-1] - x[i] - vehicle_length`` and its
range rate ``v[i-1] - v[i]``; the gap from follower k to the leader (``h_L`` in the config's distance convention)
is ``x[1] - vehicle_length - x[k+1]``.

Initial state: equilibrium at the profile's initial speed ``v``, every acceleration 0, followers ``desired_gap``
apart, and the leader at the driver model's equilibrium gap ``s*`` with ``v_op(s*) = v`` (closed form, see
:func:`hil_sim.vehicles.ovm_equilibrium_gap`), unless ``leader_gap`` is given (e.g. for a replay from standstill,
where ``s* = 0``). The leader's front bumper starts at x = 0.

Time stepping: every vehicle advances from the state at ``t_n`` simultaneously -- the leader's driver model sees
its gap at ``t_n``, each follower holds its command over ``[t_n, t_{n+1})``. Gaps are checked after each step; a
gap <= 0 is recorded as a :class:`Collision` (once per contact, at its first sample) and the simulation goes on
with the vehicles overlapping, so one run yields every MOE. Contacts that open and close between two samples are
not seen.

History is written into arrays preallocated for ``duration / dt`` steps; :meth:`World.trajectories` returns the
table ``t, vehicle, role, x, v, a, gap, u, mode`` of ``sdhl sil``. Row ``n`` holds the state at ``t_n`` and the
command (and controller mode) applied from ``t_n``; the last row has no command.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sdhl_runtime.config import DriverModel, SdhlConfig
from sdhl_runtime.errors import ConfigError, SdhlError

from .profiles import PiecewiseAccelProfile, Scenario
from .vehicles import LEADER_ACCEL_LIMITS, Follower, HumanLeader, ovm_equilibrium_gap


def simulated_human(config: SdhlConfig) -> DriverModel:
    """The driver model of the simulated human leader for ``config`` (see ``World``)."""
    return config.driver if config.driver.model == "paper" else DriverModel()

FloatArray = NDArray[np.float64]

ROLE_BACKGROUND = "background_hv"
ROLE_LEADER = "leader"
ROLE_FOLLOWER = "follower"
BACKGROUND = 0  # vehicle index of the background HV
LEADER = 1  # vehicle index of the platoon leader

TRAJECTORY_COLUMNS = ("t", "vehicle", "role", "x", "v", "a", "gap", "u", "mode")


class SimulationError(SdhlError):
    """The world was driven wrongly: a missing or non-finite command, or a step past its preallocated end."""

    exit_code = 1


def follower_vehicle(k: int) -> int:
    """Vehicle index of follower k (1-based)."""
    return k + 1


@dataclass(frozen=True)
class Collision:
    """First sample at which vehicle ``rear``'s gap to vehicle ``front`` was <= 0."""

    t: float
    step: int
    front: int
    rear: int
    gap: float


@dataclass(frozen=True)
class LeaderSensors:
    """What the leader (CHV) measures and broadcasts: own state and radar to the background HV."""

    position: float
    speed: float
    accel: float
    radar_gap: float
    radar_range_rate: float  # v_background - v_leader


@dataclass(frozen=True)
class FollowerSensors:
    """Follower k's own sensors: speed, acceleration, position and radar to its predecessor."""

    position: float
    speed: float
    accel: float
    radar_gap: float
    radar_range_rate: float  # v_predecessor - v_own


@dataclass(frozen=True)
class Trajectories:
    """Recorded history, arrays of shape ``(n_rows, n_vehicles)`` (``t``: ``(n_rows,)``).

    ``gap`` is NaN for the background HV; ``u`` is NaN and ``mode`` None for human-driven cars and in the last row.
    """

    t: FloatArray
    x: FloatArray
    v: FloatArray
    a: FloatArray
    gap: FloatArray
    u: FloatArray
    mode: NDArray[np.object_]
    roles: tuple[str, ...]

    @property
    def n_followers(self) -> int:
        return len(self.roles) - 2

    def follower(self, k: int) -> int:
        """Column of follower k."""
        return follower_vehicle(k)

    def rows(
        self,
    ) -> Iterator[tuple[float, int, str, float, float, float, float | None, float | None, str | None]]:
        """One row per step and vehicle in :data:`TRAJECTORY_COLUMNS` order; None where a field is empty."""
        for n in range(self.t.size):
            t = float(self.t[n])
            for i, role in enumerate(self.roles):
                gap = float(self.gap[n, i])
                u = float(self.u[n, i])
                yield (
                    t,
                    i,
                    role,
                    float(self.x[n, i]),
                    float(self.v[n, i]),
                    float(self.a[n, i]),
                    None if math.isnan(gap) else gap,
                    None if math.isnan(u) else u,
                    self.mode[n, i],
                )


class World:
    """Background HV + human leader + ``n_followers`` lagged followers, stepped at ``config.vehicle.dt``.

    ``seed`` seeds the leader's noise (``numpy.random.default_rng(seed)``); two worlds built alike and given the
    same commands produce identical histories.
    """

    def __init__(
        self,
        profile: PiecewiseAccelProfile,
        n_followers: int,
        *,
        config: SdhlConfig | None = None,
        seed: int = 0,
        duration: float | None = None,
        leader_gap: float | None = None,
        leader_accel_limits: tuple[float, float] = LEADER_ACCEL_LIMITS,
        plant_tau_a: float | Sequence[float] | None = None,
    ) -> None:
        if (
            isinstance(n_followers, bool)
            or not isinstance(n_followers, (int, np.integer))
            or not 1 <= n_followers <= 8
        ):
            raise ConfigError("n_followers", f"must be an integer in [1, 8], got {n_followers!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError("seed", f"must be a non-negative integer, got {seed!r}")
        config = config or SdhlConfig()
        veh = config.vehicle
        self.config = config
        # The simulated human leader is the stochastic OVM of eq. 11 (HumanLeader samples that model only): the
        # controller's own driver parameters when its model is that OVM (the paper's set-up), else Table 2's -- a
        # controller with another leader model (fvdm, ou_fvdm: `--driver-params calibrated`) meets the same human
        # as the paper's controller, so the grids compare controllers, not scenarios.
        self.leader_model = simulated_human(config)
        self.profile = profile
        self.seed = int(seed)
        self.dt = veh.dt
        self.vehicle_length = veh.vehicle_length
        self.n_followers = int(n_followers)
        self.n_vehicles = self.n_followers + 2
        duration = profile.duration if duration is None else float(duration)
        if not math.isfinite(duration) or duration < self.dt:
            raise ConfigError("duration", f"must be >= dt = {self.dt} s, got {duration}")
        self.n_steps = round(duration / self.dt)

        v0 = profile.initial_speed
        if leader_gap is None:
            gap0 = ovm_equilibrium_gap(self.leader_model, v0)
            if gap0 <= 0.0:
                raise ConfigError(
                    "leader_gap",
                    f"the driver model's equilibrium gap at {v0} m/s is {gap0} m (cars at rest touch): give leader_gap",
                )
        else:
            gap0 = float(leader_gap)
            if not math.isfinite(gap0) or gap0 <= 0.0:
                raise ConfigError("leader_gap", f"must be a finite gap > 0 m, got {leader_gap!r}")
        self.initial_leader_gap = gap0

        # The background HV follows its profile exactly; precomputing it on the grid makes its step a lookup.
        L = self.vehicle_length
        sampled = profile.sample(self.dt, self.n_steps)
        x_bg0 = gap0 + L
        self._bg_x: list[float] = (x_bg0 + sampled.distance).tolist()
        self._bg_v: list[float] = sampled.speed.tolist()
        self._bg_a: list[float] = sampled.accel.tolist()

        self.leader = HumanLeader(
            self.leader_model,
            self.dt,
            np.random.default_rng(self.seed),
            0.0,
            v0,
            0.0,
            accel_limits=leader_accel_limits,
        )
        # The followers' true actuator lag: the model's (config) unless ``plant_tau_a`` says otherwise (one value
        # for all, or one per follower).
        if plant_tau_a is None or isinstance(plant_tau_a, (int, float)):
            taus: list[float | None] = [plant_tau_a] * self.n_followers  # type: ignore[list-item]
        else:
            taus = [float(x) for x in plant_tau_a]
            if len(taus) != self.n_followers:
                raise ConfigError("plant_tau_a", f"needs one lag per follower ({self.n_followers}), got {len(taus)}")
        self.followers: tuple[Follower, ...] = tuple(
            Follower(veh, -k * (veh.desired_gap + L), v0, tau_a=taus[k - 1]) for k in range(1, self.n_followers + 1)
        )
        self._n = 0
        self.collisions: list[Collision] = []
        self._in_contact = [False] * self.n_vehicles

        rows, nv = self.n_steps + 1, self.n_vehicles
        self._hx = np.full((rows, nv), np.nan)
        self._hv = np.full((rows, nv), np.nan)
        self._ha = np.full((rows, nv), np.nan)
        self._hgap = np.full((rows, nv), np.nan)
        self._hu = np.full((rows, nv), np.nan)
        self._hmode = np.full((rows, nv), None, dtype=object)
        self._t = np.arange(rows, dtype=float) * self.dt
        self._roles = (ROLE_BACKGROUND, ROLE_LEADER) + (ROLE_FOLLOWER,) * self.n_followers
        self._x = [0.0] * nv
        self._v = [0.0] * nv
        self._a = [0.0] * nv
        self._gap = [math.nan] * nv
        self._sync_state()
        self._record()

    @classmethod
    def from_scenario(cls, scenario: Scenario, config: SdhlConfig | None = None, **kwargs: object) -> World:
        """A world for one :class:`~hil_sim.profiles.Scenario` (its profile, followers, seed and duration)."""
        return cls(
            scenario.profile(),
            scenario.n_followers,
            config=config,
            seed=scenario.seed,
            duration=scenario.duration,
            **kwargs,  # type: ignore[arg-type]
        )

    # -- state -----------------------------------------------------------------------------------------------

    @property
    def step_index(self) -> int:
        return self._n

    @property
    def t(self) -> float:
        return self._n * self.dt

    @property
    def done(self) -> bool:
        return self._n >= self.n_steps

    def position(self, vehicle: int) -> float:
        return self._x[vehicle]

    def speed(self, vehicle: int) -> float:
        return self._v[vehicle]

    def accel(self, vehicle: int) -> float:
        return self._a[vehicle]

    def gap(self, vehicle: int) -> float:
        """Radar gap (bumper to bumper) of ``vehicle`` (>= 1) to the vehicle in front."""
        if vehicle < 1:
            raise ConfigError("vehicle", f"the background HV (0) has no predecessor; got {vehicle}")
        return self._gap[vehicle]

    def range_rate(self, vehicle: int) -> float:
        """Radar range rate of ``vehicle`` (>= 1): v_front - v_own (> 0 when the gap opens)."""
        if vehicle < 1:
            raise ConfigError("vehicle", f"the background HV (0) has no predecessor; got {vehicle}")
        return self._v[vehicle - 1] - self._v[vehicle]

    def gap_to_leader(self, k: int) -> float:
        """h_L of follower k: its front bumper to the leader's rear bumper (config distance convention)."""
        return self._x[LEADER] - self.vehicle_length - self._x[follower_vehicle(k)]

    def leader_sensors(self) -> LeaderSensors:
        return LeaderSensors(
            position=self._x[LEADER],
            speed=self._v[LEADER],
            accel=self._a[LEADER],
            radar_gap=self._gap[LEADER],
            radar_range_rate=self._v[BACKGROUND] - self._v[LEADER],
        )

    def follower_sensors(self, k: int) -> FollowerSensors:
        i = follower_vehicle(k)
        return FollowerSensors(
            position=self._x[i],
            speed=self._v[i],
            accel=self._a[i],
            radar_gap=self._gap[i],
            radar_range_rate=self._v[i - 1] - self._v[i],
        )

    def use_recorded_leader(self, speeds: Sequence[float], accels: Sequence[float],
                             gaps: Sequence[float]) -> RecordedLeader:
        """Replace the leader by a record: at step ``n`` its speed is ``speeds[n]``, its broadcast acceleration
        ``accels[n]`` and its position the one that makes its radar gap to the background HV ``gaps[n]`` (so its range
        rate is the background HV's speed minus ``speeds[n]``). One sample per world step, ``n_steps + 1`` of them.

        Call it on a fresh world (step 0): the initial state and the first history row are redone with the record.
        """
        if self._n != 0:
            raise SimulationError(f"use_recorded_leader: the world is at step {self._n}; call it before stepping")
        rows = self.n_steps + 1
        if not len(speeds) == len(accels) == len(gaps) == rows:
            raise ConfigError("recorded leader", f"need {rows} samples (n_steps + 1) of speed, accel and gap; got "
                                                 f"{len(speeds)}, {len(accels)}, {len(gaps)}")
        g = np.asarray(gaps, dtype=float)
        if not np.all(np.isfinite(g)) or g.min() <= 0.0:
            bad = int(np.argmax(~np.isfinite(g) | (g <= 0.0)))
            raise ConfigError("recorded leader gap", f"must be finite and > 0 m; got {g[bad]} at sample {bad}")
        positions = np.asarray(self._bg_x[:rows], dtype=float) - self.vehicle_length - g
        leader = RecordedLeader(speeds, accels, positions)
        self.leader = leader  # type: ignore[assignment]
        self.initial_leader_gap = float(g[0])
        self.collisions = []
        self._in_contact = [False] * self.n_vehicles
        self._sync_state()
        self._record()
        return leader

    # -- stepping --------------------------------------------------------------------------------------------

    def step(self, commands: Mapping[int, float], modes: Mapping[int, str] | None = None) -> None:
        """Advance one ``dt``. ``commands[k]`` is follower k's acceleration command (k = 1 .. n_followers).

        Every follower needs a finite command; an unknown key, a missing or non-finite command, or a step past
        the preallocated duration raises :class:`SimulationError`. ``modes`` optionally records the controller
        mode of each follower for the trajectories table.
        """
        n = self._n
        if n >= self.n_steps:
            raise SimulationError(f"world is at its end (t = {self.t:.6g} s, {self.n_steps} steps)")
        nf = self.n_followers
        if len(commands) != nf:
            extra = sorted(set(commands) - set(range(1, nf + 1)))
            missing = sorted(set(range(1, nf + 1)) - set(commands))
            raise SimulationError(
                f"commands: need one per follower 1..{nf}; missing {missing}, unknown {extra}"
            )
        us = [0.0] * nf
        for k in range(1, nf + 1):
            try:
                u = float(commands[k])
            except KeyError:
                raise SimulationError(f"commands[{k}]: missing (need one per follower 1..{nf})") from None
            if not math.isfinite(u):
                raise SimulationError(f"commands[{k}]: must be finite, got {u!r}")
            us[k - 1] = u
        self._hu[n, 2:] = us
        if modes is not None:
            hm = self._hmode[n]
            for k, mode in modes.items():
                hm[follower_vehicle(k)] = mode
        # Everyone moves from the state at t_n: the leader's driver sees its gap at t_n.
        self.leader.step(self._gap[LEADER])
        followers = self.followers
        for k in range(nf):
            followers[k].step(us[k])
        self._n = n + 1
        self._sync_state()
        self._record()

    def run(self, policy: Callable[[World], Mapping[int, float]], n_steps: int | None = None) -> None:
        """Step ``n_steps`` times (default: to the end), asking ``policy(world)`` for the commands each step."""
        remaining = self.n_steps - self._n if n_steps is None else int(n_steps)
        for _ in range(remaining):
            self.step(policy(self))

    def _sync_state(self) -> None:
        n = self._n
        x, v, a, gap = self._x, self._v, self._a, self._gap
        x[0], v[0], a[0] = self._bg_x[n], self._bg_v[n], self._bg_a[n]
        lead = self.leader
        x[1], v[1], a[1] = lead.position, lead.speed, lead.accel
        i = 2
        for f in self.followers:
            x[i], v[i], a[i] = f.position, f.speed, f.accel
            i += 1
        L = self.vehicle_length
        contact = self._in_contact
        for i in range(1, self.n_vehicles):
            g = x[i - 1] - x[i] - L
            gap[i] = g
            if g <= 0.0:
                if not contact[i]:
                    contact[i] = True
                    self.collisions.append(Collision(t=n * self.dt, step=n, front=i - 1, rear=i, gap=g))
            else:
                contact[i] = False

    def _record(self) -> None:
        n = self._n
        self._hx[n] = self._x
        self._hv[n] = self._v
        self._ha[n] = self._a
        self._hgap[n] = self._gap

    # -- output ----------------------------------------------------------------------------------------------

    def rows(
        self, start: int = 0, stop: int | None = None
    ) -> Iterator[tuple[float, int, str, float, float, float, float | None, float | None, str | None]]:
        """Rows ``start .. stop - 1`` of the trajectory table (default: to the current step), without copying the
        history; the same tuples as :meth:`Trajectories.rows` (for writing the table as the run goes)."""
        stop = self._n + 1 if stop is None else min(stop, self._n + 1)
        for n in range(max(start, 0), stop):
            t = float(self._t[n])
            for i, role in enumerate(self._roles):
                gap = float(self._hgap[n, i])
                u = float(self._hu[n, i])
                yield (t, i, role, float(self._hx[n, i]), float(self._hv[n, i]), float(self._ha[n, i]),
                       None if math.isnan(gap) else gap, None if math.isnan(u) else u, self._hmode[n, i])

    def trajectories(self) -> Trajectories:
        """The history up to now (copies), rows 0 .. step_index."""
        rows = self._n + 1
        return Trajectories(
            t=self._t[:rows].copy(),
            x=self._hx[:rows].copy(),
            v=self._hv[:rows].copy(),
            a=self._ha[:rows].copy(),
            gap=self._hgap[:rows].copy(),
            u=self._hu[:rows].copy(),
            mode=self._hmode[:rows].copy(),
            roles=self._roles,
        )


class RecordedLeader:
    """A platoon leader that replays a record instead of driving the stochastic model.

    The world asks its leader to ``step(radar_gap)`` like :class:`hil_sim.vehicles.HumanLeader`; this one ignores
    the gap and moves to the next sample: the recorded speed, the recorded (broadcast) acceleration and a position.
    The position is given, not integrated from the speed: :meth:`World.use_recorded_leader` puts the leader at the
    recorded radar gap behind the background HV, because integrating a GNSS speed drifts the gap over a long
    record (negative on AstaZero pair 2). Past the last sample the leader holds it.
    """

    __slots__ = ("accel", "accels", "n", "position", "positions", "speed", "speeds")

    def __init__(self, speeds: Sequence[float], accels: Sequence[float], positions: Sequence[float]) -> None:
        if not len(speeds) == len(accels) == len(positions) or len(speeds) == 0:
            raise ConfigError("recorded leader", f"need equal, non-empty speeds, accelerations and positions; got "
                                                 f"{len(speeds)}, {len(accels)}, {len(positions)}")
        self.speeds = [float(v) for v in speeds]
        self.accels = [float(a) for a in accels]
        self.positions = [float(x) for x in positions]
        for name, values in (("speed", self.speeds), ("accel", self.accels), ("position", self.positions)):
            bad = [i for i, v in enumerate(values) if not math.isfinite(v)]
            if bad:
                raise ConfigError(f"recorded leader {name}", f"non-finite value at sample {bad[0]}")
        if min(self.speeds) < 0.0:
            raise ConfigError("recorded leader speed", f"negative speed {min(self.speeds)} m/s")
        self.n = 0
        self.position = self.positions[0]
        self.speed = self.speeds[0]
        self.accel = self.accels[0]

    def step(self, radar_gap: float) -> None:
        n = self.n = min(self.n + 1, len(self.speeds) - 1)
        self.position = self.positions[n]
        self.speed = self.speeds[n]
        self.accel = self.accels[n]
