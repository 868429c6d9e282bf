"""Software-in-the-loop world of the SDHL-CACC platoon: background HV profiles, the stochastic human leader,
lagged follower dynamics, scenarios and the paper's measures of effectiveness.

The world knows nothing about the controller; followers are commanded through CAN frames (SIL) or a callable.
Importing this package loads numpy only (no matplotlib, no scipy).

Sub-packages by job (the old flat names ``hil_sim.<module>`` stay: each is an alias of the moved module):

- ``traffic``: profiles, vehicles, world, metrics -- the traffic and its measures of effectiveness;
- ``harness``: sil, faults, plant, state_stream -- the closed loop over CAN, fault injection, the HIL plant;
- ``campaigns``: evaluate, hard, eval_replay, replay, eval_stats, adaptation, corpus, fault_campaign -- many
  runs; run_metrics, the typed keys of a run's scalar metrics;
- ``reports``: report, calib_plots -- markdown and figures;
- ``calib``: calib_data, calib_sim, calibration, calib_family -- fitting the driver model;
- ``jobs``: the atomic writer, the progress bar and the process pool every campaign shares.
"""

from __future__ import annotations

from . import profiles, vehicles, world  # noqa: F401  (the old module names stay importable attributes)
from .traffic.profiles import (
    PAPER_GRID,
    BrakingProfile,
    OscillationProfile,
    PiecewiseAccelProfile,
    ReplayProfile,
    SampledProfile,
    Scenario,
    paper_scenarios,
)
from .traffic.vehicles import Follower, HumanLeader, ovm_equilibrium_gap, ovm_max_speed
from .traffic.world import (
    TRAJECTORY_COLUMNS,
    Collision,
    FollowerSensors,
    LeaderSensors,
    SimulationError,
    Trajectories,
    World,
    follower_vehicle,
)

__all__ = [
    "PAPER_GRID",
    "TRAJECTORY_COLUMNS",
    "BrakingProfile",
    "Collision",
    "Follower",
    "FollowerSensors",
    "HumanLeader",
    "LeaderSensors",
    "OscillationProfile",
    "PiecewiseAccelProfile",
    "ReplayProfile",
    "SampledProfile",
    "Scenario",
    "SimulationError",
    "Trajectories",
    "World",
    "follower_vehicle",
    "ovm_equilibrium_gap",
    "ovm_max_speed",
    "paper_scenarios",
]
