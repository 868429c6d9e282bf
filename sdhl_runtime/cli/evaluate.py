"""``sdhl evaluate``: the paper's test grid (or real-data replays) for both controllers, many seeds per cell, on
a local process pool or a Dask cluster; writes ``metrics.json``, ``report.md`` and the figures (DESIGN.md).

Runs are stored one file each under ``OUT/runs/`` as they finish; rerunning the same command resumes an
interrupted campaign. ``distributed`` is imported only with ``--scheduler``.
"""

from __future__ import annotations

import argparse
import math
import json
import os
import sys
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .common import add_adapt, add_build_dir, add_driver_params, add_json, config_from_args, print_json, writable_dir


def add_parser(sub: argparse._SubParsersAction) -> None:
    from hil_sim.campaigns.evaluate import DEFAULT_SEEDS, DEFAULT_TREE_SIZES, DEFAULT_WORKERS, GRIDS
    from hil_sim.campaigns.replay import DEFAULT_HUMAN_WINDOW

    p = sub.add_parser("evaluate", help="the paper's grid (or real-data replays) for SDHL and the baseline: "
                                        "metrics.json, report.md, figures")
    p.add_argument("--grid", choices=GRIDS, default="paper",
                   help="paper: Table 1 (Case 1 and 2, 18 cells); replay: real front-vehicle speeds from --data; "
                        "human: the platoon leader replays recorded human followers from --data")
    p.add_argument("--cells", default=None, metavar="IDS",
                   help="comma-separated cell ids to run (default: the whole grid), e.g. case1_a2_r2,case2_a-6_r5")
    p.add_argument("--seeds", type=int, default=None,
                   help=f"Monte Carlo runs of the human leader per cell and controller (default {DEFAULT_SEEDS}; "
                        "the human grid is deterministic: 1)")
    p.add_argument("--out", type=Path, default=Path("build") / "eval", help="output folder (default build/eval)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run on this existing Dask distributed scheduler instead of the local process pool")
    p.add_argument("--connect-timeout", type=float, default=5.0, metavar="S",
                   help="seconds to wait for --scheduler (default 5)")
    p.add_argument("--workers", type=int, default=DEFAULT_WORKERS,
                   help=f"local worker processes (default {DEFAULT_WORKERS}; ignored with --scheduler)")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated seconds per run, settle included (default 60; replay: the window, capped by this)")
    p.add_argument("--data", type=Path, nargs="+", default=None,
                   help="replay, human: pair CSV files (pair_id,t,v_leader,a_leader,v_follower,a_follower,gap) or "
                        "folders (default ../shared/data beside the checkout; human: its human-follower files)")
    p.add_argument("--pairs", default=None, metavar="IDS",
                   help="human: pair ids to run, e.g. 2-4,6-8,46-165 (default: every pair in --data)")
    p.add_argument("--window", type=float, default=DEFAULT_HUMAN_WINDOW, metavar="S",
                   help=f"human: cut longer records into windows of S seconds (default {DEFAULT_HUMAN_WINDOW:g})")
    p.add_argument("--followers", type=int, default=2, help="automated followers, 1..8 (default 2)")
    p.add_argument("--safety", choices=("on", "off"), default="on",
                   help="the nodes' safety layer (default on; the hard grid runs every cell with it on and off)")
    p.add_argument("--profile", type=Path, default=None, metavar="FILE",
                   help="`sdhl profile --json` output for the computation-time figure (default: measure here)")
    p.add_argument("--tree-sizes", default=",".join(str(n) for n in DEFAULT_TREE_SIZES),
                   help="tree sizes to time when there is no --profile (default %(default)s)")
    p.add_argument("--no-generate", action="store_true", help="do not build missing solvers, fail instead")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--no-figures", action="store_true", help="write report.md without drawing the PNG figures")
    p.add_argument("--splice", default=None, metavar="A:B,...",
                   help="human: spliced records, the lead driver changing mid-run: pair A's driver for --splice-at "
                        "seconds, then pair B's from the sample of matching speed (with --pairs: in addition)")
    p.add_argument("--splice-at", type=float, default=150.0, metavar="S",
                   help="human: seconds of the first driver in a spliced record (default 150)")
    p.add_argument("--nodes", dest="nodes_single", type=int, default=None,
                   help="SDHL tree size n_max of every run (default: the params file's tree.n_max, else 50)")
    add_build_dir(p)
    add_driver_params(p)
    add_adapt(p, both=True)
    add_json(p)
    p.set_defaults(func=run)


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError("--tree-sizes", f"expected comma-separated integers, got {text!r}") from None
    if not sizes or any(not 2 <= n <= 2000 for n in sizes):
        raise ConfigError("--tree-sizes", f"need sizes in 2..2000, got {text!r}")
    return sorted(set(sizes))


