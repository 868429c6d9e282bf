"""Software-in-the-loop world of the SDHL-CACC platoon: background HV profiles, the stochastic human leader,
lagged follower dynamics, scenarios and the paper's measures of effectiveness.

The world knows nothing about the controller; followers are commanded through CAN frames (SIL) or a callable.
Importing this package loads numpy only (no matplotlib, no scipy).
"""

from __future__ import annotations

from .profiles import (
    PAPER_GRID,
    BrakingProfile,
    OscillationProfile,
    PiecewiseAccelProfile,
    ReplayProfile,
    SampledProfile,
    Scenario,
    paper_scenarios,
)
from .vehicles import Follower, HumanLeader, ovm_equilibrium_gap, ovm_max_speed
from .world import (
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
