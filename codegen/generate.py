"""Generate the C of one solver (pure: returns ``{filename: text}``) and build it (writes, compiles, manifest).

A solver directory ``<out>/<controller>_n<nodes>/`` holds the generated sources, ``lib<name>.so`` and
``manifest.json``. ``build`` reuses an existing library when the manifest's spec hash equals the config's.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import subprocess
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from string import Template

import numpy as np

from sdhl_runtime import config as _config
from sdhl_runtime.config import BRANCHINGS, GENERATOR_VERSION, ISO15622_ENVELOPE, LIMITS, SdhlConfig, spec_hash
from sdhl_runtime.driver_model import SPREAD_RAMP_V, gauss_hermite, hv_decay, hv_gap_variance
from sdhl_runtime.errors import InternalError

from sdhl_runtime.solver import PRED_HORIZON_S

from .abi import abi_header
from .symbolic import STATE, generate_model_c, input_response

TEMPLATE = Path(__file__).with_name("step_template.c")
# The hand-written C of the step: the shared header and its units (generated file suffix -> template).
SOLVER_UNITS = {"solver.h": Path(__file__).with_name("solver_template.h"),
                "tree.c": Path(__file__).with_name("tree_template.c"),
                "qp.c": Path(__file__).with_name("qp_template.c"),
                "step.c": TEMPLATE}
BACKUP_TEMPLATE = Path(__file__).with_name("backup_daqp.c")
ADAPT_TEMPLATE = Path(__file__).with_name("adapt_template.c")
# -O3: 5-8 % faster than -O2 on the replayed stream (docs/performance.md). -ffp-contract=off: no FMA contraction, so the
# tree's probabilities are bit-identical to the numpy reference (ties in the best-first order stay ties).
# -fno-math-errno lets gcc inline sqrt. -flto: the tree calls the generated model (<prefix>_model.c) for every node;
# across units without it the calls cost 2.4 us of a 14 us tree phase at 50 nodes (docs/performance.md). No
# -march=native: the library must run on any x86-64 of the fleet.
CFLAGS = ("-O3", "-std=gnu99", "-fPIC", "-shared", "-Wall", "-Wextra", "-Wconversion", "-Wshadow", "-Werror",
          "-ffp-contract=off", "-fno-math-errno", "-flto")


def _c_list(values) -> str:
    return ", ".join(repr(float(v)) for v in values)


def hv_gap_var(config: SdhlConfig) -> float:
    """HV_GAP_VAR of the generated code: the background HV's share of the variance of the leader's radar gap
    PRED_HORIZON_S ahead (``driver.sigma_hv``; 0 for the paper's model)."""
    dt = config.vehicle.dt
    return config.driver.sigma_hv**2 * hv_gap_variance(round(PRED_HORIZON_S / dt), dt)


def generate_sources(config: SdhlConfig) -> dict[str, str]:
    """All C sources of the solver for ``config``."""
    from .casadi_qp import generate_condense_c

    prefix = config.solver_name
    N = config.tree.horizon
    gap_rows = input_response(config)[:, STATE.index("gap_err_pred"), :]
    cond_c, cond_h, sz_iw, sz_w = generate_condense_c(config, prefix)
    model_c, model_h, stages = generate_model_c(config, prefix)
    if sz_iw > 64:
        raise InternalError(f"condense needs {sz_iw} integer work entries, the template has 64")
    v, w, d = config.vehicle, config.weights, config.driver
    hv_var = repr(hv_gap_var(config))
    values = dict(
        generator_version=GENERATOR_VERSION,
        spec_hash=spec_hash(config),
        prefix=prefix,
        horizon=N,
        n_max=config.n_nodes,
        branches=d.n_branches,
        branching_id=BRANCHINGS.index(d.branching),
        gh_z=_c_list(gauss_hermite(d.n_branches)[0]),
        gh_w=_c_list(gauss_hermite(d.n_branches)[1]),
        baseline=1 if config.controller == "baseline" else 0,
        pred_steps=round(PRED_HORIZON_S / v.dt),
        dt=repr(v.dt),
        a_min=repr(v.a_min),
        a_max=repr(v.a_max),
        limits_id=LIMITS.index(v.limits),
        **{f"lim_{k}_{end}": repr(val) for end, row in zip(("slow", "fast"), ISO15622_ENVELOPE)
           for k, val in zip(("v", "lo", "hi"), row[:3])},
        v0=repr(d.v0),
        beta=repr(d.beta),
        s_c=repr(d.s_c),
        alpha=repr(d.alpha),
        sigma0=repr(d.sigma0),
        hv_gap_var=hv_var,
        hv_accel=1 if d.tau_hv > 0.0 else 0,
        rho_hv=repr(hv_decay(d.tau_hv, v.dt)),
        lam=repr(d.lam),
        tau_r=repr(d.tau_r),
        Q=_c_list(w.Q),
        e=repr(w.e),
        M=repr(config.hinge_weight),
        per_depth=1 if w.node_weight == "per_depth" else 0,
        depth_power=repr(float(w.depth_power)),
        risk_cvar=1 if (w.risk == "cvar" and config.hinge_weight > 0) else 0,
        cvar_scale=repr(1.0 / (1.0 - w.cvar_alpha)),
        sqrt2=repr(math.sqrt(2.0)),
        inv_sqrt_2pi=repr(1.0 / math.sqrt(2.0 * math.pi)),
        gap_rows=", ".join("{" + _c_list(row) + "}" for row in gap_rows),
        gap_row_nonzero=", ".join("1" if np.any(row != 0.0) else "0" for row in gap_rows),
        condense_sz_w=max(sz_w, 1),
        n_driver_q=stages.n_q,
        n_leader_g=stages.n_g,
    )
    units = {f"{prefix}_{unit}": Template(path.read_text()).substitute(values) for unit, path in SOLVER_UNITS.items()}
    banner = f"/* AUTOGENERATED by codegen {GENERATOR_VERSION} (CasADi) for spec {spec_hash(config)} */\n"
    backup = Template(BACKUP_TEMPLATE.read_text()).substitute(
        generator_version=GENERATOR_VERSION, spec_hash=spec_hash(config), prefix=prefix)
    adapt = Template(ADAPT_TEMPLATE.read_text()).substitute(
        generator_version=GENERATOR_VERSION, spec_hash=spec_hash(config), prefix=prefix,
        model_id=_config.MODELS.index(d.model), dt=repr(v.dt), pred_steps=round(PRED_HORIZON_S / v.dt),
        hv_gap_var=hv_var, spread_flat=1 if d.spread == "flat" else 0, spread_ramp_v=repr(SPREAD_RAMP_V))
    return {
        # CasADi's fixed calling convention passes work arrays this function does not need
        f"{prefix}_condense.c": banner + '#pragma GCC diagnostic ignored "-Wunused-parameter"\n' + cond_c,
        f"{prefix}_condense.h": cond_h,
        # the same convention: no work arrays, an unused memory index
        f"{prefix}_model.c": banner + '#pragma GCC diagnostic ignored "-Wunused-parameter"\n' + model_c,
        f"{prefix}_model.h": model_h,
        f"{prefix}_abi.h": abi_header(prefix),
        **units,
        f"{prefix}_adapt.c": adapt,
        f"{prefix}_backup.c": backup,
        f"{prefix}_backup.h": banner + _backup_header(prefix),
    }


DRIVER_TEMPLATE = Path(__file__).with_name("driver_template.c")


def driver_source(config: SdhlConfig) -> dict[str, str]:
    """The batch driver program of ``config``'s solver (see driver_template.c): for the sanitizer build and for
    cross builds run under an emulator, where the library cannot be loaded into Python."""
    from sdhl_runtime.solver import IN_PLAN, INFO_LEN

    text = Template(DRIVER_TEMPLATE.read_text()).substitute(
        generator_version=GENERATOR_VERSION, spec_hash=spec_hash(config), prefix=config.solver_name,
        n_in=IN_PLAN + config.tree.horizon, info_len=INFO_LEN)
    return {f"{config.solver_name}_driver.c": text}


def build_driver(config: SdhlConfig, directory: Path, flags: tuple[str, ...] = ("-O2",), cc: str = "gcc",
                 backup: bool = True) -> Path:
    """Write the solver's sources and its driver to ``directory`` and compile them into one executable with
    ``cc`` and ``flags`` (e.g. the sanitizers); the backup needs the host's DAQP, so a cross build leaves it out."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    sources = {**generate_sources(config), **driver_source(config)}
    for name, text in sources.items():
        (directory / name).write_text(text)
    units = [directory / n for n in sources if n.endswith(".c") and (backup or not n.endswith("_backup.c"))]
    exe = directory / f"{config.solver_name}_driver"
    link = backup_link_flags() if backup else ("-DSDHL_NO_BACKUP",)
    cmd = [cc, "-std=gnu99", "-ffp-contract=off", "-fno-math-errno", *flags, "-o", str(exe), *map(str, units),
           *link, "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise InternalError(f"{cc} failed building {exe.name}: {proc.stderr.strip()[:2000]}")
    return exe


def _backup_header(prefix: str) -> str:
    guard = f"{prefix.upper()}_BACKUP_H"
    return (f"#ifndef {guard}\n#define {guard}\n"
            f"/* DAQP on the condensed QP (see {prefix}_backup.c); returns DAQP's exit flag (> 0: solved) */\n"
            f"int {prefix}_backup_qp(int n, int n_eta, double g_eta, int nh, int ld, const double *H,\n"
            f"                       const double *g, const double *gap_rows, const int *h_start,\n"
            f"                       const double *h_off, const double *h_cost, double amin, double amax,\n"
            f"                       double *U, double *t, int *iters);\n#endif\n")


def backup_link_flags() -> tuple[str, ...]:
    """Compiler and linker flags for the DAQP backup: its headers and static library from the casadi wheel, its
    symbols kept local to the solver library (two solvers in one process each keep their own copy)."""
    import casadi

    root = Path(casadi.__file__).parent
    lib, include = root / "libdaqpstat.a", root / "include" / "daqp"
    if not lib.exists() or not (include / "api.h").exists():
        raise InternalError(f"the DAQP backup needs {lib} and {include}/api.h from the casadi wheel; "
                            "reinstall casadi>=3.7 (pip install --force-reinstall casadi)")
    return (f"-I{include}", str(lib), "-Wl,--exclude-libs,ALL")



@dataclass(frozen=True)
class BuiltSolver:
    directory: Path
    library: Path
    manifest: Path
    reused: bool


def solver_dir(config: SdhlConfig, out: Path) -> Path:
    return Path(out) / config.solver_name


def compile_sources(sources: list[Path], library: Path, extra_flags: tuple[str, ...] = ()) -> None:
    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        raise InternalError("no C compiler (gcc) on PATH: install gcc to build the solver")
    cmd = [gcc, *CFLAGS, "-o", str(library), *map(str, sources), *extra_flags, "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise InternalError(f"gcc failed building {library.name}: {proc.stderr.strip()[:2000]}")


def _gcc_version() -> str:
    gcc = shutil.which("gcc") or shutil.which("cc") or "gcc"
    try:
        return subprocess.run([gcc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    except (OSError, IndexError):
        return "unknown"


# The generator's own sources: a change to any of them can change the emitted C.
_GENERATOR_SOURCES = tuple(Path(__file__).with_name(n)
                           for n in ("generate.py", "casadi_qp.py", "symbolic.py", "model.py", "abi.py"))


@lru_cache(maxsize=1)
def build_digest() -> str:
    """sha256 of every build input that the spec hash (the configuration) does not cover: the C template, the
    generator's sources, the compiler flags, the CasADi, gcc and generator versions. A library is reused only
    when both this and the spec hash match, so an edited template or a new compiler is never silently skipped."""
    from .casadi_qp import casadi_version

    h = hashlib.sha256()
    for path in (*SOLVER_UNITS.values(), BACKUP_TEMPLATE, ADAPT_TEMPLATE, DRIVER_TEMPLATE, *_GENERATOR_SOURCES):
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(abi_header("sdhl").encode() + b"\0")  # the layouts the runtime defines
    for item in (" ".join(CFLAGS), casadi_version(), _gcc_version(), GENERATOR_VERSION):
        h.update(item.encode() + b"\0")
    return h.hexdigest()[:16]


def _current(manifest_path: Path, config: SdhlConfig) -> bool:
    """Whether the manifest at ``manifest_path`` is of a build of ``config`` from today's build inputs."""
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, ValueError):
        return False  # missing or corrupt: rebuilt
    return manifest.get("spec_hash") == spec_hash(config) and manifest.get("build_digest") == build_digest()


