"""A small PNG reader for the browser tests' screenshots (8-bit RGB/RGBA, non-interlaced): no PIL here."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import numpy.typing as npt

_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def read_png(data: bytes) -> npt.NDArray[np.uint8]:
    """Pixels of a PNG as an (height, width, 3) uint8 RGB array."""
    if not data.startswith(_SIGNATURE):
        raise ValueError("not a PNG")
    pos = len(_SIGNATURE)
    idat = bytearray()
    width = height = channels = 0
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            width, height, depth, color, _, _, interlace = struct.unpack(">IIBBBBB", body)
            if depth != 8 or color not in (2, 6) or interlace:
                raise ValueError(f"unsupported PNG: depth {depth}, colour type {color}, interlace {interlace}")
            channels = 3 if color == 2 else 4
        elif kind == b"IDAT":
            idat += body
        elif kind == b"IEND":
            break
    raw = np.frombuffer(zlib.decompress(bytes(idat)), dtype=np.uint8)
    stride = width * channels
    rows = raw.reshape(height, stride + 1)
    out = np.zeros((height, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.int32)
    for y in range(height):
        kind = int(rows[y, 0])
        line = rows[y, 1:].astype(np.int32)
        if kind == 0:
            cur = line
        elif kind == 1:   # Sub: running sum per channel
            cur = np.cumsum(line.reshape(width, channels), axis=0).reshape(stride) & 0xFF
        elif kind == 2:   # Up
            cur = (line + prev) & 0xFF
        elif kind in (3, 4):
            cur = np.zeros(stride, dtype=np.int32)
            lv = line.tolist()
            pv = prev.tolist()
            cv = [0] * stride
            for x in range(stride):
                a = cv[x - channels] if x >= channels else 0
                b = pv[x]
                if kind == 3:
                    cv[x] = (lv[x] + ((a + b) >> 1)) & 0xFF
                else:
                    c = pv[x - channels] if x >= channels else 0
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                    cv[x] = (lv[x] + pred) & 0xFF
            cur = np.array(cv, dtype=np.int32)
        else:
            raise ValueError(f"bad PNG filter {kind} on row {y}")
        out[y] = cur.astype(np.uint8)
        prev = cur
    return out.reshape(height, width, channels)[:, :, :3].copy()
