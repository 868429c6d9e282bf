"""The generated step built for other targets than the x86-64 host library: aarch64 Linux and bare-metal Cortex-M7.

``build_target(config, target)`` writes two folders:

- the firmware folder ``build/firmware/<prefix>_<target>/`` (what a firmware engineer takes away, no Python needed):
  ``<prefix>.h`` (the API, the input/info layouts and the workspace size on that target), the step's and CasADi's
  sources, a Makefile, an example ``main.c`` that allocates the workspace statically and calls the step once, and
  ``README.txt``;
- the target build ``build/targets/<target>/<prefix>/``: the static library compiled by the target's cross
  compiler from exactly those sources, the ``-fstack-usage``/``-fcallgraph-info`` outputs, for aarch64 the static
  batch driver (run under ``qemu-aarch64`` to compare with the host build), and ``manifest.json`` with the size
  report (``.text``/``.rodata``/``.data``/``.bss``, the worst stack path from the step, the workspace bytes at
  10/50/100 nodes, the undefined symbols).

Neither target has the DAQP backup (the casadi wheel's ``libdaqpstat.a`` is x86-64 and allocates), so the step is
compiled with ``-DSDHL_NO_BACKUP``; Cortex-M7 has no POSIX clock, so ``-DSDHL_NO_CLOCK`` unless the firmware gives
its own (``-DSDHL_CLOCK_US=fn``). The only libc symbols the step uses besides ``<math.h>`` are ``memcpy``,
``memmove`` and ``memset``, which GCC requires of every freestanding environment anyway (it emits calls to them
for struct and array copies whatever the source says); there is no heap.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from sdhl_runtime.config import GENERATOR_VERSION, SdhlConfig, spec_hash
from sdhl_runtime.errors import ConfigError, InternalError

DEFAULT_TARGET_DIR = Path("build") / "targets"
DEFAULT_FIRMWARE_DIR = Path("build") / "firmware"
WORKSPACE_NODES = (10, 50, 100)
# What the compiled step may import: <math.h>, and the three memory functions GCC needs of any freestanding
# environment (it emits them for struct/array copies and zeroing loops, whatever the source says).
ALLOWED_UNDEFINED = frozenset({"exp", "erfc", "tanh", "sqrt", "memcpy", "memmove", "memset"})
# and on Linux targets the step's phase clock (bare metal: compiled out or the firmware's own, SDHL_CLOCK_US)
POSIX_CLOCK = frozenset({"clock_gettime"})
HEAP_SYMBOLS = frozenset({"malloc", "calloc", "realloc", "free", "_malloc_r", "_calloc_r", "_realloc_r", "_free_r",
                          "aligned_alloc", "posix_memalign", "memalign", "sbrk", "_sbrk"})
WARNINGS = ("-Wall", "-Wextra", "-Wconversion", "-Wshadow", "-Werror")


@dataclass(frozen=True)
class Target:
    """One build target: its tools (and the Debian packages that provide them) and flags. ``-ffp-contract=off``
    everywhere: an FMA contraction (aarch64 and the M7's FPU both have fused multiply-add) would round
    differently from the host, and the tree's tie-breaking and the 1e-9 equality depend on identical rounding."""

    name: str
    triplet: str  # tool prefix, e.g. "arm-none-eabi-"
    cflags: tuple[str, ...]
    packages: tuple[str, ...]  # Debian packages with the compiler, binutils and the C library it links
    defines: tuple[str, ...]  # put in front of the firmware's step source, so its build needs no -D
    example_ldflags: tuple[str, ...]
    # a C library file the compiler must find (with cflags), else the package that provides it is missing
    libc_probe: str
    libc_package: str
    driver: bool  # a static batch driver for running under user-mode emulation (Linux targets)

    @property
    def cc(self) -> str:
        return self.triplet + "gcc"

    def tool(self, name: str) -> str:
        return self.triplet + name


TARGETS: dict[str, Target] = {
    "aarch64": Target(
        name="aarch64", triplet="aarch64-linux-gnu-",
        cflags=("-O3", "-std=gnu99", "-ffp-contract=off", "-fno-math-errno"),
        packages=("gcc-aarch64-linux-gnu", "binutils-aarch64-linux-gnu", "libc6-dev-arm64-cross"),
        defines=("SDHL_NO_BACKUP",), example_ldflags=("-static",),
        libc_probe="libc.a", libc_package="libc6-dev-arm64-cross", driver=True),
    "cortex-m7": Target(
        name="cortex-m7", triplet="arm-none-eabi-",
        cflags=("-mcpu=cortex-m7", "-mthumb", "-mfpu=fpv5-d16", "-mfloat-abi=hard", "-O2", "-std=gnu99",
                "-ffunction-sections", "-fdata-sections", "-ffp-contract=off", "-fno-math-errno"),
        packages=("gcc-arm-none-eabi", "binutils-arm-none-eabi", "libnewlib-arm-none-eabi"),
        defines=("SDHL_NO_BACKUP", "SDHL_NO_CLOCK"), example_ldflags=("--specs=nosys.specs", "-Wl,--gc-sections"),
        libc_probe="libm.a", libc_package="libnewlib-arm-none-eabi", driver=False),
}
TARGET_NAMES = ("x86_64", *TARGETS)
# analysis flags of the library build only (not in the firmware Makefile): per-function frames and the call graph
ANALYSIS_FLAGS = ("-fstack-usage", "-fcallgraph-info=su")


def get_target(name: str) -> Target:
    try:
        return TARGETS[name]
    except KeyError:
        raise ConfigError("--target", f"unknown target {name!r}; choose one of {', '.join(TARGET_NAMES)}") from None


def _install_hint(target: Target) -> str:
    return f"apt-get install {' '.join(target.packages)}"


def check_tools(target: Target) -> None:
    """A one-line ConfigError naming the Debian package when a tool or the target's C library is missing."""
    for tool, package in ((target.cc, target.packages[0]), (target.tool("ar"), target.packages[1]),
                          (target.tool("size"), target.packages[1]), (target.tool("nm"), target.packages[1])):
        if shutil.which(tool) is None:
            raise ConfigError("--target", f"{target.name} needs {tool}, which is not on PATH: install the Debian "
                                          f"package {package} ({_install_hint(target)})")
    found = subprocess.run([target.cc, *target.cflags, f"-print-file-name={target.libc_probe}"],
                           capture_output=True, text=True).stdout.strip()
    if not Path(found).is_absolute():
        raise ConfigError("--target", f"{target.cc} finds no {target.libc_probe}: install the Debian package "
                                      f"{target.libc_package} ({_install_hint(target)})")


def _run(cmd: list[str], cwd: Path | None = None) -> str:
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    if proc.returncode != 0:
        raise InternalError(f"{Path(cmd[0]).name} failed: {' '.join(cmd)[:300]}: {proc.stderr.strip()[:2000]}")
    return proc.stdout


def _compiler_version(cc: str) -> str:
    try:
        return subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    except (OSError, IndexError):
        return "unknown"


# -- the firmware folder (pure: text) ---------------------------------------------------------------------------


def _layout() -> tuple[list[tuple[str, int]], list[tuple[str, int]], list[tuple[str, int]]]:
    """The step's input, info and status indices as the runtime defines them (codegen/abi.py); the build's check
    unit static-asserts each against the generated ABI header the step includes, so a drift fails the build."""
    from .abi import layout

    groups = layout()
    return groups["IN"], groups["INFO"], groups["ST"]


def _estimator_and_tree_layout() -> list[tuple[str, int]]:
    from .abi import layout

    groups = layout()
    return [*groups["ADAPT_OPT"], *groups["ADAPT_STATE"], *groups["TREE"]]


def header_source(config: SdhlConfig, target: Target, workspace_bytes: int) -> str:
    p, P = config.solver_name, config.solver_name.upper()
    ins, info, status = _layout()
    n = config.tree.horizon
    lines = [
        f"/* AUTOGENERATED by codegen {GENERATOR_VERSION} for spec {spec_hash(config)} and target {target.name} -- "
        "do not edit; regenerate with `sdhl generate --target`. */",
        f"#ifndef {P}_H", f"#define {P}_H", "",
        f"#define {P}_HORIZON {n}            /* N: inputs U[0..N-1], U[0] is applied */",
        f"#define {P}_N_MAX {config.n_nodes}              /* scenario-tree nodes, root included */",
        f"#define {P}_N_IN ({P}_IN_PLAN + {P}_HORIZON)  /* doubles of the input vector */",
        f"#define {P}_WORKSPACE_BYTES {workspace_bytes}  /* sizeof the workspace on {target.name}, 8-byte aligned */",
        f"#define {P}_U_MIN {config.vehicle.a_min!r}  /* input bounds, m/s^2 */",
        f"#define {P}_U_MAX {config.vehicle.a_max!r}",
        "", "/* input vector in[] (SI units; plan: the predecessor's planned accelerations, n_plan of them) */",
        *(f"#define {P}_{name} {value}" for name, value in ins),
        "", "/* info[] written by the step (times are 0 unless built with -DSDHL_CLOCK_US=fn) */",
        *(f"#define {P}_{name} {value}" for name, value in info),
        "", "/* return codes of the step (also info[INFO_STATUS]) */",
        *(f"#define {P}_{name} {value}" for name, value in status),
        "",
        "/* One control step: in[N_IN] -> U_out[HORIZON], info[INFO_LEN]; returns ST_OK or why not. workspace:",
        f" * {P}_WORKSPACE_BYTES bytes, 8-byte aligned, owned by one caller at a time; nothing is allocated. */",
        f"int {p}_step(const double *in, double *U_out, double *info, void *workspace);",
        f"int {p}_workspace_size(void);    /* == {P}_WORKSPACE_BYTES */",
        f"const char *{p}_spec_hash(void); /* \"{spec_hash(config)}\" */",
        f"int {p}_horizon(void);",
        f"int {p}_n_max(void);",
        f"int {p}_info_len(void);",
        f"/* the leader model the solver was generated for into in[{P}_IN_V0 .. {P}_IN_TAU_R] (an estimator may",
        " * write others there: the step validates them, ST_BAD_INPUT otherwise) */",
        f"void {p}_default_driver(double *in);",
        "/* the online estimator of the leader model (docs/adaptation.md): a workspace of adapt_size() bytes set",
        f" * up by adapt_init(ws, in, opt[{P}_ADAPT_OPT_LEN]) with the prior in in[]; adapt_update(ws, in) before",
        " * each step reads the leader's sample from in[] and writes the parameters to use into it */",
        f"int {p}_adapt_size(void);",
        f"int {p}_adapt_init(void *adapt_ws, const double *in, const double *opt);",
        f"int {p}_adapt_update(void *adapt_ws, double *in);",
        f"void {p}_adapt_interrupt(void *adapt_ws);",
        f"void {p}_adapt_reset(void *adapt_ws);",
        f"void {p}_adapt_state(const void *adapt_ws, double *out);",
        *(f"#define {P}_{name} {value}" for name, value in _estimator_and_tree_layout()),
        f"/* the last step's tree into out[{P}_TREE_LEN * {P}_N_MAX], field {P}_TREE_<F> of node i at",
        f" * out[{P}_TREE_<F> * {P}_N_MAX + i] (the TREE_ macros above); returns the number of nodes */",
        f"int {p}_tree(const void *workspace, double *out);",
        "", "#endif", "",
    ]
    return "\n".join(lines)


def example_main(config: SdhlConfig) -> str:
    p, P = config.solver_name, config.solver_name.upper()
    return f"""\
/* Example: one control step of solver {p}; the workspace is static (no heap), the state is steady following. */
#include "{p}.h"

static double workspace[({P}_WORKSPACE_BYTES + 7) / 8]; /* doubles: 8-byte aligned */
volatile double command;                                 /* U[0], the acceleration to apply now (m/s^2) */

int main(void) {{
    double in[{P}_N_IN] = {{0}}, U[{P}_HORIZON], info[{P}_INFO_LEN];
    if ({p}_workspace_size() > (int)sizeof workspace) return 3;
    /* follower 1 at 20 m/s, 15 m behind the leader, which is 25 m behind the car in front of it */
    in[{P}_IN_FOLLOWER] = 1; in[{P}_IN_V] = 20.0; in[{P}_IN_A] = 0.0;
    in[{P}_IN_VL] = 20.0; in[{P}_IN_AL] = 0.0; in[{P}_IN_GAP_L] = 15.0;
    in[{P}_IN_RADAR_GAP] = 25.0; in[{P}_IN_RANGE_RATE] = 0.0;
    in[{P}_IN_VP] = 20.0; in[{P}_IN_AP] = 0.0; in[{P}_IN_GAP_P] = 15.0; in[{P}_IN_NPLAN] = 0;
    {p}_default_driver(in); /* the generated leader model */
    if ({p}_step(in, U, info, workspace) != {P}_ST_OK) return 1;
    command = U[0]; /* U[1..] is the plan to broadcast to the follower behind */
    return (U[0] >= {P}_U_MIN && U[0] <= {P}_U_MAX) ? 0 : 2;
}}
"""


# The units of the firmware library (<prefix>_<unit>.c): the hand-written step (its interface, the tree, the QP),
# the generated model and condensing, the estimator. The DAQP backup stays out (x86-64, allocates).
FIRMWARE_UNITS = ("step", "tree", "qp", "model", "condense", "adapt")
FIRMWARE_HEADERS = ("solver", "model", "condense", "abi")


def _makefile(config: SdhlConfig, target: Target) -> str:
    p = config.solver_name
    objects = " ".join(f"{p}_{u}.o" for u in FIRMWARE_UNITS)
    headers = " ".join(f"{p}_{h}.h" for h in FIRMWARE_HEADERS)
    return (f"# Builds lib{p}.a and the example with the {target.name} toolchain alone: `make`.\n"
            f"CC = {target.cc}\nAR = {target.tool('ar')}\n"
            f"CFLAGS = {' '.join(target.cflags)} {' '.join(WARNINGS)}\n"
            f"LDFLAGS = {' '.join(target.example_ldflags)}\n\n"
            f"all: lib{p}.a example.elf\n\n"
            f"lib{p}.a: {objects}\n\t$(AR) rcs $@ $^\n\n"
            f"%.o: %.c {headers}\n\t$(CC) $(CFLAGS) -c $< -o $@\n\n"
            f"example.elf: main.c {p}.h lib{p}.a\n\t$(CC) $(CFLAGS) main.c -L. -l{p} -lm $(LDFLAGS) -o $@\n\n"
            f"clean:\n\trm -f *.o lib{p}.a example.elf\n\n.PHONY: all clean\n")


def _readme(config: SdhlConfig, target: Target, report: dict | None) -> str:
    p = config.solver_name
    flags = " ".join(target.cflags)
    if "SDHL_NO_CLOCK" in target.defines:
        libc = "  - libc: <math.h> (exp, erfc, tanh, sqrt) and memcpy/memmove/memset only; no heap, no stdio, no clock."
        clock = ("  - Timing: info[INFO_T_*] are 0 unless you build with -DSDHL_CLOCK_US=my_clock_us and provide\n"
                 "    `double my_clock_us(void)` (a cycle counter, say).")
    else:
        libc = ("  - libc: <math.h> (exp, erfc, tanh, sqrt), memcpy/memmove/memset and clock_gettime(CLOCK_MONOTONIC)\n"
                "    for the phase times; no heap, no stdio.")
        clock = ("  - Timing: CLOCK_MONOTONIC; -DSDHL_CLOCK_US=my_clock_us uses `double my_clock_us(void)` instead,\n"
                 "    -DSDHL_NO_CLOCK reports 0.")
    text = f"""\
{p} for {target.name} -- the SDHL control step as plain C (AUTOGENERATED by codegen {GENERATOR_VERSION}, spec \
{spec_hash(config)})

Files
  {p}.h            the API: {p}_step(), the input/info layouts, {p.upper()}_WORKSPACE_BYTES on {target.name}
  {p}_step.c       the step call; {p}_tree.c the scenario tree; {p}_qp.c the aggregation and the
                   interior-point QP; {p}_solver.h what they share (constants, workspace, the target's defines)
  {p}_model.c/.h   the leader model and Definition 1, generated by CasADi from codegen/symbolic.py
  {p}_condense.c/.h  the condensing, generated by CasADi
  {p}_adapt.c      the online estimator of the leader model
  main.c           an example: static workspace, one step
  Makefile         `make` builds lib{p}.a and example.elf

Build without make:
  {target.cc} {flags} -c {' '.join(f"{p}_{u}.c" for u in FIRMWARE_UNITS)}
  {target.tool('ar')} rcs lib{p}.a {' '.join(f"{p}_{u}.o" for u in FIRMWARE_UNITS)}
  {target.cc} {flags} main.c -L. -l{p} -lm {' '.join(target.example_ldflags)} -o example.elf

Keep -ffp-contract=off: fused multiply-add changes the rounding and the answers would no longer equal the host's.

Integration
  - Nothing is allocated: give the step a workspace of {p}_workspace_size() bytes, 8-byte aligned, once (static
    is fine); one workspace per caller that may run concurrently. The step is reentrant otherwise.
{libc}
  - Defines ({', '.join(target.defines)}) are set at the top of {p}_solver.h. No DAQP backup solver here: when
    the interior-point method fails, the step returns its status (not ST_OK) and the caller falls back (ACC, stop).
{clock}
  - Call once per control period (0.1 s) with the measured state; apply U[0].
"""
    if report:
        ws = ", ".join(f"{n} nodes {b} B" for n, b in report["workspace_bytes"].items())
        lib, stack = report["library"], report["stack"]
        text += (f"\nSizes on {target.name} (library, all functions): .text {lib['text']} B, .rodata {lib['rodata']} B,"
                 f" .data {lib['data']} B, .bss {lib['bss']} B; worst stack from {p}_step {stack['worst_path_bytes']} B"
                 f" (without libm); workspace {ws}.\n")
    return text


def firmware_sources(config: SdhlConfig, target: Target, workspace_bytes: int,
                     report: dict | None = None) -> dict[str, str]:
    """The firmware folder's files: ``{name: text}``."""
    from .generate import generate_sources

    p = config.solver_name
    sources = generate_sources(config)
    prelude = "".join(f"#ifndef {d}\n#define {d}\n#endif\n" for d in target.defines)
    if "SDHL_NO_CLOCK" in target.defines:  # a clock given by the firmware wins
        prelude = prelude.replace("#ifndef SDHL_NO_CLOCK", "#if !defined(SDHL_NO_CLOCK) && !defined(SDHL_CLOCK_US)")
    prelude = (f"/* AUTOGENERATED by codegen {GENERATOR_VERSION} for spec {spec_hash(config)}: the {target.name} "
               "firmware prelude (no DAQP backup: it is x86-64 and allocates; see README.txt) */\n" + prelude)
    return {
        f"{p}.h": header_source(config, target, workspace_bytes),
        **{f"{p}_{u}.c": sources[f"{p}_{u}.c"] for u in FIRMWARE_UNITS},
        **{f"{p}_{h}.h": sources[f"{p}_{h}.h"] for h in FIRMWARE_HEADERS},
        f"{p}_solver.h": prelude + sources[f"{p}_solver.h"],  # every unit includes it first
        "main.c": example_main(config),
        "Makefile": _makefile(config, target),
        "README.txt": _readme(config, target, report),
    }


# -- measurements ----------------------------------------------------------------------------------------------


def workspace_bytes(config: SdhlConfig, target: Target, directory: Path) -> int:
    """sizeof(ws_t) of ``config``'s step as ``target``'s compiler lays it out, read from an object without running
    it: a probe unit includes the step and defines ``char probe[sizeof(ws_t)]``, whose size ``nm -S`` prints."""
    from .generate import generate_sources

    directory.mkdir(parents=True, exist_ok=True)
    p = config.solver_name
    for name, text in generate_sources(config).items():
        if not name.endswith("_backup.c"):
            (directory / name).write_text(text)
    probe = directory / "ws_probe.c"
    probe.write_text(f'#include "{p}_step.c"\nchar sdhl_ws_probe[sizeof(ws_t)];\n')
    obj = directory / "ws_probe.o"
    _run([target.cc, *target.cflags, *(f"-D{d}" for d in target.defines), "-c", str(probe), "-o", str(obj)])
    for line in _run([target.tool("nm"), "-S", "--defined-only", str(obj)]).splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[3] == "sdhl_ws_probe":
            return int(parts[1], 16)
    raise InternalError(f"{target.tool('nm')} shows no sdhl_ws_probe in {obj}")


def section_sizes(size_tool: str, path: Path) -> dict[str, int]:
    """.text / .rodata / .data / .bss bytes summed over the sections of every object in ``path`` (SysV format,
    so that -ffunction-sections' .text.<fn> sections are counted under .text)."""
    sums = {"text": 0, "rodata": 0, "data": 0, "bss": 0}
    for line in _run([size_tool, "-A", str(path)]).splitlines():
        parts = line.split()
        if len(parts) < 2 or not parts[1].isdigit() or not parts[0].startswith("."):
            continue
        for kind in sums:
            if parts[0] == f".{kind}" or parts[0].startswith(f".{kind}."):
                sums[kind] += int(parts[1])
    return sums


_CI_NODE = re.compile(r'node: \{ title: "([^"]+)" label: "([^"]*)"')
_CI_EDGE = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"')
_CI_FRAME = re.compile(r"\\n(\d+) bytes \(([a-z,]+)\)")


def worst_stack(ci_files: list[Path], entry: str) -> dict:
    """The deepest call path from ``entry`` by the call graph and frame sizes of gcc's ``-fcallgraph-info=su``:
    the sum of the frames along it. Functions defined elsewhere (libm, memcpy) have no frame in the graph and are
    listed; a cycle (recursion) or a dynamic frame makes the bound unknown, which is reported, not hidden."""
    frames: dict[str, int] = {}
    qualifiers: dict[str, str] = {}
    edges: dict[str, set[str]] = {}
    for path in ci_files:
        text = path.read_text()
        for title, label in _CI_NODE.findall(text):
            m = _CI_FRAME.search(label)
            if m:
                name = title.rsplit(":", 1)[-1]
                frames[name] = int(m.group(1))
                qualifiers[name] = m.group(2)
        for src, dst in _CI_EDGE.findall(text):
            edges.setdefault(src.rsplit(":", 1)[-1], set()).add(dst.rsplit(":", 1)[-1])
    if entry not in frames:
        raise InternalError(f"the call graph has no {entry}")
    external: set[str] = set()
    cyclic = False
    memo: dict[str, tuple[int, list[str]]] = {}

    def deepest(fn: str, on_path: frozenset[str]) -> tuple[int, list[str]]:
        nonlocal cyclic
        if fn in memo:
            return memo[fn]
        best: tuple[int, list[str]] = (0, [])
        for callee in sorted(edges.get(fn, ())):
            if callee not in frames:
                external.add(callee)
            elif callee in on_path:
                cyclic = True
            else:
                best = max(best, deepest(callee, on_path | {callee}), key=lambda b: b[0])
        memo[fn] = (frames[fn] + best[0], [fn, *best[1]])
        return memo[fn]

    total, path = deepest(entry, frozenset({entry}))
    largest = max(frames, key=lambda f: frames[f])
    return {
        "worst_path_bytes": total, "worst_path": path,
        "largest_frame": {"function": largest, "bytes": frames[largest]},
        "all_frames_static": all(q == "static" for q in qualifiers.values()),
        "recursion": cyclic,
        "not_counted": sorted(external),  # libm and the memory functions: their frames come on top
    }


def undefined_symbols(nm_tool: str, library: Path) -> list[str]:
    """Symbols the library needs from elsewhere (its own objects resolved among themselves)."""
    out = _run([nm_tool, "-A", str(library)])
    defined, undefined = set(), set()
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[-2] == "U":
            undefined.add(parts[-1])
        elif len(parts) >= 3:
            defined.add(parts[-1])
    return sorted(undefined - defined)


# -- the build ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BuiltTarget:
    target: str
    directory: Path
    library: Path
    firmware: Path
    manifest: Path
    driver: Path | None
    reused: bool


def target_digest(target: Target) -> str:
    """Every input of a target build the spec hash does not cover: the host build digest (templates, generator,
    CasADi), this module, the target's compiler version and flags."""
    from .generate import build_digest

    h = hashlib.sha256()
    for item in (build_digest(), Path(__file__).read_text(), _compiler_version(target.cc), " ".join(target.cflags),
                 " ".join(target.defines)):
        h.update(item.encode() + b"\0")
    return h.hexdigest()[:16]


def build_target(config: SdhlConfig, target_name: str, out: Path | None = None, firmware_root: Path | None = None,
                 force: bool = False) -> BuiltTarget:
    """Build ``config``'s step for ``target_name`` ("aarch64", "cortex-m7"): the firmware folder under
    ``firmware_root`` and the library, size report and manifest under ``out`` (defaults: build/firmware,
    build/targets/<target>). Reused when the manifest's spec hash and target digest match."""
    from .generate import build_driver

    target = get_target(target_name)
    check_tools(target)
    p = config.solver_name
    out = Path(out) if out is not None else DEFAULT_TARGET_DIR / target.name
    directory = out / p
    firmware = Path(firmware_root if firmware_root is not None else DEFAULT_FIRMWARE_DIR) / f"{p}_{target.name}"
    library = directory / f"lib{p}.a"
    manifest_path = directory / "manifest.json"
    driver = directory / f"{p}_driver" if target.driver else None
    digest = target_digest(target)
    try:
        old = json.loads(manifest_path.read_text())
    except (OSError, ValueError):
        old = None
    if (not force and old is not None and old.get("spec_hash") == spec_hash(config)
            and old.get("target_digest") == digest and library.exists() and (firmware / "main.c").exists()
            and (driver is None or driver.exists())):
        return BuiltTarget(target.name, directory, library, firmware, manifest_path, driver, reused=True)

    directory.mkdir(parents=True, exist_ok=True)
    work = directory / "work"
    ws = {n: workspace_bytes(config.with_nodes(n), target, work / f"n{n}") for n in WORKSPACE_NODES}
    own = ws.get(config.n_nodes) if config.n_nodes in WORKSPACE_NODES else None
    if own is None:
        own = workspace_bytes(config, target, work / "own")
    files = firmware_sources(config, target, own)
    firmware.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        (firmware / name).write_text(text)

    # the layout check: the header's indices, status codes, declarations and workspace size against the step's own
    ins, info, status = _layout()
    checks = "".join(f"_Static_assert({p.upper()}_{n} == {n}, \"{p}.h: {n} differs from the step\");\n"
                     for n, _ in (*ins, *info, *status, *_estimator_and_tree_layout()))
    check = work / "layout_check.c"
    check.write_text(f'#include "{p}_step.c"\n#include "{p}.h"\n{checks}'
                     f'_Static_assert(sizeof(ws_t) == {p.upper()}_WORKSPACE_BYTES, "{p}.h: workspace size");\n')
    _run([target.cc, *target.cflags, f"-I{firmware.resolve()}", "-fsyntax-only", str(check.resolve())])

    objects = []
    for unit in (f"{p}_{u}.c" for u in FIRMWARE_UNITS):
        obj = directory / unit.replace(".c", ".o")
        _run([target.cc, *target.cflags, *WARNINGS, *ANALYSIS_FLAGS, "-c", str((firmware / unit).resolve()),
              "-o", str(obj.resolve())], cwd=directory)
        objects.append(obj)
    tmp = library.with_suffix(".a.tmp")
    tmp.unlink(missing_ok=True)
    _run([target.tool("ar"), "rcs", str(tmp), *map(str, objects)])
    tmp.replace(library)

    undefined = undefined_symbols(target.tool("nm"), library)
    report = {
        "library": section_sizes(target.tool("size"), library),
        "stack": worst_stack(sorted(directory.glob("*.ci")), f"{p}_step"),
        "workspace_bytes": {str(n): b for n, b in ws.items()},
        "workspace_bytes_this_build": own,
        "undefined_symbols": undefined,
        "heap_symbols": sorted(set(undefined) & HEAP_SYMBOLS),
    }
    # the example linked against the target's C library, unused sections dropped: the flash/RAM of a firmware
    # that does nothing else (libm and the C runtime start-up included)
    example = directory / "example.elf"
    _run([target.cc, *target.cflags, *WARNINGS, str((firmware / "main.c").resolve()), f"-L{directory.resolve()}",
          f"-l{p}", "-lm", *target.example_ldflags, "-o", str(example.resolve())])
    report["linked_example"] = section_sizes(target.tool("size"), example)
    (firmware / "README.txt").write_text(_readme(config, target, report))

    if driver is not None:
        build_driver(config, work / "driver", flags=(*target.cflags[:1], "-static"), cc=target.cc, backup=False)
        shutil.copy2(work / "driver" / f"{p}_driver", driver)

    manifest = {
        "solver_name": p, "target": target.name, "spec_hash": spec_hash(config), "target_digest": digest,
        "generator_version": GENERATOR_VERSION, "compiler": _compiler_version(target.cc),
        "cflags": list(target.cflags), "defines": list(target.defines), "library": str(library),
        "firmware": str(firmware), "driver": str(driver) if driver else None, "size": report,
        "params": config.params_json(), "created_unix": time.time(),
    }
    tmp_manifest = manifest_path.with_suffix(".json.tmp")
    tmp_manifest.write_text(json.dumps(manifest, indent=2) + "\n")
    tmp_manifest.replace(manifest_path)
    return BuiltTarget(target.name, directory, library, firmware, manifest_path, driver, reused=False)
