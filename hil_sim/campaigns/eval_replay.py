"""The ``replay`` grid of ``sdhl evaluate``: the background HV replays a real front vehicle's speed.

Each cell is a window of one recorded pair from ``shared/data`` (see its README); the background HV drives the
pair's ``v_leader`` (the real front car), the platoon's human leader follows it with the stochastic driver
model, and the seeds vary the leader's noise as in the paper grid. The windows were picked from
``pairs_index.csv`` and the README's list of braking events for what the controllers must handle: human
oscillations near the paper's 17 m/s, congested stop-and-go, and the hardest real braking. Speeds above the
driver model's top speed (``v0/2 (1 + tanh alpha)`` = 19.55 m/s with the paper's parameters) are avoided: the
leader could not follow them, so the platoon would just fall behind.

The raw GNSS speed is replayed as it is (no smoothing): the leader only sees it through its radar gap, which
integrates the speed. Before the window the trace holds its first sample for the settle time, so the platoon
starts in equilibrium at that speed and the settle period (excluded from the metrics) is not part of the record.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sdhl_runtime.errors import ConfigError

DATA_FILES = (
    "openacc_astazero_human_pairs.csv",
    "ngsim_i80_precise_pairs.csv",
    "openacc_zalazone_dynamic_perturbation_pairs.csv",
)


@dataclass(frozen=True)
class ReplayWindow:
    """Seconds ``[start, end)`` from the first sample of pair ``pair`` (``end`` None: to the end of the record)."""

    pair: int
    start: float
    end: float | None
    why: str


REPLAY_WINDOWS: tuple[ReplayWindow, ...] = (
    ReplayWindow(2, 100.0, 160.0, "AstaZero, human front car cruising at 15.5-17.5 m/s (near the paper's 17 m/s)"),
    ReplayWindow(54, 0.0, None, "NGSIM I-80, congested oscillation 5.6-10 m/s without stopping, -2.7 m/s^2"),
    ReplayWindow(56, 0.0, None, "NGSIM I-80, braking at -3.4 m/s^2 from 12 to 1.6 m/s and back"),
    ReplayWindow(95, 0.0, None, "NGSIM I-80, stop-and-go, braking -3.5 m/s^2 (README braking table)"),
    ReplayWindow(72, 0.0, None, "NGSIM I-80, braking -3.2 m/s^2 to standstill"),
    ReplayWindow(166, 440.0, 500.0, "ZalaZone head car, third braking 11.1 -> 4.4 m/s at -3.3 m/s^2"),
    ReplayWindow(167, 300.0, 360.0, "ZalaZone ACC car, braking 11.1 -> 5 m/s, peak -4.1 m/s^2 (hardest real event)"),
)


@dataclass(frozen=True)
class ReplayTrace:
    """The front-vehicle speed samples of one window, at ``dt``."""

    window: ReplayWindow
    dt: float
    speeds: tuple[float, ...]
    source: str

    @property
    def duration(self) -> float:
        return (len(self.speeds) - 1) * self.dt


def default_data_dir() -> Path:
    """``shared/data`` beside the checkout (``<checkout>/../shared/data``)."""
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def data_files(paths: Sequence[Path] | None, names: Sequence[str] = DATA_FILES) -> list[Path]:
    """CSV files from ``--data`` (files, or folders holding the shared data's pair files ``names``)."""
    roots = list(paths) if paths else [default_data_dir()]
    files: list[Path] = []
    for p in roots:
        if p.is_dir():
            found = [p / name for name in names if (p / name).exists()]
            if not found:
                raise ConfigError("--data", f"{p} holds none of {', '.join(names)}")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise ConfigError("--data", f"{p} does not exist")
    return files


def load_traces(paths: Sequence[Path] | None, windows: Sequence[ReplayWindow] = REPLAY_WINDOWS) -> list[ReplayTrace]:
    """The speed trace of every window, read with :func:`hil_sim.calib_data.load_pairs` (strict validation)."""
    from ..calib.calib_data import load_pairs  # lazy: scipy

    files = data_files(paths)
    pairs = {p.pair_id: p for p in load_pairs(files, [w.pair for w in windows])}
    traces = []
    for w in windows:
        p = pairs[w.pair]
        t = p.t - p.t[0]
        end = p.duration if w.end is None else w.end
        keep = (t >= w.start - 1e-9) & (t < end - 1e-9 if w.end is not None else t <= end + 1e-9)
        v = np.asarray(p.v_leader[keep], dtype=float)
        if v.size < 2:
            raise ConfigError("--data", f"pair {w.pair}: window {w.start}-{end} s holds {v.size} samples")
        traces.append(ReplayTrace(w, p.dt, tuple(round(float(x), 4) for x in v), p.source))
    return traces
