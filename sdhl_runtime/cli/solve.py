"""``sdhl solve``: one control step for one follower, JSON in, JSON out (DESIGN.md, CLI contract)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import ConfigError
from ..solver import Controller
from ..state import from_json
from .common import add_build_dir, add_driver_params, add_json, config_from_args, print_json


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("solve", help="one control step for one follower from a JSON state")
    p.add_argument("--state", required=True, help="JSON state file ('-' for standard input)")
    p.add_argument("--controller", choices=("sdhl", "baseline"), default="sdhl")
    p.add_argument("--nodes", dest="nodes_single", type=int, default=None,
                   help="tree size of the solver (default: the params file's tree.n_max, else 50)")
    add_build_dir(p)
    add_driver_params(p)
    add_json(p)
    p.set_defaults(func=run)


def _read_state(path: str) -> str:
    if path == "-":
        return sys.stdin.read()
    try:
        return Path(path).read_text()
    except FileNotFoundError:
        raise ConfigError("--state", f"file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("--state", f"cannot read {path}: {exc}") from None


def run(args: argparse.Namespace) -> int:
    state = from_json(_read_state(args.state))
    config = config_from_args(args)
    controller = Controller(config, build_dir=args.build_dir)
    result = controller.step(state)
    out = {
        "u0": result.u0,
        "U": list(result.U),
        "objective": result.objective,
        "status": result.status,
        "solve_time_us": result.time_us,
        "iterations": result.iterations,
        "qp_solver": result.solver,
        "kkt_residual": result.kkt_residual,
        "nodes": result.nodes,
        "tree_depth": result.depth,
        "breakdown_us": {"tree": result.tree_us, "condense": result.condense_us, "solve": result.solve_us},
        "x0": list(result.x0),
        "params": config.params_json(),
        "spec_hash": controller.manifest["spec_hash"],
        "tree": controller.tree(),
    }
    if args.json:
        print_json(out)
    else:
        print(f"u0 = {result.u0:+.4f} m/s^2  status {result.status}  objective {result.objective:.6g}  "
              f"{result.nodes} nodes, depth {result.depth}, {result.iterations} iterations ({result.solver}), "
              f"{result.time_us:.1f} us")
    return 0 if result.ok else 1
