"""``sdhl profile``: per-step latency of the compiled step on replayed closed-loop states (DESIGN.md, CLI contract).

What is measured, and how:

* The states: :func:`hil_sim.harness.state_stream.record_stream` runs a Case 1 and a Case 2 scenario closed loop with
  the compiled step (at ``--stream-nodes``, default the paper's 50) and records every follower's input, so the
  replay sees the active sets, tree shapes and predecessor plans of real use. It is recorded once per run and
  replayed through every tree size.
* The step: ``Controller.step`` timed from Python with ``perf_counter_ns`` around the call, ``--repeat`` passes
  over the whole stream after a warm-up pass; median, p90, p99 and max over all samples. The split comes from
  the clocks inside the C step (tree growth; per-depth aggregates + condensing; QP solve); ``call`` is the
  Python-timed step minus the C total (argument packing, ctypes, building the result).
* Memory: the workspace the step works in (allocated once by the runtime), a tracemalloc pass showing what
  Python retains per step after warm-up, and a scan of the generated C sources (and, with binutils, of the
  library's imports) for malloc/calloc/realloc/free.
* Peers (:mod:`codegen.peers`): CasADi + qpOASES, cvxpy + Clarabel and OSQP on the same states at a few sizes,
  each one's median, its ratio to ours on the same states, and its largest |u0 - ours|.

Imports of codegen (casadi), hil_sim, matplotlib and the peers are inside ``run``.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import SdhlConfig, TreeSpec
from ..errors import ConfigError
from ..solver import Controller
from ..state import ControllerInput
from .common import add_build_dir, add_driver_params, add_json, config_from_args, print_json, writable_dir

DEFAULT_NODES = (10, 20, 50, 100, 200, 500, 1000)
PEER_NAMES = ("casadi", "cvxpy", "osqp")
DEFAULT_PEER_NODES = (50, 100)
# The paper (section 5, Fig. 14): MATLAB quadprog on an i5-13500H.
PAPER_POINTS_US = {50: 3200.0, 100: 8100.0}
PAPER_SLOPE_US_PER_10 = 790.0
SLOPE_RANGE = (50, 1000)
TRACEMALLOC_STEPS = 200
_ALLOC_CALL = re.compile(r"\b(malloc|calloc|realloc|free)\s*\(")
_ALLOC_SYMBOLS = ("malloc", "calloc", "realloc", "free")


# -- arguments ------------------------------------------------------------------------------------------------

def _node_list(text: str) -> tuple[int, ...]:
    """Comma-separated tree sizes, each valid for TreeSpec (argparse names the flag in its message)."""
    items = [t.strip() for t in text.split(",")]
    if any(not t for t in items):
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")
    sizes = []
    for t in items:
        try:
            n = int(t)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{t!r} is not an integer") from None
        try:
            TreeSpec(n_max=n)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(f"tree size {exc.problem}") from None
        sizes.append(n)
    return tuple(sorted(set(sizes)))


def _node_count(text: str) -> int:
    sizes = _node_list(text)
    if len(sizes) != 1:
        raise argparse.ArgumentTypeError(f"expected one tree size, got {text!r}")
    return sizes[0]


def _int_at_least(lo: int) -> Any:
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if n < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {n}")
        return n
    return parse


def _positive_float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(x) or x <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return x


def _peer_list(text: str) -> tuple[str, ...]:
    if text == "none":
        return ()
    if text == "all":
        return PEER_NAMES
    names = tuple(t.strip() for t in text.split(","))
    bad = [n for n in names if n not in PEER_NAMES]
    if bad:
        raise argparse.ArgumentTypeError(
            f"unknown peer {bad[0]!r}; valid: none, all, or a list of {', '.join(PEER_NAMES)}")
    return tuple(dict.fromkeys(names))


COMPILED_PEER_NAMES = ("daqp", "piqp", "proxsuite")


def _compiled_peer_list(text: str) -> tuple[str, ...]:
    if text == "none":
        return ()
    if text == "all":
        return COMPILED_PEER_NAMES
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [n for n in names if n not in COMPILED_PEER_NAMES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown compiled peer {bad[0] if bad else text!r}; choose from none, all, "
                                         f"{', '.join(COMPILED_PEER_NAMES)}")
    return names


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("profile", help="latency of the compiled step on replayed closed-loop states, and peers")
    p.add_argument("--nodes", type=_node_list, default=DEFAULT_NODES,
                   help="tree sizes n_max, comma-separated (default: %(default)s)".replace(
                       "%(default)s", ",".join(map(str, DEFAULT_NODES))))
    p.add_argument("--repeat", type=_int_at_least(1), default=5,
                   help="timed passes over the replayed stream per size (default 5)")
    p.add_argument("--controller", choices=("sdhl", "baseline"), default="sdhl")
    p.add_argument("--peers", type=_peer_list, default=PEER_NAMES,
                   help="peer solvers on the same states: none, all, or a list of casadi,cvxpy,osqp (default all)")
    p.add_argument("--peer-nodes", type=_node_list, default=None,
                   help="tree sizes at which the peers (Python-level and compiled) run, a subset of --nodes "
                        "(default: 50 and 100 where "
                        "profiled, else the smallest size)")
    p.add_argument("--peer-states", type=_int_at_least(1), default=20,
                   help="states of the stream the peers solve, spread over it (default 20)")
    p.add_argument("--peer-repeat", type=_int_at_least(1), default=3,
                   help="timed solves per peer and state (default 3)")
    p.add_argument("--compiled-peers", type=_compiled_peer_list, default=COMPILED_PEER_NAMES,
                   help="like-for-like compiled peers on our condensed QP: none, all, or a list of "
                        "daqp,piqp,proxsuite (default all)")
    p.add_argument("--compiled-states", type=_int_at_least(1), default=300,
                   help="states of the stream the compiled peers solve, spread over it (default 300)")
    p.add_argument("--duration", type=_positive_float, default=30.0,
                   help="simulated seconds of each recorded scenario (default 30, of which 5 s settle)")
    p.add_argument("--stream-nodes", type=_node_count, default=50,
                   help="tree size of the controller that drives the recorded closed loop (default 50)")
    p.add_argument("--adapt-cost", action="store_true",
                   help="also time the online estimator of the leader model (at --stream-nodes)")
    p.add_argument("--plot", type=Path, default=None, help="write a PNG of time against tree size (cf. Fig. 14)")
    p.add_argument("--force", action="store_true", help="regenerate the solvers even when the spec hash matches")
    add_build_dir(p)
    add_driver_params(p)
    add_json(p)
    p.set_defaults(func=run)


# -- measurement -------------------------------------------------------------------------------------------------

@dataclass
class Samples:
    py_us: list[float]
    c_total: list[float]
    tree: list[float]
    condense: list[float]
    solve: list[float]
    iterations: list[int]
    depth: list[int]
    nodes: list[int]
    failed: int


def _percentile(values: Sequence[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else math.nan


def _median(values: Sequence[float]) -> float:
    return _percentile(values, 50.0)


def time_steps(ctrl: Controller, states: Sequence[ControllerInput], repeat: int, progress: Any = None) -> Samples:
    """``repeat`` timed passes over ``states`` after one untimed warm-up pass (at most 200 states)."""
    step = ctrl.step
    clock = time.perf_counter_ns
    for s in states[:200]:
        step(s)
    out = Samples([], [], [], [], [], [], [], [], 0)
    gc.collect()
    for _ in range(repeat):
        for s in states:
            t0 = clock()
            r = step(s)
            t1 = clock()
            out.py_us.append((t1 - t0) / 1e3)
            out.c_total.append(r.time_us)
            out.tree.append(r.tree_us)
            out.condense.append(r.condense_us)
            out.solve.append(r.solve_us)
            out.iterations.append(r.iterations)
            out.depth.append(r.depth)
            out.nodes.append(r.nodes)
            out.failed += not r.ok
        if progress is not None:
            progress.update(len(states))
    return out


def adaptation_cost(cfg: SdhlConfig, build_dir: Path, states: Sequence[ControllerInput], repeat: int) -> dict[str, Any]:
    """The online estimator's cost in the runtime (issue 16: at most 5 us per step): on the same states, in
    interleaved passes, the estimator's C call alone (timed from Python, ctypes included) and the whole step
    with adaptation off and on; medians, p99 and the ratio of the step's medians."""
    off = Controller(cfg.with_adapt(False), build_dir)
    on = Controller(cfg.with_adapt(True), build_dir)
    assert on.estimator is not None
    est, clock = on.estimator, time.perf_counter_ns
    for s in states[:200]:
        off.step(s)
        on.step(s)
    t_est: list[float] = []
    t_off: list[float] = []
    t_on: list[float] = []
    gc.collect()
    for _ in range(repeat):
        for s in states:
            t0 = clock()
            off.step(s)
            t1 = clock()
            on.step(s)
            t2 = clock()
            est.update()  # (one more sample of the same state: only its time is kept)
            t3 = clock()
            t_off.append((t1 - t0) / 1e3)
            t_on.append((t2 - t1) / 1e3)
            t_est.append((t3 - t2) / 1e3)
    out = {"samples": len(t_est), "nodes": cfg.n_nodes}
    for name, xs in (("estimator_call_us", t_est), ("step_off_us", t_off), ("step_on_us", t_on)):
        out[name] = {"median": _percentile(xs, 50), "p99": _percentile(xs, 99)}
    out["step_on_over_off"] = out["step_on_us"]["median"] / out["step_off_us"]["median"]
    out["estimator_state"] = est.state()
    return out


