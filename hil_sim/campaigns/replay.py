"""Replay a real leader's speed trace as the background HV (``sdhl sil --replay PAIR_ID --data CSV``).

The background HV drives exactly the recorded speed of the pair's *leader*; the platoon's human leader (the
stochastic driver model) follows it, starting where the recorded *follower* was: the recorded initial gap,
so a record that starts at standstill, where the model's equilibrium gap is zero, still starts sensibly.

The human grid (``sdhl evaluate --grid human``, :class:`HumanWindow`) turns it around: the pair's recorded
*follower* is the platoon leader, replayed exactly (:meth:`hil_sim.world.World.use_recorded_leader`), and the
recorded *leader* is the background HV. Over the settle before the record the leader holds its first recorded
speed, and the automated followers start at the desired gap at that speed. The background HV starts at that speed
too and, over the settle's last seconds, moves smoothly to the front car's first recorded speed, with the leader's
gap following from both motions so that it is the first recorded gap when the record starts (:meth:`HumanWindow.
lead_in`): every frame the leader sends over the settle and into the record is then self-consistent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from sdhl_runtime.errors import ConfigError

from ..calib.calib_data import Pair, load_pairs
from ..traffic.profiles import ReplayProfile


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


# -- the human grid (``sdhl evaluate --grid human``) --------------------------------------------------------------

DEFAULT_HUMAN_WINDOW = 300.0  # s: a longer record is cut into windows of this length
MIN_HUMAN_WINDOW = 30.0  # s: a shorter tail is merged into the window before it
LEAD_IN_S = 5.0  # s: the settle's last seconds, over which the background HV moves to the front car's speed
# The lead-in's version, in the human cells' fingerprints: 1 is HumanWindow.lead_in. Before it (no version), the
# background HV held the leader's speed over the settle and stepped to the front car's at the record's start, and
# the leader's frames there failed the followers' plausibility check (3-4 steps of ACC in 44 of 153 windows).
LEAD_IN_VERSION = 1


@dataclass(frozen=True)
class HumanWindow:
    """Seconds ``[start, start + duration]`` of one recorded pair, as the human grid drives it: the pair's leader
    is the background HV (``v_front``), its follower the platoon leader (``v_lead``, ``a_lead``, radar ``gap``)."""

    pair: int
    start: float
    dt: float
    source: str  # the CSV file's stem, e.g. ngsim_i80_precise_pairs
    v_front: tuple[float, ...]
    v_lead: tuple[float, ...]
    a_lead: tuple[float, ...]
    gap: tuple[float, ...]
    # a spliced record (splice_windows): the pair whose driver takes over, and when (seconds into the window)
    splice: tuple[int, float] | None = None

    @property
    def duration(self) -> float:
        return (len(self.v_front) - 1) * self.dt

    def truncated(self, seconds: float) -> HumanWindow:
        """The first ``seconds`` of the window (itself when it is not longer)."""
        n = round(seconds / self.dt) + 1
        if n >= len(self.v_front):
            return self
        return HumanWindow(self.pair, self.start, self.dt, self.source, self.v_front[:n], self.v_lead[:n],
                           self.a_lead[:n], self.gap[:n],
                           self.splice if self.splice is None or self.splice[1] < seconds else None)

    def settle_steps(self, settle: float) -> int:
        return round(settle / self.dt)

    def lead_in(self, settle: float) -> tuple[list[float], list[float]]:
        """The background HV's speed and the leader's radar gap over the settle: ``settle_steps + 1`` samples each,
        the last one the record's first (front car's speed, recorded gap).

        The leader holds its first recorded speed ``v0``. The HV starts at ``v0`` and, over the last
        :data:`LEAD_IN_S` seconds, moves to the front car's first speed ``v1`` along a smoothstep. The gap is
        what the two motions make of it (trapezoids of the HV's speed, as the world integrates it, against the
        leader's ``v0 dt``), counted back from the recorded gap ``g0``. It changes by ``(v1 - v0) * ramp / 2`` in
        all; when the HV is the faster one the ramp is cut to ``g0 / (v1 - v0)``, so the gap stays >= ``g0 / 2``.
        """
        hold = self.settle_steps(settle)
        v0, v1, g0, dt = self.v_lead[0], self.v_front[0], self.gap[0], self.dt
        dv = v1 - v0
        ramp = min(LEAD_IN_S, hold * dt)
        if dv > 0.0:
            ramp = min(ramp, g0 / dv)
        m = min(max(int(ramp / dt + 1e-9), 1), hold)
        speeds = [v0] * (hold + 1)
        for k in range(hold - m + 1, hold + 1):
            x = (k - hold + m) / m
            speeds[k] = v0 + dv * x * x * (3.0 - 2.0 * x)
        speeds[hold] = v1  # also without a settle
        gaps = [g0] * (hold + 1)
        for k in range(hold - 1, -1, -1):
            gaps[k] = gaps[k + 1] - (0.5 * (speeds[k] + speeds[k + 1]) - v0) * dt
        return speeds, gaps

    def initial_gap(self, settle: float) -> float:
        """The leader's radar gap at the start of the settle (where the world places the platoon)."""
        return self.lead_in(settle)[1][0]

    def background_speeds(self, settle: float) -> list[float]:
        """The background HV's speed per step: the settle's lead-in (:meth:`lead_in`), then the recorded front car."""
        return self.lead_in(settle)[0][:-1] + list(self.v_front)

    def leader_samples(self, settle: float, n_rows: int) -> tuple[list[float], list[float], list[float]]:
        """Speed, broadcast acceleration and radar gap of the platoon leader per world step (``n_rows`` of them):
        over the settle the first recorded speed with acceleration 0 at the lead-in's gaps, then the record."""
        hold = self.settle_steps(settle)
        v = [self.v_lead[0]] * hold + list(self.v_lead)
        a = [0.0] * hold + list(self.a_lead)
        g = self.lead_in(settle)[1][:-1] + list(self.gap)
        if n_rows > len(v):
            raise ConfigError("--duration", f"pair {self.pair}: {n_rows} steps asked, the window has {len(v)}")
        return v[:n_rows], a[:n_rows], g[:n_rows]


def human_windows(pairs: Sequence[Pair], window: float = DEFAULT_HUMAN_WINDOW,
                  min_window: float = MIN_HUMAN_WINDOW) -> list[HumanWindow]:
    """Each pair as one window, or cut into windows of ``window`` seconds when longer (a tail shorter than
    ``min_window`` joins the window before it). A record with a gap of 0 (a recorded contact) cannot be replayed
    as a radar gap and is an error naming the pair."""
    if not (math.isfinite(window) and window >= min_window):
        raise ConfigError("--window", f"must be >= {min_window:g} s, got {window}")
    out: list[HumanWindow] = []
    for p in pairs:
        if not p.gap.min() > 0.0:
            i = int(np.argmin(p.gap))
            raise ConfigError(f"--data {p.source}: pair {p.pair_id}: column gap",
                              f"gap {p.gap[i]:g} m at t = {p.t[i]:g} s; the human grid needs gaps > 0")
        per = round(window / p.dt)
        n = p.n
        starts = list(range(0, max(n - 1, 1), per))
        if len(starts) > 1 and (n - 1 - starts[-1]) * p.dt < min_window:
            starts.pop()
        for i0 in starts:  # the lead-in's shortest ramp (one step) must keep the gap before the record > 0
            dv = p.v_leader[i0] - p.v_follower[i0]
            if dv * p.dt / 2.0 >= p.gap[i0]:
                raise ConfigError(f"--data {p.source}: pair {p.pair_id}", f"at t = {p.t[i0]:g} s the front car is "
                                  f"{dv:.3g} m/s faster at a gap of {p.gap[i0]:.3g} m; no lead-in into that start "
                                  "keeps the gap before it > 0")
        for j, i0 in enumerate(starts):
            i1 = starts[j + 1] if j + 1 < len(starts) else n - 1
            sl = slice(i0, i1 + 1)
            out.append(HumanWindow(
                pair=p.pair_id, start=round(i0 * p.dt, 6), dt=p.dt, source=Path(p.source).stem,
                v_front=tuple(float(x) for x in p.v_leader[sl]), v_lead=tuple(float(x) for x in p.v_follower[sl]),
                a_lead=tuple(float(x) for x in p.a_follower[sl]), gap=tuple(float(x) for x in p.gap[sl])))
    return out


def load_human_windows(paths: Sequence[str | Path], pair_ids: Sequence[int] | None = None,
                       window: float = DEFAULT_HUMAN_WINDOW) -> list[HumanWindow]:
    """:func:`human_windows` of the pairs in ``paths`` (all, or ``pair_ids`` in that order), read and validated by
    :func:`hil_sim.calib_data.load_pairs` (its errors name file, pair and column)."""
    return human_windows(load_pairs(paths, pair_ids), window)


# -- spliced records: the lead driver changes mid-run (issue 16) --------------------------------------------------

SPLICE_BLEND_S = 3.0  # s: the second record's residual speed and gap offsets decay with this time constant
MIN_SPLICE_PART = 30.0  # s: each driver drives at least this long


def parse_splices(text: str, field: str = "--splice") -> list[tuple[int, int]]:
    """``"A:B,C:D"`` -> [(A, B), (C, D)]: pair A's driver, then pair B's."""
    out = []
    for item in text.split(","):
        parts = item.strip().split(":")
        if len(parts) != 2 or not all(x.strip().isdigit() for x in parts):
            raise ConfigError(field, f"must be a list of A:B pair ids, e.g. 2:3,6:7; got {item.strip()!r}")
        a, b = (int(x) for x in parts)
        if a == b:
            raise ConfigError(field, f"{item.strip()}: a splice joins two different drivers")
        out.append((a, b))
    if not out:
        raise ConfigError(field, "is empty")
    return out


def splice_windows(first: Pair, second: Pair, at: float, total: float) -> HumanWindow:
    """Pair ``first``'s record for ``at`` seconds, then pair ``second``'s from the sample whose speeds and gap are
    nearest to where ``first`` left off (the follower's speed weighs most), for up to ``total - at`` seconds.

    The joint is smooth and self-consistent: the second record's residual offsets of the follower's speed and of
    the gap decay with time constant :data:`SPLICE_BLEND_S`, the follower's acceleration and the front car's speed
    carry the matching terms, so the gap still integrates the speed difference. ``splice`` names the second pair
    and the time of the change."""
    dt = first.dt
    if abs(second.dt - dt) > 1e-9:
        raise ConfigError("--splice", f"pairs {first.pair_id} and {second.pair_id} have different time steps")
    na = round(at / dt)
    if not (MIN_SPLICE_PART <= at and na < first.n):
        raise ConfigError("--splice-at", f"pair {first.pair_id} ({first.duration:g} s) cannot give {at:g} s "
                          f"(at least {MIN_SPLICE_PART:g} s)")
    min_b = round(MIN_SPLICE_PART / dt)
    if second.n <= min_b + 1:
        raise ConfigError("--splice", f"pair {second.pair_id} is shorter than {MIN_SPLICE_PART:g} s")
    vf, vl, g = first.v_follower[na], first.v_leader[na], first.gap[na]
    cand = slice(0, second.n - min_b)
    cost = (np.abs(second.v_follower[cand] - vf) + 0.5 * np.abs(second.v_leader[cand] - vl)
            + 0.05 * np.abs(second.gap[cand] - g))
    ib = int(np.argmin(cost))
    nb = min(second.n - ib, round((total - at) / dt) + 1)
    if nb <= min_b:
        raise ConfigError("--window", f"a splice of {total:g} s leaves pair {second.pair_id} under "
                          f"{MIN_SPLICE_PART:g} s")
    tb = np.arange(1, nb) * dt  # the samples of the second record after the joint sample
    decay = np.exp(-tb / SPLICE_BLEND_S)
    dv = vf - second.v_follower[ib]
    dg = g - second.gap[ib]
    sl = slice(ib + 1, ib + nb)
    v_lead = second.v_follower[sl] + dv * decay
    a_lead = second.a_follower[sl] - dv / SPLICE_BLEND_S * decay
    gap = second.gap[sl] + dg * decay
    v_front = second.v_leader[sl] + dv * decay - dg / SPLICE_BLEND_S * decay
    if not (np.all(gap > 0.0) and np.all(v_lead >= -1e-9) and np.all(v_front >= -1e-9)):
        raise ConfigError("--splice", f"pairs {first.pair_id}:{second.pair_id} cannot be joined smoothly "
                          "(a blended gap or speed leaves its range); choose another pair")
    head = slice(0, na + 1)

    def cat(x: np.ndarray, y: np.ndarray) -> tuple[float, ...]:
        return tuple(float(u) for u in np.concatenate((x[head], y)))

    return HumanWindow(pair=first.pair_id, start=0.0, dt=dt, source="spliced",
                       v_front=cat(first.v_leader, np.maximum(v_front, 0.0)),
                       v_lead=cat(first.v_follower, np.maximum(v_lead, 0.0)),
                       a_lead=cat(first.a_follower, a_lead), gap=cat(first.gap, gap),
                       splice=(second.pair_id, round(na * dt, 6)))


def load_spliced_windows(paths: Sequence[str | Path], splices: Sequence[tuple[int, int]], at: float,
                         total: float = DEFAULT_HUMAN_WINDOW) -> list[HumanWindow]:
    """:func:`splice_windows` for each (first, second) pair of ``splices``."""
    ids = sorted({i for ab in splices for i in ab})
    pairs = {p.pair_id: p for p in load_pairs(paths, ids)}
    return [splice_windows(pairs[a], pairs[b], at, total) for a, b in splices]
