"""Bind a :class:`ControllerNode` to any ``can.BusABC`` and pace it: lock-step with a simulator, or real time.

Real-time pacing uses absolute deadlines from an injected monotonic clock (``t0 + n * period``), so a slow
step does not shift every later one; a step that finishes after its period ends is a deadline miss. A compute
-time histogram is kept. The clock is injected (waiting happens in ``bus.recv``), so the timing logic is
tested without waiting.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass, field
from typing import Callable

import can

from .node import ControllerNode

# Histogram bucket upper edges in microseconds (the last bucket is open).
HISTOGRAM_EDGES_US = (10, 20, 50, 100, 200, 500, 1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000)


def drain(bus: can.BusABC, quiet_s: float = 0.0, max_frames: int = 10_000) -> list[can.Message]:
    """Every frame waiting on ``bus``; with ``quiet_s > 0`` keep reading until the bus is quiet that long."""
    frames: list[can.Message] = []
    while len(frames) < max_frames:
        msg = bus.recv(timeout=quiet_s)
        if msg is None:
            break
        frames.append(msg)
    return frames


@dataclass
class TimingStats:
    """Per-step compute times, deadline misses against ``budget_ns``, and a histogram (HISTOGRAM_EDGES_US)."""

    budget_ns: int
    steps: int = 0
    deadline_misses: int = 0
    late_starts: int = 0
    histogram: list[int] = field(default_factory=lambda: [0] * (len(HISTOGRAM_EDGES_US) + 1))

    def record(self, compute_ns: int, missed: bool) -> None:
        self.steps += 1
        if missed:
            self.deadline_misses += 1
        us = compute_ns / 1000.0
        for i, edge in enumerate(HISTOGRAM_EDGES_US):
            if us <= edge:
                self.histogram[i] += 1
                break
        else:
            self.histogram[-1] += 1

    def as_dict(self) -> dict[str, object]:
        labels = [f"<={e}us" for e in HISTOGRAM_EDGES_US] + [f">{HISTOGRAM_EDGES_US[-1]}us"]
        return {"budget_us": self.budget_ns / 1000.0, "steps": self.steps, "deadline_misses": self.deadline_misses,
                "late_starts": self.late_starts, "histogram": dict(zip(labels, self.histogram))}


class LockstepRunner:
    """One node on one bus, stepped by the caller (the simulator) at simulated time ``now_ns``.

    In lock-step there is no wall-clock deadline; the budget is checked against the step's *CPU* time (the
    thread's CPU clock), which is the controller's own work: a shared, loaded simulation host that preempts the
    process does not turn into false deadline misses. The real-time runner checks wall-clock deadlines.
    """

    def __init__(self, node: ControllerNode, bus: can.BusABC, budget_ns: int = 10_000_000, quiet_s: float = 0.0,
                 cpu_clock: Callable[[], int] = time.thread_time_ns) -> None:
        self.node = node
        self.bus = bus
        self.quiet_s = quiet_s
        self.cpu_clock = cpu_clock
        self.timing = TimingStats(budget_ns)

    def step(self, now_ns: int) -> list[can.Message]:
        """Take every waiting frame, run one control step, send its frames; the step's compute time is checked
        against the budget (in lock-step, a miss is a step slower than the budget)."""
        t0 = self.cpu_clock()
        for msg in drain(self.bus, self.quiet_s):
            self.node.on_frame(msg, now_ns)
        out = self.node.tick(now_ns)
        for msg in out:
            self.bus.send(msg)
        compute = self.cpu_clock() - t0
        self.timing.record(compute, compute > self.timing.budget_ns)
        return out


class RealtimeRunner:
    """A node on a live bus, paced by absolute deadlines of ``clock`` (monotonic ns)."""

    def __init__(self, node: ControllerNode, bus: can.BusABC, period_ns: int | None = None,
                 budget_ns: int = 10_000_000, clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.node = node
        self.bus = bus
        self.period_ns = period_ns or node.timing.period_ns
        self.clock = clock
        self.timing = TimingStats(budget_ns)

    def run(self, n_steps: int, on_step: Callable[[int, list[can.Message]], None] | None = None) -> TimingStats:
        gc.collect()
        gc.freeze()  # long-lived objects out of the cyclic collector: no full-heap pauses inside a period
        try:
            return self._run(n_steps, on_step)
        finally:
            gc.unfreeze()

    def _run(self, n_steps: int, on_step: Callable[[int, list[can.Message]], None] | None) -> TimingStats:
        t0 = self.clock()
        for n in range(n_steps):
            deadline = t0 + n * self.period_ns
            # Between deadlines, receive frames as they come, each stamped with its own arrival time.
            while True:
                now = self.clock()
                if now >= deadline:
                    break
                msg = self.bus.recv(timeout=min((deadline - now) / 1e9, 0.01))
                if msg is not None:
                    self.node.on_frame(msg, self.clock())
            start = self.clock()
            if start > deadline + self.period_ns:
                self.timing.late_starts += 1
            out = self.node.tick(start)
            for msg in out:
                self.bus.send(msg)
            end = self.clock()
            # the command must be out within the budget after the deadline, and before the next period
            missed = end - deadline > self.timing.budget_ns or end > deadline + self.period_ns
            self.timing.record(end - start, missed)
            if on_step is not None:
                on_step(n, out)
        return self.timing