def python_allocations(ctrl: Controller, states: Sequence[ControllerInput]) -> dict[str, Any]:
    """What Python keeps per step after warm-up (tracemalloc).

    The first traced windows of steps settle interpreter caches and free lists; over the next window, the memory
    still held that was allocated outside this module and tracemalloc itself (i.e. by the step: the runtime,
    ctypes) is what a step retains. Also the transient peak within the window (one step's result objects).
    """
    n = min(len(states), TRACEMALLOC_STEPS)
    window = list(states[:n])
    step = ctrl.step
    for s in window:
        step(s)
    gc.collect()
    # not the step's: anything tracemalloc does (snapshots, its filters' regexes) and this module's own readings
    ours = [tracemalloc.Filter(False, tracemalloc.__file__, all_frames=True), tracemalloc.Filter(False, __file__)]
    tracemalloc.start(32)
    try:
        for _ in range(2):
            for s in window:
                step(s)
        before = tracemalloc.take_snapshot().filter_traces(ours)
        base, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for s in window:
            step(s)
        _, peak = tracemalloc.get_traced_memory()
        after = tracemalloc.take_snapshot().filter_traces(ours)
    finally:
        tracemalloc.stop()
    diff = after.compare_to(before, "lineno")
    grown = [st for st in diff if st.size_diff > 0]
    # blocks allocated during the window and still held (a leak would show here, with its line in grown_at);
    # the net change can be negative when the window frees what an earlier one held (e.g. the last result)
    return {"steps": n, "retained_bytes_per_step": sum(st.size_diff for st in grown) / n,
            "net_bytes_over_window": sum(st.size_diff for st in diff), "transient_peak_bytes": peak - base,
            "grown_at": [str(st) for st in grown[:3]]}


