"""``sdhl compare``: several ``sdhl evaluate`` campaigns side by side, and the trade-off between two of their
paired results as a figure.

Each campaign folder holds a ``metrics.json`` whose ``headline`` has, per metric, the paired relative change of
SDHL against the baseline with its 95 % CI over the grid's cells (docs/evaluation.md, "Statistics"). This module
reads those, checks that the campaigns can be compared (the same grid; a different set of cells is said, not
refused), and lays them out: a table (Markdown and JSON) with the checks a user looks at first (collisions,
solver failures, O_t < 1, the lowest minimum gap), and a scatter of one metric's change against another's with the
CIs as error bars, one point per campaign (e.g. follower 1's RMS jerk against its minimum gap: the smoothing
bought with gap). Nothing is re-run: a campaign is read as it was written.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from sdhl_runtime.errors import ConfigError

from ..campaigns.run_metrics import finite_number as _num

DEFAULT_X = "rms_jerk.f1"
DEFAULT_Y = "min_gap.f1"


@dataclass(frozen=True)
class Campaign:
    label: str
    path: Path
    grid: str
    driver: str
    cells: tuple[str, ...]
    headline: dict[str, dict[str, Any]]  # key -> the headline entry (label, better, all: mean_pct, ci95_pct, ...)
    checks: dict[str, dict[str, Any]]  # controller -> checks


def _cell_ids(campaign: dict[str, Any]) -> tuple[str, ...]:
    cells = campaign.get("cells")
    if not isinstance(cells, list):
        return ()
    return tuple(str(c.get("cell")) for c in cells if isinstance(c, dict))


def load_campaign(path: Path, label: str | None = None) -> Campaign:
    """The campaign in folder ``path`` (or its ``metrics.json`` given directly); a one-line ConfigError naming the
    folder when it is not an ``sdhl evaluate`` output."""
    path = Path(path)
    file = path if path.is_file() else path / "metrics.json"
    where = str(path)
    if not file.exists():
        raise ConfigError(where, "has no metrics.json (not an `sdhl evaluate` output folder)")
    try:
        doc = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(where, f"cannot read {file.name}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(where, f"{file.name} is not valid JSON (line {exc.lineno}: {exc.msg})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("headline"), list) or not doc["headline"]:
        raise ConfigError(where, f"{file.name} has no headline (a campaign with no finished pair of runs?)")
    headline: dict[str, dict[str, Any]] = {}
    for entry in doc["headline"]:
        if isinstance(entry, dict) and isinstance(entry.get("key"), str) and isinstance(entry.get("all"), dict):
            headline[entry["key"]] = entry
    if not headline:
        raise ConfigError(where, f"{file.name}: the headline has no entry with a key and an 'all' block")
    camp = doc.get("campaign") if isinstance(doc.get("campaign"), dict) else {}
    checks = doc.get("checks") if isinstance(doc.get("checks"), dict) else {}
    return Campaign(label=label or (path.parent.name if path.is_file() else path.name), path=path,
                    grid=str(camp.get("grid", "?")), driver=str(camp.get("driver", "?")), cells=_cell_ids(camp),
                    headline=headline, checks={k: v for k, v in checks.items() if isinstance(v, dict)})


def _change(entry: dict[str, Any] | None) -> dict[str, Any]:
    """``{mean_pct, ci95_pct: [lo, hi], sdhl_mean, baseline_mean, n_cells}`` of a headline entry (None where absent)."""
    block = (entry or {}).get("all") or {}
    ci = block.get("ci95_pct")
    ci_pair = [_num(ci[0]), _num(ci[1])] if isinstance(ci, list) and len(ci) == 2 else [None, None]
    return {"mean_pct": _num(block.get("mean_pct")), "ci95_pct": ci_pair, "sdhl_mean": _num(block.get("sdhl_mean")),
            "baseline_mean": _num(block.get("baseline_mean")), "n_cells": block.get("n_cells")}


def _check_row(c: Campaign) -> dict[str, Any]:
    s, b = c.checks.get("sdhl", {}), c.checks.get("baseline", {})
    return {
        "collisions": {"sdhl": s.get("runs_with_collision"), "baseline": b.get("runs_with_collision")},
        "solver_failures": {"sdhl": s.get("solver_failures"), "baseline": b.get("solver_failures")},
        "ot_below_1": {"sdhl": s.get("runs_ot_below_1"), "of": s.get("runs_with_ot")},
        "lowest_min_gap": {"sdhl": _num(s.get("min_gap_min")), "baseline": _num(b.get("min_gap_min"))},
        "runs_min_ttc_below_4s": {"sdhl": s.get("runs_min_ttc_below_4s"), "baseline": b.get("runs_min_ttc_below_4s")},
    }


def compare(paths: Sequence[Path], labels: Sequence[str] | None = None) -> dict[str, Any]:
    """The campaigns' paired results side by side (JSON-ready). ``labels`` default to the folder names."""
    if not paths:
        raise ConfigError("DIR", "give at least one `sdhl evaluate` output folder")
    if labels is not None and len(labels) != len(paths):
        raise ConfigError("--labels", f"needs one label per folder ({len(paths)}), got {len(labels)}")
    camps = [load_campaign(p, None if labels is None else labels[i]) for i, p in enumerate(paths)]
    grids = {c.grid for c in camps}
    if len(grids) > 1:
        raise ConfigError("DIR", "the campaigns are of different grids (" + ", ".join(
            f"{c.label}: {c.grid}" for c in camps) + "); their paired results do not compare")
    warnings = []
    ref = camps[0]
    for c in camps[1:]:
        if c.cells and ref.cells and set(c.cells) != set(ref.cells):
            warnings.append(f"{c.label} has {len(c.cells)} cells, {ref.label} {len(ref.cells)}; "
                            f"{len(set(c.cells) & set(ref.cells))} in common: the changes are over different cells")
    keys = list(ref.headline)
    for c in camps[1:]:
        keys += [k for k in c.headline if k not in keys]
    labels_of = {k: next(c.headline[k].get("label", k) for c in camps if k in c.headline) for k in keys}
    better_of = {k: next(c.headline[k].get("better") for c in camps if k in c.headline) for k in keys}
    return {
        "grid": ref.grid,
        "keys": keys,
        "metric_labels": labels_of,
        "better": better_of,
        "campaigns": [{"label": c.label, "path": str(c.path), "driver": c.driver, "n_cells": len(c.cells) or None,
                       "changes": {k: _change(c.headline.get(k)) for k in keys}, "checks": _check_row(c)}
                      for c in camps],
        "warnings": warnings,
    }


