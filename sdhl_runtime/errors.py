"""One root exception for the project; subclasses carry the context a user needs to act.

The CAN layer is a leaf package with its own errors (``can_dbc.errors``): ``FrameError`` is reused here as it
is, so ``except FrameError`` catches what the codec raises whichever module it is imported from, and the
runtime's ``ConfigError`` derives from the CAN layer's. The CLI turns every error of ``PROJECT_ERRORS`` into a
one-line message and ``exit_status(exc)``: 2 (bad input) or 1 (internal).
"""

from __future__ import annotations

from can_dbc import errors as _can
from can_dbc.errors import CanDbcError, DbcError, FrameError

__all__ = ["PROJECT_ERRORS", "CanDbcError", "ConfigError", "DbcError", "FrameError", "InternalError", "SdhlError",
           "SolverError", "exit_status"]


class SdhlError(Exception):
    """Root of the runtime's errors (and of codegen's and the simulator's); the CAN layer's have their own root,
    ``CanDbcError``. ``PROJECT_ERRORS`` names both."""

    exit_code = 2


class ConfigError(SdhlError, _can.ConfigError):
    """A configuration or input field is missing, malformed or out of range; the message names the field.

    ``ConfigError(field, problem)``; rebuilt from its own fields when unpickled (``can_dbc.errors.ConfigError``):
    an error raised in a worker process (sdhl evaluate, the calibration pool) reaches the parent as itself, with
    its one-line message, not as a broken pool.
    """


class SolverError(SdhlError):
    """The compiled solver is missing, mismatched or failed to load."""


class InternalError(SdhlError):
    """A bug or an environment failure, not the user's input."""

    exit_code = 1


PROJECT_ERRORS: tuple[type[Exception], ...] = (SdhlError, CanDbcError)
"""Every error the project raises on purpose: the runtime's, and those of the leaf package ``can_dbc``."""


def exit_status(exc: Exception) -> int:
    """The CLI's exit status for one of ``PROJECT_ERRORS``: 2 for bad input, 1 for an internal failure."""
    if isinstance(exc, SdhlError):
        return exc.exit_code
    return 1 if isinstance(exc, DbcError) else 2
