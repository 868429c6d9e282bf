"""The ``sdhl`` command: one module per subcommand, shared argument helpers, errors become one line.

Each subcommand module listed in ``SUBCOMMANDS`` defines ``add_parser(subparsers)`` (which registers its
parser and sets ``func``) and is imported lazily, so ``sdhl solve`` never imports casadi or matplotlib.
Exit status: 0 success, 2 bad input (one line naming the bad field), 1 internal failure.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

from ..errors import PROJECT_ERRORS, exit_status

# name -> module (relative to this package) that implements it
SUBCOMMANDS: dict[str, str] = {
    "generate": "generate",
    "solve": "solve",
    "profile": "profile",
    "sil": "sil",
    "evaluate": "evaluate",
    "calibrate": "calibrate",
    "campaign": "campaign",
    "compare": "compare",
    "node": "node",
    "plant": "plant",
}


class _Parser(argparse.ArgumentParser):
    """argparse exits with status 2 on bad arguments already; keep its message to one line."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"sdhl: error: {message}\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = _Parser(prog="sdhl", description="SDHL-CACC: scenario-tree stochastic MPC for human-led platoons")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, module in SUBCOMMANDS.items():
        if only is not None and name != only:
            # Register a placeholder so `sdhl --help` lists every command without importing it.
            sub.add_parser(name, help=f"(see `sdhl {name} --help`)")
            continue
        try:
            mod = importlib.import_module(f"{__name__}.{module}")
        except ModuleNotFoundError as exc:
            if exc.name == f"{__name__}.{module}":
                continue  # not built yet
            raise
        mod.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(only=command if command in SUBCOMMANDS else None)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except PROJECT_ERRORS as exc:
        if args.debug:
            raise
        print(f"sdhl {args.command}: error: {exc}", file=sys.stderr)
        return exit_status(exc)
    except KeyboardInterrupt:
        print(f"sdhl {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the CLI boundary: one line, exit 1, --debug for the traceback
        if args.debug:
            raise
        print(f"sdhl {args.command}: internal error: {type(exc).__name__}: {exc} (rerun with --debug)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
