"""The allowed direction of imports (pyproject.toml ``[tool.importlinter]``): checked statically by import-linter,
and at run time by importing a package alone and looking at what came with it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SIBLINGS = ("sdhl_runtime", "codegen", "hil_sim")


def test_import_linter_contracts_are_kept() -> None:
    # lint-imports reads the contracts from pyproject.toml in the working directory
    out = subprocess.run([sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
                          "sys.exit(lint_imports_command())"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "can_dbc is a leaf KEPT" in out.stdout


def test_can_dbc_alone_loads_no_sibling_package() -> None:
    """Every module of can_dbc, the codec and the DBC generator included, imported in a fresh interpreter."""
    code = ("import sys, json, pkgutil, importlib, can_dbc\n"
            "for m in pkgutil.iter_modules(can_dbc.__path__):\n"
            "    importlib.import_module('can_dbc.' + m.name)\n"
            "can_dbc.decode(can_dbc.encode(can_dbc.LeaderState(10.0, 0.0), 0))\n"
            f"print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {SIBLINGS!r})))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert json.loads(out.stdout) == []


def test_the_runtime_errors_need_only_the_standard_library() -> None:
    """sdhl_runtime.errors reuses can_dbc.errors; that must not load the codec (cantools, python-can)."""
    code = ("import sys, json, sdhl_runtime.errors\n"
            "print(json.dumps(sorted(m for m in ('can', 'cantools', 'can_dbc.codec') if m in sys.modules)))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert json.loads(out.stdout) == []
