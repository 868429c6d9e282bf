"""Argument helpers shared by the subcommands (bus, output folder, driver parameters, JSON printing)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from ..config import SdhlConfig, load_driver_params, parse_adapt
from ..errors import ConfigError
from ..jsonio import dumps

DEFAULT_BUILD_DIR = Path("build") / "solvers"


def add_build_dir(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--build-dir", type=Path, default=DEFAULT_BUILD_DIR,
                        help=f"where generated solvers live (default: {DEFAULT_BUILD_DIR})")


def add_driver_params(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--driver-params", type=Path, default=None, metavar="paper|calibrated|FILE",
                        help="the leader model: 'paper' (Table 2, the default), 'calibrated' (fitted on the shared "
                             "recordings, shipped) or a params.json from `sdhl calibrate`")


def add_adapt(parser: argparse.ArgumentParser, both: bool = False) -> None:
    choices = ("on", "off", "both") if both else ("on", "off")
    parser.add_argument("--adapt", choices=choices, default=None,
                        help="online adaptation of the leader model to the actual driver (default: the params' "
                             "'adapt', off)" + ("; both: SDHL with and without it, compared" if both else ""))


def add_json(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def add_bus(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bus", choices=("virtual", "socketcan"), default="virtual",
                        help="python-can interface (default: virtual, in-process)")
    parser.add_argument("--channel", default=None, help="bus channel (default: a fresh virtual channel, or vcan0)")


# Online adaptation is validated with Gauss-Hermite branching (the calibrated file). With the paper's fixed intervals
# the adapted sigma0 moves the plan: in the hard grid's stop-and-go it runs to its cap, and SDHL stops about 3 m
# behind where it stops 12 m behind without adaptation (docs/adaptation.md, "With the paper's branching").
ADAPT_PAPER_WARNING = ("warning: online adaptation with branching 'paper' is not validated; in the hard grid's "
                       "stop-and-go it brings SDHL to about 3 m (docs/adaptation.md)")


def warn_adapt(config: SdhlConfig, adapt: bool) -> None:
    """One line on stderr when ``adapt`` is on for SDHL (the baseline has no leader model) over the paper's
    branching: once per command, from the SDHL configuration of :func:`config_from_args`."""
    if adapt and config.controller == "sdhl" and config.driver.branching == "paper":
        print(f"sdhl: {ADAPT_PAPER_WARNING}", file=sys.stderr)


def config_from_args(args: argparse.Namespace, controller: str | None = None) -> SdhlConfig:
    config = SdhlConfig(controller=controller or getattr(args, "controller", None) or "sdhl")
    if getattr(args, "driver_params", None) is not None:
        config = load_driver_params(args.driver_params, config)
    nodes = getattr(args, "nodes_single", None)
    if nodes is not None:  # the command line's tree size over the params file's
        config = config.with_nodes(nodes)
    if getattr(args, "adapt", None) in ("on", "off"):
        config = config.with_adapt(parse_adapt(args.adapt))
    warn_adapt(config, config.adapt or getattr(args, "adapt", None) == "both")  # both: evaluate runs it on too
    return config


def writable_dir(path: Path, field: str = "--out") -> Path:
    """Create ``path`` and check it can be written, else a one-line ConfigError."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(field, f"cannot create {path}: {exc.strerror or exc}") from None
    if not os.access(path, os.W_OK):
        raise ConfigError(field, f"{path} is not writable")
    return path


def print_json(obj: Any) -> None:
    sys.stdout.write(dumps(obj) + "\n")
