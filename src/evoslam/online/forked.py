"""The graph side (:class:`~evoslam.online.back.Back`) in a process of its own, forked at the
start of a run: steps go to it in batches over a pipe (written by a thread, so that the
front-end need not wait while the graph side is busy), its outcome comes back at the end;
its death, its error or the front-end's ends the run cleanly. :func:`open_back` chooses
between it and running the graph side here."""

from __future__ import annotations

import contextlib
import gc
import io
import multiprocessing
import os
import pickle
import queue
import signal
import socket
import threading
import time
from collections.abc import Sequence
from multiprocessing.reduction import ForkingPickler
from typing import Any

import psutil

from evoslam import parallel
from evoslam.config import RunConfig
from evoslam.faults import closure_faults
from evoslam.limits import give_back
from evoslam.online.back import (
    BATCH,
    Back,
    ClosureSource,
    GraphInline,
    Outcome,
    Step,
    searches_loops,
)
from evoslam.online.submap import Submap

AHEAD = 64  # batches the front-end may be ahead of the graph side before it waits
RING = 1024  # the latest closures the graph process shows the main one during a run


def _own_mb(me: psutil.Process) -> float:
    """The pages of this process's own [MB] (its resident set would count the ones it
    shares with its parent twice); 0 where that cannot be read."""
    try:
        return float(me.memory_full_info().uss) / 2**20
    except (psutil.Error, OSError):
        return 0.0


