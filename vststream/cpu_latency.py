"""A Linux PM QoS CPU latency request: the CPUs may take at most N µs to wake from idle.

A daemon that sleeps between frames runs each frame on a CPU that idled: on the 2-core VMs these
figures come from, label + solve of a 240 Hz stream took 1.6-1.8x (an Intel VM, 2026-12-23) and
2.4x (an AMD VM, 2026-12-24) the CPU time of frames run back to back (docs/latency.md, "An idle
CPU is a slow CPU"). ``pipeline.busy_poll`` keeps the
daemon's own thread spinning, which costs a core and competes with every other process. A CPU
latency request of 0 µs makes the kernel's idle loop poll instead of halting: the daemon still
sleeps, any runnable process gets the CPU at once, and the frames run almost as fast as with a
spinning daemon. It holds for the whole machine while the request is open (every idle CPU stays
awake: more power, more heat), and it needs write access to ``/dev/cpu_dma_latency``: root, or
a udev rule granting the daemon's user the device. The request is dropped when the file is
closed, so a daemon that dies leaves nothing behind.

Interface (Documentation/power/pm_qos_interface.rst in the Linux sources): write the value as a
native 32-bit integer and keep the file open; reading the file gives the value in force, the
smallest of all open requests (2 000 000 000 µs with none).
"""

from __future__ import annotations

import os
import struct

DEVICE = "/dev/cpu_dma_latency"
#: The largest request the kernel accepts (µs); also the value in force with no request.
MAX_US = 2_000_000_000


class CpuLatencyRequest:
    """Holds one request from ``open()`` until ``close()`` (or the process's end)."""

    def __init__(self, us: int, *, device: str | None = None) -> None:
        if not 0 <= us <= MAX_US:
            raise ValueError(f"CPU latency request must be from 0 to {MAX_US} µs, got {us}")
        self.us = int(us)
        self.device = DEVICE if device is None else device
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def open(self) -> None:
        """Place the request. Raises OSError naming the device when it cannot be written (absent, no
        permission, not a PM QoS device); nothing is held then."""
        if self._fd is not None:
            return
        try:
            fd = os.open(self.device, os.O_WRONLY)
        except OSError as e:
            raise OSError(e.errno, f"cannot open {self.device} for a CPU latency request: {e.strerror}") from None
        try:
            os.write(fd, struct.pack("=i", self.us))
        except OSError as e:
            os.close(fd)
            raise OSError(e.errno, f"cannot write a CPU latency request to {self.device}: {e.strerror}") from None
        self._fd = fd

    def close(self) -> None:
        """Drop the request (closing the file is what drops it)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def __enter__(self) -> CpuLatencyRequest:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def latency_in_force(device: str | None = None) -> int:
    """The CPU latency the kernel holds to now (µs): the smallest open request, ``MAX_US`` with none."""
    device = DEVICE if device is None else device
    with open(device, "rb") as f:
        raw = f.read(4)
    if len(raw) != 4:
        raise OSError(f"{device}: expected a 4-byte value, read {len(raw)} bytes")
    (value,) = struct.unpack("=i", raw)
    return int(value)