def build(config: SdhlConfig, out: Path, force: bool = False) -> BuiltSolver:
    """Generate and compile the solver for ``config`` under ``out``; reuse it when the spec hash and the build
    digest (every other build input) match."""
    from .casadi_qp import casadi_version

    directory = solver_dir(config, out)
    library = directory / f"lib{config.solver_name}.so"
    manifest_path = directory / "manifest.json"
    wanted = spec_hash(config)
    if not force and library.exists() and _current(manifest_path, config):
        return BuiltSolver(directory, library, manifest_path, reused=True)
    directory.mkdir(parents=True, exist_ok=True)
    sources = generate_sources(config)
    for name, text in sources.items():
        (directory / name).write_text(text)
    tmp_lib = library.with_suffix(".so.tmp")
    compile_sources([directory / n for n in sources if n.endswith(".c")], tmp_lib, backup_link_flags())
    tmp_lib.replace(library)  # atomic: a running process never sees a half-written library
    manifest = {
        "solver_name": config.solver_name,
        "spec_hash": wanted,
        "build_digest": build_digest(),
        "generator_version": GENERATOR_VERSION,
        "casadi_version": casadi_version(),
        "compiler": _gcc_version(),
        "cflags": list(CFLAGS),
        "library": library.name,
        "sources": sorted(sources),
        "params": config.params_json(),
        "config": config.to_dict(),
        "created_unix": time.time(),
    }
    tmp_manifest = manifest_path.with_suffix(".json.tmp")
    tmp_manifest.write_text(json.dumps(manifest, indent=2) + "\n")
    tmp_manifest.replace(manifest_path)  # atomic, after the library: a reader never sees a half-written manifest
    return BuiltSolver(directory, library, manifest_path, reused=False)


