"""Replay a real leader's speed trace as the background HV (``sdhl sil --replay PAIR_ID --data CSV``).

The background HV drives exactly the recorded speed of the pair's *leader*; the platoon's human leader (the
stochastic driver model) follows it, starting where the recorded *follower* was: the recorded initial gap,
so a record that starts at standstill, where the model's equilibrium gap is zero, still starts sensibly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from sdhl_runtime.errors import ConfigError

from .calib_data import load_pairs
from .profiles import ReplayProfile


def replay_profile(paths: Sequence[str | Path], pair_id: int, duration: float | None = None) -> ReplayProfile:
    """The pair's leader speed as a profile (cut to ``duration`` seconds), with ``leader_gap`` set."""
    pair = load_pairs(paths, [pair_id])[0]
    n = pair.n
    if duration is not None:
        if not duration > 0:
            raise ConfigError("--duration", f"must be > 0, got {duration}")
        n = min(n, int(round(duration / pair.dt)) + 1)
    if n < 2:
        raise ConfigError("--replay", f"pair {pair_id} has fewer than 2 samples in {duration} s")
    profile = ReplayProfile(pair.v_leader[:n], pair.dt, name=f"replay_pair{pair_id}")
    gap0 = float(pair.gap[0])
    if not gap0 > 0.5:
        raise ConfigError("--replay", f"pair {pair_id} starts with a gap of {gap0:.2f} m; need > 0.5 m")
    profile.leader_gap = gap0  # type: ignore[attr-defined]
    return profile
