"""Recording files ``.vstm`` v1 (PROTOCOLS.md section 1b): sans-I/O reader plus small file helpers.

::

    offset 0   8 bytes  magic b"VSTMREC1"
           8   u64      recording start, µs since the Unix epoch
          16   ...      records to the end of the file: u32 length, then length bytes of one VSTM v1 message

A truncated last record (a crash mid-write) is ignored: ``RecordingReader.truncated_bytes`` says how
many bytes were left over. A record longer than ``MAX_RECORD_BYTES`` cannot be a VSTM v1 message:
the reader stops there (``corrupt``) because a length field cannot be resynchronised.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, Self

from vststream.wire.vstm import MAX_MESSAGE_BYTES

MAGIC = b"VSTMREC1"
FILE_HEADER = struct.Struct("<8sQ")
FILE_HEADER_SIZE = FILE_HEADER.size  # 16
RECORD_LENGTH = struct.Struct("<I")
#: Longest record the reader accepts (the largest VSTM v1 message).
MAX_RECORD_BYTES = MAX_MESSAGE_BYTES


class RecordingFormatError(ValueError):
    """The bytes do not start with a ``.vstm`` v1 header."""


def encode_header(start_us: int) -> bytes:
    return FILE_HEADER.pack(MAGIC, int(start_us) & (2**64 - 1))


def encode_record(message: bytes) -> bytes:
    if len(message) > MAX_RECORD_BYTES:
        raise ValueError(f"record of {len(message)} bytes is over the limit of {MAX_RECORD_BYTES}")
    return RECORD_LENGTH.pack(len(message)) + message


class RecordingReader:
    """``feed(bytes) -> list[message]``; the first 16 bytes must be the file header.

    Holds at most ``MAX_RECORD_BYTES + 4`` bytes between calls. ``start_us`` is set once the header
    has been read; a bad header raises ``RecordingFormatError`` (a local file, not remote garbage).
    """

    def __init__(self) -> None:
        self.start_us: int | None = None
        self.corrupt = False
        self.records = 0
        self._buf = bytearray()

    @property
    def truncated_bytes(self) -> int:
        """Bytes of an incomplete record (or header) held: what a truncated file leaves over."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        if self.corrupt:
            return []
        self._buf += data
        out: list[bytes] = []
        pos = 0
        buf = self._buf
        if self.start_us is None:
            if len(buf) < FILE_HEADER_SIZE:
                if not MAGIC.startswith(bytes(buf[:8])):
                    raise RecordingFormatError("not a .vstm recording (magic is not VSTMREC1)")
                return out
            magic, start = FILE_HEADER.unpack_from(buf, 0)
            if magic != MAGIC:
                raise RecordingFormatError("not a .vstm recording (magic is not VSTMREC1)")
            self.start_us = int(start)
            pos = FILE_HEADER_SIZE
        n = len(buf)
        while n - pos >= 4:
            (length,) = RECORD_LENGTH.unpack_from(buf, pos)
            if length > MAX_RECORD_BYTES:
                self.corrupt = True
                self._buf.clear()
                return out
            if n - pos - 4 < length:
                break
            out.append(bytes(buf[pos + 4 : pos + 4 + length]))
            pos += 4 + length
        del self._buf[:pos]
        self.records += len(out)
        return out


def iter_recording(path: str | Path, chunk_size: int = 1 << 16) -> Iterator[bytes]:
    """The messages of a recording file, in order (a truncated last record is left out)."""
    reader = RecordingReader()
    with open(path, "rb") as fh:
        while chunk := fh.read(chunk_size):
            yield from reader.feed(chunk)
    if reader.start_us is None:
        raise RecordingFormatError("not a .vstm recording (shorter than its 16-byte header)")


def read_header(path: str | Path) -> int:
    """The recording start time (µs) of a ``.vstm`` file."""
    with open(path, "rb") as fh:
        head = fh.read(FILE_HEADER_SIZE)
    if len(head) < FILE_HEADER_SIZE or head[:8] != MAGIC:
        raise RecordingFormatError("not a .vstm recording (magic is not VSTMREC1)")
    return int(FILE_HEADER.unpack(head)[1])


class RecordingWriter:
    """Append VSTM messages to a new ``.vstm`` file: ``with RecordingWriter(path, start_us) as w: w.write(msg)``."""

    def __init__(self, path: str | Path, start_us: int) -> None:
        self.path = Path(path)
        self._fh: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._fh.write(encode_header(start_us))
        self.records = 0

    def write(self, message: bytes) -> None:
        self._fh.write(encode_record(message))
        self.records += 1

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
