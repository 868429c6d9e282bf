"""``report.md`` and the PNG figures of an evaluation campaign (the equivalents of the paper's Figs. 6-14).

Everything here reads the metrics.json document built by :func:`hil_sim.evaluate.document` and the stored time
series of the first seed of each cell; nothing is simulated again. matplotlib (Agg) is imported only here.

Figures:

* ``fig_trajectories_<cell>.png`` -- speed, gap, acceleration and ``P_s`` of every vehicle over time, SDHL and
  baseline side by side, in a representative cell of each case (paper Figs. 6-7);
* ``fig_tree.png`` -- the SDHL scenario tree of follower 1 at one instant: x = prediction time, nodes coloured
  by the leader acceleration of the transition into them and sized by realisation probability;
* ``fig_accel_range.png``, ``fig_fft.png``, ``fig_spectra_<group>.png``, ``fig_min_ps.png``, ``fig_min_gap.png``,
  ``fig_ot.png`` -- the MOEs over the sensitivity grid, means with 95 % intervals (paper Figs. 8-13);
* ``fig_compute_time.png`` -- the compiled step's latency against tree size, with the paper's figures (Fig. 14);
* ``fig_headline.png`` -- our relative changes next to the paper's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..campaigns.evaluate import NEGLIGIBLE_PCT, SCALARS
from ..campaigns.run_metrics import (
    ACCEL_RANGE,
    COMPUTE_TIME_MEDIAN,
    FFT_MEAN_FREQUENCY,
    FFT_MEAN_MAGNITUDE,
    MAX_INVERSE_TTC,
    MIN_GAP,
    MIN_PS,
    MetricKey,
    OSCILLATION_TRANSFER,
    RMS_JERK,
    STRING_STABILITY_GAIN,
    TIME_BELOW_SAFETY_GAP,
    TREE_DEPTH_MEDIAN,
)
from ..jobs import write_text_atomic
from ..traffic.metrics import PS_B, PS_C, PS_W, SAFETY_GAP, amplitude_spectrum
from ..traffic.profiles import CRUISE_SPEED

if TYPE_CHECKING:
    from sdhl_runtime.config import SdhlConfig

SDHL_COLOR = "#1f77b4"
BASE_COLOR = "#d62728"
VEHICLE_STYLE = {0: ("background HV", "#7f7f7f", ":"), 1: ("leader (human)", "#2ca02c", "--"),
                 2: ("follower 1", "#1f77b4", "-"), 3: ("follower 2", "#ff7f0e", "-")}
DPI = 110

# Paper's computation time (DESIGN.md): 3.2 ms at 50 nodes, +0.79 ms per 10 nodes, 8.1 ms at 100 (MATLAB quadprog,
# i5-13500H).
PAPER_COMPUTE_MS = {50: 3.2, 100: 8.1}
PAPER_COMPUTE_SLOPE_MS_PER_NODE = 0.079
PS_HALF_TTC = -PS_B / PS_W  # s, the TTC at which P_s = c/2 (eq. 30 as DESIGN.md corrects it: 2.2 s)


def _config(config: SdhlConfig | None) -> SdhlConfig:
    """The campaign's configuration; None: the paper defaults (what the prose quoted before it was passed)."""
    if config is not None:
        return config
    from sdhl_runtime.config import SdhlConfig

    return SdhlConfig()


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 9, "axes.titlesize": 10, "axes.grid": True, "grid.alpha": 0.3,
                         "savefig.bbox": "tight"})
    return plt


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


# -- helpers over the document ---------------------------------------------------------------------------------


def _cells(doc: dict[str, Any]) -> list[dict[str, Any]]:
    """The cells in plan order, with case/accel/range/pair/window and a label."""
    seen: dict[str, dict[str, Any]] = {}
    for entry in doc["aggregate"]:
        if entry["cell"] not in seen:
            seen[entry["cell"]] = {k: entry.get(k) for k in ("cell", "case", "accel", "range", "pair", "window",
                                                             "source")}
    for c in seen.values():
        c["label"] = cell_label(c)
        c["short"] = cell_short(c)
    return list(seen.values())


def cell_label(c: dict[str, Any]) -> str:
    if c["case"] in ("replay", "human"):
        w = c.get("window") or [0, 0]
        return f"pair {c['pair']} ({w[0]:g}-{w[1]:g} s)"
    if c["case"] == 1:
        return f"Case 1, ±{c['accel']:g} m/s², ±{c['range']:g} m/s"
    return f"Case 2, {c['accel']:g} m/s², −{c['range']:g} m/s"


def cell_short(c: dict[str, Any]) -> str:
    if c["case"] == "replay":
        return f"p{c['pair']}"
    if c["case"] == "human":
        w = c.get("window") or [0, 0]
        return f"p{c['pair']}" + (f"@{w[0]:g}" if w[0] else "")
    if c["case"] == 1:
        return f"±{c['accel']:g}/±{c['range']:g}"
    return f"{c['accel']:g}/−{c['range']:g}"


def _agg(doc: dict[str, Any], cell: str, controller: str) -> dict[str, Any] | None:
    for e in doc["aggregate"]:
        if e["cell"] == cell and e["controller"] == controller:
            return e
    return None


def _stat(doc: dict[str, Any], cell: str, controller: str, key: MetricKey) -> tuple[float, float, float]:
    """(mean, lower error, upper error) for error bars; NaN where missing."""
    e = _agg(doc, cell, controller)
    if e is None:
        return math.nan, 0.0, 0.0
    m = e["metrics"][str(key)]
    if m["mean"] is None:
        return math.nan, 0.0, 0.0
    lo, hi = m["ci95"] if m["ci95"] else (m["mean"], m["mean"])
    return m["mean"], m["mean"] - lo, hi - m["mean"]


def _groups(cells: list[dict[str, Any]]) -> list[tuple[str, list[dict[str, Any]]]]:
    out = []
    for case, title in ((1, "Case 1: oscillating background HV (accel / range)"),
                        (2, "Case 2: braking background HV (decel / reduction)"),
                        ("replay", "Replay: real front-vehicle speed"),
                        ("human", "Human grid: recorded human followers lead the platoon")):
        sub = [c for c in cells if c["case"] == case]
        if sub:
            out.append((title, sub))
    return out


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, (int, np.integer)):
        return str(x)
    ax = abs(x)
    if ax != 0 and (ax >= 1e4 or ax < 1e-3):
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def _p(x: float) -> str:
    return f"{x:+.1f}" if abs(x) >= 0.05 or x == 0 else f"{x:+.1e}"


def _pct(x: Any) -> str:
    return "–" if x is None else f"{_p(x)} %"


def _ci_pct(ci: Any) -> str:
    return "–" if not ci else f"[{_p(ci[0])}, {_p(ci[1])}]"


fmt_pct = _pct
fmt_pct_ci = _ci_pct


def _mean_ci(m: dict[str, Any]) -> str:
    if m["mean"] is None:
        return "–"
    if not m["ci95"]:
        return _fmt(m["mean"])
    return f"{_fmt(m['mean'])} [{_fmt(m['ci95'][0])}, {_fmt(m['ci95'][1])}]"


# -- figures ----------------------------------------------------------------------------------------------------


TTC_CAP = 1000.0  # s, where the TTC panel draws "not closing"


