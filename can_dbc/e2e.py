"""End-to-end protection of the SDHL frames: CRC and rolling counter (AUTOSAR E2E profile 5 style).

Frame layout shared by every message (see also the global comment in ``sdhl.dbc``)::

    byte 0..1   CRC, little-endian (low byte in byte 0)
    byte 2      rolling counter, 0..255 (bits 16..23)
    bits 24..63 data (40 bits)

This is profile 5's header: a 16-bit CRC at offset 0 and an 8-bit counter in the byte after it. The 40 data
bits are enough for every message: the largest payload, ``EgoSensors`` (speed 13, acceleration 12, radar gap 15
bits), fills them exactly; ``NodeHeartbeat`` fits by a 2-bit mode and 11-bit counts (``HEARTBEAT_COUNT_MAX``).

CRC: CRC-16/CCITT-FALSE -- polynomial 0x1021, initial value 0xFFFF, no input or output reflection,
final XOR 0 (check value: ``crc16_ccitt_false(b"123456789") == 0x29B1``). It is computed over bytes 2..7 of
the frame (every payload byte except the two CRC bytes, in order, the counter included), followed by the
message's 16-bit data ID, low byte first, then high byte: the profile 5 order (data after the CRC, then the data
ID). The data ID is not sent; it is the ``E2EDataID`` message attribute of the DBC (``0x4000 + frame ID``), so a
frame that reaches a receiver under the wrong ID fails the CRC.

Counter: the sender adds 1 modulo 256 per frame on one ID (``can_dbc.Encoder`` does this). The receiver's
``CounterMonitor`` classifies each frame that passed the CRC. At the platoon's 10 Hz the counter wraps every
25.6 s, so a frame replayed up to 25.2 s after it was sent is rejected (with the earlier 4-bit counter, a frame
1.3 to 1.5 s old looked 1 to 3 frames ahead and was accepted).
"""

from __future__ import annotations

from binascii import crc_hqx

from .errors import ConfigError

CRC_INIT = 0xFFFF
CRC_BYTES = 2
"""The CRC occupies bytes ``0 .. CRC_BYTES - 1``; the CRC covers the bytes after it."""
COUNTER_START_BIT = 16
COUNTER_BITS = 8
COUNTER_MODULO = 1 << COUNTER_BITS
AHEAD_WINDOW = COUNTER_MODULO // 2
"""A counter 1..``AHEAD_WINDOW - 1`` steps past the last accepted one is ahead of it (frames were lost); one
``AHEAD_WINDOW`` or more steps past it, i.e. up to half the circle behind, is an older frame."""

REPEATED_COUNTER = "repeated_counter"
COUNTER_JUMP = "counter_jump"
OLD_COUNTER = "old_counter"
COUNTER_REJECT_REASONS: tuple[str, ...] = (REPEATED_COUNTER, COUNTER_JUMP, OLD_COUNTER)


def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = CRC_INIT) -> int:
    """CRC-16/CCITT-FALSE of ``data``, continuing from ``crc``.

    ``binascii.crc_hqx`` is this CRC (poly 0x1021, MSB first, no reflection, no final XOR) from a given start
    value, in C: the profile's init 0xFFFF makes it CCITT-FALSE.
    """
    return crc_hqx(data, crc)


def e2e_crc(frame_data: bytes | bytearray, data_id: int) -> int:
    """The E2E CRC of a frame: over ``frame_data[CRC_BYTES:]``, then ``data_id`` low byte, high byte.

    ``frame_data`` is the whole frame payload; the CRC bytes themselves are skipped, whatever they hold.
    """
    return crc_hqx(data_id.to_bytes(2, "little"), crc_hqx(frame_data[CRC_BYTES:], CRC_INIT))


class CounterMonitor:
    """Receiver-side rolling-counter check, one state per frame ID (AUTOSAR E2E profile 5 style).

    For each ID, with ``delta = (counter - last) mod 256``, ``last`` being the last accepted counter:

    * the first frame of an ID (or the first after ``reset``) is accepted and sets ``last``;
    * ``delta == 0`` -> ``"repeated_counter"`` (the same frame again, or a frozen sender);
    * ``1 <= delta <= max_delta`` -> accepted (``None``), ``last = counter``; ``delta > 1`` means frames were lost
      in between, which ``max_delta`` tolerates (profile 5's "OK, some lost");
    * ``max_delta < delta < 128`` -> ``"counter_jump"``: more frames lost than tolerated, or an old frame from
      more than 12.8 s ago (at 10 Hz);
    * ``delta >= 128`` (the counter is 1..128 steps *behind* ``last``) -> ``"old_counter"``: an older frame,
      replayed or overtaken (reordered).

    A rejected frame does not move ``last``: it becomes a candidate, and the next frame that follows the
    candidate by ``1..max_delta`` is accepted and re-syncs the monitor to the sender. So a burst of lost frames
    costs one rejected frame (the first after it), a restarted sender two, and a replayed frame only itself:
    the genuine frame after it is judged against the genuine stream, never against the replay.

    What a counter cannot catch: a frame ``a`` periods old, sent again right after the genuine one, whose
    ``a mod 256`` is ``256 - max_delta .. 255`` looks like the next frames (25.3 s to 25.5 s old at 10 Hz with
    ``max_delta = 3``), as does one from an earlier wrap; the plausibility checks compare its values with the
    stream. The 4-bit counter before this one accepted frames 1.3 to 1.5 s old, and re-synced to any other old
    frame, so that the genuine frame after it was rejected.

    Only feed frames that passed the CRC check. After a long silence (a message declared lost by its age), call
    ``reset(msg_id)``, so that the first frame after the outage is accepted as a fresh start.
    """

    def __init__(self, max_delta: int = 1) -> None:
        # a delta of AHEAD_WINDOW or more is an older frame, so it can never be accepted as frames lost
        if not 1 <= max_delta <= AHEAD_WINDOW - 1:
            raise ConfigError("max_delta", f"must be in 1..{AHEAD_WINDOW - 1}, got {max_delta}")
        self.max_delta = max_delta
        self._last: dict[int, int] = {}
        self._candidate: dict[int, int] = {}

    def check(self, msg_id: int, counter: int) -> str | None:
        """Classify one frame's counter: ``None`` if accepted, else one of ``COUNTER_REJECT_REASONS``."""
        last = self._last.get(msg_id)
        delta = None if last is None else (counter - last) % COUNTER_MODULO
        if delta == 0:
            return REPEATED_COUNTER
        if delta is None or delta <= self.max_delta or self._follows_candidate(msg_id, counter):
            self._last[msg_id] = counter
            self._candidate.pop(msg_id, None)
            return None
        self._candidate[msg_id] = counter
        return OLD_COUNTER if delta >= AHEAD_WINDOW else COUNTER_JUMP

    def _follows_candidate(self, msg_id: int, counter: int) -> bool:
        candidate = self._candidate.get(msg_id)
        return candidate is not None and 1 <= (counter - candidate) % COUNTER_MODULO <= self.max_delta

    def reset(self, msg_id: int | None = None) -> None:
        """Forget the state of ``msg_id`` (or of every ID): its next frame is accepted as a first frame."""
        if msg_id is None:
            self._last.clear()
            self._candidate.clear()
        else:
            self._last.pop(msg_id, None)
            self._candidate.pop(msg_id, None)
