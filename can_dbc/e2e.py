"""End-to-end protection of the SDHL frames: CRC and rolling counter (AUTOSAR E2E profile 5 style).

Frame layout shared by every message (see also the global comment in ``sdhl.dbc``)::

    byte 0..1   CRC, little-endian (low byte in byte 0)
    bits 16..19 rolling counter, 0..15 (low nibble of byte 2)
    bits 20..63 data (44 bits)

CRC: CRC-16/CCITT-FALSE -- polynomial 0x1021, initial value 0xFFFF, no input or output reflection,
final XOR 0 (check value: ``crc16_ccitt_false(b"123456789") == 0x29B1``). It is computed over bytes 2..7 of
the frame (every payload byte except the two CRC bytes, in order), followed by the message's 16-bit data
ID, low byte first, then high byte. This is the profile 5 order (data after the CRC, then the data ID), with a
4-bit counter instead of profile 5's 8-bit one because classic CAN leaves only 64 bits. The data ID is not
sent; it is the ``E2EDataID`` message attribute of the DBC (``0x4000 + frame ID``), so a frame that reaches a
receiver under the wrong ID fails the CRC.

Counter: the sender adds 1 modulo 16 per frame on one ID (``can_dbc.Encoder`` does this). The receiver's
``CounterMonitor`` classifies each frame that passed the CRC.
"""

from __future__ import annotations

from binascii import crc_hqx

from .errors import ConfigError

CRC_POLY = 0x1021
CRC_INIT = 0xFFFF
CRC_BYTES = 2
"""The CRC occupies bytes ``0 .. CRC_BYTES - 1``; the CRC covers the bytes after it."""
COUNTER_START_BIT = 16
COUNTER_BITS = 4
COUNTER_MODULO = 1 << COUNTER_BITS

REPEATED_COUNTER = "repeated_counter"
COUNTER_JUMP = "counter_jump"
COUNTER_REJECT_REASONS: tuple[str, ...] = (REPEATED_COUNTER, COUNTER_JUMP)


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
    crc = crc_hqx(memoryview(frame_data)[CRC_BYTES:], CRC_INIT)
    return crc_hqx(bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)), crc)


class CounterMonitor:
    """Receiver-side rolling-counter check, one state per frame ID (AUTOSAR E2E style).

    For each ID, with ``delta = (counter - last) mod 16``:

    * the first frame of an ID (or the first after ``reset``) is accepted and sets ``last``;
    * ``delta == 0`` -> ``"repeated_counter"`` (the same frame again, or a frozen sender); ``last`` is kept;
    * ``1 <= delta <= max_delta`` -> accepted (``None``); ``delta > 1`` means frames were lost in between,
      which ``max_delta`` tolerates;
    * ``delta > max_delta`` -> ``"counter_jump"``; the monitor re-syncs to this counter (``last = counter``),
      so the frame after it, at ``+1``, is accepted again and one burst of lost frames costs one rejected frame,
      not the rest of the stream.

    Only feed frames that passed the CRC check. A 4-bit counter cannot tell "one frame later" from
    "17 frames later": after a long silence (a message declared lost by its age), call ``reset(msg_id)`` so the
    first frame after the outage is accepted as a fresh start instead of being judged against a stale value.
    """

    def __init__(self, max_delta: int = 1) -> None:
        # delta = 15 is indistinguishable from "one frame older than the last", so it can never be accepted.
        if not 1 <= max_delta <= COUNTER_MODULO - 2:
            raise ConfigError("max_delta", f"must be in 1..{COUNTER_MODULO - 2}, got {max_delta}")
        self.max_delta = max_delta
        self._last: dict[int, int] = {}

    def check(self, msg_id: int, counter: int) -> str | None:
        """Classify one frame's counter: ``None`` if accepted, else ``"repeated_counter"`` or ``"counter_jump"``."""
        last = self._last.get(msg_id)
        if last is None:
            self._last[msg_id] = counter
            return None
        delta = (counter - last) % COUNTER_MODULO
        if delta == 0:
            return REPEATED_COUNTER
        self._last[msg_id] = counter
        if delta > self.max_delta:
            return COUNTER_JUMP
        return None

    def reset(self, msg_id: int | None = None) -> None:
        """Forget the state of ``msg_id`` (or of every ID): its next frame is accepted as a first frame."""
        if msg_id is None:
            self._last.clear()
        else:
            self._last.pop(msg_id, None)
