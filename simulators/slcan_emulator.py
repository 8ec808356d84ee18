"""An slcan (Lawicel) CAN adapter emulated on a pseudo-terminal.

It answers what python-can's own ``can/interfaces/slcan.py`` sends when it opens and closes a bus:
``V`` (hardware/software version), ``v``, ``N`` (serial number), ``F`` (status flags), ``Z0``/``Z1``
(timestamps), ``S0``..``S9`` and ``s....`` (bitrate), ``Y2``/``Y5`` (CAN FD data bitrate), ``O``
(open), ``L`` (open listen-only), ``C`` (close), and an empty command; ``t``/``T``/``r``/``R`` frames
sent by the host are acknowledged (``z``/``Z``) and dropped. Anything else gets the error byte
0x07. Frames reach the host as ``T<8 hex id><dlc><hex data>\\r`` (or ``t<3 hex id>...`` for
standard identifiers), only while the channel is open.

    emu = SlcanEmulator.on_new_pty()
    print(emu.device)          # /dev/pts/N: give it to can.Bus(interface="slcan", channel=...)
    emu.start()
    emu.wait_open(10.0)
    emu.send(0x1A000000, b"...8 bytes")
"""

from __future__ import annotations

import contextlib
import os
import pty
import select
import threading
import tty

OK = b"\r"
ERROR = b"\x07"
VERSION_REPLY = b"V1013\r"
SERIAL_REPLY = b"NVST1\r"


class SlcanEmulator:
    def __init__(self, master_fd: int, device: str) -> None:
        self.master_fd = master_fd
        self.device = device
        self.is_open = threading.Event()
        self.commands: list[str] = []
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def on_new_pty(cls) -> SlcanEmulator:
        master, slave = pty.openpty()
        tty.setraw(slave)
        name = os.ttyname(slave)
        os.close(slave)  # the host opens it; POLLHUP on the master says whether someone has
        return cls(master, name)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._serve, name="slcan-emulator", daemon=True)
        self._thread.start()

    def wait_open(self, timeout: float | None = None) -> bool:
        return self.is_open.wait(timeout)

    def host_connected(self) -> bool:
        p = select.poll()
        p.register(self.master_fd, select.POLLHUP)
        return not any(ev & select.POLLHUP for _, ev in p.poll(0))

    def _write(self, data: bytes) -> None:
        with self._write_lock:
            view = memoryview(data)
            while view:
                n = os.write(self.master_fd, view)
                view = view[n:]

    def reply(self, cmd: str) -> bytes:
        """The answer to one command (without its ``\\r``); updates the open state."""
        self.commands.append(cmd)
        if cmd == "":
            return OK
        head = cmd[0]
        if head in "OL":
            self.is_open.set()
            return OK
        if head == "C":
            self.is_open.clear()
            return OK
        if head == "V":
            return VERSION_REPLY
        if head == "v":
            return b"v1013\r"
        if head == "N":
            return SERIAL_REPLY
        if head == "F":
            return b"F00\r"
        if head in "SsYZXWMm":
            return OK
        if head in "tr":
            return b"z\r"
        if head in "TR":
            return b"Z\r"
        return ERROR

    def _serve(self) -> None:
        buf = bytearray()
        poller = select.poll()
        poller.register(self.master_fd, select.POLLIN | select.POLLHUP)
        while not self._stop.is_set():
            events = poller.poll(50)
            if not events:
                continue
            try:
                data = os.read(self.master_fd, 4096)
            except OSError:  # no host on the slave side (EIO): wait for one
                self.is_open.clear()
                buf.clear()
                self._stop.wait(0.05)
                continue
            buf += data
            while True:
                i = buf.find(b"\r")
                if i < 0:
                    break
                cmd = buf[:i].decode("ascii", "replace")
                del buf[: i + 1]
                with contextlib.suppress(OSError):
                    self._write(self.reply(cmd))

    def send(self, arbitration_id: int, data: bytes, extended: bool = True) -> None:
        """Send one frame to the host (call once ``wait_open`` is true)."""
        if extended:
            line = f"T{arbitration_id:08X}{len(data):d}{data.hex().upper()}\r"
        else:
            line = f"t{arbitration_id:03X}{len(data):d}{data.hex().upper()}\r"
        self._write(line.encode("ascii"))

    def send_many(self, frames: list[tuple[int, bytes]]) -> None:
        """Send several extended frames in one write."""
        text = "".join(f"T{aid:08X}{len(d):d}{d.hex().upper()}\r" for aid, d in frames)
        self._write(text.encode("ascii"))

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        with contextlib.suppress(OSError):
            os.close(self.master_fd)