def _check_args(args: argparse.Namespace) -> None:
    from hil_sim.traffic.profiles import DEFAULT_SETTLE

    from hil_sim.campaigns.evaluate import DEFAULT_SEEDS

    if args.seeds is None:
        args.seeds = 1 if args.grid == "human" else DEFAULT_SEEDS
    if args.seeds < 1:
        raise ConfigError("--seeds", f"must be >= 1, got {args.seeds}")
    if not 1 <= args.followers <= 8:
        raise ConfigError("--followers", f"must be in 1..8, got {args.followers}")
    if args.pairs is not None and args.grid != "human":
        raise ConfigError("--pairs", "only the human grid takes --pairs (the replay grid has fixed windows)")
    if args.splice is not None and args.grid != "human":
        raise ConfigError("--splice", "only the human grid takes --splice")
    if args.splice is not None:  # its syntax before any data is read
        from hil_sim.campaigns.replay import parse_splices

        parse_splices(args.splice)
    if args.adapt == "both" and args.grid != "human":
        raise ConfigError("--adapt", "both: only on the human grid (the others' leader is the controller's own model)")
    if not (math.isfinite(args.splice_at) and args.splice_at > 0):
        raise ConfigError("--splice-at", f"must be > 0, got {args.splice_at}")
    if args.workers < 1:
        raise ConfigError("--workers", f"must be >= 1, got {args.workers}")
    if args.duration is not None and not args.duration > DEFAULT_SETTLE + 1.0:
        raise ConfigError("--duration", f"must exceed the settle time {DEFAULT_SETTLE:g} s by at least 1 s, "
                                        f"got {args.duration}")
    if not args.connect_timeout > 0:
        raise ConfigError("--connect-timeout", f"must be > 0, got {args.connect_timeout}")
    if args.scheduler is not None:
        from hil_sim.campaigns.evaluate import check_scheduler_address

        check_scheduler_address(args.scheduler)


def _human_files(paths: list[Path] | None) -> list[Path]:
    """``--data`` for the human grid: files as given; a folder gives its human-follower files (the ZalaZone
    followers drove on ACC)."""
    from hil_sim.campaigns.eval_replay import data_files

    return data_files(paths, names=("ngsim_i80_precise_pairs.csv", "openacc_astazero_human_pairs.csv"))


def _cells(args: argparse.Namespace) -> list[Any]:
    from hil_sim.campaigns import evaluate as ev

    if args.grid == "human":
        from hil_sim.calib.calib_data import parse_pair_ids
        from hil_sim.campaigns.replay import load_human_windows

        from hil_sim.traffic.profiles import DEFAULT_SETTLE

        files = _human_files(args.data)
        windows = []
        if args.pairs is not None or args.splice is None:
            windows = load_human_windows(files, None if args.pairs is None else parse_pair_ids(args.pairs),
                                         args.window)
        if args.splice is not None:
            from hil_sim.campaigns.replay import load_spliced_windows, parse_splices

            windows += load_spliced_windows(files, parse_splices(args.splice), args.splice_at, args.window)
        if args.duration is not None:  # the cell's window is what is replayed
            windows = [w.truncated(args.duration - DEFAULT_SETTLE) for w in windows]
        return ev.human_cells(windows)
    if args.grid == "hard":
        from hil_sim.campaigns.hard import hard_cells

        return hard_cells()
    if args.grid == "replay":
        from hil_sim.campaigns.eval_replay import load_traces

        return ev.replay_cells(load_traces(args.data))
    return ev.paper_cells()


def _solver_dir(config: Any, build_dir: Path) -> Path:
    """The default configuration's solvers live in ``build_dir``; others (``--driver-params``) in a folder of
    their own, keyed by spec hash: a process cannot load two libraries of one name from one path."""
    from ..config import SdhlConfig, spec_hash

    if config.with_controller("sdhl") == SdhlConfig():
        return build_dir
    return build_dir / "variants" / spec_hash(config.with_controller("sdhl"))


