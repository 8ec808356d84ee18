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

import asyncio
import contextlib
import gc
import logging
import multiprocessing as mp
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from vststream.frames import MarkerFrame, PoseFrame, now_us
from vststream.publishers.base import SubjectTopology

log = logging.getLogger(__name__)

#: Seconds a stopping child gets before it is terminated.
STOP_TIMEOUT_S = 0.5
#: Seconds the child may take to start (imports, JIT warm-up) before its first answer.
START_TIMEOUT_S = 120.0
#: Young-generation threshold of the garbage collector in the child (Python's default is 700).
CHILD_GC_GEN0_THRESHOLD = 10_000
#: The child adds its processor's ``subject_stats()`` to a frame's answer at most this often (s):
#: the parent's ``/metrics`` shows them that fresh, at no cost to the other frames.
STATS_EVERY_S = 0.5


class ProcessorFailed(RuntimeError):
    """The child's processor raised on a frame; the message carries its traceback."""


def _worker_main(conn: Connection, factory: Callable[..., Any], args: tuple[Any, ...]) -> None:
    try:
        proc = factory(*args)
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return
    # what start-up built (imports, compiled kernels, the processor) is frozen out of the garbage
    # collector, and young collections are made rarer: a full collection over a numba-sized heap
    # is a pause of tens of ms in the middle of a frame (the daemon does the same)
    gc.collect()
    gc.freeze()
    _, g1, g2 = gc.get_threshold()
    gc.set_threshold(CHILD_GC_GEN0_THRESHOLD, g1, g2)
    conn.send(("ready", None))
    stats_fn = getattr(proc, "subject_stats", None)
    stats_due = 0.0  # time.monotonic() of the next answer that carries them
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError, KeyboardInterrupt):
            return
        kind = msg[0]
        try:
            if kind in ("frame", "frame_timed"):  # "frame_timed", the asyncio path: also when process() ran
                t0 = now_us()
                pose = proc.process(msg[1])
                payload = pose if kind == "frame" else (pose, t0, now_us())
                stats = None
                if stats_fn is not None and time.monotonic() >= stats_due:
                    stats_due = time.monotonic() + STATS_EVERY_S
                    stats = stats_fn()
                conn.send(("ok", payload, stats))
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


def _log_restart_failure(fut: asyncio.Future[None]) -> None:
    if not fut.cancelled() and fut.exception() is not None:
        log.error("processing child could not be started again: %s", fut.exception())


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
        self._subject_stats: dict[str, dict[str, float]] = {}
        self.restarts = 0
        #: asyncio side: the loop reading the pipe (None = not reading), the answers awaited in
        #: order, and a restart running in a thread
        self._reader_loop: asyncio.AbstractEventLoop | None = None
        self._waiting: deque[asyncio.Future[Any]] = deque()
        self._restarting: asyncio.Future[None] | None = None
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
        if self._reader_loop is not None:
            raise RuntimeError("RemoteProcessor: the event loop reads its pipe; use acall()")
        with self._lock:
            if self._conn is None:
                self.restarts += 1
                log.warning("processing child is gone: starting it again")
                self._start()
            conn = self._conn
            assert conn is not None
            try:
                conn.send(msg)
                status, payload, *extra = conn.recv()
            except (EOFError, OSError, BrokenPipeError) as exc:
                self._conn = None
                raise ProcessorFailed(f"processing child died: {exc}") from exc
            self._take_stats(extra)
        if status != "ok":
            raise ProcessorFailed(str(payload))
        return payload

    def process(self, frame: MarkerFrame) -> PoseFrame:
        pose: PoseFrame = self._call("frame", frame)
        return pose

    def subject_stats(self) -> dict[str, dict[str, float]]:
        """The child processor's ``subject_stats()`` as last sent (``STATS_EVERY_S``); empty
        before the first frame."""
        return self._subject_stats

    def _take_stats(self, extra: list[Any]) -> None:
        if extra and isinstance(extra[0], dict):
            self._subject_stats = extra[0]

    def topology(self) -> list[SubjectTopology]:
        if self._topology is None:
            topo = self._call("topology")
            self._topology = [] if topo is None else list(topo)
        return self._topology

    def replace_subject(self, name: str, skel: Any) -> None:
        self._call("replace", name, skel)
        self._topology = None

    # -- the asyncio side (the pipeline's "remote" mode): the loop reads the pipe, no thread --------

    def submit(self, frame: MarkerFrame) -> asyncio.Future[tuple[PoseFrame, int, int]]:
        """Send ``frame`` to the child; the future gets (pose, process() start µs, end µs), or
        ``ProcessorFailed``. Never blocks on the child: a dead child fails this frame and is
        started again in a thread, for the frames after it."""
        fut: asyncio.Future[tuple[PoseFrame, int, int]] = self._request("frame_timed", frame)
        return fut

    async def acall(self, *msg: Any) -> Any:
        """Any request (``("replace", name, skeleton)``, ``("topology",)``), answered in order
        with the frames."""
        return await self._request(*msg)

    async def areplace_subject(self, name: str, skel: Any) -> None:
        await self.acall("replace", name, skel)
        self._topology = None

    def detach_loop(self) -> None:
        """Stop reading the pipe from the loop (call on the loop before ``close``)."""
        loop, self._reader_loop = self._reader_loop, None
        if loop is not None and self._conn is not None:
            with contextlib.suppress(Exception):
                loop.remove_reader(self._conn.fileno())
        while self._waiting:
            fut = self._waiting.popleft()
            if not fut.done():
                fut.set_exception(ProcessorFailed("processing child detached"))

    def _request(self, *msg: Any) -> asyncio.Future[Any]:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Any] = loop.create_future()
        conn = self._conn
        if conn is None:
            self._restart_in_thread(loop)
            fut.set_exception(ProcessorFailed("processing child is restarting"))
            return fut
        if self._reader_loop is None:
            loop.add_reader(conn.fileno(), self._on_readable)
            self._reader_loop = loop
        self._waiting.append(fut)
        try:
            conn.send(msg)  # a frame is a few KiB: the pipe takes it at once
        except (OSError, BrokenPipeError) as exc:
            self._lost(exc)
        return fut

    def _on_readable(self) -> None:
        conn = self._conn
        if conn is None:
            return
        try:
            status, payload, *extra = conn.recv()
        except (EOFError, OSError) as exc:
            self._lost(exc)
            return
        self._take_stats(extra)
        if not self._waiting:
            return
        fut = self._waiting.popleft()
        if fut.done():  # cancelled: its answer is skipped, the order is kept
            return
        if status == "ok":
            fut.set_result(payload)
        else:
            fut.set_exception(ProcessorFailed(str(payload)))

    def _lost(self, exc: BaseException) -> None:
        """The child died: fail what is awaited, stop reading, reap it."""
        loop, self._reader_loop = self._reader_loop, None
        conn, self._conn = self._conn, None
        if conn is not None:
            if loop is not None:
                with contextlib.suppress(Exception):
                    loop.remove_reader(conn.fileno())
            conn.close()
        if self._proc is not None:
            self._proc.join(0)
        while self._waiting:
            fut = self._waiting.popleft()
            if not fut.done():
                fut.set_exception(ProcessorFailed(f"processing child died: {exc}"))

    def _restart_in_thread(self, loop: asyncio.AbstractEventLoop) -> None:
        if self._restarting is not None and not self._restarting.done():
            return
        self.restarts += 1
        log.warning("processing child is gone: starting it again")
        self._restarting = loop.run_in_executor(None, self._start)
        self._restarting.add_done_callback(_log_restart_failure)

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
