"""``sdhl campaign``: every fault schedule x Case 1 and Case 2 x seeds x both controllers, in the SIL.

``--faults DIR`` takes every ``*.toml`` / ``*.json`` schedule in DIR (docs/faults.md); without it the built-in set
of ``hil_sim.harness.faults.builtin_schedules()`` runs (one schedule per fault class, and the clean reference ``none``;
docs/faults/ holds the same as files). Runs go to a process pool (``--workers``, default 2); a progress bar goes
to stderr. The summary (stdout, ``campaign.json`` and ``campaign.md`` in ``--out``; JSON on stdout with ``--json``)
has, per schedule, case and controller: collisions, minimum gap, time in each mode, detection of each fault and
its latency (time from the fault's onset to the first evidence that reveals it, see docs/faults.md), commands
outside the bounds (every ``AccelCommand`` frame on the bus is checked), and exceptions. The verdict checks what
the SDHL controller must show: no collision, no command outside the bounds, no exception, every fault meant to be
detected detected in every run. Exit status 0 when the campaign ran (whatever the verdict), 130 when
interrupted (the partial summary is written, marked ``"partial": true``).

The campaign itself (plan, runs, summary, outputs) is :mod:`hil_sim.campaigns.fault_campaign`; this module parses
and checks the arguments, builds the solvers once and turns SIGTERM into the same partial end as Ctrl-C.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .common import add_build_dir, add_json, print_json, writable_dir


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("campaign", help="fault-injection campaign: every fault class x cases x seeds x controllers")
    p.add_argument("--faults", type=Path, default=None, metavar="DIR",
                   help="folder of fault schedules (.toml/.json); default: the built-in set (docs/faults/)")
    p.add_argument("--only", default=None, metavar="NAMES", help="comma-separated schedule names to run")
    p.add_argument("--cases", default="1,2", help="comma-separated cases (default 1,2)")
    p.add_argument("--seeds", type=int, default=2, help="seeds 0..K-1 per case (default 2)")
    p.add_argument("--controllers", default="sdhl,baseline", help="comma-separated (default sdhl,baseline)")
    p.add_argument("--duration", type=float, default=40.0, help="simulated seconds per run (default 40)")
    p.add_argument("--followers", type=int, default=2, help="followers per platoon (default 2)")
    p.add_argument("--workers", type=int, default=2, help="process pool size (default 2; 1 runs in-process)")
    p.add_argument("--solve-timeout-ms", type=float, default=50.0,
                   help="the nodes discard a solve slower than this (default 50, half a period)")
    p.add_argument("--out", type=Path, default=Path("build") / "campaign",
                   help="output folder (default build/campaign)")
    p.add_argument("--keep-runs", action="store_true", help="also write every run's can.log, CSV and metrics")
    p.add_argument("--no-generate", action="store_true", help="do not build a missing or stale solver, fail instead")
    add_build_dir(p)
    add_json(p)
    p.set_defaults(func=run)


def _int_list(text: str, field: str, allowed: tuple[int, ...] | None = None) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(field, f"must be comma-separated integers, got {text!r}") from None
    if not values or (allowed is not None and any(v not in allowed for v in values)):
        raise ConfigError(field, f"must be a comma-separated subset of {', '.join(map(str, allowed or ()))}, "
                                 f"got {text!r}")
    return values


def _jobs(args: argparse.Namespace) -> tuple[list[dict[str, Any]], list[Any]]:
    from hil_sim.campaigns.fault_campaign import plan_jobs
    from hil_sim.harness.faults import builtin_schedules, load_schedules

    schedules = load_schedules(args.faults) if args.faults is not None else builtin_schedules()
    if args.only:
        wanted = [n.strip() for n in args.only.split(",") if n.strip()]
        names = {s.name for s in schedules}
        missing = [n for n in wanted if n not in names]
        if missing:
            raise ConfigError("--only", f"no schedule named {missing[0]!r}; have: {', '.join(sorted(names))}")
        schedules = [s for s in schedules if s.name in wanted]
    cases = _int_list(args.cases, "--cases", (1, 2))
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in controllers if c not in ("sdhl", "baseline")]
    if not controllers or bad:
        raise ConfigError("--controllers",
                          f"must be a comma-separated subset of sdhl, baseline, got {args.controllers!r}")
    if args.seeds < 1:
        raise ConfigError("--seeds", f"must be >= 1, got {args.seeds}")
    if not (math.isfinite(args.duration) and args.duration > 12.0):
        raise ConfigError("--duration", f"must be > 12 s (10 s of cruise come first), got {args.duration}")
    if args.workers < 1:
        raise ConfigError("--workers", f"must be >= 1, got {args.workers}")
    if not 1 <= args.followers <= 8:
        raise ConfigError("--followers", f"must be in 1..8, got {args.followers}")
    for sched in schedules:
        named = [k for f in sched.faults for k in f.followers]
        if named and max(named) > args.followers:
            raise ConfigError("--followers", f"schedule {sched.name!r} needs follower {max(named)}; "
                                             f"got {args.followers} followers")
    jobs = plan_jobs(schedules, controllers, cases, args.seeds, args.duration, args.followers, args.build_dir,
                     args.solve_timeout_ms, args.out, args.keep_runs)
    return jobs, schedules


def _ensure_solvers(controllers: list[str], build_dir: Path, allow_generate: bool) -> None:
    """Every run loads the same libraries: build a missing or stale one (spec hash) once, before the pool starts."""
    from codegen.generate import ensure_built

    from ..config import SdhlConfig

    for controller in controllers:
        ensure_built(SdhlConfig(controller=controller), build_dir, allow_generate, who="sdhl campaign")


def run(args: argparse.Namespace) -> int:
    from hil_sim.campaigns.fault_campaign import document, execute, format_text, write_outputs
    from hil_sim.jobs import RunStore, sigterm_as_interrupt

    writable_dir(args.out)
    jobs, schedules = _jobs(args)
    _ensure_solvers(sorted({j["controller"] for j in jobs}), args.build_dir, not args.no_generate)

    with sigterm_as_interrupt():  # kill ends it as Ctrl-C does, with the partial outputs written
        t0 = time.perf_counter()
        results, partial, reused = execute(jobs, args.workers, RunStore(args.out))
        wall = time.perf_counter() - t0
        report = document(results, jobs, schedules, seeds=args.seeds, duration=args.duration,
                          followers=args.followers, workers=args.workers, wall_s=wall, partial=partial,
                          faults_dir=str(args.faults) if args.faults else "builtin", reused=reused)
        write_outputs(args.out, report)
        if args.json:
            print_json(report)
        else:
            print(format_text(report))
            print(f"\n{len(results)} runs ({reused} reused from {args.out / 'runs'}) in {wall:.0f} s "
                  f"({args.workers} workers); "
                  f"{args.out / 'campaign.md'}, {args.out / 'campaign.json'}")
        if partial:
            print(f"sdhl campaign: interrupted after {len(results)} of {len(jobs)} runs; partial summary written "
                  f"(\"partial\": true)", file=sys.stderr)
            return 130
        return 0

