"""Smoke test of a real SocketCAN vcan0 (run it with tests/vcan/run_in_vm.sh where the kernel has no CAN)."""

from __future__ import annotations

import statistics
import time

import pytest

can = pytest.importorskip("can")

N_FRAMES = 100


def _payload(i: int) -> bytes:
    return bytes((i * 7 + k) & 0xFF for k in range(8))


@pytest.mark.vcan
def test_vcan_two_sockets_roundtrip(vcan_channel: str, capsys: pytest.CaptureFixture[str]) -> None:
    with (
        can.Bus(interface="socketcan", channel=vcan_channel) as tx,
        can.Bus(interface="socketcan", channel=vcan_channel) as rx,
    ):
        # 1. A burst of frames from one socket, all received in order by the other.
        for i in range(N_FRAMES):
            tx.send(can.Message(arbitration_id=0x100 + i, data=_payload(i), is_extended_id=False))
        for i in range(N_FRAMES):
            msg = rx.recv(timeout=5.0)
            assert msg is not None, f"frame {i} of {N_FRAMES} not received"
            assert (msg.arbitration_id, msg.dlc, bytes(msg.data)) == (0x100 + i, 8, _payload(i))
            assert not msg.is_extended_id and not msg.is_error_frame and not msg.is_remote_frame
        # socketcan does not loop a socket's own frames back to it (receive_own_messages=False).
        assert tx.recv(timeout=0.05) is None
        assert rx.recv(timeout=0.0) is None

        # 2. Ping-pong: tx -> rx, rx echoes on another id -> tx; time each round trip.
        rtts_ns = []
        for i in range(N_FRAMES):
            t0 = time.perf_counter_ns()
            tx.send(can.Message(arbitration_id=0x200, data=_payload(i), is_extended_id=False))
            ping = rx.recv(timeout=5.0)
            assert ping is not None and bytes(ping.data) == _payload(i), f"ping {i} lost or corrupted"
            rx.send(can.Message(arbitration_id=0x201, data=bytes(ping.data)[::-1], is_extended_id=False))
            pong = tx.recv(timeout=5.0)
            rtts_ns.append(time.perf_counter_ns() - t0)
            assert pong is not None and pong.arbitration_id == 0x201, f"pong {i} lost"
            assert bytes(pong.data) == _payload(i)[::-1]

    median_us = statistics.median(rtts_ns) / 1e3
    with capsys.disabled():
        print(
            f"\n{vcan_channel}: {N_FRAMES} frames ok; round trip median {median_us:.1f} us, "
            f"max {max(rtts_ns) / 1e3:.1f} us"
        )
