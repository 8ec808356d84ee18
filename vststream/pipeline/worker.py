"""Label + solve in a child process (``pipeline.processing = "process"``).

The event loop then keeps a whole core for sockets and fan-out, and label + solve get the other one
(a thread shares the GIL with the loop). ``RemoteProcessor`` has the ``Processor`` shape: its
``process`` is a blocking round trip over a pipe (pickled ``MarkerFrame`` out, ``PoseFrame`` back),
called from the pipeline's worker thread, which only waits on the pipe and (un)pickles.

The child builds the processor with ``factory(*args)`` (both picklable: a module-level function
and plain records), so its tracking state lives there. An exception on one frame comes back as a
``ProcessorFailed`` for that frame; a child that dies is started again on the next frame.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import threading
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from vststream.frames import MarkerFrame, PoseFrame
from vststream.publishers.base import SubjectTopology

log = logging.getLogger(__name__)

#: Seconds a stopping child gets before it is terminated.
STOP_TIMEOUT_S = 0.5
#: Seconds the child may take to start (imports, JIT warm-up) before its first answer.
START_TIMEOUT_S = 120.0


class ProcessorFailed(RuntimeError):
    """The child's processor raised on a frame; the message carries its traceback."""


def _worker_main(conn: Connection, factory: Callable[..., Any], args: tuple[Any, ...]) -> None:
    try:
        proc = factory(*args)
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return
    conn.send(("ready", None))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError, KeyboardInterrupt):
            return
        kind = msg[0]
        try:
            if kind == "frame":
                conn.send(("ok", proc.process(msg[1])))
            elif kind == "topology":
                topo = getattr(proc, "topology", None)
                conn.send(("ok", None if topo is None else list(topo())))
            elif kind == "replace":
                proc.replace_subject(msg[1], msg[2])
                conn.send(("ok", None))
            elif kind == "stop":
                return
            else:
                conn.send(("error", f"unknown request {kind!r}"))
        except KeyboardInterrupt:
            return
        except Exception:
            conn.send(("error", traceback.format_exc()))


class RemoteProcessor:
    """A processor running in a spawned child process; one request at a time."""

    def __init__(self, factory: Callable[..., Any], *args: Any) -> None:
        self._factory = factory
        self._args = args
        self._ctx = mp.get_context("spawn")
        self._lock = threading.Lock()
        self._proc: Any = None
        self._conn: Connection | None = None
        self._topology: list[SubjectTopology] | None = None
        self.restarts = 0
        self._start()

    def _start(self) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=_worker_main, args=(child, self._factory, self._args), name="vststream-process", daemon=True
        )
        proc.start()
        child.close()
        if not parent.poll(START_TIMEOUT_S):
            proc.terminate()
            raise RuntimeError(f"processing child did not start within {START_TIMEOUT_S} s")
        status, payload = parent.recv()
        if status != "ready":
            proc.join(STOP_TIMEOUT_S)
            raise RuntimeError(f"processing child failed to start:\n{payload}")
        self._proc, self._conn = proc, parent

    def _call(self, *msg: Any) -> Any:
        with self._lock:
            if self._conn is None:
                self.restarts += 1
                log.warning("processing child is gone: starting it again")
                self._start()
            conn = self._conn
            assert conn is not None
            try:
                conn.send(msg)
                status, payload = conn.recv()
            except (EOFError, OSError, BrokenPipeError) as exc:
                self._conn = None
                raise ProcessorFailed(f"processing child died: {exc}") from exc
        if status != "ok":
            raise ProcessorFailed(str(payload))
        return payload

    def process(self, frame: MarkerFrame) -> PoseFrame:
        pose: PoseFrame = self._call("frame", frame)
        return pose

    def topology(self) -> list[SubjectTopology]:
        if self._topology is None:
            topo = self._call("topology")
            self._topology = [] if topo is None else list(topo)
        return self._topology

    def replace_subject(self, name: str, skel: Any) -> None:
        self._call("replace", name, skel)
        self._topology = None

    def close(self) -> None:
        with self._lock:
            conn, proc = self._conn, self._proc
            self._conn = None
        if conn is not None:
            with contextlib.suppress(OSError, BrokenPipeError):
                conn.send(("stop",))
            conn.close()
        if proc is not None:
            proc.join(STOP_TIMEOUT_S)
            if proc.is_alive():
                proc.terminate()
                proc.join(STOP_TIMEOUT_S)