def _fmt_change(ch: dict[str, Any]) -> str:
    m, (lo, hi) = ch["mean_pct"], ch["ci95_pct"]
    if m is None:
        return "–"
    return f"{m:+.1f} % [{lo:+.1f}, {hi:+.1f}]" if lo is not None and hi is not None else f"{m:+.1f} %"


def _fmt_pair(d: dict[str, Any], fmt: str = "{}") -> str:
    return " / ".join("–" if v is None else fmt.format(v) for v in d.values())


def markdown(result: dict[str, Any]) -> str:
    """The comparison as a Markdown table: one column per campaign."""
    camps = result["campaigns"]
    head = "| SDHL against the baseline (paired, 95 % CI) | " + " | ".join(c["label"] for c in camps) + " |"
    lines = [f"# `sdhl compare`: {len(camps)} campaigns of the {result['grid']} grid", "", head,
             "|---|" + "---|" * len(camps)]
    for k in result["keys"]:
        lines.append(f"| {result['metric_labels'][k]} | " + " | ".join(_fmt_change(c["changes"][k]) for c in camps)
                     + " |")
    rows = [("collisions, runs (SDHL / baseline)", lambda ch: _fmt_pair(ch["collisions"])),
            ("solver failures, steps (SDHL / baseline)", lambda ch: _fmt_pair(ch["solver_failures"])),
            ("runs with O_t < 1 (SDHL / of)", lambda ch: _fmt_pair(ch["ot_below_1"])),
            ("lowest min gap, m (SDHL / baseline)", lambda ch: _fmt_pair(ch["lowest_min_gap"], "{:.2f}")),
            ("runs with min TTC < 4 s (SDHL / baseline)", lambda ch: _fmt_pair(ch["runs_min_ttc_below_4s"]))]
    for name, fn in rows:
        lines.append(f"| {name} | " + " | ".join(fn(c["checks"]) for c in camps) + " |")
    lines += ["", "Cells per campaign: " + ", ".join(f"{c['label']} {c['n_cells'] or '?'}" for c in camps) + "."]
    lines += [f"Warning: {w}." for w in result["warnings"]]
    return "\n".join(lines) + "\n"


def _error_bar(ch: dict[str, Any]) -> list[list[float]]:
    """matplotlib's [[below], [above]] of a change's mean from its CI (0 on a side without a bound)."""
    m, (lo, hi) = ch["mean_pct"], ch["ci95_pct"]
    return [[m - (m if lo is None else lo)], [(m if hi is None else hi) - m]]


def plot_tradeoff(result: dict[str, Any], x: str, y: str, path: Path, line: bool = False) -> Path:
    """One point per campaign: the change of metric ``x`` against that of ``y`` (SDHL against the baseline, %),
    with the 95 % CIs as error bars and the campaign's label beside it; ``line`` joins the points in the order
    given (the steps of a sweep of one knob)."""
    for key, axis in ((x, "--x"), (y, "--y")):
        if key not in result["keys"]:
            raise ConfigError(axis, f"unknown metric {key!r}; the campaigns have: {', '.join(result['keys'])}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 5.0))
    path_x: list[float] = []
    path_y: list[float] = []
    for c in result["campaigns"]:
        cx, cy = c["changes"][x], c["changes"][y]
        if cx["mean_pct"] is None or cy["mean_pct"] is None:
            continue
        ax.errorbar([cx["mean_pct"]], [cy["mean_pct"]], xerr=_error_bar(cx), yerr=_error_bar(cy), fmt="o", capsize=3)
        ax.annotate(c["label"], (cx["mean_pct"], cy["mean_pct"]), textcoords="offset points", xytext=(6, 4),
                    fontsize=8)
        path_x.append(cx["mean_pct"])
        path_y.append(cy["mean_pct"])
    if line and len(path_x) > 1:
        ax.plot(path_x, path_y, color="0.5", lw=0.8, zorder=0)
    if not path_x:
        plt.close(fig)
        raise ConfigError("--plot", f"no campaign has both {x} and {y}")
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.axvline(0.0, color="0.6", lw=0.8)
    better = result["better"]
    ax.set_xlabel(f"{result['metric_labels'][x]}: SDHL vs baseline, % ({better.get(x) or '?'} is better)")
    ax.set_ylabel(f"{result['metric_labels'][y]}: SDHL vs baseline, % ({better.get(y) or '?'} is better)")
    ax.set_title(f"{result['grid']} grid: paired change, mean and 95 % CI per campaign", fontsize=10)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
