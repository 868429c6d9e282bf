"""``sdhl compare DIR [DIR ...]``: the paired results of several ``sdhl evaluate`` campaigns side by side.

Reads each folder's ``metrics.json`` (nothing is re-run), prints one column per campaign (every headline metric's
paired change of SDHL against the baseline with its 95 % CI, and the checks: collisions, solver failures, O_t < 1,
the lowest minimum gap, min TTC < 4 s), and with ``--plot FILE`` draws the trade-off between two metrics (``--x``,
``--y``; default follower 1's RMS jerk against its minimum gap), one point per campaign with its CIs. The campaigns
must be of the same grid; different cell sets are allowed and said. Logic: :mod:`hil_sim.reports.compare`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import ConfigError
from .common import add_json, print_json


def add_parser(sub: argparse._SubParsersAction) -> None:
    from hil_sim.reports.compare import DEFAULT_X, DEFAULT_Y

    p = sub.add_parser("compare", help="several `sdhl evaluate` campaigns side by side, and their trade-off plot")
    p.add_argument("dirs", nargs="+", type=Path, metavar="DIR", help="`sdhl evaluate` output folders")
    p.add_argument("--labels", default=None, metavar="A,B,...",
                   help="one label per folder, comma-separated (default: the folder names)")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png", help="draw the trade-off of --x against --y")
    p.add_argument("--x", default=DEFAULT_X, help=f"headline metric on the x axis (default {DEFAULT_X})")
    p.add_argument("--y", default=DEFAULT_Y, help=f"headline metric on the y axis (default {DEFAULT_Y})")
    p.add_argument("--line", action="store_true", help="join the plot's points in the order given (a sweep)")
    p.add_argument("--out", type=Path, default=None, metavar="FILE.md", help="also write the table to this file")
    add_json(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil_sim.reports import compare as cmp

    labels = None
    if args.labels is not None:
        labels = [s.strip() for s in args.labels.split(",")]
        if any(not s for s in labels):
            raise ConfigError("--labels", f"empty label in {args.labels!r}")
    result = cmp.compare(args.dirs, labels)
    if args.plot is not None:
        if args.plot.suffix.lower() not in (".png", ".pdf", ".svg"):
            raise ConfigError("--plot", f"must end in .png, .pdf or .svg, got {args.plot.name!r}")
        result["plot"] = str(cmp.plot_tradeoff(result, args.x, args.y, args.plot, line=args.line))
    text = cmp.markdown(result)
    if args.out is not None:
        try:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(text)
        except OSError as exc:
            raise ConfigError("--out", f"cannot write {args.out}: {exc.strerror or exc}") from None
    if args.json:
        print_json(result)
    else:
        print(text, end="")
        if "plot" in result:
            print(f"plot: {result['plot']}")
    return 0
