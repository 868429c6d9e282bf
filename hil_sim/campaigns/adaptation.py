"""Adaptation on against off on the human grid (``sdhl evaluate --grid human --adapt both``, issue 16).

Both campaigns replay the same windows; SDHL runs once with the offline leader model and once with the online
estimator, the baseline once (it has no leader model). This module pairs the two SDHL runs of every window:

* the leader model's online 1 s-ahead prediction (``prediction.over_time`` of each run: per 10 s bin the summed
  NLL and the counts inside the central 50 / 90 % intervals, for the leader's speed and radar gap), step-weighted
  over windows, after the first :data:`AFTER_S` seconds and over time since the start;
* on spliced records (``splice``: the lead driver changes mid-run), the same around the change, and whether the
  adaptive model has recovered :data:`RECOVERY_S` seconds after it;
* the closed-loop MOEs, paired over windows (relative change of the mean, 95 % paired bootstrap interval), plus
  collisions, solver failures and the nodes' compute time.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .eval_stats import paired_difference
from .run_metrics import ACCEL_RANGE, MIN_GAP, MIN_TTC, OSCILLATION_TRANSFER, RMS_JERK

AFTER_S = 60.0  # s: the scores "after the first minute" (the estimator's memory is 30 s)
RECOVERY_S = 60.0  # s: a spliced run has recovered when, from this long after the change on, the adaptive model
#                    predicts at least as well as the offline one and its 90 % coverage is in COVERAGE90_BAND
COVERAGE90_BAND = (0.85, 0.95)
CHANNELS = ("v_leader", "radar_gap")
MOES: tuple[tuple[str, str, str], ...] = (
    (str(MIN_GAP.f(1)), "min gap, follower 1", "higher"), (str(MIN_GAP.f(2)), "min gap, follower 2", "higher"),
    (str(MIN_TTC.f(1)), "min TTC, follower 1", "higher"), (str(MIN_TTC.f(2)), "min TTC, follower 2", "higher"),
    (str(ACCEL_RANGE.f(1)), "acceleration range, follower 1", "lower"),
    (str(ACCEL_RANGE.f(2)), "acceleration range, follower 2", "lower"),
    (str(RMS_JERK.f(1)), "RMS jerk, follower 1", "lower"), (str(RMS_JERK.f(2)), "RMS jerk, follower 2", "lower"),
    (str(OSCILLATION_TRANSFER), "oscillation transfer O_t", "lower"),
)


def _bins(record: dict[str, Any]) -> dict[str, Any] | None:
    return ((record.get("metrics") or {}).get("prediction") or {}).get("over_time")


def _sum_bins(items: Sequence[tuple[dict[str, Any], int]], lo: int | None = None,
              hi: int | None = None) -> dict[str, dict[str, float]]:
    """Totals over runs of the bins ``[lo, hi)`` (in bin units relative to each item's own offset)."""
    out = {c: {"n": 0.0, "nll": 0.0, "in50": 0.0, "in90": 0.0} for c in CHANNELS}
    for ot, offset in items:
        for c in CHANNELS:
            b = ot[c]
            for j in range(len(b["n"])):
                rel = j - offset
                if (lo is None or rel >= lo) and (hi is None or rel < hi):
                    for k in ("n", "nll", "in50", "in90"):
                        out[c][k] += b[k][j]
    return out


def _scores(tot: dict[str, dict[str, float]]) -> dict[str, Any]:
    """Mean NLL and coverages per channel, and their mean over the two channels."""
    out: dict[str, Any] = {}
    for c in CHANNELS:
        n = tot[c]["n"]
        out[c] = {"n": int(n), "nll": tot[c]["nll"] / n if n else None,
                  "coverage50": tot[c]["in50"] / n if n else None, "coverage90": tot[c]["in90"] / n if n else None}
    for k in ("nll", "coverage50", "coverage90"):
        vals = [out[c][k] for c in CHANNELS if out[c][k] is not None]
        out[k] = sum(vals) / len(vals) if len(vals) == len(CHANNELS) else None
    return out


def _curve(items: Sequence[tuple[dict[str, Any], int]], bin_s: float, lo: int, hi: int) -> dict[str, list[Any]]:
    t, nll, c90 = [], [], []
    for j in range(lo, hi):
        s = _scores(_sum_bins(items, j, j + 1))
        if s["nll"] is None:
            continue
        t.append(j * bin_s)
        nll.append(s["nll"])
        c90.append(s["coverage90"])
    return {"t": t, "nll": nll, "coverage90": c90}


def _window_nll_after(record: dict[str, Any], after_bins: int) -> float | None:
    ot = _bins(record)
    return None if ot is None else _scores(_sum_bins([(ot, 0)], after_bins))["nll"]


def compare(cells: Sequence[Any], off: dict[str, dict[str, Any]], on: dict[str, dict[str, Any]],
            baseline: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """The comparison of the SDHL records ``off`` and ``on`` (each cell id -> its run record), cell by cell."""
    from .evaluate import NEGLIGIBLE_PCT, scalars

    pairs = [(c, off[c.id], on[c.id]) for c in cells if c.id in off and c.id in on]
    if not pairs:
        return {"windows": 0}
    bin_s = float(next((_bins(r) or {}).get("bin_s", 10.0) for _, r, _ in pairs))
    after = round(AFTER_S / bin_s)
    doc: dict[str, Any] = {"windows": len(pairs), "after_s": AFTER_S, "bin_s": bin_s}
    # prediction after the first minute, step-weighted over windows, and per data set
    groups: dict[str, list[Any]] = {"all": pairs}
    for c, a, b in pairs:
        groups.setdefault(c.source or "other", []).append((c, a, b))
    doc["prediction_after"] = {}
    for name, members in groups.items():
        doc["prediction_after"][name] = {
            mode: _scores(_sum_bins([(_bins(rec), 0) for rec in recs if _bins(rec)], after))
            for mode, recs in (("off", [a for _, a, _ in members]), ("on", [b for _, _, b in members]))}
        doc["prediction_after"][name]["windows"] = len(members)
    per_window = [(_window_nll_after(a, after), _window_nll_after(b, after)) for _, a, b in pairs]
    both = [(x, y) for x, y in per_window if x is not None and y is not None]
    doc["nll_after_paired"] = {
        "windows": len(both), "on_lower": sum(1 for x, y in both if y < x),
        **paired_difference([y for _, y in both], [x for x, _ in both])}
    longest = max(len(_bins(r)[CHANNELS[0]]["n"]) for _, r, _ in pairs if _bins(r))
    doc["over_time"] = {mode: _curve([(_bins(rec), 0) for rec in recs if _bins(rec)], bin_s, 0, longest)
                        for mode, recs in (("off", [a for _, a, _ in pairs]), ("on", [b for _, _, b in pairs]))}
    # spliced records: aligned at the change
    spliced = [(c, a, b) for c, a, b in pairs if getattr(c, "splice", None) is not None]
    if spliced:
        def aligned(recs: list[tuple[Any, dict[str, Any]]]) -> list[tuple[dict[str, Any], int]]:
            return [(_bins(r), round(c.splice[1] / bin_s)) for c, r in recs if _bins(r)]

        off_al, on_al = aligned([(c, a) for c, a, _ in spliced]), aligned([(c, b) for c, _, b in spliced])
        rec = round(RECOVERY_S / bin_s)
        span = max(len(ot[CHANNELS[0]]["n"]) - k for ot, k in on_al)
        start = -max(k for _, k in on_al)
        seg = {}
        for label, lo, hi in (("before change", None, 0), ("0-30 s after", 0, round(30 / bin_s)),
                              ("30-60 s after", round(30 / bin_s), rec), (f"{RECOVERY_S:g} s after and later", rec,
                                                                          None)):
            seg[label] = {"off": _scores(_sum_bins(off_al, lo, hi)), "on": _scores(_sum_bins(on_al, lo, hi))}
        late = seg[f"{RECOVERY_S:g} s after and later"]
        lo_c, hi_c = COVERAGE90_BAND
        recovered = (late["on"]["nll"] is not None and late["off"]["nll"] is not None
                     and late["on"]["nll"] <= late["off"]["nll"]
                     and lo_c <= (late["on"]["coverage90"] or -1.0) <= hi_c)
        doc["splice"] = {"windows": len(spliced), "segments": seg, "recovered_within_s": RECOVERY_S
                         if recovered else None,
                         "curves": {"off": _curve(off_al, bin_s, start, span), "on": _curve(on_al, bin_s, start, span)},
                         "cells": [c.id for c, _, _ in spliced]}
    # closed loop, paired over windows
    moe = []
    for key, label, better in MOES:
        a = [scalars(x["metrics"]).get(key) for _, x, _ in pairs]
        b = [scalars(y["metrics"]).get(key) for _, _, y in pairs]
        d = paired_difference(b, a)
        lo, hi = d["rel_ci95_pct"] if d["rel_ci95_pct"] else (None, None)
        worse = None
        if lo is not None and hi is not None:
            # worse: the whole interval on the bad side of 0 and not inside the negligible band (the paper grid's
            # convention, evaluate.NEGLIGIBLE_PCT)
            worse = (lo > 0 if better == "lower" else hi < 0) and not (-NEGLIGIBLE_PCT <= lo and hi <= NEGLIGIBLE_PCT)
        moe.append({"key": key, "label": label, "better": better, "mean_off": float(np.nanmean(
            [v for v in a if v is not None])) if any(v is not None for v in a) else None,
            "mean_on": float(np.nanmean([v for v in b if v is not None])) if any(v is not None for v in b) else None,
            "rel_change_pct": d["rel_change_pct"], "rel_ci95_pct": d["rel_ci95_pct"], "worse_beyond_ci": worse})
    doc["moe"] = moe
    doc["checks"] = {}
    for mode, recs in (("off", [a for _, a, _ in pairs]), ("on", [b for _, _, b in pairs])):
        m = [r["metrics"] for r in recs]
        comp = [(x.get("compute_time_us") or {}) for x in m]
        doc["checks"][mode] = {
            "runs_with_collision": sum(1 for x in m if (x.get("follower_collisions_whole_run") or 0) > 0),
            "solver_failures": sum(sum(x.get("solver_failures") or []) for x in m),
            "windows_ot_below_1": sum(1 for x in m if (x.get("oscillation_transfer") or [math.inf])[0] < 1),
            "min_gap_lowest": min((v for x in m for v in (x.get("min_gap") or []) if v is not None), default=None),
            "compute_p99_us_max": max((c["p99"] for c in comp if c.get("p99") is not None), default=None),
            "compute_max_us": max((c["max"] for c in comp if c.get("max") is not None), default=None),
            "budget_ms": next((x.get("budget_ms") for x in m if x.get("budget_ms") is not None), None),
            "deadline_misses": sum(int(x.get("deadline_misses") or 0) for x in m),
        }
    finals = [((b["metrics"].get("adaptation") or [None])[0] or {}).get("params") for _, _, b in pairs]
    finals = [f for f in finals if f]
    if finals:
        doc["final_params"] = {k: {"min": min(f[k] for f in finals), "median": float(np.median([f[k] for f in finals])),
                                   "max": max(f[k] for f in finals)} for k in finals[0]}
    return doc


def _f(x: Any, fmt: str = ".3f") -> str:
    return "–" if x is None else format(x, fmt)


def report_markdown(doc: dict[str, Any], command: str = "") -> str:
    """The comparison as markdown (every figure from ``doc``)."""
    if not doc.get("windows"):
        return "# Online adaptation of the leader model\n\nNo window has both runs.\n"
    lines = ["# Online adaptation of the leader model: on against off", ""]
    if command:
        lines += ["```", command, "```", ""]
    lines += [f"{doc['windows']} windows; SDHL with the offline leader model (off) and with the online estimator "
              f"(on), the same records, paired. Leader prediction 1 s ahead as follower 1's tree represents it, "
              f"after the first {doc['after_s']:g} s of each window, step-weighted:", "",
              "| data | windows | NLL off | NLL on | 50 % cov. off | on | 90 % cov. off | on |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, g in doc["prediction_after"].items():
        o, n = g["off"], g["on"]
        lines.append(f"| {name} | {g['windows']} | {_f(o['nll'])} | {_f(n['nll'])} | {_f(o['coverage50'])} | "
                     f"{_f(n['coverage50'])} | {_f(o['coverage90'])} | {_f(n['coverage90'])} |")
    pw = doc["nll_after_paired"]
    ci = pw.get("ci95") or (None, None)
    lines += ["", f"(NLL: mean over the leader's speed and radar gap, nats. Per window, after {doc['after_s']:g} s: "
              f"the NLL is lower with adaptation in {pw['on_lower']} of {pw['windows']}; mean change "
              f"{_f(pw.get('mean_diff'))} nats [{_f(ci[0])}, {_f(ci[1])}].)", ""]
    if "splice" in doc:
        sp = doc["splice"]
        lines += [f"**Driver change** ({sp['windows']} spliced records, aligned at the change):", "",
                  "| segment | NLL off | NLL on | 90 % cov. off | 90 % cov. on |", "|---|---:|---:|---:|---:|"]
        for label, s in sp["segments"].items():
            lines.append(f"| {label} | {_f(s['off']['nll'])} | {_f(s['on']['nll'])} | {_f(s['off']['coverage90'])} "
                         f"| {_f(s['on']['coverage90'])} |")
        lines += ["", "Recovered within {:g} s: **{}** (from then on the adaptive NLL is at most the offline one and "
                  "its 90 % coverage in {}–{}).".format(RECOVERY_S, "yes" if sp["recovered_within_s"] else "no",
                                                      *COVERAGE90_BAND), ""]
    lines += ["**Closed loop**, adaptation on against off, paired over windows (relative change of the mean, 95 % "
              "paired bootstrap interval; worse: the whole interval on the bad side and not inside ±0.5 %, the paper "
              "grid's negligible band):", "", "| MOE | off | on | change | 95 % CI | worse beyond its CI |",
              "|---|---:|---:|---:|---|---|"]
    for m in doc["moe"]:
        ci = m["rel_ci95_pct"]
        lines.append(f"| {m['label']} | {_f(m['mean_off'])} | {_f(m['mean_on'])} | {_f(m['rel_change_pct'], '+.1f')} % "
                     f"| {'–' if not ci else f'[{ci[0]:+.1f}, {ci[1]:+.1f}]'} | "
                     f"{'–' if m['worse_beyond_ci'] is None else ('**yes**' if m['worse_beyond_ci'] else 'no')} |")
    c = doc["checks"]
    lines += ["", "| check | off | on |", "|---|---:|---:|"]
    for key, label in (("runs_with_collision", "runs with a collision"), ("solver_failures", "solver failures"),
                       ("windows_ot_below_1", "windows with O_t < 1"), ("min_gap_lowest", "lowest min gap (m)"),
                       ("compute_p99_us_max", "node compute p99, worst run (µs)"),
                       ("compute_max_us", "node compute max (µs)"), ("deadline_misses", "deadline misses")):
        fmt = ".2f" if key == "min_gap_lowest" else ".0f"
        lines.append(f"| {label} | {_f(c['off'][key], fmt)} | {_f(c['on'][key], fmt)} |")
    if "final_params" in doc:
        lines += ["", "Adapted parameters at the end of the windows (min / median / max): " + "; ".join(
            f"{k} {v['min']:.3g} / {v['median']:.3g} / {v['max']:.3g}" for k, v in doc["final_params"].items()
            if v["min"] != v["max"]), ""]
    return "\n".join(lines) + "\n"


def plot(doc: dict[str, Any], path: Path) -> Path | None:
    """NLL and 90 % coverage over time since the start (and around the driver change) for off and on."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not doc.get("windows"):
        return None
    panels = [("since the start of the window", doc["over_time"])]
    if "splice" in doc:
        panels.append(("since the driver change", doc["splice"]["curves"]))
    fig, axes = plt.subplots(2, len(panels), figsize=(6.5 * len(panels), 6.5), squeeze=False, sharex="col")
    for j, (title, curves) in enumerate(panels):
        for mode, style in (("off", "C0--"), ("on", "C3-")):
            cur = curves[mode]
            axes[0, j].plot(cur["t"], cur["nll"], style, label=f"adaptation {mode}")
            axes[1, j].plot(cur["t"], cur["coverage90"], style, label=f"adaptation {mode}")
        axes[1, j].axhspan(*COVERAGE90_BAND, color="0.9", zorder=0)
        axes[1, j].axhline(0.9, color="0.5", lw=0.8)
        axes[0, j].set_title(f"leader prediction 1 s ahead, {title}")
        axes[0, j].set_ylabel("mean NLL per 10 s (nats)")
        axes[1, j].set_ylabel("90 % coverage")
        axes[1, j].set_xlabel("s")
        if title.endswith("change"):
            for ax in axes[:, j]:
                ax.axvline(0.0, color="k", lw=0.8)
        axes[0, j].legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
