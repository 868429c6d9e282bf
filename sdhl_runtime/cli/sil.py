"""``sdhl sil``: the closed loop over CAN (DESIGN.md, CLI contract)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ..errors import PROJECT_ERRORS, ConfigError
from .common import (add_adapt, add_build_dir, add_bus, add_driver_params, add_json, config_from_args, print_json,
                     writable_dir)

DEFAULTS = {1: (2.0, 2.0), 2: (-6.0, 5.0)}  # case -> (accel, range)
SUMMARY = ("collisions", "min_gap", "accel_range", "min_ps", "fft_mean_magnitude", "fft_mean_frequency",
           "oscillation_transfer", "rms_jerk")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sil", help="software-in-the-loop: simulated platoon and controllers over CAN")
    p.add_argument("--case", type=int, choices=(1, 2), default=2, help="1: oscillation, 2: braking (Table 1)")
    p.add_argument("--accel", type=float, default=None, help="m/s^2 (case 1 > 0, case 2 < 0)")
    p.add_argument("--range", type=float, default=None, help="speed amplitude (case 1) or reduction (case 2), m/s")
    p.add_argument("--controller", choices=("sdhl", "baseline", "both"), default="sdhl",
                   help="'both' runs SDHL and the baseline on the same seed and prints them side by side")
    p.add_argument("--followers", type=int, default=2, help="number of automated followers, 1..8 (default 2)")
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    p.add_argument("--seed", type=int, default=0, help="seed of the human leader's noise")
    p.add_argument("--realtime", action="store_true", help="pace the loop in real time (default: lock-step)")
    p.add_argument("--budget-ms", type=float, default=10.0, help="compute budget per control step (default 10)")
    p.add_argument("--out", type=Path, default=Path("build") / "sil", help="output folder (default build/sil)")
    p.add_argument("--nodes", dest="nodes_single", type=int, default=None,
                   help="SDHL tree size (default: the params file's tree.n_max, else 50)")
    p.add_argument("--no-generate", action="store_true", help="do not build a missing solver, fail instead")
    p.add_argument("--replay", type=int, default=None, metavar="PAIR_ID",
                   help="drive the background HV with a real leader's speed from --data")
    p.add_argument("--data", type=Path, nargs="+", default=None, help="CSV files for --replay")
    p.add_argument("--faults", type=Path, default=None, metavar="FILE",
                   help="fault schedule (.toml or .json, see docs/faults.md) injected into the run")
    p.add_argument("--solve-timeout-ms", type=float, default=None,
                   help="the nodes discard a solve slower than this (default: no timeout, reproducible lock-step)")
    p.add_argument("--safety", choices=("on", "off"), default="on",
                   help="the safety layer between controller and actuator (default on; off shows what it prevents)")
    add_bus(p)
    add_build_dir(p)
    add_driver_params(p)
    add_adapt(p)
    add_json(p)
    p.set_defaults(func=run)


def _profile(args: argparse.Namespace) -> Any:
    from hil_sim.traffic.profiles import Scenario

    if args.replay is not None:
        from hil_sim.campaigns.replay import replay_profile

        if not args.data:
            raise ConfigError("--data", "--replay needs --data CSV")
        return replay_profile(args.data, args.replay, args.duration), None
    accel, rng = DEFAULTS[args.case]
    accel = accel if args.accel is None else args.accel
    rng = rng if args.range is None else args.range
    scenario = Scenario(case=args.case, accel=accel, range=rng, duration=args.duration, seed=args.seed,
                        n_followers=args.followers)
    return scenario.profile(), scenario


def _ensure_solver(config: Any, build_dir: Path, allow_generate: bool) -> None:
    from codegen.generate import ensure_built

    ensure_built(config, build_dir, allow_generate, who="sdhl sil")


def _progress(enabled: bool, label: str):  # type: ignore[no-untyped-def]
    if not enabled:
        return None, lambda: None
    from hil_sim.jobs import progress_bar

    bar = progress_bar(None, label, unit="step", leave=False)

    def update(n: int, total: int) -> None:
        if bar.total is None:
            bar.total = total
        bar.n = n
        if n % 20 == 0 or n == total:
            bar.refresh()

    return update, bar.close


def run_one(args: argparse.Namespace, controller: str, out: Path) -> dict[str, Any]:
    from hil_sim.harness.sil import SilOptions, SilRun

    faults = None
    if getattr(args, "faults", None) is not None:
        from hil_sim.harness.faults import load_schedule

        faults = load_schedule(args.faults)
    config = config_from_args(args, controller=controller)
    profile, scenario = _profile(args)  # bad input (an unknown pair, a bad CSV) before any solver build
    _ensure_solver(config, args.build_dir, not args.no_generate)
    options = SilOptions(
        profile=profile, n_followers=args.followers, controller=controller, seed=args.seed,
        duration=args.duration, bus=args.bus, channel=args.channel, realtime=args.realtime,
        budget_ms=args.budget_ms, config=config, build_dir=args.build_dir, out=out,
        leader_gap=getattr(profile, "leader_gap", None), faults=faults, solve_timeout_ms=args.solve_timeout_ms,
        safety=getattr(args, "safety", "on") == "on",
    )
    sil = SilRun(options)
    update, close = _progress(sys.stderr.isatty() and args.duration >= 5, f"sil {controller}")
    try:
        result = sil.run(progress=update)
    except PROJECT_ERRORS:
        if sil.result is not None and sil.result.metrics_json is not None:
            print(f"sdhl sil: the run ended early; partial results written to {out}", file=sys.stderr)
        raise
    finally:
        close()
    metrics = result.metrics
    metrics["files"] = {"trajectories": str(result.trajectories_csv), "metrics": str(result.metrics_json),
                        "can_log": str(result.can_log)}
    return metrics


def _fmt(value: Any) -> str:
    if isinstance(value, list):
        return ", ".join(_fmt(v) for v in value)
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


def run(args: argparse.Namespace) -> int:
    from hil_sim.jobs import sigterm_as_interrupt

    writable_dir(args.out)

    with sigterm_as_interrupt():  # kill ends it as Ctrl-C does, with the partial outputs written
        controllers = ("sdhl", "baseline") if args.controller == "both" else (args.controller,)
        results = {}
        for c in controllers:
            out = args.out / c if len(controllers) > 1 else args.out
            results[c] = run_one(args, c, out)
            if results[c]["partial"]:
                break
        if args.json:
            print_json(results if len(controllers) > 1 else results[controllers[0]])
        else:
            names = list(results)
            print(f"{'metric':<24}" + "".join(f"{n:>26}" for n in names))
            rows = list(SUMMARY) + ["safety", "safety_interventions", "safety_min_slack", "peak_decel"]
            rows += ["deadline_misses", "missed_commands", "rejected_frames", "realtime_factor"]
            for key in rows:
                print(f"{key:<24}" + "".join(f"{_fmt(results[n].get(key)):>26}" for n in names))
            ct = [results[n]["compute_time_us"] for n in names]
            print(f"{'compute_time_us p50/p99':<24}" + "".join(
                f"{_fmt(c['median']) + ' / ' + _fmt(c['p99']):>26}" for c in ct))
            for n in names:
                for f in results[n].get("faults", []):
                    seen = (f"detected after {f['latency_s']:.1f} s by follower {f['detected_by_follower']} "
                            f"({f['detected_by']})" if f["detected"] else "not detected")
                    print(f"{n}: fault {f['label']} ({f['kind']}, expect {f['expect']}): onset "
                          f"{'-' if f['onset'] is None else format(f['onset'], '.1f')} s, {seen}")
            for n in names:
                print(f"{n}: {results[n]['files']['trajectories']}, {results[n]['files']['can_log']}")
        partial = any(r["partial"] for r in results.values())
        if partial:
            print("sdhl sil: interrupted; partial results written (metrics.json has \"partial\": true)",
                  file=sys.stderr)
            return 130
        return 0
