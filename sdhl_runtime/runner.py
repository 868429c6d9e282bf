"""Bind a :class:`ControllerNode` to any ``can.BusABC`` and pace it: lock-step with a simulator, or real time.

Real-time pacing uses absolute deadlines from an injected monotonic clock (``t0 + n * period``), so a slow
step does not shift every later one; a step that finishes after its period ends is a deadline miss. A compute
-time histogram is kept. The clock is injected (waiting happens in ``bus.recv``, or in an injected ``sleep``
when there is no bus), so the timing logic is tested without waiting.
"""

from __future__ import annotations

import bisect
import gc
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import can

from .node import ControllerNode


class Steppable(Protocol):
    """What a runner paces: a :class:`ControllerNode`, or anything stepped like one (the SIL's whole step)."""

    def on_frame(self, msg: can.Message, now_ns: int) -> None: ...

    def tick(self, now_ns: int) -> list[can.Message]: ...

# Histogram bucket upper edges in microseconds (the last bucket is open).
HISTOGRAM_EDGES_US = (10, 20, 50, 100, 200, 500, 1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000)


def histogram_bucket(value: float, edges: tuple[float, ...]) -> int:
    """The bucket of ``value``: the first edge it does not exceed, ``len(edges)`` (the open one) above them all."""
    return bisect.bisect_left(edges, value)


def histogram_labels(edges: tuple[float, ...], unit: str) -> list[str]:
    """``<=e<unit>`` for each edge, then ``>last<unit>`` for the open bucket."""
    return [f"<={e}{unit}" for e in edges] + [f">{edges[-1]}{unit}"]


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
        self.histogram[histogram_bucket(compute_ns / 1000.0, HISTOGRAM_EDGES_US)] += 1

    def as_dict(self) -> dict[str, object]:
        labels = histogram_labels(HISTOGRAM_EDGES_US, "us")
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
    """A node on a live bus, paced by absolute deadlines of ``clock`` (monotonic ns).

    Period ``n`` is the window ``(D(n-1), D(n)]`` with ``D(n) = t0 + n * period``: the deadlines are absolute, so a
    slow step does not shift the later ones. The step runs at ``D(n)``, or, with ``trigger_id``, as soon as that
    frame arrives inside the window (the last sensor frame the plant sends for this follower: the command then
    follows its inputs by the compute time instead of by an arbitrary phase); ``D(n)`` is then the latest time it
    may run. A trigger outside the middle half of its window re-anchors the grid so that the deadlines fall half
    a period after the triggers (``timing.resyncs``): the node follows the plant's phase, and a trigger jittering
    across a window edge does not make every other window untriggered. A step is a deadline miss when it
    computes longer than the budget or its frames go out more than the budget after ``D(n)``. A step that
    starts more than a period after its deadline skips the windows it lost (``timing.late_starts`` counts them)
    instead of sending a burst of catch-up commands.

    ``stop`` (set by a signal handler, say) ends the run within one receive timeout (at most ``poll_s``); frames from
    ``extra()`` (a heartbeat) are sent after the node's own each step. Waiting happens in ``bus.recv``, so an
    injected clock and a fake bus test the timing logic without waiting.

    Without a bus (``bus=None``: something that receives nothing and sends nothing, as the SIL's whole step, which
    steps its nodes itself) the runner waits for each deadline in ``sleep`` (seconds, at most ``poll_s`` at a time);
    ``period_ns`` must then be given unless ``node`` has a ``timing.period_ns``.
    """

    def __init__(self, node: ControllerNode | Steppable, bus: can.BusABC | None, period_ns: int | None = None,
                 budget_ns: int = 10_000_000, clock: Callable[[], int] = time.monotonic_ns,
                 trigger_id: int | None = None, poll_s: float = 0.01,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if bus is None and trigger_id is not None:
            raise ValueError("RealtimeRunner: a trigger frame needs a bus to arrive on")
        self.node = node
        self.poll_s = poll_s
        self.bus = bus
        self.period_ns = period_ns or node.timing.period_ns  # type: ignore[union-attr]
        self.clock = clock
        self.sleep = sleep
        self.trigger_id = trigger_id
        self.timing = TimingStats(budget_ns)
        self.stop = False
        self.resyncs = 0
        self.triggered_steps = 0
        self.trigger_to_send_ns: list[int] = []  # per triggered step: trigger frame in -> last frame out

    def run(self, n_steps: int | None, on_step: Callable[[int, list[can.Message]], None] | None = None,
            extra: Callable[[], list[can.Message]] | None = None) -> TimingStats:
        """Run ``n_steps`` periods (``None``: until ``stop`` is set)."""
        if extra is not None and self.bus is None:
            raise ValueError("RealtimeRunner.run: extra frames need a bus to be sent on")
        gc.collect()
        gc.freeze()  # long-lived objects out of the cyclic collector: no full-heap pauses inside a period
        try:
            return self._run(n_steps, on_step, extra)
        finally:
            gc.unfreeze()

    def _receive(self, deadline: int, not_before: int | None = None) -> int | None:
        """Take frames as they come until ``deadline``, each stamped with its own arrival time; stop early at the
        trigger frame and return its arrival time. A trigger before ``not_before`` is taken as a frame only: it
        came in a burst with the one just stepped on (a backlog after a stall), not a period later."""
        while not self.stop:
            now = self.clock()
            if now >= deadline:
                return None
            if self.bus is None:
                self.sleep(min((deadline - now) / 1e9, self.poll_s))
                continue
            msg = self.bus.recv(timeout=min((deadline - now) / 1e9, self.poll_s))
            if msg is None:
                continue
            at = self.clock()
            self.node.on_frame(msg, at)
            if self.trigger_id is not None and msg.arbitration_id == self.trigger_id \
                    and (not_before is None or at >= not_before):
                return at
        return None

    def _run(self, n_steps: int | None, on_step: Callable[[int, list[can.Message]], None] | None,
             extra: Callable[[], list[can.Message]] | None) -> TimingStats:
        period = self.period_ns
        budget = self.timing.budget_ns
        t0 = self.clock()
        n = 0
        pending: int | None = None  # a trigger that came after the step of its window ran: the next window's
        while (n_steps is None or n < n_steps) and not self.stop:
            deadline = t0 + n * period
            trigger_at = pending if pending is not None else self._receive(deadline)
            pending = None
            if self.stop:
                break
            if trigger_at is not None and not period // 4 <= trigger_at - (deadline - period) <= 3 * period // 4:
                t0 = trigger_at + period // 2 - n * period  # this window now ends half a period after its trigger
                deadline = t0 + n * period
                self.resyncs += 1
            start = self.clock()
            if start > deadline + period:
                lost = (start - deadline) // period
                self.timing.late_starts += lost
                n += lost
                deadline = t0 + n * period
            out = self.node.tick(start)
            if self.bus is not None:
                for msg in out:
                    self.bus.send(msg)
            end = self.clock()
            if extra is not None and self.bus is not None:  # (run() refuses extra without a bus)
                for msg in extra():
                    self.bus.send(msg)
            self.timing.record(end - start, end - start > budget or end - deadline > budget)
            if trigger_at is not None:
                self.triggered_steps += 1
                self.trigger_to_send_ns.append(end - trigger_at)
            if on_step is not None:
                on_step(n, out)
            if trigger_at is not None:
                # the step ran early, on its trigger: the rest of the window is spent receiving; a second trigger
                # in it (half a period or more later) belongs to the next window, which is re-anchored on it
                pending = self._receive(deadline, not_before=trigger_at + period // 2)
            n += 1
        return self.timing
