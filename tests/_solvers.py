"""Build (or reuse, by spec hash) the solvers the tests need, under build/test-solvers of the checkout."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from sdhl_runtime.config import SdhlConfig, spec_hash
from sdhl_runtime.solver import Controller

ROOT = Path(__file__).resolve().parents[1]
TEST_BUILD = ROOT / "build" / "test-solvers"


@lru_cache(maxsize=None)
def ensure(config: SdhlConfig) -> Path:
    """The build dir holding ``config``'s solver. Variants of a default (same name, other parameters) get a
    folder of their own: a process cannot load two libraries from one path (dlopen returns the first)."""
    from codegen.generate import build

    defaults = (SdhlConfig(controller=config.controller).with_nodes(config.tree.n_max),)
    where = TEST_BUILD if config in defaults else TEST_BUILD / "variants" / spec_hash(config)
    build(config, where)
    return where


def controller(config: SdhlConfig) -> Controller:
    return Controller(config, build_dir=ensure(config))