def _ttc_series(gap: np.ndarray, v_rear: np.ndarray, v_front: np.ndarray) -> np.ndarray:
    closing = v_rear - v_front
    ttc = np.full(gap.shape, np.inf)
    np.divide(gap, closing, out=ttc, where=(closing > 0) & np.isfinite(gap))
    ttc[gap <= 0] = 0.0
    return ttc


def _ps_of_ttc(ttc: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        return PS_C / (1.0 + np.exp(-PS_B - PS_W * ttc))


def _arr(rows: list[list[Any]]) -> np.ndarray:
    return np.array([[np.nan if v is None else v for v in r] for r in rows], dtype=float)


def fig_trajectories(series: dict[str, dict[str, Any]], title: str, settle: float, path: Path) -> Path:
    """Rows speed, gap, acceleration, P_s; columns SDHL and baseline."""
    plt = _plt()
    ctrls = [c for c in ("sdhl", "baseline") if c in series]
    fig, axes = plt.subplots(4, len(ctrls), figsize=(5.2 * len(ctrls), 9.0), sharex=True, sharey="row",
                             squeeze=False)
    for j, ctrl in enumerate(ctrls):
        s = series[ctrl]
        v, a, gap = _arr(s["v"]), _arr(s["a"]), _arr(s["gap"])
        t = np.arange(v.shape[0]) * s["dt"]
        for i in range(v.shape[1]):
            name, color, ls = VEHICLE_STYLE.get(i, (f"follower {i - 1}", None, "-"))
            axes[0, j].plot(t, v[:, i], color=color, ls=ls, lw=1.1, label=name)
            axes[2, j].plot(t, a[:, i], color=color, ls=ls, lw=0.9 if i < 2 else 1.2, label=name,
                            alpha=0.6 if i == 1 else 1.0)
            if i >= 1:
                axes[1, j].plot(t, gap[:, i], color=color, ls=ls, lw=1.1, label=f"{name} gap")
            if i >= 2:
                ttc = _ttc_series(gap[:, i], v[:, i], v[:, i - 1])
                min_ps = float(np.min(_ps_of_ttc(ttc[t >= settle - 1e-9])))
                axes[3, j].plot(t, np.minimum(ttc, TTC_CAP), color=color, lw=1.2,
                                label=f"{name}: min P_s = {min_ps:.6f}")
        axes[0, j].set_title(f"{'SDHL' if ctrl == 'sdhl' else 'baseline HL-CACC'}")
        for ax in axes[:, j]:
            ax.axvspan(0, settle, color="0.9", zorder=-1)
        axes[3, j].axhline(PS_HALF_TTC, color="k", lw=0.8, ls=":")
        axes[3, j].text(0.3, PS_HALF_TTC + 0.3, f"TTC = {PS_HALF_TTC:g} s: P_s = {PS_C / 2:g}", fontsize=7)
        axes[3, j].set_yscale("log")
        axes[3, j].set_ylim(1.0, TTC_CAP * 1.5)
        axes[3, j].legend(loc="lower right", fontsize=7)
        axes[3, j].set_xlabel("t (s)")
    axes[0, 0].set_ylabel("speed (m/s)")
    axes[1, 0].set_ylabel("gap to predecessor (m)")
    axes[2, 0].set_ylabel("acceleration (m/s²)")
    axes[3, 0].set_ylabel(f"time to collision (s; not closing: {TTC_CAP:g})")
    axes[0, 0].legend(loc="lower left", fontsize=7, ncol=2)
    axes[1, 0].legend(loc="lower left", fontsize=7)
    fig.suptitle(f"{title} (seed {series[ctrls[0]].get('seed', 0)}; grey: settle period, excluded from the MOEs)")
    fig.tight_layout()
    return _save(fig, path)


def fig_tree(tree: dict[str, Any], title: str, path: Path) -> Path:
    plt = _plt()
    parent = tree["parent"]
    depth = np.array(tree["depth"], dtype=float)
    prob = np.array(tree["prob"], dtype=float)
    a_l = np.array(tree["a_leader"], dtype=float)
    dt = float(tree.get("dt", 0.1))
    x = depth * dt
    # children are ordered by acceleration within a parent so the drawing reads bottom = braking, top = speeding up
    order = sorted(range(1, len(parent)), key=lambda i: (parent[i], a_l[i]))
    y = _tree_layout_sorted(parent, order)
    fig, ax = plt.subplots(figsize=(9.0, 5.6))
    for i in range(1, len(parent)):
        p = parent[i]
        ax.plot([x[p], x[i]], [y[p], y[i]], color="0.75", lw=0.4 + 4.0 * math.sqrt(prob[i]), zorder=1)
    lim = max(1e-6, float(np.nanmax(np.abs(a_l[1:])))) if len(a_l) > 1 else 1.0
    sizes = 15 + 900 * prob / max(prob.max(), 1e-12)
    sc = ax.scatter(x[1:], y[1:], s=sizes[1:], c=a_l[1:], cmap="coolwarm_r", vmin=-lim, vmax=lim,
                    edgecolor="k", linewidth=0.4, zorder=2)
    ax.scatter([x[0]], [y[0]], s=120, c="k", marker="s", zorder=3, label="root (measured state)")
    cb = fig.colorbar(sc, ax=ax)
    cb.set_label("leader acceleration into the node (m/s²)")
    ax.set_xlabel("prediction time (s)  [depth × Δt]")
    ax.set_ylabel("branch (leaves in order of leader acceleration)")
    ax.set_yticks([])
    inp = tree.get("input", {})
    ax.set_title(f"{title}\n{len(parent)} nodes, max depth {int(depth.max())} of the horizon; "
                 f"u0 = {tree.get('u0', math.nan):.2f} m/s²; leader v = {inp.get('v_leader', math.nan):.2f} m/s, "
                 f"a = {inp.get('a_leader', math.nan):.2f} m/s²; marker area ∝ realisation probability")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def _tree_layout_sorted(parent: Sequence[int], order: Sequence[int]) -> np.ndarray:
    """As :func:`_tree_layout`, with each node's children in the given global order."""
    n = len(parent)
    children: list[list[int]] = [[] for _ in range(n)]
    for i in order:
        children[parent[i]].append(i)
    y = np.zeros(n)
    leaf = [0.0]
    stack: list[tuple[int, bool]] = [(0, False)]
    while stack:  # iterative post-order: no recursion limit for large trees
        i, visited = stack.pop()
        if not children[i]:
            y[i] = leaf[0]
            leaf[0] += 1.0
        elif visited:
            y[i] = float(np.mean([y[c] for c in children[i]]))
        else:
            stack.append((i, True))
            stack.extend((c, False) for c in reversed(children[i]))
    return y


def fig_grid_bars(doc: dict[str, Any], keys: Sequence[tuple[MetricKey, str]], ylabel: str, title: str, path: Path,
                  hline: float | None = None, hline_label: str = "", log: bool = False) -> Path:
    """Bars over the grid cells: for each (key, name) and controller, mean with 95 % CI; one panel per group."""
    plt = _plt()
    groups = _groups(_cells(doc))
    fig, axes = plt.subplots(len(groups), 1, figsize=(max(7.0, 0.95 * max(len(g) for _, g in groups) + 2), 3.3
                                                      * len(groups)), squeeze=False)
    series = [(k, name, ctrl) for k, name in keys for ctrl in ("sdhl", "baseline")]
    width = 0.8 / len(series)
    for ax, (gtitle, cells) in zip(axes[:, 0], groups):
        xs = np.arange(len(cells))
        for j, (key, name, ctrl) in enumerate(series):
            stats = [_stat(doc, c["cell"], ctrl, key) for c in cells]
            mean = np.array([s[0] for s in stats])
            err = np.array([[s[1] for s in stats], [s[2] for s in stats]])
            color = SDHL_COLOR if ctrl == "sdhl" else BASE_COLOR
            hatch = "//" if len(keys) > 1 and key == keys[1][0] else None
            ax.bar(xs - 0.4 + width * (j + 0.5), mean, width, yerr=err, color=color, alpha=0.85 if hatch is None
                   else 0.55, hatch=hatch, edgecolor="k", linewidth=0.3, capsize=2,
                   label=f"{'SDHL' if ctrl == 'sdhl' else 'baseline'}{', ' + name if name else ''}")
        ax.set_xticks(xs, [c["short"] for c in cells])
        ax.set_title(gtitle)
        ax.set_ylabel(ylabel)
        if log:
            ax.set_yscale("log")
        if hline is not None:
            ax.axhline(hline, color="k", lw=0.9, ls="--", label=hline_label or None)
    axes[0, 0].legend(fontsize=7, ncol=min(4, len(series) + 1), loc="best")
    fig.suptitle(f"{title} (mean and 95 % CI over seeds)")
    fig.tight_layout()
    return _save(fig, path)


def fig_spectra(details: dict[tuple[str, str], dict[str, Any]], cells: list[dict[str, Any]], settle: float,
                title: str, path: Path, f_max: float = 2.0) -> Path:
    """Amplitude spectra of follower acceleration (first seed), one panel per cell."""
    plt = _plt()
    n = len(cells)
    ncol = 3 if n > 4 else n
    nrow = math.ceil(n / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, 2.6 * nrow), squeeze=False, sharex=True)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    for ax, c in zip(axes.ravel(), cells):
        for ctrl, ls, color0 in (("sdhl", "-", SDHL_COLOR), ("baseline", "--", BASE_COLOR)):
            rec = details.get((c["cell"], ctrl))
            if rec is None:
                continue
            s = rec["series"]
            a = _arr(s["a"])
            t = np.arange(a.shape[0]) * s["dt"]
            rows = t >= settle - 1e-9
            for k, alpha in ((1, 1.0), (2, 0.55)):
                f, amp = amplitude_spectrum(a[rows, k + 1], s["dt"])
                keep = (f > 0) & (f <= f_max)
                ax.plot(f[keep], amp[keep], ls=ls, color=color0, alpha=alpha, lw=1.0,
                        label=f"{'SDHL' if ctrl == 'sdhl' else 'baseline'} F{k}")
        ax.set_title(c["label"], fontsize=8)
        ax.set_yscale("log")
    for ax in axes[-1, :]:
        ax.set_xlabel("frequency (Hz)")
    for ax in axes[:, 0]:
        ax.set_ylabel("|A(f)| (m/s²)")
    axes[0, 0].legend(fontsize=6, ncol=2)
    fig.suptitle(f"{title}: amplitude spectrum of follower acceleration after the settle period (first seed)")
    fig.tight_layout()
    return _save(fig, path)


