"""Closed-loop controller inputs for benchmarking: what each follower's step actually sees in use.

A profile of the compiled step on a few hand-made states would measure one active set over and over; in the
loop the hinge switches on and off, inputs hit their bounds during braking and the tree's shape follows the
leader's state. :func:`record_stream` runs scenarios of the paper's grid (a Case 1 oscillation and a Case 2
braking by default) closed loop in the :class:`~hil_sim.world.World`, calling the controller's public step
directly (no CAN), and records every :class:`~sdhl_runtime.state.ControllerInput` it was given, in order. Replaying
that stream through any solver (another tree size, a peer QP solver) reproduces the inputs of real use.

How each follower's input is built from the world's sensor views (``sdhl solve`` contract, DESIGN.md):

* ego: its own speed and acceleration; leader (broadcast): speed, acceleration, radar gap and range rate to the
  background HV; ``gap_to_ego`` = :meth:`World.gap_to_leader`;
* predecessor: the vehicle in front (the leader for follower 1), its speed and acceleration and the ego's radar
  gap to it; for follower k >= 2 also its plan: the predecessor's U from the previous step, shifted by one so
  that entry 0 is the acceleration planned for the current step, and cut to the :data:`PLAN_LENGTH` values one
  CAN frame carries (not quantised: the stream is for timing and agreement checks, not for CAN fidelity).

The controller is any object with ``step(ControllerInput) -> result`` whose result has ``u0`` and ``U`` (e.g.
:class:`sdhl_runtime.solver.Controller`); one instance per follower, so per-instance state (if a solver had
any) is not shared between followers.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.state import ControllerInput

from ..traffic.profiles import Scenario
from ..traffic.world import LEADER, World, follower_vehicle

# Planned accelerations one VehiclePlan frame carries (can_dbc.messages.PLAN_LENGTH; not imported, so that
# this module does not pull the CAN stack into a benchmark).
PLAN_LENGTH = 4

# The two scenarios of the default stream: one of each case of Table 1, mid-grid, with a short settle so the
# stream is mostly manoeuvre rather than equilibrium.
DEFAULT_SETTLE = 5.0
DEFAULT_DURATION = 30.0


class _StepResult(Protocol):
    u0: float
    U: Sequence[float]


class StepController(Protocol):
    def step(self, s: ControllerInput) -> _StepResult: ...


@dataclass(frozen=True)
class StateStream:
    """Recorded controller inputs in the order they were solved, with the scenario each one came from."""

    states: tuple[ControllerInput, ...]
    scenario: tuple[str, ...]  # per state: Scenario.name
    scenarios: tuple[Scenario, ...]

    def __len__(self) -> int:
        return len(self.states)

    def subset(self, k: int) -> tuple[ControllerInput, ...]:
        """``k`` states spread evenly over the whole stream (every scenario and phase), in stream order."""
        n = len(self.states)
        if k >= n:
            return self.states
        if k <= 0:
            return ()
        return tuple(self.states[(i * n) // k] for i in range(k))


def default_scenarios(duration: float = DEFAULT_DURATION, seed: int = 0, n_followers: int = 2,
                      settle: float = DEFAULT_SETTLE) -> tuple[Scenario, ...]:
    """Case 1 (oscillation +-2 m/s^2 by +-2 m/s) and Case 2 (braking at -5 m/s^2 by 4 m/s)."""
    return (
        Scenario(1, 2.0, 2.0, duration=duration, seed=seed, n_followers=n_followers, settle=settle),
        Scenario(2, -5.0, 4.0, duration=duration, seed=seed, n_followers=n_followers, settle=settle),
    )


def follower_input(world: World, k: int, plan: Sequence[float] = ()) -> ControllerInput:
    """Follower k's controller input from the world's sensor views (see the module docstring)."""
    lead = world.leader_sensors()
    ego = world.follower_sensors(k)
    front = follower_vehicle(k) - 1  # vehicle index of the predecessor (LEADER for k = 1)
    return ControllerInput(
        follower_index=k,
        v=ego.speed,
        a=ego.accel,
        v_leader=lead.speed,
        a_leader=lead.accel,
        gap_to_leader=world.gap_to_leader(k),
        leader_radar_gap=lead.radar_gap,
        leader_range_rate=lead.radar_range_rate,
        v_pred=world.speed(front),
        a_pred=world.accel(front),
        gap_pred=ego.radar_gap,
        pred_plan=tuple(plan) if front != LEADER else (),
    )


def run_closed_loop(scenario: Scenario, controllers: Sequence[StepController],
                    config: SdhlConfig | None = None,
                    on_state: Callable[[ControllerInput], None] | None = None) -> list[ControllerInput]:
    """Run ``scenario`` with ``controllers[k - 1]`` driving follower k; return every input, in order.

    Within a step the followers are solved front to back; follower k >= 2 gets its predecessor's plan from the
    previous step (a broadcast frame is one period old when it is used).
    """
    world = World.from_scenario(scenario, config=config)
    if len(controllers) != world.n_followers:
        raise ValueError(f"need one controller per follower: {world.n_followers}, got {len(controllers)}")
    states: list[ControllerInput] = []

    def record(s: ControllerInput) -> None:
        states.append(s)
        if on_state is not None:
            on_state(s)

    run_world(world, controllers, record)
    return states


def run_world(world: World, controllers: Sequence[StepController],
              record: Callable[[ControllerInput], None]) -> None:
    """Step ``world`` to its end with ``controllers[k - 1]`` driving follower k (the loop of
    :func:`run_closed_loop`, on a world built by the caller, e.g. one with a recorded leader)."""
    nf = world.n_followers
    plans: list[tuple[float, ...]] = [()] * (nf + 1)  # plans[k]: follower k's last U, shifted to now
    while not world.done:
        commands: dict[int, float] = {}
        new_plans: list[tuple[float, ...]] = [()] * (nf + 1)
        for k in range(1, nf + 1):
            s = follower_input(world, k, plans[k - 1] if k >= 2 else ())
            record(s)
            r = controllers[k - 1].step(s)
            commands[k] = r.u0
            new_plans[k] = tuple(float(u) for u in r.U[1:1 + PLAN_LENGTH])
        plans = new_plans
        world.step(commands)


def record_stream(make_controller: Callable[[], StepController], scenarios: Sequence[Scenario] | None = None,
                  config: SdhlConfig | None = None) -> StateStream:
    """Record the controller inputs of ``scenarios`` (default :func:`default_scenarios`) run closed loop.

    ``make_controller()`` is called once per follower and scenario, so every follower has its own instance.
    """
    scenarios = tuple(scenarios) if scenarios is not None else default_scenarios()
    states: list[ControllerInput] = []
    names: list[str] = []
    for sc in scenarios:
        ctrls = [make_controller() for _ in range(sc.n_followers)]
        got = run_closed_loop(sc, ctrls, config=config)
        states.extend(got)
        names.extend([sc.name] * len(got))
    return StateStream(tuple(states), tuple(names), scenarios)
