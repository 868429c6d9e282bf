"""``sdhl calibrate``: fit the stochastic driver model to real leader-follower pairs (docs/calibration.md).

Writes ``params.json`` (``{"driver", "ci95", "fit", "validation"}``; its ``driver`` object is what
``--driver-params`` of the other commands reads), prints the same summary with ``--json``, and draws
validation figures with ``--plot DIR``. Progress bars go to stderr.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any, Callable

from ..config import SPREADS, load_driver_params
from ..errors import ConfigError
from .common import add_json, dumps, print_json, writable_dir

DEFAULT_OUT = Path("build") / "calibration" / "params.json"
# the hinge weight M that `--model` writes with the per-depth node weights (Table 2's is 1000; docs/safety.md)
CALIBRATED_HINGE_WEIGHT = 100.0


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "calibrate", help="fit the driver model (eq. 11-12) to real car-following pairs",
        description="Fit v0, beta, s_c, alpha by replaying each follower against its recorded leader "
                    "(differential evolution + polish; the one-step likelihood breaks the ties the replay leaves), "
                    "then sigma0 by maximum likelihood of cross-fitted one-step residuals; validate on held-out "
                    "pairs (one holdout or K-fold cross-validation) against the paper's Table 2.")
    p.add_argument("--data", nargs="+", required=True, metavar="CSV",
                   help="pair CSVs in the layout of shared/data (pair_id, t, v_leader, v_follower, gap)")
    p.add_argument("--pairs", default=None, metavar="IDS", help="pair ids to use, e.g. 2-4,6-8,46-165 (default: all)")
    p.add_argument("--holdout", type=float, default=0.25, metavar="FRACTION",
                   help="share of pairs per file held out for validation (default 0.25)")
    p.add_argument("--method", choices=("de", "mle"), default="de",
                   help="de: trajectory fit by differential evolution + sigma0 MLE (default); "
                        "mle: all parameters by one-step maximum likelihood")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"params.json to write (default {DEFAULT_OUT})")
    p.add_argument("--plot", type=Path, default=None, metavar="DIR", help="write validation figures (PNG) here")
    p.add_argument("--seed", type=int, default=0, help="seed of the split, DE and bootstrap (default 0)")
    p.add_argument("--bootstrap", type=int, default=40, metavar="B",
                   help="bootstrap resamples of pairs for the CIs (default 40; 0 = none)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="worker processes for the replay (default: min(2, CPUs))")
    p.add_argument("--smooth", type=float, default=1.0, metavar="SECONDS",
                   help="Savitzky-Golay window of the follower speed for the one-step accelerations "
                        "(default 1.0 s; 0 = raw forward differences)")
    p.add_argument("--v-min", type=float, default=1.0, metavar="M_S",
                   help="exclude samples below this speed from the likelihood (default 1.0 m/s)")
    p.add_argument("--sigma0", choices=("crossfit", "mle", "coverage90"), default="crossfit",
                   dest="sigma0_estimator",
                   help="sigma0 estimator: MLE of cross-fitted (out-of-fold) residuals (default), MLE of the "
                        "in-sample residuals, or the in-sample 90%%-coverage quantile estimator")
    p.add_argument("--inner-folds", type=int, default=5, metavar="K",
                   help="folds of the cross-fitted sigma0 (default 5)")
    p.add_argument("--folds", type=int, default=0, metavar="K",
                   help="validate by K-fold cross-validation over pairs and fit the output on all pairs "
                        "(default 0: one --holdout split)")
    p.add_argument("--nll-weight", type=float, default=0.01, metavar="W",
                   help="weight of the one-step NLL per step added to the replay error (method de; default "
                        "0.01; 0 = replay error only)")
    p.add_argument("--maxiter", type=int, default=150, help="DE generations at most (default 150)")
    p.add_argument("--popsize", type=int, default=15, help="DE population per parameter (default 15)")
    p.add_argument("--model", default=None, metavar="NAME",
                   help="fit a leader model of the family on its multi-step predictive distribution instead: "
                        "paper, fvdm, ou_fvdm, or all (each scored against constant-acceleration extrapolation "
                        "by K-fold cross-validation over pairs, --folds default 5)")
    p.add_argument("--horizon", type=int, default=10, metavar="STEPS",
                   help="--model: prediction horizon in steps (default 10 = 1 s, the tree's)")
    p.add_argument("--stride", type=int, default=10, metavar="SAMPLES",
                   help="--model: samples between prediction starts (default 10)")
    p.add_argument("--leader-accel", choices=("causal", "broadcast"), default="causal",
                   help="--model: the leader's acceleration at a prediction start: the causal 0.5 s slope of its "
                        "speed (default), or the file's acceleration column, as the leader broadcasts it")
    p.add_argument("--spread", choices=SPREADS, default="sqrt_v",
                   help="--model: the speed dependence of the leader's spread: sigma0 sqrt(v dt), the paper's "
                        "(default), or flat, sigma0 sqrt(dt) at any speed above 1 m/s (ramped to 0 at standstill)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    add_json(p)
    p.set_defaults(func=run)


def _summary_lines(out: dict[str, Any]) -> list[str]:
    d, ci = out["driver"], out["ci95"]
    lines = [f"driver model ({out['fit']['method']}, {len(out['fit']['pairs']['train'])} training pairs):"]
    for name in ("v0", "beta", "s_c", "alpha", "sigma0"):
        band = f"  [{ci[name][0]:.4g}, {ci[name][1]:.4g}]" if name in ci else ""
        lines.append(f"  {name:7s} {d[name]:10.4g}{band}")
    val = out["validation"]
    if val:
        lines.append(f"validation ({val['scheme']}) on {len(val['pairs'])} pairs   fitted      paper")
        for key in ("gap_rmse", "speed_rmse", "nll_per_step", "coverage50", "coverage90"):
            lines.append(f"  {key:14s} {val['fitted'][key]:10.4g} {val['paper'][key]:10.4g}")
    lines.append(f"runtime {out['fit']['runtime_s']['total']} s")
    return lines


def _family_lines(out: dict[str, Any]) -> list[str]:
    from hil_sim.calib.calib_family import summary_rows

    cv = out["family"]["cross_validation"]
    models = list(cv)
    rows = {m: summary_rows(cv[m]) for m in models}
    lines = [f"leader models, {out['provenance']['folds']}-fold cross-validation over "
             f"{len(out['provenance']['pairs'])} pairs ({out['family']['starts']['used']} starts), spread "
             f"{out['family']['settings'].get('spread', 'sqrt_v')}"]
    lines.append(f"  {'':18s}" + "".join(f"{m:>12s}" for m in models))
    for key in rows[models[0]]:
        lines.append(f"  {key:18s}" + "".join(f"{rows[m][key]:12.4g}" for m in models))
    lines.append(f"chosen: {out['driver']['model']}  " + ", ".join(
        f"{k} {v:.4g}" for k, v in out["driver"].items() if isinstance(v, float)))
    for m, v in out["scores"]["verdicts"].items():
        lines.append(f"  {m}: " + ", ".join(f"{k}={val}" for k, val in v.items()))
    lines.append(f"runtime {out['family']['runtime_s']} s")
    return lines


def _git_version() -> dict[str, Any]:
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "hil_sim", "sdhl_runtime/driver_model.py",
                                "sdhl_runtime/config.py"], cwd=root, capture_output=True, text=True,
                               check=True).stdout.split("\n")
    except (OSError, subprocess.CalledProcessError) as exc:
        return {"commit": None, "why_none": str(exc).splitlines()[0] if str(exc) else type(exc).__name__}
    return {"commit": commit, "uncommitted_model_code": [d[3:] for d in dirty if d.strip()]}


def _run_family(args: argparse.Namespace, out_dir: Path, plot_dir: Path | None) -> int:
    import datetime
    import sys

    from hil_sim.calib.calib_data import load_pairs, parse_pair_ids
    from hil_sim.calib.calib_family import FAMILY, FLOOR, FamilySettings, choose_model, compare_family, driver_of

    from ..config import DriverModel

    if args.model == "all":
        models = FAMILY
    elif args.model in FAMILY[:-1]:
        models = (args.model, FLOOR)
    else:
        raise ConfigError("--model", f"must be one of {', '.join(FAMILY[:-1])} or all, got {args.model!r}")
    settings = FamilySettings(models=models, folds=args.folds or 5, seed=args.seed, horizon=args.horizon,
                              stride=args.stride, v_min=args.v_min, leader_accel=args.leader_accel,
                              spread=args.spread, progress=not args.no_progress)
    ids = parse_pair_ids(args.pairs) if args.pairs is not None else None
    pairs = load_pairs(args.data, ids)
    result = compare_family(pairs, settings)
    chosen, verdicts = choose_model(result.cv) if args.model == "all" else \
        (args.model, choose_model(result.cv)[1])
    # The shipped parameters branch on the predictive distribution itself (issue 11 item 3): at a calibrated
    # noise level the paper's fixed intervals would put almost all mass in one or two of them.
    driver = driver_of(chosen, result.fits[chosen]["params"], DriverModel(spread=settings.spread))
    driver_json = {f: getattr(driver, f) for f in ("model", "v0", "beta", "s_c", "alpha", "lam", "tau_r", "sigma0",
                                                   "sigma_hv", "tau_hv", "intervals")}
    if settings.spread != "sqrt_v":  # (the paper's spread stays implicit, as in the files made before)
        driver_json["spread"] = settings.spread
    driver_json.update(branching="gauss_hermite", branches=3)
    from hil_sim.calib.calib_family import summary_rows

    family = result.to_json()
    counts: dict[str, int] = {}
    for p in pairs:
        counts[Path(p.source).name] = counts.get(Path(p.source).name, 0) + 1
    summary = {
        "driver": driver_json,
        # ... and its Gauss-Hermite tree holds little mass at depth: every depth weighs as a whole in the cost, or
        # the second half of the horizon hardly counts and the plan brakes late; with every depth carrying the hinge
        # in full, its weight is 100, not 1000, or a shortfall no input clears within the horizon turns into full
        # braking followed by full acceleration (docs/safety.md, node weights and the hinge's weight)
        "weights": {"node_weight": "per_depth", "M": CALIBRATED_HINGE_WEIGHT},
        "provenance": {
            "command": "sdhl calibrate " + " ".join(sys.argv[2:] if sys.argv[1:2] == ["calibrate"] else
                                                    sys.argv[1:]),
            "data": [str(x) for x in args.data], "sources": counts, "pairs": [p.pair_id for p in pairs],
            "folds": settings.folds, "seed": settings.seed,
            "code_version": _git_version(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "objective": "mean over starts and k = 1..K of the bivariate Gaussian NLL of the recorded (v_k, s_k) "
                         "under the model's moment-propagated predictive distribution (the HV's speed a random "
                         "walk of intensity sigma_hv around its forecast: its measured acceleration decaying with "
                         "time constant tau_hv), "
                         f"measurement-noise floor {settings.obs_sd_v} m/s, {settings.obs_sd_s} m",
        },
        "scores": {"chosen": chosen, "criterion": "beats const_accel on more of cross-validated 1 s gap RMSE and "
                                                  "1 s joint NLL; then the lower 1 s joint NLL; then 90 % coverage "
                                                  "closest to 0.90",
                   "cross_validated": {m: summary_rows(c) for m, c in result.cv.items()},
                   "by_source": {m: {s: summary_rows(c2) for s, c2 in c["by_source"].items()}
                                 for m, c in result.cv.items()},
                   "verdicts": verdicts},
        "family": family,
    }
    if plot_dir is not None:
        from hil_sim.reports.calib_plots import write_family_plot

        summary["provenance"]["plots"] = [str(write_family_plot(result, plot_dir))]
    return _write_params(args, out_dir, summary, _family_lines)


def run(args: argparse.Namespace) -> int:
    # Imported here so that `sdhl solve` and friends never pay for scipy.optimize / matplotlib.
    from hil_sim.calib.calib_data import load_pairs, parse_pair_ids
    from hil_sim.calib.calibration import CalibrationSettings, calibrate

    if args.workers < 1:
        raise ConfigError("--workers", f"must be >= 1, got {args.workers}")
    if args.model is not None:
        out_dir = writable_dir(args.out.parent if str(args.out.parent) else Path("."), "--out")
        plot_dir = writable_dir(args.plot, "--plot") if args.plot is not None else None
        return _run_family(args, out_dir, plot_dir)
    ids = parse_pair_ids(args.pairs) if args.pairs is not None else None
    settings = CalibrationSettings(
        method=args.method, holdout=args.holdout, seed=args.seed, bootstrap=args.bootstrap,
        workers=args.workers, smooth_s=args.smooth, v_min=args.v_min, sigma0_estimator=args.sigma0_estimator,
        inner_folds=args.inner_folds, folds=args.folds, nll_weight=args.nll_weight, maxiter=args.maxiter,
        popsize=args.popsize, progress=not args.no_progress)
    out_dir = writable_dir(args.out.parent if str(args.out.parent) else Path("."), "--out")
    plot_dir = writable_dir(args.plot, "--plot") if args.plot is not None else None
    pairs = load_pairs(args.data, ids)
    result = calibrate(pairs, settings, data_paths=args.data)
    summary = result.to_json()
    if plot_dir is not None:
        from hil_sim.reports.calib_plots import write_plots

        summary["fit"]["plots"] = [str(p) for p in write_plots(result, plot_dir)]
    return _write_params(args, out_dir, summary, _summary_lines)


def _write_params(args: argparse.Namespace, out_dir: Path, summary: dict[str, Any],
                  lines: Callable[[dict[str, Any]], list[str]]) -> int:
    """Write the params file, check it is what --driver-params accepts (fail here, not downstream), report."""
    out_path = out_dir / args.out.name
    out_path.write_text(dumps(summary) + "\n")
    load_driver_params(out_path)
    if args.json:
        print_json(summary)
    else:
        print("\n".join(lines(summary)))
        print(f"wrote {out_path}")
    return 0