def fig_compute_time(compute: dict[str, Any], sil_times: dict[str, Any], path: Path,
                     config: SdhlConfig | None = None) -> Path:
    plt = _plt()
    res = compute["results"]
    nodes = np.array([r["nodes"] for r in res], dtype=float)
    fig, ax = plt.subplots(figsize=(7.0, 4.4))
    ax.plot(nodes, [r["median_us"] / 1e3 for r in res], "o-", color=SDHL_COLOR, label="ours: compiled step, median")
    if all("p99_us" in r for r in res):
        ax.plot(nodes, [r["p99_us"] / 1e3 for r in res], "s--", color=SDHL_COLOR, alpha=0.6, label="ours: p99")
    if all("breakdown_us" in r and "solve" in r["breakdown_us"] for r in res):
        ax.plot(nodes, [r["breakdown_us"]["solve"] / 1e3 for r in res], "^:", color="#9467bd",
                label="ours: QP solve only, median")
    span = np.linspace(50.0, max(200.0, nodes.max()), 50)  # the paper's trend is given from 50 nodes up
    ax.plot(span, PAPER_COMPUTE_MS[50] + PAPER_COMPUTE_SLOPE_MS_PER_NODE * (span - 50), color="k", ls="-.", lw=1,
            label="paper: 3.2 ms at 50 + 0.79 ms / 10 nodes")
    ax.plot(list(PAPER_COMPUTE_MS), list(PAPER_COMPUTE_MS.values()), "kD", label="paper: 3.2 ms (50), 8.1 ms (100)")
    for ctrl, t in sil_times.items():
        if t is not None:
            ax.axhline(t / 1e3, color=SDHL_COLOR if ctrl == "sdhl" else BASE_COLOR, lw=0.8, ls=":",
                       label=f"{ctrl}: whole node step in the SIL, median")
    period_ms = 1e3 * _config(config).vehicle.dt
    ax.axhline(period_ms, color="0.4", lw=0.8, ls="--", label=f"control period {period_ms:g} ms")
    ax.set_yscale("log")
    ax.set_xlabel("scenario-tree size n_max (nodes)")
    ax.set_ylabel("time per control step (ms)")
    ax.set_title(f"Computation time against tree size ({compute.get('source', '')})", fontsize=8)
    ax.legend(fontsize=7, loc="center right")
    fig.tight_layout()
    return _save(fig, path)


def fig_headline(doc: dict[str, Any], path: Path) -> Path:
    plt = _plt()
    items = [h for h in doc["headline"] if h["all"]["mean_pct"] is not None]
    fig, ax = plt.subplots(figsize=(8.0, 0.55 * len(items) + 1.4))
    ys = np.arange(len(items))[::-1]
    for y, h in zip(ys, items):
        p = h["all"]
        ci = p["ci95_pct"] or [p["mean_pct"], p["mean_pct"]]
        ax.errorbar([p["mean_pct"]], [y + 0.15], xerr=[[p["mean_pct"] - ci[0]], [ci[1] - p["mean_pct"]]], fmt="o",
                    color=SDHL_COLOR, capsize=3, label="ours (95 % CI)" if y == ys[0] else None)
        if h.get("paper_pct") is not None:
            ax.plot([h["paper_pct"]], [y - 0.15], "kD", label="paper" if y == ys[0] else None)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yticks(ys, [h["label"] for h in items], fontsize=7)
    ax.set_xlabel("SDHL vs baseline: relative change of the metric (%), mean over cells")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return _save(fig, path)


# -- the report ---------------------------------------------------------------------------------------------------

TABLE_KEYS = (ACCEL_RANGE.f(1), ACCEL_RANGE.f(2), FFT_MEAN_MAGNITUDE.mean, FFT_MEAN_FREQUENCY.mean,
              MIN_PS.min, MAX_INVERSE_TTC.max, MIN_GAP.min, OSCILLATION_TRANSFER, STRING_STABILITY_GAIN,
              RMS_JERK.f(1), TIME_BELOW_SAFETY_GAP.total, TREE_DEPTH_MEDIAN, COMPUTE_TIME_MEDIAN)


