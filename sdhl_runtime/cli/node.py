"""``sdhl node``: one follower's controller as a long-running process on a CAN interface (issue 15)."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .common import add_adapt, add_build_dir, add_driver_params, add_json, config_from_args, print_json


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("node", help="one follower's controller process on a CAN interface (e.g. can0)")
    p.add_argument("--channel", required=True, help="CAN interface, e.g. can0 or vcan0")
    p.add_argument("--follower", type=int, required=True, help="this car's follower index k, 1..8")
    p.add_argument("--interface", choices=("socketcan", "virtual"), default="socketcan",
                   help="python-can interface (default socketcan)")
    p.add_argument("--controller", choices=("sdhl", "baseline"), default="sdhl")
    p.add_argument("--nodes", dest="nodes_single", type=int, default=None,
                   help="SDHL tree size (default: the params file's tree.n_max, else 50)")
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="run under SCHED_FIFO at priority N (1..99) and lock memory; if not permitted, says so "
                        "and runs at normal priority")
    p.add_argument("--log", type=Path, default=None, metavar="FILE",
                   help="candump log of every frame received and sent (flushed each period)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: run until SIGTERM/SIGINT)")
    p.add_argument("--budget-ms", type=float, default=10.0, help="compute budget per step (default 10)")
    p.add_argument("--no-trigger", action="store_true",
                   help="step at the deadline only (default: on this follower's VehiclePosition frame, at the "
                        "latest at the deadline)")
    p.add_argument("--stats", type=Path, default=None, metavar="FILE", help="also write the final stats as JSON")
    p.add_argument("--safety", choices=("on", "off"), default="on",
                   help="the safety layer between controller and actuator (default on; docs/safety.md)")
    p.add_argument("--check", action="store_true",
                   help="verify the solver library, the DBC and the interface, then exit (0 all good, 1 not)")
    add_build_dir(p)
    add_driver_params(p)
    add_adapt(p)
    add_json(p)
    p.set_defaults(func=run)


def _options(args: argparse.Namespace) -> Any:
    from ..process import NodeOptions

    if args.rt_priority is not None and not 1 <= args.rt_priority <= 99:
        raise ConfigError("--rt-priority", f"must be in 1..99, got {args.rt_priority}")
    return NodeOptions(channel=args.channel, follower=args.follower, interface=args.interface,
                       config=config_from_args(args), build_dir=args.build_dir, rt_priority=args.rt_priority,
                       log=args.log, duration=args.duration, trigger=not args.no_trigger, budget_ms=args.budget_ms,
                       safety=args.safety == "on")


def _check(args: argparse.Namespace) -> int:
    from ..process import check

    options = _options(args)
    results = check(options)
    if args.json:
        print_json({"ok": all(r["ok"] for r in results), "checks": results})
    else:
        for r in results:
            print(f"{'ok  ' if r['ok'] else 'FAIL'} {r['check']}: {r['detail']}")
    return 0 if all(r["ok"] for r in results) else 1


def run(args: argparse.Namespace) -> int:
    if args.check:
        return _check(args)
    # A stop asked for while the library loads is honoured too: the loop then ends before its first step.
    stop_requested: list[Any] = []

    def on_signal(signum: int, frame: Any) -> None:
        stop_requested.append(signum)
        if proc is not None:
            proc.request_stop()

    proc: Any = None
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    from ..jsonio import dumps
    from ..process import NodeProcess, enable_realtime

    options = _options(args)
    proc = NodeProcess(options)
    if stop_requested:
        proc.request_stop()
    realtime = enable_realtime(options.rt_priority)
    for line in realtime.messages:
        print(f"sdhl node: {line}", file=sys.stderr)
    try:
        stats = proc.run(realtime)
    finally:
        proc.close()  # flushes and closes the candump log
    if args.stats is not None:
        args.stats.parent.mkdir(parents=True, exist_ok=True)
        args.stats.write_text(dumps(stats) + "\n")
    if args.json:
        print_json(stats)
    else:
        c, t = stats["compute"], stats["trigger_to_send"]
        print(f"follower {stats['follower']} on {stats['channel']}: {stats['steps']} steps in "
              f"{stats['run_time_s']:.1f} s, mode {stats['mode']} (steps per mode {stats['steps_per_mode']}), "
              f"deadline misses {stats['deadline_misses']}, rejected {sum(stats['rejected'].values())}, "
              f"bus errors {stats['bus']['errors']} ({len(stats['bus']['outages'])} outages), "
              f"compute median {_us(c['median_us'])} p99 {_us(c['p99_us'])}, "
              f"trigger->send median {_us(t['median_us'])} p99 {_us(t['p99_us'])}")
    return 0


def _us(x: float | None) -> str:
    return "-" if x is None else f"{x:.0f} us"
