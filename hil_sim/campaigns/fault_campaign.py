"""The fault-injection campaign (``sdhl campaign``): every fault schedule x case x seed x controller, in the SIL.

:func:`plan_jobs` lays the runs out, :func:`execute` runs them on the shared process pool
(:class:`hil_sim.jobs.ProcessPool`) or in-process and keeps each result in the campaigns' run store
(:class:`hil_sim.jobs.RunStore`, ``OUT/runs/<name>.json``: a campaign run again into the same folder reuses the
runs whose job and solver libraries are unchanged), :func:`run_job` is one run (in a worker), :func:`summarize`
aggregates per (schedule, case, controller) with the verdict, and :func:`write_outputs` writes ``campaign.json``
and ``campaign.md``. The CLI (``sdhl_runtime/cli/campaign.py``) only parses and checks the arguments;
docs/faults.md describes the schedules, the detection latency and the verdict.
"""

from __future__ import annotations

import hashlib
import json
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sdhl_runtime.jsonio import dumps

from ..jobs import ProcessPool, RunStore, fmt_cell, progress_bar, write_text_atomic

CASES = {1: (2.0, 2.0), 2: (-6.0, 5.0)}  # case -> (accel, range), as `sdhl sil`'s defaults
MODES = ("SDHL", "ACC", "STOP")
RECORD_VERSION = 2  # of a stored run's result; a change makes every stored run stale


def plan_jobs(schedules: Sequence[Any], controllers: Sequence[str], cases: Sequence[int], seeds: int,
              duration: float, followers: int, build_dir: Path, solve_timeout_ms: float, out: Path,
              keep_runs: bool) -> list[dict[str, Any]]:
    """One job (a picklable mapping) per schedule x controller x case x seed, in that order."""
    jobs = []
    for sched in schedules:
        for controller in controllers:
            for case in cases:
                for seed in range(seeds):
                    accel, rng = CASES[case]
                    name = f"{sched.name}_{controller}_case{case}_seed{seed}"
                    jobs.append({
                        "schedule": sched.to_mapping(), "fault": sched.name, "kinds": list(sched.kinds),
                        "controller": controller, "case": case, "accel": accel, "range": rng, "seed": seed,
                        "duration": duration, "followers": followers, "build_dir": str(build_dir),
                        "solve_timeout_ms": solve_timeout_ms,
                        "out": str(Path(out) / "runs" / name) if keep_runs else None, "name": name})
    return jobs


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """One campaign run (in a worker process): the SIL with the job's schedule, summarised. Never raises."""
    from sdhl_runtime.config import SdhlConfig

    from ..harness.faults import schedule_from_mapping
    from ..harness.sil import SilOptions, SilRun
    from ..traffic.profiles import Scenario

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
        "emergency_steps": sum(metrics.get("safety_emergency_steps", [])),
        "faults": metrics.get("faults", []),
    })
    return out


def _fmt(x: Any, digits: int = 1) -> str:
    return fmt_cell(x, digits, none="-")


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
            "emergency_steps": sum(r["emergency_steps"] for r in runs),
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
           "latency med/max s", "first evidence", "emerg", "oob", "exc")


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
                    str(row["emergency_steps"]), str(row["commands_out_of_bounds"]), str(row["exceptions"])))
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
             "latency from the fault's onset to the first evidence (docs/faults.md); `emerg` steps the safety layer "
             "braked beyond the comfort bound; `oob` AccelCommand frames "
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
            self.bar = progress_bar(total, "campaign", unit="run", leave=False)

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


def _library_sha256(build_dir: str, controller: str) -> str | None:
    from sdhl_runtime.config import SdhlConfig
    from sdhl_runtime.solver import library_path

    try:
        return hashlib.sha256(library_path(SdhlConfig(controller=controller), Path(build_dir)).read_bytes()
                              ).hexdigest()
    except OSError:
        return None


def fingerprint(job: dict[str, Any], solver_sha256: str | None) -> str:
    """What a stored result of ``job`` must have been made from: the job itself (schedule, case, seed,
    controller, duration, followers, timeout, folders) and the compiled library it loaded."""
    data = {"version": RECORD_VERSION, "job": job, "solver_sha256": solver_sha256}
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:20]


def execute(jobs: Sequence[dict[str, Any]], workers: int, store: RunStore | None = None
            ) -> tuple[list[dict[str, Any]], bool, int]:
    """Every job's :func:`run_job` result as it finishes, whether the campaign was interrupted (Ctrl-C, or
    SIGTERM made a KeyboardInterrupt by the caller: the runs not started are cancelled, those in flight are
    waited for and left out, and the results so far come back, a partial campaign), and how many results came
    from ``store`` (each new one is saved there as it arrives)."""
    results: list[dict[str, Any]] = []
    progress = _Progress(len(jobs))
    partial = False
    shas: dict[tuple[str, str], str | None] = {}
    prints: dict[str, str] = {}
    todo: list[dict[str, Any]] = []
    for job in jobs:
        if store is None:
            todo.append(job)
            continue
        key = (job["build_dir"], job["controller"])
        if key not in shas:
            shas[key] = _library_sha256(*key)
        prints[job["name"]] = fingerprint(job, shas[key])
        record = store.load(job["name"], prints[job["name"]])
        if record is not None and isinstance(record.get("result"), dict):
            results.append(record["result"])
            progress.update(results[-1])
        else:
            todo.append(job)
    reused = len(results)

    def done(result: dict[str, Any]) -> None:
        results.append(result)
        if store is not None:
            store.save({"id": result["name"], "fingerprint": prints[result["name"]], "result": result})
        progress.update(result)

    try:
        if workers == 1:
            for job in todo:
                done(run_job(job))
        else:
            with ProcessPool(workers) as pool:
                pending = [pool.submit(run_job, job) for job in todo]
                try:
                    for fut in pool.as_completed(pending):
                        done(fut.result())
                except KeyboardInterrupt:
                    pool.stop(pending)
                    raise
    except KeyboardInterrupt:
        partial = True
    finally:
        progress.close()
    return results, partial, reused


def document(results: list[dict[str, Any]], jobs: Sequence[dict[str, Any]], schedules: list[Any], *, seeds: int,
             duration: float, followers: int, workers: int, wall_s: float, partial: bool,
             faults_dir: str, reused: int = 0) -> dict[str, Any]:
    """The campaign's summary document (``campaign.json``, ``--json``): ``meta``, ``partial``, the
    :func:`summarize` rows and verdict, and every run's result by name."""
    summary = summarize(results, schedules)
    meta = {"runs": len(results), "planned_runs": len(jobs), "schedules": len(schedules),
            "cases": sorted({j["case"] for j in jobs}), "seeds": seeds,
            "controllers": sorted({j["controller"] for j in jobs}, key=lambda c: c != "sdhl"),
            "duration": duration, "followers": followers, "workers": workers, "wall_s": wall_s,
            "partial": partial, "faults_dir": faults_dir, "reused_runs": reused}
    return {"meta": meta, "partial": partial, **summary, "runs": sorted(results, key=lambda r: r["name"])}


def write_outputs(out: Path, report: dict[str, Any]) -> None:
    """``campaign.json`` and ``campaign.md`` of a :func:`document` in ``out``, each written atomically."""
    write_text_atomic(Path(out) / "campaign.json", dumps(report) + "\n")
    write_text_atomic(Path(out) / "campaign.md", format_markdown(report, report["meta"]))
