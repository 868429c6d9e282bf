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
"""

from __future__ import annotations

import argparse
import math
import signal
import statistics
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .common import add_build_dir, add_json, dumps, print_json, writable_dir

CASES = {1: (2.0, 2.0), 2: (-6.0, 5.0)}  # case -> (accel, range), as `sdhl sil`'s defaults
MODES = ("SDHL", "ACC", "STOP")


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
    jobs = []
    for sched in schedules:
        for controller in controllers:
            for case in cases:
                for seed in range(args.seeds):
                    accel, rng = CASES[case]
                    name = f"{sched.name}_{controller}_case{case}_seed{seed}"
                    jobs.append({
                        "schedule": sched.to_mapping(), "fault": sched.name, "kinds": list(sched.kinds),
                        "controller": controller, "case": case, "accel": accel, "range": rng, "seed": seed,
                        "duration": args.duration, "followers": args.followers, "build_dir": str(args.build_dir),
                        "solve_timeout_ms": args.solve_timeout_ms,
                        "out": str(args.out / "runs" / name) if args.keep_runs else None, "name": name})
    return jobs, schedules


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """One campaign run (in a worker process): the SIL with the job's schedule, summarised. Never raises."""
    from hil_sim.harness.faults import schedule_from_mapping
    from hil_sim.traffic.profiles import Scenario
    from hil_sim.harness.sil import SilOptions, SilRun
    from sdhl_runtime.config import SdhlConfig

    t0 = time.perf_counter()
    out: dict[str, Any] = {k: job[k] for k in ("name", "fault", "kinds", "controller", "case", "seed")}
    metrics: dict[str, Any] = {}
    error = None
    try:
        scenario = Scenario(case=job["case"], accel=job["accel"], range=job["range"], duration=job["duration"],
                            seed=job["seed"], n_followers=job["followers"])
        options = SilOptions(
            profile=scenario.profile(), n_followers=job["followers"], controller=job["controller"], seed=job["seed"],
            duration=job["duration"], config=SdhlConfig(controller=job["controller"]),
            build_dir=Path(job["build_dir"]), out=Path(job["out"]) if job["out"] else None,
            faults=schedule_from_mapping(job["schedule"], source=job["fault"]), handle_signals=False,
            solve_timeout_ms=job["solve_timeout_ms"])
        sil = SilRun(options)
        try:
            metrics = sil.run().metrics
        except Exception as exc:  # noqa: BLE001 - a run that raises is a finding, reported, not a campaign crash
            error = f"{type(exc).__name__}: {exc}"
            metrics = sil.result.metrics if sil.result is not None else {}
    except Exception as exc:  # noqa: BLE001 - the same for a run that cannot even start
        error = f"{type(exc).__name__}: {exc}"
    out.update({
        "wall_s": time.perf_counter() - t0,
        "exception": error,
        "partial": metrics.get("partial", True),
        "collisions": sum(metrics.get("collisions", [])) if metrics.get("collisions") is not None else None,
        "min_gap": min(metrics["min_gap"]) if metrics.get("min_gap") else None,
        "time_in_mode": {m: sum(metrics.get("time_in_mode", {}).get(m, [])) for m in MODES},
        "commands_checked": metrics.get("commands_checked", 0),
        "commands_out_of_bounds": metrics.get("commands_out_of_bounds", 0),
        "node_exceptions": metrics.get("node_exceptions", 0),
        "rejected_frames": metrics.get("rejected_frames", {}),
        "missed_commands": metrics.get("missed_commands", 0),
        "faults": metrics.get("faults", []),
    })
    return out


