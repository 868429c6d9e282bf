"""Shared pytest fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

VCAN_CHANNEL = "vcan0"


def _vcan_problem(channel: str) -> str | None:
    """Why a socketcan bus on `channel` cannot be used, or None if it can."""
    flags = Path(f"/sys/class/net/{channel}/flags")
    if not flags.exists():
        return f"no network interface {channel}"
    if not int(flags.read_text(), 16) & 0x1:  # IFF_UP
        return f"{channel} is down"
    try:
        import can

        bus = can.Bus(interface="socketcan", channel=channel)
    except Exception as exc:  # noqa: BLE001 - any failure means "no usable vcan"
        return f"cannot open a socketcan bus on {channel}: {exc!r}"
    bus.shutdown()
    return None


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """The vcan channel name if a socketcan bus opens on it; else skip (fail if SDHL_REQUIRE_VCAN=1)."""
    problem = _vcan_problem(VCAN_CHANNEL)
    if problem is None:
        return VCAN_CHANNEL
    if os.environ.get("SDHL_REQUIRE_VCAN") == "1":
        pytest.fail(f"SDHL_REQUIRE_VCAN=1 but {problem}", pytrace=False)
    pytest.skip(f"{problem} (run under tests/vcan/run_in_vm.sh)")