def _serve(
    conn: Any,
    theirs: Any,
    cfg: RunConfig,
    sources: Sequence[ClosureSource],
    loops: Any,
    memory: Any,
    ring: Any,
    parent: int,
) -> None:
    """The forked graph side: take batches of steps until None, then send the outcome
    (or the error that stopped it). ``theirs``: the main process's end of the pipe, closed
    here so that the main process closing it reads here as the end."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    parallel.die_with_parent(parent)  # and a kill of it ends this process too
    theirs.close()
    me = psutil.Process()
    try:
        back = Back(cfg, sources)
        n = 0
        while (batch := conn.recv()) is not None:
            for s in batch:
                back.step(s)
            for j in range(ring[0], len(back.closures)):  # shown before they are counted
                i, k, _, false = back.closures[j]
                ring[1 + 3 * (j % RING) : 4 + 3 * (j % RING)] = [i, k, int(false)]
            ring[0] = len(back.closures)
            loops.value = back.loops
            if n % 16 == 0:
                give_back()
                memory.value = _own_mb(me)
            n += 1
        out = back.end()
        give_back()
        out.memory_mb = _own_mb(me)
        conn.send((True, out))  # a closed pipe here (Ctrl-C while it waited): OSError above
    except (EOFError, OSError):  # the main process stopped (Ctrl-C, an error of its own)
        pass  # mid-message or not: nobody to report to
    except Exception as exc:  # reported to the main process, which raises it
        with contextlib.suppress(OSError):  # unless it is gone too
            conn.send((False, f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def _dumps(batch: list[Step]) -> memoryview:
    """A batch pickled as ``ForkingPickler.dumps`` does, closed submaps as their counts."""
    buf = io.BytesIO()
    pickler = ForkingPickler(buf, pickle.HIGHEST_PROTOCOL)
    pickler.dispatch_table[Submap] = Submap.shipped  # this pickler's own table
    pickler.dump(batch)
    return buf.getbuffer()


class GraphProcess:
    """The graph side in a process of its own (a context manager: the process ends with
    it). Steps go in batches of ``BATCH``; a closed submap travels as its counts
    (:meth:`Submap.shipped`), and this process then drops its fields."""

    def __init__(self, cfg: RunConfig, sources: Sequence[ClosureSource] = ()) -> None:
        ctx = multiprocessing.get_context("fork")
        self.conn, theirs = ctx.Pipe()
        self.loops_v = ctx.Value("l", 0, lock=False)
        self.memory_v = ctx.Value("d", 0.0, lock=False)
        # [closures so far, then (node i, node k, injected) of the latest RING]
        self.ring = ctx.Array("l", 1 + 3 * RING, lock=False)
        self.proc = ctx.Process(
            target=_serve,
            daemon=True,
            args=(
                theirs,
                self.conn,
                cfg,
                sources,
                self.loops_v,
                self.memory_v,
                self.ring,
                os.getpid(),
            ),
        )
        # the graph process shares this one's pages until it writes them; its collector
        # would write every object it scans, so the objects made so far are kept out of
        # its collections (Intel: its own pages 150 -> 131 MB)
        gc.freeze()
        try:
            self.proc.start()
        except OSError as exc:  # no memory or no process left for a fork
            self.conn.close()
            theirs.close()
            raise parallel.WorkerError(
                f"could not start the graph process ({exc}); --threads 1 runs without it"
            ) from None
        finally:
            gc.unfreeze()
        theirs.close()  # so that its death reads here as a broken pipe
        self.batch: list[Step] = []
        self.wait_s = 0.0
        # a thread of this process writes the batches, so that the front-end goes on while
        # the graph side is busy (a batch with a submap's counts fills the pipe, and the
        # graph side reads only between its steps): the same steps in the same order,
        # pickled here before the front-end drops a sent submap's fields
        self.ahead: queue.Queue[memoryview | None] = queue.Queue(maxsize=AHEAD)
        self.broken = False
        self.stop = False
        self.error: BaseException | None = None  # the sending thread's, if not the pipe's end
        self.sender = threading.Thread(target=self._pump, name="evoslam-graph-send", daemon=True)
        self.sender.start()
        self.exitcode: int | None = None  # the process's, once it is joined

    def __enter__(self) -> GraphProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.sender.is_alive():  # an error here: what is unsent stays so
            self.stop = True  # the thread ends at its next batch (or this None)
            with contextlib.suppress(queue.Full):
                self.ahead.put_nowait(None)
            with contextlib.suppress(OSError):  # a write under way ends (EPIPE), the graph
                end = socket.socket(fileno=os.dup(self.conn.fileno()))  # side reads the end
                try:
                    end.shutdown(socket.SHUT_RDWR)
                finally:
                    end.close()
            if threading.current_thread() is not self.sender:  # (a finalizer may run there)
                self.sender.join(timeout=5.0)  # then nobody else has the pipe
        self.conn.close()  # it ends when it reads that (it has sent all it had by now)
        self.proc.join(timeout=5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()
        self.exitcode = self.proc.exitcode
        self.proc.close()  # its sentinel's file descriptor

    def send(self, s: Step) -> None:
        self.batch.append(s)
        if len(self.batch) >= BATCH or s.finished:
            self._flush()

    def _pump(self) -> None:
        """The sending thread: each batch to the graph process until None; after a failed
        write the rest is dropped (the main process learns of it at its next batch)."""
        while (batch := self.ahead.get()) is not None and not self.stop:
            if self.broken:
                continue
            try:
                self.conn.send_bytes(batch)
            except (BrokenPipeError, ConnectionResetError):  # the graph side ended
                self.broken = True
            except BaseException as exc:  # not the graph side's end: the main thread raises it
                self.error = exc
                self.broken = True

    def _flush(self) -> None:
        t0 = time.perf_counter()
        if self.broken:
            self._failed()
        # as Connection.send pickles; waits only when AHEAD batches are still unsent, and
        # not for a sending thread that has ended (the front-end's inserts run on a thread
        # of their own, which nobody interrupts)
        data = _dumps(self.batch)
        while True:
            try:
                self.ahead.put(data, timeout=0.25)
                break
            except queue.Full:
                if self.stop or not self.sender.is_alive():
                    raise parallel.WorkerError("the graph side was ended") from None
        self.batch = []
        self.wait_s += time.perf_counter() - t0

    def _drain(self) -> None:
        """Every batch handed to the sending thread written, and the thread ended."""
        if self.sender.is_alive():
            self.ahead.put(None)
            self.sender.join()

    def _failed(self) -> None:
        """The graph side stopped: its error if it sent one, else that it died (or the
        sending thread's own error)."""
        if self.error is not None:
            raise self.error
        try:
            ok, value = self.conn.recv()
        except (EOFError, OSError):
            raise parallel.WorkerError("the graph process died") from None
        raise parallel.WorkerError(value if not ok else "the graph process stopped early")

    @property
    def loops(self) -> int:
        return int(self.loops_v.value)

    def closures_since(self, n: int) -> tuple[int, list[tuple[int, int, bool]]]:
        """The closures entered so far, and those after the first ``n`` (node i, node k,
        injected) as far as the graph process has shown them (the latest :data:`RING`)."""
        total = int(self.ring[0])
        r = self.ring
        return total, [
            (int(r[1 + 3 * (j % RING)]), int(r[2 + 3 * (j % RING)]), bool(r[3 + 3 * (j % RING)]))
            for j in range(max(n, total - RING), total)
        ]

    @property
    def memory_mb(self) -> float:
        """The memory the graph process added to the run, lately [MB]."""
        return float(self.memory_v.value)

    def end(self) -> Outcome:
        if self.batch:
            self._flush()
        t0 = time.perf_counter()
        self._drain()
        if self.broken:
            self._failed()
        try:
            self.conn.send(None)
            ok, value = self.conn.recv()
        except (BrokenPipeError, ConnectionResetError, EOFError, OSError):
            self._failed()
        self.wait_s += time.perf_counter() - t0
        if not ok:
            raise parallel.WorkerError(value)
        out: Outcome = value
        out.wait_s = self.wait_s
        return out


def open_back(cfg: RunConfig) -> GraphInline | GraphProcess:
    """The graph side: forked when it searches loops (else it is a few updates of the
    graph) and a worker process may run beside this one (and this process may start one:
    a Dask worker's may not), else here. The faults' closures join the searches' there
    (:func:`evoslam.faults.closure_faults`)."""
    sources = closure_faults(cfg)
    if (
        searches_loops(cfg)
        and parallel.workers() > 0
        and not multiprocessing.current_process().daemon
    ):
        return GraphProcess(cfg, sources)
    return GraphInline(cfg, sources)
