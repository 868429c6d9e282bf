"""One root exception for the project; subclasses carry the context a user needs to act.

The CLI turns every ``SdhlError`` into a one-line message and exit status 2 (bad input) or 1 (internal).
"""

from __future__ import annotations


class SdhlError(Exception):
    """Root of every error this project raises on purpose."""

    exit_code = 2


class ConfigError(SdhlError):
    """A configuration or input field is missing, malformed or out of range; the message names the field."""

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")

    # Rebuilt from its own fields when unpickled: an error raised in a worker process (sdhl evaluate, the
    # calibration pool) reaches the parent as itself, with its one-line message, not as a broken pool.
    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return type(self), (self.field, self.problem)


class FrameError(SdhlError):
    """A CAN frame was rejected; ``reason`` is one of the counted rejection reasons."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return type(self), (self.reason, self.detail)


class SolverError(SdhlError):
    """The compiled solver is missing, mismatched or failed to load."""


class InternalError(SdhlError):
    """A bug or an environment failure, not the user's input."""

    exit_code = 1
