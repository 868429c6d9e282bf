"""The ABI of the compiled solver as C: the index and status enums of ``sdhl_runtime.solver`` and
``sdhl_runtime.adapt`` (the one definition, which the Python loader reads directly) emitted into the generated
``<prefix>_abi.h`` that the step and the estimator include, and into the firmware header."""

from __future__ import annotations

import re

_PREFIXES = ("IN", "INFO", "DRV", "ADAPT_OPT", "ADAPT_STATE")


def layout() -> dict[str, list[tuple[str, int]]]:
    """``{group: [(name, value), ...]}`` for the groups IN, INFO, DRV, ADAPT_OPT, ADAPT_STATE, ST and TREE, each in
    value order; ``*_LEN`` entries give a group's length."""
    from sdhl_runtime import adapt, solver

    groups: dict[str, list[tuple[str, int]]] = {g: [] for g in (*_PREFIXES, "ST")}
    for module in (solver, adapt):
        for name in dir(module):
            value = getattr(module, name)
            if isinstance(value, bool) or not isinstance(value, int):
                continue
            for g in sorted(_PREFIXES, key=len, reverse=True):
                if re.fullmatch(rf"{g}_[A-Z0-9_]+", name):
                    if (name, value) not in groups[g]:
                        groups[g].append((name, value))
                    break
    groups["ST"] = [(f"ST_{n.upper()}", code) for code, n in sorted(solver.STATUS_NAMES.items())]
    # the tree's layout in <prefix>_tree's output: field k of node i at out[k * n_max + i]
    groups["TREE"] = [*((f"TREE_{n.upper()}", k) for k, n in enumerate(solver.TREE_FIELDS)),
                      ("TREE_LEN", len(solver.TREE_FIELDS))]
    for entries in groups.values():
        entries.sort(key=lambda kv: (kv[1], kv[0]))
    return groups


def abi_header(prefix: str) -> str:
    """``<prefix>_abi.h``: one enum per group."""
    guard = f"{prefix.upper()}_ABI_H"
    lines = [f"/* The call interface of solver {prefix}, generated from sdhl_runtime.solver and sdhl_runtime.adapt "
             "(codegen/abi.py) -- do not edit. */", f"#ifndef {guard}", f"#define {guard}"]
    for entries in layout().values():
        body = ", ".join(f"{n} = {v}" for n, v in entries)
        lines.append(f"enum {{ {body} }};")
    lines += ["#endif", ""]
    return "\n".join(lines)