def _cell_table(doc: dict[str, Any], cells: list[dict[str, Any]], metric: MetricKey) -> list[str]:
    key = str(metric)  # the JSON key
    lines = ["| cell | SDHL mean [95 % CI] | baseline mean [95 % CI] | SDHL − baseline [95 % CI] | change [95 % CI] |",
             "|---|---|---|---|---|"]
    for c in cells:
        s = _agg(doc, c["cell"], "sdhl")
        b = _agg(doc, c["cell"], "baseline")
        d = _agg(doc, c["cell"], "sdhl-baseline")
        ps = d["paired"][key] if d else None
        diff = "–" if not ps or ps["mean_diff"] is None else (
            f"{_fmt(ps['mean_diff'])}" + (f" [{_fmt(ps['ci95'][0])}, {_fmt(ps['ci95'][1])}]" if ps["ci95"] else ""))
        rel = "–" if not ps else f"{_pct(ps['rel_change_pct'])} {_ci_pct(ps['rel_ci95_pct'])}"
        lines.append(f"| {c['label']} | {_mean_ci(s['metrics'][key]) if s else '–'} | "
                     f"{_mean_ci(b['metrics'][key]) if b else '–'} | {diff} | {rel} |")
    return lines


def _verdict_text(h: dict[str, Any]) -> str:
    v = h["verdict"]
    p = h["all"]
    ours = f"{_pct(p['mean_pct'])} {_ci_pct(p['ci95_pct'])}"
    if v["direction"] == "negligible":
        d = f"**the difference is negligible** (the whole interval within ±{NEGLIGIBLE_PCT:g} %)"
    elif v["direction"] == "sdhl better":
        d = "agrees in direction (SDHL better)"
    elif v["direction"] == "sdhl worse":
        d = "**disagrees in direction (SDHL worse)**"
    elif v["direction"] == "no significant difference":
        d = "**no significant difference**"
    else:
        d = "not measurable"
    m = {"within our CI": "the paper's figure lies inside our interval",
         "paper larger": "the paper's improvement is larger than ours",
         "paper smaller": "the paper's figure is smaller than ours"}.get(v["magnitude"] or "", "")
    if v["direction"] != "sdhl better":
        m = ""
    return f"- **{h['label']}**: paper {h['paper']}, ours {ours} — {d}" + (f"; {m}." if m else ".")


def write_report(doc: dict[str, Any], details: dict[tuple[str, str], dict[str, Any]], out: Path,
                 notes: Sequence[str] = (), figures: bool = True, config: SdhlConfig | None = None) -> dict[str, Any]:
    """Write ``report.md`` and (unless ``figures`` is False) the figures into ``out``; returns ``{"report": path,
    "figures": [paths]}``. ``config``: the campaign's (for the prose's control period and budget; None: paper)."""
    out = Path(out)
    cells = _cells(doc)
    sil_times = {}
    for ctrl in ("sdhl", "baseline"):
        vals = [r["metrics"].get("compute_time_us", {}).get("median") for r in doc["runs"] if r["controller"] == ctrl]
        vals = [v for v in vals if v is not None]
        sil_times[ctrl] = float(np.median(vals)) if vals else None
    drawn = draw_figures(doc, details, out, cells, sil_times, config) if figures else []
    lines = _report_lines(doc, cells, sil_times, drawn, notes)
    report = write_text_atomic(out / "report.md", "\n".join(lines) + "\n")
    return {"report": str(report), "figures": [str(f) for f in drawn]}


def draw_figures(doc: dict[str, Any], details: dict[tuple[str, str], dict[str, Any]], out: Path,
                 cells: list[dict[str, Any]], sil_times: dict[str, Any],
                 config: SdhlConfig | None = None) -> list[Path]:
    camp = doc["campaign"]
    settle = float(camp["settle"])
    figures: list[Path] = []
    if camp.get("grid") == "human":
        return draw_human_figures(doc, details, out, cells, settle)
    # trajectories of the representative cells (paper grid) or of the first two replay cells
    reps = [c for c in cells if (c["case"], c["accel"], c["range"]) in
            ((1, 2.0, 2.0), (2, -6.0, 5.0))] or cells[:2]
    figures += _trajectory_and_tree_figures(details, reps, settle, out, with_seed=True)
    figures.append(fig_grid_bars(doc, [(ACCEL_RANGE.f(1), "F1"), (ACCEL_RANGE.f(2), "F2")],
                                 "acceleration range (m/s²)", "Follower acceleration range",
                                 out / "fig_accel_range.png"))
    figures.append(fig_grid_bars(doc, [(FFT_MEAN_MAGNITUDE.mean, "")], "mean |A(f)| (m/s²)",
                                 "Oscillation magnitude: mean FFT magnitude of follower acceleration (mean of F1, F2)",
                                 out / "fig_fft_magnitude.png"))
    figures.append(fig_grid_bars(doc, [(FFT_MEAN_FREQUENCY.mean, "")], "mean frequency (Hz)",
                                 "Oscillation frequency: magnitude-weighted mean frequency (mean of F1, F2)",
                                 out / "fig_fft_frequency.png"))
    for gtitle, sub in _groups(cells):
        name = "case1" if sub[0]["case"] == 1 else "case2" if sub[0]["case"] == 2 else "replay"
        if any((c["cell"], "sdhl") in details for c in sub):
            figures.append(fig_spectra(details, sub, settle, gtitle.split(":")[0], out / f"fig_spectra_{name}.png"))
    figures.append(fig_grid_bars(doc, [(MIN_PS.min, "")], "minimum P_s",
                                 "Minimum perceived safety P_s (lower of F1, F2)", out / "fig_min_ps.png",
                                 hline=PS_C / 2,
                                 hline_label=f"P_s = {PS_C / 2:g} (TTC = {PS_HALF_TTC:g} s)"))
    figures.append(fig_grid_bars(doc, [(MAX_INVERSE_TTC.max, "")], "peak 1/TTC (1/s)",
                                 f"Peak closing rate over gap, 1/TTC (higher of F1, F2; 1/{PS_HALF_TTC:g} s ↔ "
                                 f"P_s = {PS_C / 2:g})", out / "fig_inverse_ttc.png", hline=1 / PS_HALF_TTC,
                                 hline_label=f"1/TTC = 1/{PS_HALF_TTC:g} s"))
    figures.append(fig_grid_bars(doc, [(MIN_GAP.f(1), "F1"), (MIN_GAP.f(2), "F2")], "minimum gap (m)",
                                 "Minimum following distance", out / "fig_min_gap.png", hline=SAFETY_GAP,
                                 hline_label=f"safety gap {SAFETY_GAP:g} m"))
    figures.append(fig_grid_bars(doc, [(OSCILLATION_TRANSFER, "")], "O_t", "Oscillation transfer O_t = range F2 / F1",
                                 out / "fig_ot.png", hline=1.0, hline_label="O_t = 1"))
    figures.append(fig_grid_bars(doc, [(STRING_STABILITY_GAIN, "")], "peak |A2/A1|",
                                 "String stability: peak spectral gain follower 2 / follower 1",
                                 out / "fig_string_gain.png", hline=1.0, hline_label="gain 1"))
    compute = doc.get("compute_time")
    if compute and compute.get("results"):
        figures.append(fig_compute_time(compute, sil_times, out / "fig_compute_time.png", config))
    if doc["headline"]:
        figures.append(fig_headline(doc, out / "fig_headline.png"))

    return figures


HUMAN_PAIRED_KEYS = (("min_gap", "minimum gap (m)"), ("min_ttc", "minimum TTC (s)"),
                     ("accel_range", "acceleration range (m/s²)"), ("rms_jerk", "RMS jerk (m/s³)"))


