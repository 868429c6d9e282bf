"""``sdhl plant``: the hil_sim world as a real-time process that talks to the controllers only over CAN."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .common import add_driver_params, add_json, config_from_args, print_json, writable_dir


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plant", help="HIL plant: the simulated platoon as a real-time CAN process")
    p.add_argument("--channel", required=True, help="CAN interface, e.g. vcan0 or can0")
    p.add_argument("--followers", type=int, default=2, help="number of followers (controller nodes), 1..8")
    p.add_argument("--interface", choices=("socketcan", "virtual"), default="socketcan")
    p.add_argument("--case", type=int, choices=(1, 2), default=None, help="1: oscillation, 2: braking (Table 1)")
    p.add_argument("--accel", type=float, default=None, help="m/s^2 (case 1 > 0, case 2 < 0)")
    p.add_argument("--range", type=float, default=None, help="speed amplitude (case 1) or reduction (case 2), m/s")
    p.add_argument("--grid", default=None, metavar="CASE:ACCEL:RANGE", help="one cell of the paper grid, e.g. 2:-6:5")
    p.add_argument("--replay", type=int, default=None, metavar="PAIR_ID",
                   help="drive the background HV with a real leader's speed from --data")
    p.add_argument("--data", type=Path, nargs="+", default=None, help="CSV files for --replay")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of real time (default 60)")
    p.add_argument("--seed", type=int, default=0, help="seed of the human leader's noise")
    p.add_argument("--late-ms", type=float, default=50.0,
                   help="a command arriving later than this after its sensor frame counts as late (default 50)")
    p.add_argument("--wait-nodes", type=float, default=0.0, metavar="S",
                   help="before the clock starts, wait up to S seconds for every follower's first command")
    p.add_argument("--out", type=Path, default=Path("build") / "plant", help="output folder (default build/plant)")
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="run under SCHED_FIFO at priority N and lock memory, as a HIL rig would (if not permitted, "
                        "says so and runs at normal priority)")
    add_driver_params(p)
    add_json(p)
    p.set_defaults(func=run)


def _scenario_args(args: argparse.Namespace) -> argparse.Namespace:
    chosen = [name for name, v in (("--case", args.case), ("--grid", args.grid), ("--replay", args.replay))
              if v is not None]
    if len(chosen) > 1:
        raise ConfigError(chosen[1], f"give one of --case, --grid, --replay (got {' and '.join(chosen)})")
    ns = argparse.Namespace(**vars(args))
    if args.grid is not None:
        parts = args.grid.split(":")
        try:
            case, accel, rng = int(parts[0]), float(parts[1]), float(parts[2])
            if len(parts) != 3:
                raise ValueError
        except (ValueError, IndexError):
            raise ConfigError("--grid", f"must be CASE:ACCEL:RANGE (e.g. 2:-6:5), got {args.grid!r}") from None
        if case not in (1, 2):
            raise ConfigError("--grid", f"case must be 1 or 2, got {case}")
        ns.case, ns.accel, ns.range = case, accel, rng
    if ns.case is None:
        ns.case = 2
    return ns


def run(args: argparse.Namespace) -> int:
    from hil_sim.harness.plant import Plant, PlantOptions

    from .sil import _profile

    writable_dir(args.out)
    profile, _ = _profile(_scenario_args(args))
    options = PlantOptions(profile=profile, channel=args.channel, n_followers=args.followers,
                           interface=args.interface, duration=args.duration, seed=args.seed,
                           config=config_from_args(args), out=args.out,
                           leader_gap=getattr(profile, "leader_gap", None), late_ms=args.late_ms,
                           wait_nodes_s=args.wait_nodes)
    if args.rt_priority is not None and not 1 <= args.rt_priority <= 99:
        raise ConfigError("--rt-priority", f"must be in 1..99, got {args.rt_priority}")
    plant = Plant(options)

    def on_signal(signum: int, frame: Any) -> None:
        plant.request_stop()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    from sdhl_runtime.process import enable_realtime

    realtime = enable_realtime(args.rt_priority)
    for line in realtime.messages:
        print(f"sdhl plant: {line}", file=sys.stderr)
    plant.realtime = {"sched_fifo": realtime.realtime, "priority": realtime.priority,
                      "memory_locked": realtime.memory_locked, "messages": realtime.messages}
    try:
        metrics = plant.run()
    finally:
        plant.close()
    if args.json:
        print_json(metrics)
    else:
        lat = metrics["command_latency_ms"]
        print(f"plant on {args.channel}: {metrics['steps']} steps, collisions {metrics.get('collisions')}, "
              f"min_gap {metrics.get('min_gap')}")
        for f in metrics["followers"]:
            fl = f["latency_ms"]
            print(f"follower {f['follower']}: commanded {f['commanded_periods']}, missing {f['missing']}, "
                  f"late {f['late']}, latency median {_ms(fl['median'])} p99 {_ms(fl['p99'])} max {_ms(fl['max'])}")
        print(f"all: command latency median {_ms(lat['median'])} p99 {_ms(lat['p99'])}; files in {args.out}")
    if metrics["partial"]:
        print("sdhl plant: stopped early; partial results written (metrics.json has \"partial\": true)",
              file=sys.stderr)
    return 0


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f} ms"
