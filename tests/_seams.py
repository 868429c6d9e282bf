"""Test doubles for the runtime's public seams: a clock that moves only when told, and a controller wrapper that
makes a step slow (on that clock) or failed. Nothing of the runtime is patched: a node is built with them."""

from __future__ import annotations

from typing import Any

from sdhl_runtime.solver import Controller, StepResult


class ManualClock:
    """A monotonic ns clock (``ControllerNode(cpu_clock=...)``, ``LockstepRunner(cpu_clock=...)``, the real-time
    runner's ``clock``) that moves only by :meth:`advance` or :meth:`sleep`."""

    def __init__(self, now: int = 0) -> None:
        self.now = now
        self.slept: list[float] = []

    def __call__(self) -> int:
        return self.now

    def advance(self, ns: int) -> None:
        self.now += ns

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.now += round(seconds * 1e9)


class ScriptedController:
    """The Controller's public interface around a real one. Each :meth:`step` first advances ``clock`` by
    ``solve_ns`` (the solve takes that long, as the node measures it), then solves; with ``fail`` set the result
    is the solver's reported failure (``fallback:numerical``: the node uses nothing of a result that is not ok)."""

    def __init__(self, inner: Controller, clock: ManualClock | None = None) -> None:
        self.inner = inner
        self.clock = clock
        self.solve_ns = 0
        self.fail = False
        self.steps = 0

    @property
    def config(self) -> Any:
        return self.inner.config

    @property
    def horizon(self) -> int:
        return self.inner.horizon

    def step(self, s: Any) -> StepResult:
        self.steps += 1
        if self.clock is not None:
            self.clock.advance(self.solve_ns)
        result = self.inner.step(s)
        return result._replace(status="fallback:numerical") if self.fail else result

    def tree(self) -> dict[str, list[float]]:
        return self.inner.tree()

    def interrupt(self) -> None:
        self.inner.interrupt()

    def reset_adaptation(self) -> None:
        self.inner.reset_adaptation()