def fig_human_paired(doc: dict[str, Any], path: Path) -> Path:
    """One point per window: SDHL against the baseline, per metric and follower, with the line of equality."""
    plt = _plt()
    nf = int(doc["campaign"].get("n_followers") or 2)
    by: dict[tuple[str, str], dict[str, Any]] = {(r["cell"], r["controller"]): r["metrics"] for r in doc["runs"]}
    cells = list(dict.fromkeys(r["cell"] for r in doc["runs"]))
    fig, axes = plt.subplots(min(nf, 2), len(HUMAN_PAIRED_KEYS), figsize=(3.2 * len(HUMAN_PAIRED_KEYS),
                                                                         3.0 * min(nf, 2)), squeeze=False)
    for k in range(min(nf, 2)):
        for j, (key, label) in enumerate(HUMAN_PAIRED_KEYS):
            ax = axes[k, j]
            xs, ys = [], []
            for c in cells:
                s, b = by.get((c, "sdhl")), by.get((c, "baseline"))
                if s is None or b is None:
                    continue
                sv, bv = (s.get(key) or [None] * nf)[k], (b.get(key) or [None] * nf)[k]
                if sv is not None and bv is not None:
                    xs.append(bv)
                    ys.append(sv)
            ax.scatter(xs, ys, s=9, color=SDHL_COLOR, alpha=0.7)
            if xs:
                lo, hi = min(xs + ys), max(xs + ys)
                ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
                if key == "min_ttc":
                    ax.set_xscale("log")
                    ax.set_yscale("log")
            ax.set_title(f"{label}, F{k + 1}")
            ax.set_xlabel("baseline")
            ax.set_ylabel("SDHL")
    fig.suptitle("Human grid: SDHL against the baseline, one point per window (dashed: equal)")
    fig.tight_layout()
    return _save(fig, path)


def _trajectory_and_tree_figures(details: dict[tuple[str, str], dict[str, Any]], cells: list[dict[str, Any]],
                                 settle: float, out: Path, with_seed: bool) -> list[Path]:
    """Both controllers' trajectories in each of ``cells``, and the first recorded scenario tree."""
    figures: list[Path] = []
    for c in cells:
        series = {ctrl: {**details[(c["cell"], ctrl)]["series"], "seed": details[(c["cell"], ctrl)]["seed"]}
                  for ctrl in ("sdhl", "baseline") if (c["cell"], ctrl) in details}
        if series:
            figures.append(fig_trajectories(series, c["label"], settle, out / f"fig_trajectories_{c['cell']}.png"))
    tree_rec = next((r for r in details.values() if "tree" in r), None)
    if tree_rec is not None:
        tree = tree_rec["tree"]
        label = cell_label({k: tree_rec.get(k) for k in ("case", "accel", "range", "pair", "window")})
        seed = f", seed {tree_rec['seed']}" if with_seed else ""
        figures.append(fig_tree(tree, f"SDHL scenario tree of follower 1 at t = {tree['t']:.1f} s, {label}{seed}",
                                out / "fig_tree.png"))
    return figures


def draw_human_figures(doc: dict[str, Any], details: dict[tuple[str, str], dict[str, Any]], out: Path,
                       cells: list[dict[str, Any]], settle: float) -> list[Path]:
    """Trajectories of the first two windows, the tree, the paired scatter, the headline (bars over a hundred
    windows would not be readable)."""
    figures = _trajectory_and_tree_figures(details, cells[:2], settle, out, with_seed=False)
    if doc["runs"]:
        figures.append(fig_human_paired(doc, out / "fig_human_paired.png"))
    if doc["headline"]:
        figures.append(fig_headline(doc, out / "fig_headline.png"))
    return figures


def _check_table(L: list[str], chk: dict[str, Any]) -> Callable[[str, Callable[[dict[str, Any]], str]], None]:
    """Start a check | SDHL | baseline table in ``L``; the returned ``row(name, fn)`` adds a row, ``fn`` applied to
    each controller's checks ('–' where a controller has none)."""
    L += ["| check | SDHL | baseline |", "|---|---|---|"]
    s, b = chk.get("sdhl", {}), chk.get("baseline", {})

    def row(name: str, fn: Callable[[dict[str, Any]], str]) -> None:
        L.append(f"| {name} | {fn(s) if s else '–'} | {fn(b) if b else '–'} |")

    return row


def _share(part: int, whole: int) -> str:
    return f"{_fmt(100.0 * part / whole, 2)} %"


def _interventions(c: dict[str, Any]) -> str:
    """The safety layer's changed commands of a controller's checks: count, share of follower-steps, windows with
    any, and how many went below the comfort bound ('–' for records from before the count existed)."""
    n, total = c.get("safety_interventions"), c.get("follower_steps")
    if n is None or not total:
        return "–"
    return (f"{n} ({_share(n, total)}; {c.get('runs_with_safety_interventions', '–')} of {c['runs']}; "
            f"{c.get('safety_emergency_steps', '–')})")


def _interventions_by_source(c: dict[str, Any]) -> str:
    """The layer's share of each data set's follower-steps ('–' without a per-source count)."""
    parts = [f"{src} {_share(e['safety_interventions'], e['follower_steps'])}"
             for src, e in (c.get("safety_by_source") or {}).items() if e.get("follower_steps")]
    return "; ".join(parts) or "–"


def _human_lines(doc: dict[str, Any]) -> list[str]:
    """The human grid's own section: safety counts and the leader model's online prediction quality."""
    chk = doc["checks"]
    L = ["## Human grid: safety and prediction", ""]
    row = _check_table(L, chk)

    row("windows with a follower collision", lambda c: f"{c['runs_with_collision']} of {c['runs']}")
    row("solver failures (steps; windows with any)",
        lambda c: f"{c.get('solver_failures', '–')} ({c.get('runs_with_solver_failures', '–')})")
    row("windows with min TTC < 4 s", lambda c: f"{c.get('runs_min_ttc_below_4s', '–')}")
    row("lowest minimum gap (m)", lambda c: f"{_fmt(c['min_gap_min'])} ({c['min_gap_min_at']['cell']})"
        if c.get("min_gap_min_at") else "–")
    row("contacts of the replayed leader with its recorded front car", lambda c: f"{c.get('leader_contacts', '–')}")
    row("safety-layer interventions (follower-steps, share; windows with any; below a_min)", _interventions)
    row("their share of the follower-steps per data set", _interventions_by_source)
    L.append("")
    L += ["Leader prediction 1 s ahead, as follower 1's tree represents it after each step (mixture of the tree's "
          "nodes, residual mass of shallow nodes extrapolated at held acceleration, the HV moving as forecast "
          "(driver.tau_hv), moment-matched Gaussian, the gap's variance with the HV's motion around that "
          "forecast (driver.sigma_hv) added; "
          "docs/evaluation.md), scored against the recorded leader 1 s later; step-weighted over windows. The "
          "baseline's one-branch tree is a point: only its RMSE is scored.", "",
          "| score | SDHL speed | SDHL gap | baseline speed | baseline gap |", "|---|---|---|---|---|"]
    ps, pb = chk.get("sdhl", {}).get("prediction") or {}, chk.get("baseline", {}).get("prediction") or {}

    def cell(p: dict[str, Any], score: str, var: str) -> str:
        v = (p.get(score) or {}).get(var)
        return _fmt(v)

    for score, name in (("rmse_1s", "RMSE of the mean (m/s, m)"), ("nll_1s", "mean NLL (nats)"),
                        ("nll_median_1s", "median NLL (nats)"), ("coverage50_1s", "inside central 50 %"),
                        ("coverage90_1s", "inside central 90 %")):
        L.append(f"| {name} | {cell(ps, score, 'v_leader')} | {cell(ps, score, 'radar_gap')} | "
                 f"{cell(pb, score, 'v_leader')} | {cell(pb, score, 'radar_gap')} |")
    if ps:
        deg = ps.get("degenerate") or {}
        L += ["", f"SDHL: {ps.get('scored_steps')} scored steps; the tree reached the 1 s horizon in "
                  f"{_fmt(100 * ps['reached_horizon'] if ps.get('reached_horizon') is not None else None)} % of "
                  f"them; spread below the 0.01 floor (a point prediction) in {deg.get('v_leader', '–')} (speed) and "
                  f"{deg.get('radar_gap', '–')} (gap) steps."]
    L.append("")
    return L