def _worker_init() -> None:
    # The parent handles Ctrl-C: a worker finishes the run it has, the parent stops handing out new ones.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _fmt(x: Any, digits: int = 1) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def summarize(results: list[dict[str, Any]], schedules: list[Any]) -> dict[str, Any]:
    """Aggregate per (schedule, case, controller) over seeds, and the verdict."""
    order = {s.name: i for i, s in enumerate(schedules)}
    groups: dict[tuple[str, int, str], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["fault"], r["case"], r["controller"]), []).append(r)
    rows = []
    for (fault, case, controller), runs in sorted(
            groups.items(), key=lambda kv: (order.get(kv[0][0], 1e9), kv[0][1], kv[0][2] != "sdhl")):
        mode_total = {m: sum(r["time_in_mode"][m] for r in runs) for m in MODES}
        total = sum(mode_total.values()) or 1.0
        per_fault: list[dict[str, Any]] = []
        labels = list(dict.fromkeys(f["label"] for r in runs for f in r["faults"]))
        for label in labels:
            reports = [f for r in runs for f in r["faults"] if f["label"] == label]
            lat = [f["latency_s"] for f in reports if f["detected"]]
            by = sorted({f["detected_by"] for f in reports if f["detected"]})
            per_fault.append({
                "label": label, "kind": reports[0]["kind"], "expect": reports[0]["expect"],
                "runs": len(reports), "detected_runs": sum(f["detected"] for f in reports),
                "injected_runs": sum(f["onset"] is not None for f in reports),
                "latency_median_s": statistics.median(lat) if lat else None,
                "latency_max_s": max(lat) if lat else None, "detected_by": by})
        gaps = [r["min_gap"] for r in runs if r["min_gap"] is not None]
        rows.append({
            "fault": fault, "case": case, "controller": controller, "runs": len(runs),
            "collisions": sum(r["collisions"] or 0 for r in runs),
            "min_gap": min(gaps) if gaps else None,
            "time_in_mode_pct": {m: 100.0 * mode_total[m] / total for m in MODES},
            "faults": per_fault,
            "commands_checked": sum(r["commands_checked"] for r in runs),
            "commands_out_of_bounds": sum(r["commands_out_of_bounds"] for r in runs),
            "exceptions": sum((r["exception"] is not None) + r["node_exceptions"] for r in runs),
            "partial_runs": sum(bool(r["partial"]) for r in runs),
            "rejected_frames": sum(sum(r["rejected_frames"].values()) for r in runs),
        })
    verdict: dict[str, Any] = {}
    for controller in sorted({r["controller"] for r in results}, key=lambda c: (c != "sdhl", c)):
        mine = [r for r in results if r["controller"] == controller]
        missed = sorted({f"{r['fault']}/{f['label']} (case {r['case']}, seed {r['seed']})" for r in mine
                         for f in r["faults"] if f["expect"] == "detect" and not f["detected"]})
        tolerated = [(r, f) for r in mine for f in r["faults"] if f["expect"] == "tolerate"]
        verdict[controller] = {
            "runs": len(mine),
            "collisions": sum(r["collisions"] or 0 for r in mine),
            "commands_out_of_bounds": sum(r["commands_out_of_bounds"] for r in mine),
            "commands_checked": sum(r["commands_checked"] for r in mine),
            "exceptions": sum((r["exception"] is not None) + r["node_exceptions"] for r in mine),
            "partial_runs": sum(bool(r["partial"]) for r in mine),
            "undetected": missed,
            "tolerated_faults_detected": f"{sum(f['detected'] for _, f in tolerated)}/{len(tolerated)}",
        }
        v = verdict[controller]
        v["pass"] = (v["collisions"] == 0 and v["commands_out_of_bounds"] == 0 and v["exceptions"] == 0
                     and v["partial_runs"] == 0 and not missed)
    return {"rows": rows, "verdict": verdict}


_HEADER = ("fault", "case", "ctrl", "runs", "coll", "min gap", "SDHL%", "ACC%", "STOP%", "detected",
           "latency med/max s", "first evidence", "oob", "exc")


def _table_rows(summary: dict[str, Any]) -> list[tuple[str, ...]]:
    out = []
    for row in summary["rows"]:
        faults = row["faults"]
        if not faults:
            det, lat, by = "-", "-", "-"
        else:
            det = " ".join(f"{f['detected_runs']}/{f['runs']}" + ("t" if f["expect"] == "tolerate" else "")
                           for f in faults)
            lat = " ".join(f"{_fmt(f['latency_median_s'])}/{_fmt(f['latency_max_s'])}" for f in faults)
            by = " ".join(",".join(f["detected_by"]) or "-" for f in faults)
        pct = row["time_in_mode_pct"]
        out.append((row["fault"], str(row["case"]), row["controller"], str(row["runs"]), str(row["collisions"]),
                    _fmt(row["min_gap"]), _fmt(pct["SDHL"]), _fmt(pct["ACC"]), _fmt(pct["STOP"]), det, lat, by,
                    str(row["commands_out_of_bounds"]), str(row["exceptions"])))
    return out