def _strip_c_comments(text: str) -> str:
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
    text = re.sub(r"//[^\n]*", " ", text)
    return re.sub(r'"(?:\\.|[^"\\])*"', '""', text)


def c_allocations(directory: Path, library: Path) -> dict[str, Any]:
    """Calls of malloc/calloc/realloc/free in the sources of the step's path (everything but the backup QP
    solver, which allocates and runs only when the interior-point method fails), and such imports of that path
    compiled on its own (-DSDHL_NO_BACKUP, nm): the step allocates nothing, by construction and by linking."""
    from codegen.generate import compile_sources

    calls = []
    sources = sorted(p for p in directory.glob("*.c") if not p.name.endswith(("_backup.c", "_driver.c")))
    for src in sources:
        for lineno, line in enumerate(_strip_c_comments(src.read_text()).splitlines(), 1):
            if _ALLOC_CALL.search(line):
                calls.append(f"{src.name}:{lineno}: {line.strip()}")
    imports: list[str] | None = None
    nm = shutil.which("nm")
    if nm is not None:
        step_only = directory / "step_path_only.so.tmp"
        compile_sources(sources, step_only, ("-DSDHL_NO_BACKUP",))
        proc = subprocess.run([nm, "-D", "--undefined-only", str(step_only)], capture_output=True, text=True)
        step_only.unlink()
        if proc.returncode == 0:
            names = {ln.split()[-1].split("@")[0] for ln in proc.stdout.splitlines() if ln.strip()}
            imports = sorted(names & set(_ALLOC_SYMBOLS))
    return {"sources": [s.name for s in sources], "calls": calls, "library_imports": imports,
            "none": not calls and not imports,
            "backup_path": "allocates (DAQP's workspace); taken only when the interior-point method fails"}