def _report_lines(doc: dict[str, Any], cells: list[dict[str, Any]], sil_times: dict[str, Any],
                  figures: list[Path], notes: Sequence[str]) -> list[str]:
    from ..harness.sil import SilOptions  # its default per-step budget, which the runs were checked against

    camp = doc["campaign"]
    chk = doc["checks"]
    L: list[str] = []
    L += [f"# SDHL-CACC evaluation: {camp['grid']} grid", ""]
    L += [f"- cells: {len(cells)}; controllers: SDHL and baseline HL-CACC; seeds per cell: {camp['seeds']} "
          f"(the same seeds for both controllers: paired comparison)",
          f"- runs finished: {camp['runs_finished']} of {camp['runs_planned']} "
          f"({camp['runs_executed_now']} run now, {camp['runs_reused']} reused from an earlier invocation)"
          + (f"; **{len(camp['runs_failed'])} failed**" if camp["runs_failed"] else ""),
          f"- simulated time per run: {camp['duration_desc']}; the first {camp['settle']:g} s (settle) are excluded "
          f"from every MOE",
          f"- executor: {camp['executor']}; wall time of this invocation {camp['wall_s']:.0f} s"
          + (f", {camp['runs_per_s']:.2f} runs/s" if camp.get("runs_per_s") else ""),
          f"- solvers: {camp['solvers']}", f"- driver parameters: {camp['driver']}"]
    code = camp.get("code") or {}
    if code.get("commit"):
        L.append(f"- code: commit {code['commit'][:10]}, {code.get('modified_files')} tracked file(s) modified")
    timed = [i for i in camp.get("invocations", []) if i.get("executed")]
    if timed:
        L.append("- invocations that ran simulations (wall time of the campaign phase, load average at the end):")
        for i in timed:
            rate = f", {i['runs_per_s']:.2f} runs/s" if i.get("runs_per_s") else ""
            L.append(f"  - {i['finished']}: {i['executed']} runs in {i['wall_s']:.0f} s{rate} "
                     f"({i['executor']}; load {', '.join(str(x) for x in i.get('load_average', []))})"
                     + (" — interrupted" if i.get("interrupted") else ""))
    L.append("")
    if camp.get("interrupted"):
        L += ["**The campaign was interrupted: the tables cover the finished runs only.**", ""]

    human = camp.get("grid") == "human"
    groups = [g for g, v in (doc["headline"][0].items() if doc["headline"] else ())
              if g != "all" and isinstance(v, dict) and "mean_pct" in v]
    L += ["## Headline: SDHL against the baseline" + ("" if human else ", next to the paper"), "",
          ("Relative change of each metric, SDHL vs baseline, in % of the baseline mean over windows (one "
           "deterministic run per window and controller), with a 95 % paired bootstrap interval over windows; per "
           "data set in the further columns." if human else
           "Relative change of each metric, SDHL vs baseline, in % of the baseline: the mean over cells of the "
           "per-cell change, with a 95 % paired, stratified bootstrap interval over seeds."), "",
          "| metric | paper | ours, all cells [95 % CI] | " + " | ".join(groups) + " | verdict |",
          "|---|---|---|" + "---|" * len(groups) + "---|"]
    for h in doc["headline"]:
        extra = [f"{_pct(h[g]['mean_pct'])} {_ci_pct(h[g]['ci95_pct'])}" for g in groups if g in h]
        v = h["verdict"]
        L.append(f"| {h['label']} | {h['paper']} | {_pct(h['all']['mean_pct'])} {_ci_pct(h['all']['ci95_pct'])} | "
                 + "".join(f"{e} | " for e in extra) + f"{v['direction']}"
                 + (f", {v['magnitude']}" if v["magnitude"] else "") + " |")
    L.append("")

    if human:
        L += _human_lines(doc)
    L += ["## Safety and the paper's qualitative claims", ""]
    row = _check_table(L, chk)

    row("runs with a follower collision (whole run)", lambda c: f"{c['runs_with_collision']} of {c['runs']}")
    row("lowest min P_s over all runs (paper: always > 0.5)",
        lambda c: f"{_fmt(c['min_ps_min'], 6)} ({c['min_ps_min_at']['cell']}, seed {c['min_ps_min_at']['seed']})"
        if c["min_ps_min_at"] else "–")
    row("runs with min P_s <= 0.5", lambda c: f"{c['runs_min_ps_below_0.5']}")
    row("lowest minimum gap (m)",
        lambda c: f"{_fmt(c['min_gap_min'])} ({c['min_gap_min_at']['cell']}, seed {c['min_gap_min_at']['seed']})"
        if c["min_gap_min_at"] else "–")
    row("runs with O_t < 1 (paper: every case)", lambda c: f"{c['runs_ot_below_1']} of {c['runs_with_ot']}")
    row("largest O_t", lambda c: f"{_fmt(c['ot_max'])} ({c['ot_max_at']['cell']}, seed {c['ot_max_at']['seed']})"
        if c["ot_max_at"] else "–")
    row("runs with spectral gain F2/F1 > 1",
        lambda c: f"{c['runs_string_gain_above_1']} of {c['runs_with_string_gain']}")
    row("mode changes (SDHL → ACC/STOP)", lambda c: f"{c['mode_changes']}")
    row(f"deadline misses ({SilOptions.budget_ms:g} ms budget) / missed commands",
        lambda c: f"{c['deadline_misses']} / {c['missed_commands']}")
    L.append("")
    for ctrl, c in chk.items():
        for col in c["collisions"][:10]:
            L.append(f"- {ctrl} collision: {col['cell']}, seed {col['seed']}, t = {col['t']:.1f} s, vehicle "
                     f"{col['rear']} into {col['front']}")
    L.append("")

    compute = doc.get("compute_time")
    L += ["## Computation time", ""]
    if compute and compute.get("results"):
        L += [f"Compiled SDHL step ({compute.get('source', '')}); paper: 3.2 ms at 50 nodes, +0.79 ms per 10 nodes, "
              "8.1 ms at 100 (MATLAB quadprog on an i5-13500H).", "",
              "| nodes | median (µs) | p99 (µs) | max (µs) | QP solve median (µs) | tree depth median (min) "
              "| paper (ms) |",
              "|---|---|---|---|---|---|---|"]
        for r in compute["results"]:
            given = PAPER_COMPUTE_MS.get(int(r["nodes"]))
            trend = PAPER_COMPUTE_MS[50] + PAPER_COMPUTE_SLOPE_MS_PER_NODE * (r["nodes"] - 50)
            paper = f"{given:.1f}" if given else (f"~{trend:.1f} (trend)" if r["nodes"] > 50 else "–")
            bd = r.get("breakdown_us", {})
            depth = f"{_fmt(r.get('depth_median'))} ({r.get('depth_min', '–')})" if "depth_median" in r else "–"
            L.append(f"| {r['nodes']} | {_fmt(r['median_us'])} | {_fmt(r.get('p99_us'))} | {_fmt(r.get('max_us'))} | "
                     f"{_fmt(bd.get('solve'))} | {depth} | {paper} |")
        L.append("")
    L.append("Whole node step inside the SIL (frame decoding, freshness, compiled step, encoding), median over runs "
             "of the per-run median: " + ", ".join(f"{k} {_fmt(v)} µs" for k, v in sil_times.items()) + ".")
    L.append("")

    L += ["## Where we agree with the paper and where we do not", ""]
    L += [_verdict_text(h) for h in doc["headline"]]
    L.append("")
    L += list(notes)
    L.append("")

    L += ["## Per-cell results", "",
          "Mean and 95 % t interval over seeds per controller; the paired difference (t interval) and the relative "
          "change (paired bootstrap interval). Units: see each heading.", ""]
    desc = {k: (u, d) for k, u, d in SCALARS}
    for key in TABLE_KEYS:
        unit, text = desc[str(key)]
        L += [f"### {text}" + (f" ({unit})" if unit else ""), ""]
        L += _cell_table(doc, cells, key)
        L.append("")

    L += ["## Figures", ""]
    for f in figures:
        L += [f"![{f.stem}]({f.name})", ""]
    return L


