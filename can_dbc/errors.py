"""The errors of the CAN layer, with one root, ``CanDbcError``; each carries the context a user needs to act.

``can_dbc`` is a leaf package (it imports nothing from the runtime, codegen or the simulator), so it has its own
errors. ``sdhl_runtime.errors`` reuses ``FrameError`` as it is and derives its ``ConfigError`` from this one, and
the ``sdhl`` CLI reports a ``CanDbcError`` like its own errors: one line, exit status 2 (1 for ``DbcError``).

Every error here is rebuilt from its own fields when unpickled, so one raised in a worker process reaches the
parent as itself, with its one-line message.
"""

from __future__ import annotations


class CanDbcError(Exception):
    """Root of every error ``can_dbc`` raises on purpose."""


class FrameError(CanDbcError):
    """A CAN frame was rejected, or a message cannot be encoded; ``reason`` is one of the counted rejection
    reasons (``can_dbc.REJECT_REASONS``), ``detail`` says which message, signal and value."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return type(self), (self.reason, self.detail)


class ConfigError(CanDbcError):
    """A parameter of the CAN layer is out of range; the message names the field and its valid values."""

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return type(self), (self.field, self.problem)


class DbcError(CanDbcError):
    """``sdhl.dbc`` does not have the layout the codec needs: a bug in the package (regenerate it with
    ``python -m can_dbc.generate``), not the user's input."""
