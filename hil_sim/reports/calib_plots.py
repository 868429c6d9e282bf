"""Figures of a calibration: replayed vs recorded followers, and the one-step residuals (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sdhl_runtime.config import DriverModel

from ..calib.calib_data import Pair, one_step_samples
from ..calib.calib_sim import TrajectoryBatch
from ..calib.calibration import CalibrationResult, Z50, Z90, residuals, theta_of

if TYPE_CHECKING:
    from ..calib.calib_family import FamilyResult

MAX_PAIRS = 4


def _source_label(source: str) -> str:
    """'.../openacc_astazero_human_pairs.csv' -> 'astazero', '.../ngsim_i80_precise_pairs.csv' -> 'ngsim'."""
    stem = Path(source).stem
    return stem.removeprefix("openacc_").split("_")[0]


def _pick(pairs: list[Pair], k: int) -> list[Pair]:
    """Up to ``k`` pairs, alternating over source files, longest first within each."""
    by_src: dict[str, list[Pair]] = {}
    for p in sorted(pairs, key=lambda p: -p.n):
        by_src.setdefault(p.source, []).append(p)
    out: list[Pair] = []
    while len(out) < k and any(by_src.values()):
        for group in by_src.values():
            if group and len(out) < k:
                out.append(group.pop(0))
    return out


def write_plots(result: CalibrationResult, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import norm

    pairs = result.validation_pairs or result.train
    label = ("validation" if not result.held_out_models else "cross-validated") if result.validation_pairs \
        else "training (no holdout)"
    shown = _pick(list(pairs), MAX_PAIRS)
    paper = DriverModel()
    # each pair is replayed by the model that did not see it (cross-validation) or by the one fit
    sim_fit = [TrajectoryBatch([p]).simulate(theta_of(result.model_for(p)))[0] for p in shown]
    sim_pap = TrajectoryBatch(shown).simulate(theta_of(paper))
    written: list[Path] = []

    fig, axes = plt.subplots(2, len(shown), figsize=(4.8 * len(shown), 6.4), squeeze=False)
    for c, p in enumerate(shown):
        t = p.t - p.t[0]
        for r, (obs, idx, unit) in enumerate(((p.gap, 1, "gap [m]"), (p.v_follower, 0, "follower speed [m/s]"))):
            ax = axes[r, c]
            ax.plot(t, obs, color="k", lw=1.2, label="recorded")
            ax.plot(t, sim_fit[c][idx], color="tab:blue", lw=1.0, label="fitted")
            ax.plot(t, sim_pap[c][idx], color="tab:red", lw=0.9, ls="--", label="paper Table 2")
            if r == 1:
                ax.plot(t, p.v_leader, color="0.6", lw=0.8, label="leader speed")
                ax.set_xlabel("t [s]")
            ax.set_ylabel(unit)
            ax.grid(alpha=0.3)
            if r == 0:
                ax.set_title(f"pair {p.pair_id} ({_source_label(p.source)})")
                top = float(np.percentile(np.concatenate([obs, sim_fit[c][idx]]), 99.5))
                ax.set_ylim(0, max(top * 1.3, 5.0))
        axes[1, 0].legend(fontsize=8, loc="best")
    fig.suptitle(f"Replay against the recorded leader, {label} pairs")
    fig.tight_layout()
    path = out_dir / "replay_gap_speed.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)

    smooth, v_min, dt = result.fit["smoothing"]["window_s"], result.fit["v_min_likelihood"], result.fit["dt"]
    speeds, zs_all = [], []
    for p in pairs:
        model = result.model_for(p)
        samples = one_step_samples([p], smooth, v_min)
        speeds.append(samples.v)
        zs_all.append(residuals(theta_of(model), samples) / (model.sigma0 * np.sqrt(samples.v * dt)))
    z, v_all = np.concatenate(zs_all), np.concatenate(speeds)
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(15, 4.4))
    lim = float(np.percentile(np.abs(z), 99.5))
    ax1.hist(np.clip(z, -lim, lim), bins=120, density=True, color="tab:blue", alpha=0.7, label="standardised residual")
    xs = np.linspace(-lim, lim, 400)
    ax1.plot(xs, norm.pdf(xs), color="k", label="N(0, 1)")
    for q in (Z50, Z90):
        ax1.axvline(q, color="0.4", ls=":")
        ax1.axvline(-q, color="0.4", ls=":")
    ax1.set_xlabel("r / (sigma0 sqrt(v dt))")
    ax1.set_title(f"one-step residuals ({label}, v >= {result.fit['v_min_likelihood']:g} m/s)")
    ax1.legend(fontsize=8)
    zs = np.sort(z)
    probs = (np.arange(zs.size) + 0.5) / zs.size
    step = max(zs.size // 4000, 1)
    ax2.plot(norm.ppf(probs[::step]), zs[::step], ".", ms=2, color="tab:blue")
    ax2.plot([-4, 4], [-4, 4], color="k", lw=0.8)
    ax2.set_xlabel("normal quantile")
    ax2.set_ylabel("residual quantile")
    ax2.set_title("QQ plot")
    ax2.grid(alpha=0.3)
    bins = np.unique(np.percentile(v_all, np.linspace(0, 100, 11)))
    which = np.clip(np.digitize(v_all, bins) - 1, 0, len(bins) - 2)
    mids = [0.5 * (bins[i] + bins[i + 1]) for i in range(len(bins) - 1)]
    cov90 = [float(np.mean(np.abs(z[which == i]) <= Z90)) if (which == i).any() else np.nan for i in range(len(mids))]
    cov50 = [float(np.mean(np.abs(z[which == i]) <= Z50)) if (which == i).any() else np.nan for i in range(len(mids))]
    ax3.plot(mids, cov90, "o-", label="inside 90 % interval")
    ax3.plot(mids, cov50, "s-", label="inside 50 % interval")
    ax3.axhline(0.9, color="tab:blue", ls=":")
    ax3.axhline(0.5, color="tab:orange", ls=":")
    ax3.set_ylim(0, 1)
    ax3.set_xlabel("follower speed v(k) [m/s] (deciles)")
    ax3.set_title("interval coverage by speed")
    ax3.legend(fontsize=8)
    ax3.grid(alpha=0.3)
    fig.tight_layout()
    path = out_dir / "residuals.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written


def write_family_plot(result: "FamilyResult", out_dir: Path) -> Path:
    """The leader-model family side by side, cross-validated, per horizon: RMSE of speed and gap, joint NLL, and
    the 50/90 % coverage of speed and gap (targets dotted, the 0.85-0.95 band shaded); one row for the pooled
    data and one per source file. Constant-acceleration extrapolation is the dashed black floor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..calib.calib_family import FLOOR

    cv = result.cv
    models = list(cv)
    sources = list(next(iter(cv.values()))["by_source"])
    rows = [("all pairs", {m: cv[m] for m in models})]
    if len(sources) > 1:
        rows += [(s, {m: cv[m]["by_source"][s] for m in models}) for s in sources]
    panels = [("rmse_speed", "speed RMSE [m/s]"), ("rmse_gap", "gap RMSE [m]"), ("nll_joint", "NLL (v, s) joint"),
              ("cov_speed", "speed coverage"), ("cov_gap", "gap coverage")]
    fig, axes = plt.subplots(len(rows), len(panels), figsize=(4.0 * len(panels), 3.3 * len(rows)), squeeze=False)
    colours = {m: c for m, c in zip([m for m in models if m != FLOOR], ("tab:red", "tab:orange", "tab:blue",
                                                                       "tab:green"))}
    for r, (title, sc) in enumerate(rows):
        for c, (key, label) in enumerate(panels):
            ax = axes[r, c]
            for m in models:
                per_k = sc[m]["per_k"]
                t = (np.arange(len(per_k["rmse_gap"])) + 1) * result.pairs[0].dt
                style = dict(color="k", ls="--", lw=1.3) if m == FLOOR else dict(color=colours[m], lw=1.3)
                if key.startswith("cov"):
                    q = key.split("_")[1]
                    ax.plot(t, per_k[f"cov90_{q}"], label=f"{m} 90 %", **style)
                    ax.plot(t, per_k[f"cov50_{q}"], alpha=0.6, **{**style, "lw": 0.9})
                else:
                    ax.plot(t, per_k[key], label=m, **style)
            if key.startswith("cov"):
                ax.axhspan(0.85, 0.95, color="0.85", zorder=0)
                ax.axhline(0.9, color="0.4", ls=":")
                ax.axhline(0.5, color="0.4", ls=":")
                ax.set_ylim(0.0, 1.02)
            ax.set_xlabel("horizon [s]")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if c == 0:
                ax.set_title(title, loc="left", fontsize=10)
        axes[r, 1].legend(fontsize=7)
    axes[0, 4].legend(fontsize=7)
    fig.suptitle("Leader models, cross-validated over pairs (HV at constant speed, as in the tree)")
    fig.tight_layout()
    path = out_dir / "family.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