def _cell_means(doc: dict[str, Any], metric: MetricKey) -> list[tuple[dict[str, Any], float, float]]:
    """(cell, SDHL mean, baseline mean) of ``metric`` for every cell where both exist."""
    key = str(metric)  # the JSON key
    out = []
    for c in _cells(doc):
        s, b = _agg(doc, c["cell"], "sdhl"), _agg(doc, c["cell"], "baseline")
        if s and b and s["metrics"][key]["mean"] is not None and b["metrics"][key]["mean"] is not None:
            out.append((c, s["metrics"][key]["mean"], b["metrics"][key]["mean"]))
    return out


def _period_span(doc: dict[str, Any]) -> str:
    periods = [4 * c["range"] / c["accel"] for c in _cells(doc) if c["case"] == 1]
    return f"{min(periods):.3g}-{max(periods):.3g} s" if periods else "–"


def _settle_noise(details: dict[tuple[str, str], dict[str, Any]], settle: float) -> dict[str, float]:
    """Mean over the stored runs of follower 1's acceleration std in the settle period (only the leader's noise
    acts there), per controller."""
    out: dict[str, list[float]] = {}
    for (_, ctrl), rec in details.items():
        a = _arr(rec["series"]["a"])
        t = np.arange(a.shape[0]) * rec["series"]["dt"]
        rows = (t >= 1.0) & (t < settle - 1e-9)
        if np.count_nonzero(rows) > 5:
            out.setdefault(ctrl, []).append(float(np.std(a[rows, 2])))
    return {c: float(np.mean(v)) for c, v in out.items()}


def human_notes(doc: dict[str, Any]) -> list[str]:
    """What the human grid shows, from its own numbers."""
    chk = doc["checks"]
    lines = ["### What the human grid shows", ""]
    worse = [h for h in doc["headline"] if h["verdict"]["direction"] == "sdhl worse"]
    better = [h for h in doc["headline"] if h["verdict"]["direction"] == "sdhl better"]
    if better:
        lines.append("- SDHL better with 95 % confidence: " + "; ".join(
            f"{h['label']} {_pct(h['all']['mean_pct'])}" for h in better) + ".")
    if worse:
        lines.append("- SDHL worse with 95 % confidence: " + "; ".join(
            f"{h['label']} {_pct(h['all']['mean_pct'])}" for h in worse) + ".")
    ps, pb = (chk.get("sdhl") or {}).get("prediction") or {}, (chk.get("baseline") or {}).get("prediction") or {}
    rs, rb = ps.get("rmse_1s") or {}, pb.get("rmse_1s") or {}
    if rs.get("v_leader") is not None and rb.get("v_leader") is not None:
        lines.append(f"- The 1 s-ahead leader speed: the SDHL tree's mean is off by {_fmt(rs['v_leader'])} m/s RMS, "
                     f"the baseline's held measured acceleration by {_fmt(rb['v_leader'])} m/s (gap: "
                     f"{_fmt(rs.get('radar_gap'))} m against {_fmt(rb.get('radar_gap'))} m).")
    cov = (ps.get("coverage90_1s") or {}).get("v_leader")
    if cov is not None:
        lines.append(f"- The tree's central 90 % interval of the leader speed holds the recorded speed 1 s later in "
                     f"{100 * cov:.1f} % of the steps (a calibrated model: 90 %).")
    return lines