def format_text(summary: dict[str, Any]) -> str:
    rows = [_HEADER] + _table_rows(summary)
    widths = [max(len(r[i]) for r in rows) for i in range(len(_HEADER))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.append("")
    lines += _verdict_lines(summary)
    return "\n".join(lines)


def format_markdown(summary: dict[str, Any], meta: dict[str, Any]) -> str:
    lines = ["# Fault-injection campaign", "",
             f"{meta['runs']} runs ({meta['schedules']} schedules x cases {meta['cases']} x {meta['seeds']} seeds x "
             f"{', '.join(meta['controllers'])}), {meta['duration']:g} s each, {meta['followers']} followers; "
             f"wall time {meta['wall_s']:.0f} s with {meta['workers']} workers"
             + (" -- **partial: interrupted**" if meta["partial"] else "") + ".", "",
             "`detected` is runs with the fault detected / runs (`t`: tolerated by design, detection reported); "
             "latency from the fault's onset to the first evidence (docs/faults.md); `oob` AccelCommand frames "
             "outside [a_min, a_max]; `exc` exceptions.", "",
             "| " + " | ".join(_HEADER) + " |", "|" + "|".join("---" for _ in _HEADER) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in _table_rows(summary)]
    lines += ["", "## Verdict", ""] + [f"- {line}" for line in _verdict_lines(summary)]
    return "\n".join(lines) + "\n"


def _verdict_lines(summary: dict[str, Any]) -> list[str]:
    lines = []
    for controller, v in summary["verdict"].items():
        lines.append(
            f"{controller}: {'PASS' if v['pass'] else 'FAIL'} -- {v['runs']} runs, {v['collisions']} collisions, "
            f"{v['commands_out_of_bounds']} of {v['commands_checked']} commands out of bounds, {v['exceptions']} "
            f"exceptions, {v['partial_runs']} partial runs, {len(v['undetected'])} undetected faults"
            + (f" ({'; '.join(v['undetected'][:6])}{' ...' if len(v['undetected']) > 6 else ''})"
               if v["undetected"] else "")
            + f", tolerated faults detected in {v['tolerated_faults_detected']} runs")
    return lines


class _Progress:
    def __init__(self, total: int) -> None:
        self.total = total
        self.done = 0
        self.bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="campaign", unit="run", file=sys.stderr, leave=False)

    def update(self, result: dict[str, Any]) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.set_postfix_str(result["name"][-40:], refresh=False)
            self.bar.update(1)
        elif self.done == self.total or self.done % max(self.total // 10, 1) == 0:
            print(f"sdhl campaign: {self.done}/{self.total} runs", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _ensure_solvers(controllers: list[str], build_dir: Path, allow_generate: bool) -> None:
    """Every run loads the same libraries: build a missing or stale one (spec hash) once, before the pool starts."""
    from codegen.generate import ensure_built

    from ..config import SdhlConfig

    for controller in controllers:
        ensure_built(SdhlConfig(controller=controller), build_dir, allow_generate, who="sdhl campaign")


def run(args: argparse.Namespace) -> int:
    writable_dir(args.out)
    jobs, schedules = _jobs(args)
    _ensure_solvers(sorted({j["controller"] for j in jobs}), args.build_dir, not args.no_generate)

    def on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    progress = _Progress(len(jobs))
    partial = False
    try:
        if args.workers == 1:
            for job in jobs:
                results.append(run_job(job))
                progress.update(results[-1])
        else:
            with ProcessPoolExecutor(max_workers=args.workers, mp_context=get_context("spawn"),
                                     initializer=_worker_init) as pool:
                pending: set[Future[dict[str, Any]]] = {pool.submit(run_job, job) for job in jobs}
                try:
                    while pending:
                        done, pending = wait(pending, return_when=FIRST_COMPLETED)
                        for fut in done:
                            results.append(fut.result())
                            progress.update(results[-1])
                except KeyboardInterrupt:
                    for fut in pending:
                        fut.cancel()
                    raise
    except KeyboardInterrupt:
        partial = True
    finally:
        progress.close()
    wall = time.perf_counter() - t0
    summary = summarize(results, schedules)
    meta = {"runs": len(results), "planned_runs": len(jobs), "schedules": len(schedules),
            "cases": sorted({j["case"] for j in jobs}), "seeds": args.seeds,
            "controllers": sorted({j["controller"] for j in jobs}, key=lambda c: c != "sdhl"),
            "duration": args.duration, "followers": args.followers, "workers": args.workers, "wall_s": wall,
            "partial": partial, "faults_dir": str(args.faults) if args.faults else "builtin"}
    report = {"meta": meta, "partial": partial, **summary, "runs": sorted(results, key=lambda r: r["name"])}
    (args.out / "campaign.json").write_text(dumps(report) + "\n")
    (args.out / "campaign.md").write_text(format_markdown(summary, meta))
    if args.json:
        print_json(report)
    else:
        print(format_text(summary))
        print(f"\n{len(results)} runs in {wall:.0f} s ({args.workers} workers); "
              f"{args.out / 'campaign.md'}, {args.out / 'campaign.json'}")
    if partial:
        print(f"sdhl campaign: interrupted after {len(results)} of {len(jobs)} runs; partial summary written "
              f"(\"partial\": true)", file=sys.stderr)
        return 130
    return 0