def workspace_bytes(config: SdhlConfig, library: Path) -> int:
    lib = ctypes.CDLL(str(library.resolve()))
    fn = getattr(lib, f"{config.solver_name}_workspace_size")
    fn.restype = ctypes.c_int
    return int(fn())


def summarise(nodes: int, config: SdhlConfig, s: Samples) -> dict[str, Any]:
    call = [p - c for p, c in zip(s.py_us, s.c_total)]
    other = [c - t - k - q for c, t, k, q in zip(s.c_total, s.tree, s.condense, s.solve)]
    return {
        "nodes": nodes,
        "solver": config.solver_name,
        "samples": len(s.py_us),
        "median_us": _median(s.py_us),
        "p90_us": _percentile(s.py_us, 90),
        "p99_us": _percentile(s.py_us, 99),
        "max_us": max(s.py_us),
        "min_us": min(s.py_us),
        "p1_us": _percentile(s.py_us, 1),
        "breakdown_us": {"tree": _median(s.tree), "condense": _median(s.condense), "solve": _median(s.solve),
                         "call": _median(call)},
        "c_total_median_us": _median(s.c_total),
        "c_total_p99_us": _percentile(s.c_total, 99),
        "c_other_median_us": _median(other),
        "qp_iterations_median": _median(s.iterations),
        "qp_iterations_max": max(s.iterations),
        "depth_median": _median(s.depth),
        "depth_min": min(s.depth),
        "depth_max": max(s.depth),
        "tree_nodes_median": _median(s.nodes),
        "failed_steps": s.failed,
    }