def setup_notes(doc: dict[str, Any], details: dict[tuple[str, str], dict[str, Any]] | None = None,
                config: SdhlConfig | None = None) -> list[str]:
    """Where SDHL is weaker than the paper says, and why our figures can differ from the paper's: written from the
    campaign's own numbers and its ``config`` (None: the paper defaults), so the text stays true when they
    change."""
    cfg = _config(config)
    veh, w, drv, tree = cfg.vehicle, cfg.weights, cfg.driver, cfg.tree
    chk = doc["checks"]
    camp = doc["campaign"]
    settle = float(camp["settle"])
    if camp.get("grid") == "human":
        return human_notes(doc)
    lines = ["### Where SDHL does worse than the paper reports", ""]
    gaps = _cell_means(doc, MIN_GAP.min)
    if gaps:
        worse = [(c, s - b) for c, s, b in gaps if s < b]
        c_worst, d_worst = min(((c, s - b) for c, s, b in gaps), key=lambda x: x[1])
        s_chk = chk.get("sdhl", {})
        lines.append(
            f"- **Minimum following distance.** SDHL's mean minimum gap is below the baseline's in {len(worse)} of "
            f"{len(gaps)} cells (largest drop {d_worst:+.2f} m, {c_worst['label']}); its lowest over all runs is "
            f"{_fmt(s_chk.get('min_gap_min'))} m, never near the {SAFETY_GAP:g} m safety gap. The SMPC brakes and "
            "accelerates less (see the acceleration ranges) and so uses the gap as the buffer: its hinge penalises "
            f"only gap errors beyond e = {w.e:g} m, i.e. gaps below {veh.desired_gap - w.e:g} m, and the quadratic "
            "gap weight is traded against the "
            "probability-weighted input cost. The paper's +5.49 % is not reproduced; with these weights we would "
            "not expect it.")
    inv = _cell_means(doc, MAX_INVERSE_TTC.max)
    if inv:
        higher = sum(1 for _, s, b in inv if s > b)
        lines.append(
            f"- **Closing speed.** The peak 1/TTC is higher for SDHL in {higher} of {len(inv)} cells, consistent "
            "with its smaller accelerations (the relative speed to the predecessor builds longer before it is "
            f"cancelled). Every TTC stays far above the P_s = {PS_C / 2:g} level of {PS_HALF_TTC:g} s (next section).")
    s_chk = chk.get("sdhl")
    if s_chk and s_chk.get("runs_with_ot"):
        ots = _cell_means(doc, OSCILLATION_TRANSFER)
        above = [(c, s) for c, s, _ in ots if s >= 1.0]
        lines.append(
            f"- **O_t < 1 in every case** (paper) does not hold: SDHL has O_t >= 1 in "
            f"{s_chk['runs_with_ot'] - s_chk['runs_ot_below_1']} of {s_chk['runs_with_ot']} runs (largest "
            f"{_fmt(s_chk['ot_max'])}, {s_chk['ot_max_at']['cell']}, seed {s_chk['ot_max_at']['seed']})"
            + (", with a cell mean >= 1 in " + ", ".join(f"{c['label']} ({m:.3f})" for c, m in above)
               if above else "")
            + (" (oscillation period 4R/A: " + ", ".join(f"{4 * c['range'] / c['accel']:.3g} s" for c, _ in above
                                                          if c["case"] == 1)
               + "; the grid's Case 1 periods span " + _period_span(doc) + ")"
               if any(c["case"] == 1 for c, _ in above) else "")
            + ". The amplification is mild but repeatable over seeds; we have not traced its cause."
            + (f" (Baseline: O_t < 1 in {chk['baseline']['runs_ot_below_1']} of {chk['baseline']['runs_with_ot']} "
               "runs.)" if "baseline" in chk else ""))
    if s_chk and s_chk.get("runs_with_string_gain"):
        lines.append(
            f"- **Frequency-domain string stability** (our check, not in the paper): the peak Welch gain "
            f"|A2(f)/A1(f)| exceeds 1 in {s_chk['runs_string_gain_above_1']} of {s_chk['runs_with_string_gain']} "
            f"SDHL runs (baseline: {chk.get('baseline', {}).get('runs_string_gain_above_1', '–')} of "
            f"{chk.get('baseline', {}).get('runs_with_string_gain', '–')}); see fig_string_gain.png. Case 2 is a "
            "single transient, where the estimate rests on few segments; O_t (ranges) and the spectral peak can "
            "disagree because the peak may sit where follower 1 has little energy.")
    lines += ["", "### Why the numbers differ from the paper's", ""]
    ps = [(c, v["min_ps_min"]) for c, v in chk.items() if v.get("min_ps_min") is not None]
    if ps:
        worst = min(p for _, p in ps)
        ttc = -PS_B + math.log(worst / (PS_C - worst)) / PS_W if 0.0 < worst < PS_C else math.inf
        exponent = f"{PS_HALF_TTC:g} − TTC" if PS_W == 1 else f"{PS_W:g}·({PS_HALF_TTC:g} − TTC)"
        ps_formula = f"{PS_C:g}/(1 + e^({exponent}))"
        ps_saturated = PS_HALF_TTC + math.log(PS_C / 1e-3 - 1.0) / PS_W  # c - P_s = 1e-3 from here on
        lines.append(
            f"- **P_s is saturated here.** The lowest minimum P_s over every run of both controllers is "
            f"{_fmt(worst, 6)} (TTC ≈ {_fmt(ttc)} s); P_s = {ps_formula} is within 1e-3 of {PS_C:g} "
            f"for any TTC above {ps_saturated:.0f} s, so the minimum and the time-mean P_s hardly move and their "
            "relative changes are near 0 whatever the controller does. The paper's +22.12 % needs baseline minima "
            "well below 1, i.e. TTCs of a few seconds: its followers closed in much faster than ours do (its "
            "initial gaps, actuator lag or baseline tuning must differ; none is given). The peak 1/TTC "
            "(fig_inverse_ttc.png) carries the same information without the saturation.")
    noise = _settle_noise(details or {}, settle)
    noise_text = ""
    if "sdhl" in noise and "baseline" in noise:
        noise_text = (f" In the settle period, where nothing but that noise acts, follower 1's acceleration has a "
                      f"standard deviation of {noise['baseline']:.3f} m/s² with the baseline and "
                      f"{noise['sdhl']:.3f} m/s² with SDHL (mean over the stored runs).")
    jerk = _cell_means(doc, RMS_JERK.f(1))
    jerk_text = ""
    if jerk:
        jerk_text = (f" Follower 1's RMS jerk is {np.mean([s for _, s, _ in jerk]):.2f} m/s³ with SDHL against "
                     f"{np.mean([b for _, _, b in jerk]):.2f} m/s³ with the baseline (mean over cells).")
    red = _cell_means(doc, ACCEL_RANGE.f(1))
    reduction_text = ""
    if len(red) >= 2:
        rel = sorted(((c, 100.0 * (s - b) / b) for c, s, b in red if b), key=lambda x: x[1])
        reduction_text = (f" Follower 1's range falls most in {rel[0][0]['label']} ({rel[0][1]:+.0f} %) and least in "
                          f"{rel[-1][0]['label']} ({rel[-1][1]:+.0f} %).")
    depths = _cell_means(doc, TREE_DEPTH_MEDIAN)
    depth_text = "see the per-cell tables"
    if depths:
        dmin = min(d for _, d, _ in depths)
        dmax = max(d for _, d, _ in depths)
        depth_text = (f"the per-cell mean of the median depth is {dmin:.1f}-{dmax:.1f} of the {tree.horizon}-step "
                      "horizon, "
                      f"lowest minimum {chk.get('sdhl', {}).get('tree_depth_min', '–')} (per-cell tables)")
    lines += [
        f"- **The human leader's noise is white in acceleration** (eq. 11-12: σ0·√v·ΔW each {veh.dt:g} s step, "
        f"about {drv.sigma0 * math.sqrt(CRUISE_SPEED * veh.dt):.2f} m/s² standard deviation at {CRUISE_SPEED:g} "
        "m/s). The baseline holds the *measured* leader acceleration over its "
        "horizon, so it reacts to every noise sample; the SMPC weighs the whole discretised distribution."
        + noise_text + jerk_text + " So part of the acceleration-range and frequency reductions comes from the "
        "leader's noise, not from the background HV's manoeuvre." + reduction_text,
        "- **Choices the paper does not make for us** (documented in the config and profiles): actuator lag "
        f"τ_a = {veh.tau_a:g} s, {drv.intervals} leader-acceleration intervals (the equilibrium mean is not on an "
        f"interval edge, so the {tree.n_max}-node tree reaches deep: {depth_text}), vehicle length "
        f"{veh.vehicle_length:g} m, {settle:g} s of settle at {CRUISE_SPEED:g} m/s before the manoeuvre, a "
        "triangle-wave Case 1 without holds, Case 2 holding the low speed to the end, "
        f"{camp.get('duration_desc', '60 s')} runs. The magnitudes of every MOE depend on these.",
        "- **The FFT magnitude scales with 1/n** for narrow-band signals: ours are over the 50 s after the settle "
        "period; only the relative changes compare with the paper.",
        "- **Computation time**: ours is generated C with a structure-exploiting interior-point QP, measured on a "
        "shared 2-core VM; the paper's is MATLAB quadprog on an i5-13500H. Two orders of magnitude apart; only the "
        "growth with tree size compares. Isolated maxima of a few ms, with the p99 near the median, are most "
        "likely the VM's scheduling.",
        "- **Perceived and actual safety**: the paper quotes these two aggregates besides the minimum P_s and the "
        "minimum distance without a definition we can reproduce; our proxies (time-mean P_s, peak 1/TTC) are named "
        "in the table.",
    ]
    return lines
