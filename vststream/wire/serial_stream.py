"""Serial framing of VSTM messages (PROTOCOLS.md section 1): COBS + CRC-32, sans-I/O.

On the wire one message is ``COBS(message + crc32(message) as u32 LE) + b"\\x00"``; the CRC is
zlib's (IEEE 802.3 polynomial). ``SerialFrameDecoder.feed(bytes) -> list[bytes]`` returns the
messages whose CRC is good. A bad CRC or a broken COBS block drops the bytes up to the next 0x00
(the decoder resynchronises there) and is counted; so is an unterminated run longer than
``MAX_ENCODED_BYTES``: the decoder then skips to the next 0x00 and never holds more than that bound.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

from vststream.wire.vstm import MAX_MESSAGE_BYTES

CRC_SIZE = 4
#: Largest COBS-encoded frame (message + CRC, one overhead byte per 254, no terminator).
MAX_ENCODED_BYTES = MAX_MESSAGE_BYTES + CRC_SIZE + (MAX_MESSAGE_BYTES + CRC_SIZE) // 254 + 1
#: The decoder's buffer bound: it never holds more than this many bytes of an unterminated frame.
MAX_BUFFER_BYTES = MAX_ENCODED_BYTES


def cobs_encode(data: bytes | bytearray | memoryview) -> bytes:
    """COBS-encode ``data``: the result holds no 0x00 byte (the terminator is not added)."""
    out = bytearray()
    for part in bytes(data).split(b"\x00"):
        while len(part) >= 254:
            out.append(0xFF)
            out += part[:254]
            part = part[254:]
        out.append(len(part) + 1)
        out += part
    return bytes(out)


def cobs_decode(enc: bytes | bytearray | memoryview) -> bytes | None:
    """Decode one COBS block sequence (no terminator); ``None`` when it is broken."""
    buf = bytes(enc)
    n = len(buf)
    out = bytearray()
    i = 0
    while i < n:
        code = buf[i]
        if code == 0:
            return None
        end = i + code
        if end > n:
            return None
        out += buf[i + 1 : end]
        i = end
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode_serial(message: bytes) -> bytes:
    """Frame one VSTM message for a serial line: COBS(message + CRC-32 LE) + 0x00."""
    crc = zlib.crc32(message) & 0xFFFFFFFF
    return cobs_encode(message + crc.to_bytes(4, "little")) + b"\x00"


@dataclass(slots=True)
class SerialCounters:
    frames: int = 0
    crc_errors: int = 0
    cobs_errors: int = 0
    oversize: int = 0
    resyncs: int = 0
    corrupt_bytes: int = 0


class SerialFrameDecoder:
    """Stream decoder: ``feed(bytes) -> list[message bytes]``; never raises, bounded buffer."""

    def __init__(self, max_buffer: int = MAX_BUFFER_BYTES) -> None:
        self.max_buffer = max_buffer
        self.counters = SerialCounters()
        self._pending = bytearray()
        self._skipping = False

    @property
    def buffered(self) -> int:
        """Bytes held of an unterminated frame (always <= ``max_buffer``)."""
        return len(self._pending)

    def _bad(self, n_bytes: int) -> None:
        self.counters.resyncs += 1
        self.counters.corrupt_bytes += n_bytes

    def _frame(self, enc: bytes) -> bytes | None:
        c = self.counters
        raw = cobs_decode(enc)
        if raw is None or len(raw) < CRC_SIZE + 1:
            c.cobs_errors += 1
            self._bad(len(enc) + 1)
            return None
        body = raw[:-CRC_SIZE]
        if zlib.crc32(body) & 0xFFFFFFFF != int.from_bytes(raw[-CRC_SIZE:], "little"):
            c.crc_errors += 1
            self._bad(len(enc) + 1)
            return None
        c.frames += 1
        return body

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        out: list[bytes] = []
        buf = bytes(data)
        start = 0
        n = len(buf)
        while start < n:
            z = buf.find(b"\x00", start)
            if z < 0:
                if self._skipping:
                    self.counters.corrupt_bytes += n - start
                    return out
                self._pending += buf[start:]
                if len(self._pending) > self.max_buffer:
                    self.counters.oversize += 1
                    self._bad(len(self._pending))
                    self._pending.clear()
                    self._skipping = True
                return out
            if self._skipping:
                self.counters.corrupt_bytes += z - start + 1
                self._skipping = False
                start = z + 1
                continue
            if self._pending:
                self._pending += buf[start:z]
                enc = bytes(self._pending)
                self._pending.clear()
            else:
                enc = buf[start:z]
            start = z + 1
            if not enc:
                continue  # idle 0x00 between frames
            if len(enc) > self.max_buffer:
                self.counters.oversize += 1
                self._bad(len(enc) + 1)
                continue
            msg = self._frame(enc)
            if msg is not None:
                out.append(msg)
        return out
