"""``sdhl calibrate``: fit the stochastic driver model to real leader-follower pairs (docs/calibration.md).

Writes ``params.json`` (``{"driver", "ci95", "fit", "validation"}``; its ``driver`` object is what
``--driver-params`` of the other commands reads), prints the same summary with ``--json``, and draws
validation figures with ``--plot DIR``. Progress bars go to stderr.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from ..config import load_driver_params
from ..errors import ConfigError
from .common import add_json, dumps, print_json, writable_dir

DEFAULT_OUT = Path("build") / "calibration" / "params.json"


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


def run(args: argparse.Namespace) -> int:
    # Imported here so that `sdhl solve` and friends never pay for scipy.optimize / matplotlib.
    from hil_sim.calib_data import load_pairs, parse_pair_ids
    from hil_sim.calibration import CalibrationSettings, calibrate

    if args.workers < 1:
        raise ConfigError("--workers", f"must be >= 1, got {args.workers}")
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
        from hil_sim.calib_plots import write_plots

        summary["fit"]["plots"] = [str(p) for p in write_plots(result, plot_dir)]
    out_path = out_dir / args.out.name
    out_path.write_text(dumps(summary) + "\n")
    load_driver_params(out_path)  # the file must be what --driver-params accepts; fail here, not downstream
    if args.json:
        print_json(summary)
    else:
        print("\n".join(_summary_lines(summary)))
        print(f"wrote {out_path}")
    return 0