def _ensure_solvers(config: Any, build_dir: Path, allow_generate: bool) -> list[dict[str, str]]:
    """Both solvers, rebuilt when missing or stale. (``sil._ensure_solver`` checks only that the library exists,
    which lets a library of another spec through to the workers, where every run would fail.)"""
    from hil_sim.campaigns.evaluate import ensure_solver

    from ..config import spec_hash

    out = []
    for ctrl in ("sdhl", "baseline"):
        cfg = config.with_controller(ctrl)
        ensure_solver(cfg, build_dir, allow_generate)
        out.append({"controller": ctrl, "name": cfg.solver_name, "spec_hash": spec_hash(cfg)})
    return out


def _compute_time(args: argparse.Namespace, config: Any, build_dir: Path, records: dict[str, Any],
                  specs: list[Any]) -> dict[str, Any] | None:
    """A measurement over the tree cell's recorded states (cached in OUT), when there is no ``--profile``."""
    from hil_sim.jobs import write_json_atomic
    from hil_sim.campaigns.evaluate import inputs_from_series, measure_compute_time

    from ..config import spec_hash

    sizes = _sizes(args.tree_sizes)
    tree_rec = next((records[s.id] for s in specs if s.detail and s.controller == "sdhl" and s.id in records
                     and "tree" in records[s.id]), None)
    tree_rec = tree_rec or next((records[s.id] for s in specs if s.detail and s.id in records), None)
    if tree_rec is None:
        return None
    key = {"sizes": sizes, "spec_hash": spec_hash(config.with_controller("sdhl")), "run": tree_rec["id"],
           "version": 1}
    cache = args.out / "compute_time.json"
    try:
        cached = json.loads(cache.read_text())
        if cached.get("key") == key:
            return cached["compute_time"]
    except (OSError, ValueError, AttributeError):
        pass
    length = config.vehicle.vehicle_length
    states = [s for k in (1, 2) for s in inputs_from_series(tree_rec["series"], k, length)]
    print(f"sdhl evaluate: timing the compiled step for tree sizes {','.join(map(str, sizes))} "
          f"on {len(states)} recorded states", file=sys.stderr)
    result = measure_compute_time(config, build_dir, sizes, states, repeat=3,
                                  allow_generate=not args.no_generate)
    result["states_from"] = tree_rec["id"]
    write_json_atomic(cache, {"key": key, "compute_time": result})
    return result


def _log_invocation(out: Path, outcome: Any) -> list[dict[str, Any]]:
    """Append this invocation's timing to ``OUT/invocations.jsonl`` and return the whole log: a resumed or
    report-only rerun must not hide how long the runs took when they were executed."""
    import time

    entry = {"finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "executed": outcome.executed,
             "reused": outcome.reused, "failed": len(outcome.failed), "interrupted": outcome.interrupted,
             "wall_s": round(outcome.wall_s, 3), "runs_per_s": outcome.runs_per_s, "executor": outcome.executor,
             "load_average": [round(x, 2) for x in os.getloadavg()]}
    path = out / "invocations.jsonl"
    with path.open("a") as fh:
        fh.write(json.dumps(entry) + "\n")
    log = []
    for line in path.read_text().splitlines():
        try:
            log.append(json.loads(line))
        except ValueError:
            continue  # a line torn by a crash
    return log