def slope(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Least-squares slope of the median against the tree size on SLOPE_RANGE (all sizes if fewer than 2 there)."""
    import numpy as np

    pts = [(r["nodes"], r["median_us"]) for r in results if SLOPE_RANGE[0] <= r["nodes"] <= SLOPE_RANGE[1]]
    if len(pts) < 2:
        pts = [(r["nodes"], r["median_us"]) for r in results]
    if len(pts) < 2 or len({n for n, _ in pts}) < 2:
        return {"us_per_10_nodes": None, "sizes": [n for n, _ in pts], "paper_us_per_10_nodes": PAPER_SLOPE_US_PER_10}
    x = np.array([n for n, _ in pts], dtype=float)
    y = np.array([m for _, m in pts], dtype=float)
    k, c = np.polyfit(x, y, 1)
    segments = [round(10.0 * (y[i + 1] - y[i]) / (x[i + 1] - x[i]), 3) for i in range(len(x) - 1)]
    return {"us_per_10_nodes": 10.0 * float(k), "intercept_us": float(c), "sizes": [int(v) for v in x],
            "segment_us_per_10_nodes": segments, "paper_us_per_10_nodes": PAPER_SLOPE_US_PER_10}


# -- peers ---------------------------------------------------------------------------------------------------------

def run_peers(args: argparse.Namespace, configs: dict[int, SdhlConfig], controllers: dict[int, Controller],
              stream: Any, peer_nodes: Sequence[int], progress_bar: Any) -> dict[str, Any]:
    from codegen.peers import run_peer, slack_form

    states = list(stream.subset(args.peer_states))
    out: dict[str, Any] = {"names": list(args.peers), "nodes": list(peer_nodes), "states": len(states),
                           "repeat": args.peer_repeat, "tolerance_u0": 1e-5,
                           "ours_timed": "Controller.step from Python (tree + condensing + QP + call), same states",
                           "results": []}
    if not args.peers:
        return out
    total = len(peer_nodes) * len(states) * (len(args.peers) + 1)
    with progress_bar(total, "peers", enabled=None, unit="state", leave=False) as bar:
        for n in peer_nodes:
            config, ctrl = configs[n], controllers[n]
            ours = time_steps(ctrl, states, args.peer_repeat)
            ours_u0 = [ctrl.step(s).u0 for s in states]
            bar.update(len(states))
            ours_median = _median(ours.py_us)
            entry: dict[str, Any] = {"nodes": n, "ours": {"median_us": ours_median,
                                                          "solve_median_us": _median(ours.solve)}}
            qps = [slack_form(config, s) for s in states]
            for name in args.peers:
                r = run_peer(name, config, states, ours_u0, repeat=args.peer_repeat, qps=qps,
                             progress=lambda: bar.update(1))
                median = _median(r.times_us)
                max_err = max(r.u0_errors) if r.u0_errors else math.nan
                entry[name] = {
                    "solver": r.solver,
                    "timed": r.timed,
                    "median_us": median,
                    "p99_us": _percentile(r.times_us, 99),
                    "solver_reported_median_us": _median(r.solver_times_us) if r.solver_times_us else None,
                    "setup_us": r.setup_us,
                    "ratio": median / ours_median if ours_median > 0 else None,
                    "ratio_to_our_qp_solve": median / entry["ours"]["solve_median_us"]
                    if entry["ours"]["solve_median_us"] > 0 else None,
                    "max_u0_error": max_err,
                    "agree": bool(max_err <= 1e-5) and not r.failures,
                    "failures": r.failures,
                }
            out["results"].append(entry)
    return out


# -- output ----------------------------------------------------------------------------------------------------

def print_table(report: dict[str, Any]) -> None:
    st = report["stream"]
    print(f"{report['controller']} compiled step, timed from Python: {st['states']} replayed closed-loop states "
          f"({', '.join(st['scenarios'])}; recorded with {st['recorded_with']}) x {report['repeat']} passes")
    print(f"{'nodes':>6} {'median':>8} {'p90':>8} {'p99':>8} {'max':>9} | {'tree':>7} {'cond':>6} {'solve':>7} "
          f"{'call':>5} | {'iters':>7} {'depth':>7} | {'ws KiB':>7}   (us)")
    for r in report["results"]:
        b = r["breakdown_us"]
        print(f"{r['nodes']:>6} {r['median_us']:>8.1f} {r['p90_us']:>8.1f} {r['p99_us']:>8.1f} {r['max_us']:>9.1f} | "
              f"{b['tree']:>7.1f} {b['condense']:>6.1f} {b['solve']:>7.1f} {b['call']:>5.1f} | "
              f"{r['qp_iterations_median']:>3.0f}/{r['qp_iterations_max']:<3d} "
              f"{r['depth_min']:>3d}-{r['depth_max']:<3d} | {r['workspace_bytes'] / 1024:>7.1f}"
              + (f"   {r['failed_steps']} FAILED" if r["failed_steps"] else ""))
    m = report["machine"]
    print(f"machine: {m['cpu']}, {m['cores']} cores, load average {m['load_average_1_5_15_min']} "
          f"(other processes on a loaded machine lengthen mostly p99 and max)")
    sl = report["slope"]
    if sl["us_per_10_nodes"] is not None:
        print(f"slope {sl['sizes'][0]}..{sl['sizes'][-1]} nodes: {sl['us_per_10_nodes']:.2f} us per 10 nodes "
              f"(paper: {sl['paper_us_per_10_nodes']:.0f} us; paper points 50 -> 3.2 ms, 100 -> 8.1 ms)")
    mem = report["memory"]
    alloc = "none" if mem["c_allocations_none"] else "FOUND (see --json)"
    print(f"allocation in the step: C malloc/calloc/realloc/free {alloc}; Python retains "
          f"{mem['python_retained_bytes_per_step_max']:.1f} B per step after warm-up (tracemalloc)")
    peers = report["peers"]
    if peers.get("results"):
        print(f"peers on {peers['states']} states x {peers['repeat']} (same states; ratio = peer / ours):")
        print(f"{'nodes':>6} {'solver':<8} {'median':>9} {'ratio':>7} {'max|du0|':>9}  timed")
        for e in peers["results"]:
            print(f"{e['nodes']:>6} {'ours':<8} {e['ours']['median_us']:>9.1f} {1.0:>7.2f} {'-':>9}  "
                  f"{peers['ours_timed']}")
            for name in peers["names"]:
                p = e[name]
                flag = "" if p["agree"] else "  DISAGREES" + (f" ({p['failures'][0]})" if p["failures"] else "")
                print(f"{'':>6} {name:<8} {p['median_us']:>9.1f} {p['ratio']:>7.1f} {p['max_u0_error']:>9.1e}  "
                      f"{p['timed']}{flag}")


def print_compiled_peers(compiled: dict[str, Any]) -> None:
    if not compiled.get("results"):
        return
    print(f"compiled peers on our condensed QP, {compiled['states']} states x {compiled['repeat']} (QP time alone, "
          f"each by its own clock; ratio = peer / ours):")
    print(f"{'nodes':>6} {'solver':<10} {'median':>8} {'p99':>9} {'ratio':>6} {'iters':>6} {'fail':>5} "
          f"{'max|du0|':>9} {'obj gap':>9}")
    for e in compiled["results"]:
        for name in ("ours", *compiled["names"]):
            p = e.get(name)
            if p is None:
                continue
            if "unavailable" in p:
                print(f"{e['nodes']:>6} {name:<10} {p['unavailable']}")
                continue
            print(f"{e['nodes']:>6} {name:<10} {p['qp_median_us']:>8.1f} {p['qp_p99_us']:>9.1f} "
                  f"{p['ratio_to_ours']:>6.2f} {p['iterations_median']:>6.0f} {p['failures']:>5d} "
                  f"{p['max_u0_difference']:>9.1e} {p['max_objective_gap']:>9.1e}")


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = report["results"]
    x = [r["nodes"] for r in res]
    fig, ax = plt.subplots(figsize=(9.5, 4.5), dpi=120)
    ax.fill_between(x, [r["p1_us"] for r in res], [r["p99_us"] for r in res], color="tab:blue", alpha=0.2,
                    label="ours, p1-p99 band")
    ax.plot(x, [r["median_us"] for r in res], "o-", color="tab:blue", label="ours, median (full step from Python)")
    ax.plot(x, [r["p99_us"] for r in res], ":", color="tab:blue", linewidth=1, label="ours, p99")
    px = sorted(PAPER_POINTS_US)
    ax.plot(px, [PAPER_POINTS_US[n] for n in px], "s--", color="tab:red",
            label="paper (MATLAB quadprog, i5-13500H)")
    markers = {"casadi": "^", "cvxpy": "v", "osqp": "D"}
    short = {"casadi": "CasADi + qpOASES", "cvxpy": "cvxpy + Clarabel", "osqp": "OSQP"}
    for name in report["peers"].get("names", []):
        pts = [(e["nodes"], e[name]["median_us"]) for e in report["peers"]["results"]]
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], markers.get(name, "x"), linestyle="none",
                    label=f"peer: {short.get(name, name)} (QP only, from Python)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("scenario-tree size n_max (nodes)")
    ax.set_ylabel("computation time per step (us)")
    ax.set_title(f"SDHL step against tree size ({report['stream']['states']} closed-loop states)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


# -- the command -------------------------------------------------------------------------------------------------

def _machine(report_cflags: Any) -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    # the load average says how much of the tail is other processes' (a shared VM: see DESIGN.md pitfalls)
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "cflags": report_cflags,
            "load_average_1_5_15_min": load}


def run(args: argparse.Namespace) -> int:
    from codegen.generate import build
    from hil_sim.harness.state_stream import DEFAULT_SETTLE, default_scenarios, record_stream
    from hil_sim.jobs import progress_bar

    writable_dir(args.build_dir, "--build-dir")
    if args.plot is not None and args.plot.parent and not args.plot.parent.exists():
        raise ConfigError("--plot", f"folder {args.plot.parent} does not exist")
    if args.duration <= DEFAULT_SETTLE:
        raise ConfigError("--duration", f"must exceed the {DEFAULT_SETTLE:g} s settle time, got {args.duration:g}")
    base = config_from_args(args)
    # one configuration per distinct solver (the baseline has N + 1 nodes whatever n_max is)
    configs: dict[int, SdhlConfig] = {}
    for n in args.nodes:
        cfg = base.with_nodes(n)
        if all(c.solver_name != cfg.solver_name for c in configs.values()):
            configs[cfg.n_nodes] = cfg
    if args.peer_nodes is not None:
        peer_nodes = [n for n in args.peer_nodes]
        missing = [n for n in peer_nodes if n not in configs]
        if missing:
            raise ConfigError("--peer-nodes", f"{missing[0]} is not among the profiled sizes "
                                              f"{','.join(map(str, configs))}")
    else:
        peer_nodes = [n for n in DEFAULT_PEER_NODES if n in configs] or [min(configs)]
    compiled_nodes = list(peer_nodes)  # the compiled peers run at the same sizes, even with --peers none
    if not args.peers:
        peer_nodes = []

    # the closed-loop stream, recorded once
    stream_cfg = base.with_nodes(args.stream_nodes)
    build(stream_cfg, args.build_dir, force=args.force)
    scenarios = default_scenarios(duration=args.duration)
    stream = record_stream(lambda: Controller(stream_cfg, args.build_dir), scenarios, config=stream_cfg)
    states = list(stream.states)

    results = []
    controllers: dict[int, Controller] = {}
    manifest: dict[str, Any] = {}
    total = len(configs) * args.repeat * len(states)
    with progress_bar(total, "profile", enabled=None, unit="step", leave=False) as bar:
        for n, cfg in configs.items():
            bar.set_postfix_str(f"{n} nodes")
            built = build(cfg, args.build_dir, force=args.force and cfg != stream_cfg)
            ctrl = Controller(cfg, args.build_dir)
            manifest = ctrl.manifest
            controllers[n] = ctrl
            samples = time_steps(ctrl, states, args.repeat, progress=bar)
            entry = summarise(n, cfg, samples)
            entry["workspace_bytes"] = workspace_bytes(cfg, built.library)
            entry["python_allocations"] = python_allocations(ctrl, states)
            entry["c_allocations"] = c_allocations(built.directory, built.library)
            results.append(entry)
    peers = run_peers(args, configs, controllers, stream, peer_nodes, progress_bar) if peer_nodes else \
        {"names": [], "nodes": [], "states": 0, "results": []}

    compiled: dict[str, Any] = {"names": list(args.compiled_peers), "states": 0, "results": []}
    if args.compiled_peers:
        from codegen.compiled_peers import run_compiled_peers

        sample = list(stream.subset(args.compiled_states))
        compiled["states"] = len(sample)
        compiled["repeat"] = args.peer_repeat
        compiled["nodes"] = compiled_nodes
        with progress_bar(len(compiled_nodes) * len(sample), "compiled peers", enabled=None, unit="state",
                          leave=False) as bar:
            for n in compiled_nodes:
                run_c = run_compiled_peers(controllers[n], sample, args.compiled_peers, repeat=args.peer_repeat,
                                           progress=lambda: bar.update(1))
                compiled["results"].append(run_c.summary())

    report: dict[str, Any] = {
        "results": results,
        "peers": peers,
        "compiled_peers": compiled,
        "controller": base.controller,
        "repeat": args.repeat,
        "stream": {"states": len(states), "scenarios": [sc.name for sc in stream.scenarios],
                   "duration_s": args.duration, "recorded_with": stream_cfg.solver_name},
        "timing": {
            "step": "perf_counter_ns around Controller.step (Python), after one warm-up pass",
            "breakdown": "medians of the C clocks (tree; aggregates + condensing; QP); call = Python - C total",
        },
        "slope": slope(results),
        "paper": {"points_us": {str(k): v for k, v in PAPER_POINTS_US.items()},
                  "us_per_10_nodes": PAPER_SLOPE_US_PER_10, "machine": "Intel i5-13500H, MATLAB quadprog"},
        "memory": {
            "c_allocations_none": all(r["c_allocations"]["none"] for r in results),
            "python_retained_bytes_per_step_max": max(r["python_allocations"]["retained_bytes_per_step"]
                                                      for r in results),
        },
        "machine": _machine(manifest.get("cflags")),
        "generator_version": manifest.get("generator_version"),
    }
    if args.adapt_cost:
        report["adaptation"] = adaptation_cost(stream_cfg, args.build_dir, states, args.repeat)
    if args.plot is not None:
        plot(report, args.plot)
        report["plot"] = str(args.plot)
    if args.json:
        print_json(report)
    else:
        print_table(report)
        print_compiled_peers(report["compiled_peers"])
        if "adaptation" in report:
            a = report["adaptation"]
            print(f"online adaptation at {a['nodes']} nodes, {a['samples']} samples: estimator call median "
                  f"{a['estimator_call_us']['median']:.2f} us (p99 {a['estimator_call_us']['p99']:.2f}); step off "
                  f"{a['step_off_us']['median']:.1f} us, on {a['step_on_us']['median']:.1f} us "
                  f"(ratio {a['step_on_over_off']:.3f})")
        if args.plot is not None:
            print(f"plot: {args.plot}")
    failed = sum(r["failed_steps"] for r in results)
    if failed:
        print(f"sdhl profile: warning: {failed} replayed steps fell back (status not ok); see failed_steps",
              file=sys.stderr)
    return 0
