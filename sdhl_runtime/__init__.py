"""SDHL-CACC runtime: loads the compiled scenario-tree SMPC, runs the control step, the CAN node and the CLI.

This package never imports casadi: code generation lives in ``codegen`` and is a build step.
"""

from __future__ import annotations

from typing import Any

from .config import SdhlConfig, spec_hash
from .errors import ConfigError, FrameError, SdhlError, SolverError

__all__ = ["SdhlConfig", "spec_hash", "SdhlError", "ConfigError", "FrameError", "SolverError",
           "Controller", "StepResult", "ControllerNode"]


def __getattr__(name: str) -> Any:
    # Lazy so that `import sdhl_runtime` stays cheap and the CLI only loads what a subcommand needs.
    if name in ("Controller", "StepResult"):
        from . import solver

        return getattr(solver, name)
    if name == "ControllerNode":
        from .node import ControllerNode

        return ControllerNode
    raise AttributeError(name)