def _code_version() -> dict[str, Any]:
    """The checkout's commit and how many tracked files differ from it (the runs used the working tree)."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.splitlines()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "modified_files": None}
    return {"commit": commit or None, "modified_files": len(dirty)}


def run(args: argparse.Namespace) -> int:
    from hil_sim.campaigns import evaluate as ev

    _check_args(args)
    writable_dir(args.out)
    config = config_from_args(args, controller="sdhl")
    cells = ev.select_cells(_cells(args), None if args.cells is None else
                            [c.strip() for c in args.cells.split(",") if c.strip()], args.grid)
    if args.adapt != "both":
        return _campaign(args, config, cells, args.out)
    return _adapt_both(args, config, cells)


def _adapt_both(args: argparse.Namespace, config: Any, cells: list[Any]) -> int:
    """``--adapt both``: the campaign without adaptation, then with it (the baseline's runs, which do not depend on
    it, are reused), then the paired comparison: ``adaptation.json``, ``adaptation.md``, ``fig_adaptation.png``."""
    import shutil

    from hil_sim.campaigns import adaptation
    from hil_sim.campaigns import evaluate as ev
    from hil_sim.jobs import write_json_atomic

    outs = {mode: args.out / f"adapt-{mode}" for mode in ("off", "on")}
    code = _campaign(args, config.with_adapt(False), cells, outs["off"], emit=not args.json)
    if code != 0:
        return code
    stores = {mode: ev.RunStore(out) for mode, out in outs.items()}
    for cell in cells:  # the baseline's runs do not depend on adaptation: the second campaign reuses them
        src, dst = (stores[mode].path(ev.RunSpec(cell, "baseline", 0)) for mode in ("off", "on"))
        if src.exists() and not dst.exists():
            shutil.copy2(src, dst)
    code = _campaign(args, config.with_adapt(True), cells, outs["on"], emit=not args.json)
    if code != 0:
        return code
    records: dict[str, dict[str, Any]] = {mode: {} for mode in outs}
    for mode, store in stores.items():
        for cell in cells:
            path = store.path(ev.RunSpec(cell, "sdhl", 0))
            if path.exists():
                records[mode][cell.id] = json.loads(path.read_text())
    doc = adaptation.compare(cells, records["off"], records["on"])
    write_json_atomic(args.out / "adaptation.json", doc)
    command = "sdhl " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("sdhl") else ""
    (args.out / "adaptation.md").write_text(adaptation.report_markdown(doc, command))
    fig = None if args.no_figures else adaptation.plot(doc, args.out / "fig_adaptation.png")
    summary = {"out": str(args.out), "report": str(args.out / "adaptation.md"), "figure": str(fig) if fig else None,
               "windows": doc.get("windows"), "prediction_after": doc.get("prediction_after", {}).get("all"),
               "splice": {k: v for k, v in (doc.get("splice") or {}).items() if k in ("windows", "recovered_within_s")},
               "moe_worse_beyond_ci": [m["key"] for m in doc.get("moe", []) if m["worse_beyond_ci"]],
               "checks": doc.get("checks")}
    if args.json:
        print_json(summary)
    else:
        a = summary["prediction_after"] or {}
        print(f"adaptation off vs on over {doc.get('windows')} windows, after {adaptation.AFTER_S:g} s: NLL "
              f"{(a.get('off') or {}).get('nll')} -> {(a.get('on') or {}).get('nll')}, 90 % coverage "
              f"{(a.get('off') or {}).get('coverage90')} -> {(a.get('on') or {}).get('coverage90')}; MOEs worse beyond "
              f"their CI: {summary['moe_worse_beyond_ci'] or 'none'}; report: {summary['report']}")
    return 0


def _campaign(args: argparse.Namespace, config: Any, cells: list[Any], out: Path, emit: bool = True) -> int:
    """One campaign into ``out``; ``emit``: print its summary (--adapt both prints one of its own instead)."""
    from hil_sim.campaigns import evaluate as ev
    from hil_sim.jobs import write_json_atomic
    from hil_sim.jobs import sigterm_as_interrupt
    from hil_sim.reports.report import fmt_pct, fmt_pct_ci, setup_notes, write_report

    writable_dir(out)
    profile = ev.load_profile(args.profile) if args.profile is not None else None
    build_dir = _solver_dir(config, args.build_dir)
    solvers = _ensure_solvers(config, build_dir, not args.no_generate)
    settings = ev.Settings(config=config, build_dir=str(build_dir.resolve()), duration=args.duration,
                           n_followers=args.followers, tree_cell=ev.tree_cell_id(cells),
                           solver_digests=ev.solver_digests(config, build_dir), safety=args.safety == "on")
    specs = ev.plan(cells, list(range(args.seeds)))
    store = ev.RunStore(out)
    pool = ev.DaskPool(args.scheduler, args.connect_timeout) if args.scheduler else ev.LocalPool(args.workers)

    with sigterm_as_interrupt():  # kill ends it as Ctrl-C does: the runs in flight finish, the rest is resumable
        try:
            outcome = ev.run_campaign(specs, settings, store, pool, progress=not args.no_progress)
        finally:
            pool.close()

    invocations = _log_invocation(out, outcome)
    durations = sorted({settings.run_duration(c) for c in cells})
    campaign = {
        "grid": args.grid, "seeds": args.seeds, "settle": settings.settle, "n_followers": settings.n_followers,
        "durations_s": durations,
        "duration_desc": f"{durations[0]:g} s" if len(durations) == 1 else f"{durations[0]:g}-{durations[-1]:g} s",
        "solvers": ", ".join(f"{s['name']} (spec {s['spec_hash']}, library sha256 "
                             f"{(settings.solver_digest(s['controller']) or '')[:12]})" for s in solvers),
        "driver": (f"{args.driver_params}" if args.driver_params else "paper Table 2")
        + f" (v0 {config.driver.v0:g}, beta {config.driver.beta:g}, s_c {config.driver.s_c:g}, "
          f"alpha {config.driver.alpha:g}, sigma0 {config.driver.sigma0:g}, {config.driver.intervals} intervals)",
        "cells": [{"cell": c.id, **c.describe(), "note": c.note} for c in cells],
        "tree_cell": settings.tree_cell, "tree_time": settings.tree_time, "code": _code_version(),
        "invocations": invocations, "safety": "on and off per cell" if args.grid == "hard" else args.safety,
        "adapt": "on" if config.adapt else "off",
    }
    compute = profile
    if compute is None and outcome.records and not outcome.interrupted and args.grid != "hard":
        compute = _compute_time(args, config, build_dir, outcome.records, specs)
    doc = ev.document(specs, outcome, campaign, compute)
    write_json_atomic(out / "metrics.json", doc)
    written: dict[str, Any] = {"report": None, "figures": []}
    if outcome.records and not outcome.interrupted:  # an interrupted campaign is left quickly: no figures
        details = ev.details(specs, outcome.records)
        if args.grid == "hard":
            from hil_sim.campaigns.hard import write_hard_report

            written = write_hard_report(doc, out)
        else:
            written = write_report(doc, details, out, notes=setup_notes(doc, details, config), config=config,
                                   figures=not args.no_figures)

    summary = {
        "out": str(out), "metrics": str(out / "metrics.json"), **written,
        "runs_planned": len(specs), "runs_finished": len(outcome.records), "runs_executed_now": outcome.executed,
        "runs_reused": outcome.reused, "runs_failed": len(outcome.failed), "wall_s": outcome.wall_s,
        "runs_per_s": outcome.runs_per_s, "interrupted": outcome.interrupted,
        "headline": [{"metric": h["key"], "paper": h["paper"], "ours_pct": h["all"]["mean_pct"],
                      "ci95_pct": h["all"]["ci95_pct"], **h["verdict"]} for h in doc["headline"]],
        "collisions": {c: v["runs_with_collision"] for c, v in doc["checks"].items()},
        "solver_failures": {c: v["solver_failures"] for c, v in doc["checks"].items()},
    }
    if args.grid == "hard":
        from hil_sim.campaigns.hard import summary as hard_summary

        summary["hard"] = hard_summary(doc)
    if not emit:
        pass
    elif args.json:
        print_json(summary)
    else:
        rate = f", {outcome.runs_per_s:.2f} runs/s" if outcome.runs_per_s else ""
        print(f"{len(outcome.records)}/{len(specs)} runs ({outcome.executed} now, {outcome.reused} reused) in "
              f"{outcome.wall_s:.0f} s{rate}; {outcome.executor}")
        for h in summary["headline"]:
            print(f"  {h['metric']:<26} paper {h['paper']:<15} ours {fmt_pct(h['ours_pct'])} "
                  f"{fmt_pct_ci(h['ci95_pct'])}  ({h['direction']})")
        print(f"  collisions (runs): {summary['collisions']}  solver failures (steps): {summary['solver_failures']}")
        print(f"report: {written['report']}  metrics: {summary['metrics']}")
    if outcome.interrupted:
        print(f"sdhl evaluate: interrupted; {len(outcome.records)}/{len(specs)} runs saved in {store.dir}; "
              "rerun the same command to resume", file=sys.stderr)
        return 130
    if outcome.failed:
        run_id, error = outcome.failed[0]
        print(f"sdhl evaluate: error: {len(outcome.failed)} run(s) failed, first {run_id}: {error}", file=sys.stderr)
        return 1
    return 0
