"""``sdhl generate``: generate and compile the solver(s); reuse them when the spec hash is unchanged.

This is the one subcommand that imports ``codegen`` (and so casadi), lazily, inside ``run``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..config import spec_hash
from .common import DEFAULT_BUILD_DIR, add_driver_params, add_json, config_from_args, print_json, writable_dir


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="generate the C solver with CasADi and compile it with gcc")
    p.add_argument("--nodes", dest="nodes_single", type=int, default=50, help="scenario-tree size n_max (default 50)")
    p.add_argument("--controller", choices=("sdhl", "baseline", "both"), default="both",
                   help="which solver to build (default: both)")
    p.add_argument("--out", "--build-dir", dest="out", type=Path, default=DEFAULT_BUILD_DIR,
                   help=f"output folder (default: {DEFAULT_BUILD_DIR})")
    p.add_argument("--force", action="store_true", help="rebuild even when the spec hash is unchanged")
    add_driver_params(p)
    add_json(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from codegen.generate import build

    writable_dir(args.out)
    controllers = ("sdhl", "baseline") if args.controller == "both" else (args.controller,)
    results = []
    for controller in controllers:
        config = config_from_args(args, controller=controller)
        t0 = time.perf_counter()
        built = build(config, args.out, force=args.force)
        results.append({
            "controller": controller,
            "solver": config.solver_name,
            "spec_hash": spec_hash(config),
            "library": str(built.library),
            "manifest": str(built.manifest),
            "reused": built.reused,
            "seconds": round(time.perf_counter() - t0, 3),
        })
    if args.json:
        print_json({"solvers": results})
    else:
        for r in results:
            verb = "reused" if r["reused"] else f"built in {r['seconds']:.1f} s"
            print(f"{r['solver']}: {verb} (spec {r['spec_hash']}) -> {r['library']}")
    return 0