def ensure_built(config: SdhlConfig, out: Path, allow_generate: bool = True, who: str = "sdhl") -> Path:
    """The library of ``config`` under ``out``, (re)built when missing or when its manifest's spec hash is not
    the configuration's; ``SolverError`` when that is needed but ``allow_generate`` is false. casadi is imported
    only when something is built."""
    from sdhl_runtime.errors import SolverError
    from sdhl_runtime.solver import library_path

    lib = library_path(config, out)
    if lib.exists() and _current(lib.with_name("manifest.json"), config):
        return lib
    if not allow_generate:
        try:
            current = json.loads(lib.with_name("manifest.json").read_text()) if lib.exists() else None
        except (OSError, ValueError):
            current = None
        if current is None:
            state = "missing"
        elif current.get("spec_hash") != spec_hash(config):
            state = f"built for spec {current.get('spec_hash')}, not {spec_hash(config)}"
        else:
            state = "built from other sources, flags or tool versions (build digest differs)"
        raise SolverError(f"solver {lib.parent} is {state}; run `sdhl generate --controller {config.controller} "
                          f"--nodes {config.tree.n_max} --out {out}` or drop --no-generate")
    import sys

    print(f"{who}: building solver {config.solver_name} in {out}", file=sys.stderr)
    build(config, out)
    return lib
