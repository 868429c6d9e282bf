"""``sdhl generate``: generate and compile the solver(s); reuse them when the spec hash is unchanged.

``--target x86_64`` (the default) builds the host's shared libraries that the runtime loads; ``--target aarch64``
and ``--target cortex-m7`` cross-compile the step into a static library with a size report in its manifest
(``build/targets/<target>/<solver>/``) and write the firmware folder (``build/firmware/<solver>_<target>/``), see
docs/embedded.md.

This is the one subcommand that imports ``codegen`` (and so casadi), lazily, inside ``run``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ..config import spec_hash
from .common import DEFAULT_BUILD_DIR, add_driver_params, add_json, config_from_args, print_json, writable_dir


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="generate the C solver with CasADi and compile it with gcc")
    p.add_argument("--nodes", dest="nodes_single", type=int, default=None,
                   help="scenario-tree size n_max (default: the params file's tree.n_max, else 50)")
    p.add_argument("--controller", choices=("sdhl", "baseline", "both"), default="both",
                   help="which solver to build (default: both)")
    p.add_argument("--out", "--build-dir", dest="out", type=Path, default=None,
                   help=f"output folder (default: {DEFAULT_BUILD_DIR}; build/targets/<target> for a cross target)")
    p.add_argument("--force", action="store_true", help="rebuild even when the spec hash is unchanged")
    p.add_argument("--target", choices=TARGETS, default="x86_64",
                   help="x86_64: the host libraries (default); aarch64, cortex-m7: a cross-compiled static library, "
                        "its size report and a firmware folder (needs the Debian cross compiler)")
    p.add_argument("--firmware-dir", type=Path, default=DEFAULT_FIRMWARE_DIR,
                   help=f"where cross targets put the firmware folder (default: {DEFAULT_FIRMWARE_DIR})")
    add_driver_params(p)
    add_json(p)
    p.set_defaults(func=run)


# codegen.targets.TARGET_NAMES (not imported here: the parser is built without codegen); a test keeps them equal
TARGETS = ("x86_64", "aarch64", "cortex-m7")
DEFAULT_FIRMWARE_DIR = Path("build") / "firmware"


def run(args: argparse.Namespace) -> int:
    if args.target != "x86_64":
        return _run_cross(args)
    from codegen.generate import build

    if args.out is None:
        args.out = DEFAULT_BUILD_DIR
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


def _run_cross(args: argparse.Namespace) -> int:
    from codegen.targets import DEFAULT_TARGET_DIR, build_target

    out = args.out if args.out is not None else DEFAULT_TARGET_DIR / args.target
    writable_dir(out)
    writable_dir(args.firmware_dir, field="--firmware-dir")
    controllers = ("sdhl", "baseline") if args.controller == "both" else (args.controller,)
    results = []
    for controller in controllers:
        config = config_from_args(args, controller=controller)
        t0 = time.perf_counter()
        built = build_target(config, args.target, out, args.firmware_dir, force=args.force)
        results.append({
            "controller": controller, "solver": config.solver_name, "target": args.target,
            "spec_hash": spec_hash(config), "library": str(built.library), "firmware": str(built.firmware),
            "manifest_path": str(built.manifest), "driver": str(built.driver) if built.driver else None,
            "reused": built.reused, "seconds": round(time.perf_counter() - t0, 3),
            "manifest": json.loads(built.manifest.read_text()),
        })
    if args.json:
        print_json({"solvers": results})
        return 0
    for r in results:
        size = r["manifest"]["size"]
        lib, ws = size["library"], size["workspace_bytes_this_build"]
        verb = "reused" if r["reused"] else f"built in {r['seconds']:.1f} s"
        print(f"{r['solver']} for {r['target']}: {verb} (spec {r['spec_hash']}) -> {r['library']}")
        print(f"  firmware folder: {r['firmware']}")
        print(f"  .text {lib['text']} B, .rodata {lib['rodata']} B, .data {lib['data']} B, .bss {lib['bss']} B, "
              f"worst stack {size['stack']['worst_path_bytes']} B (without libm), workspace {ws} B; "
              f"manifest: {r['manifest_path']}")
    return 0
