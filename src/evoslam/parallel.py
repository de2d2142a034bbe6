"""Workers: how many a run uses, and work handed to them in pieces big enough to pay.

One setting — ``threads`` in the config, ``--threads N`` on the command line, 0 for
all — is the number of cores a run keeps busy. "All" is what numba may use
(``NUMBA_NUM_THREADS``, by default the cores this process may run on), so
``NUMBA_NUM_THREADS=1`` makes a whole run serial.

The extra cores run *processes*, not threads: the work that can run in parallel here
(the final re-match of thousands of scans, ICP between neighbouring scans, the graph
side of the main loop) is Python around short compiled kernels, so threads would take
turns at the GIL (measured: two threads made Intel 1.4× slower, not faster). A
process forked at the moment the work is there (:func:`chunks`) shares every array
with its parent at no copying cost and returns only its results. Where ``fork`` is
not available (Windows) the work runs serially.

Parallel work is coarse: a few chunks of hundreds of scans each, never thousands of
tiny parallel regions per second — each of those waits at its join for a core the OS
may have given to another process, which beside one busy process made a run several
times slower (``benchmarks/speed.py``).

Results never depend on the number of workers: each item is computed on its own and
the chunks are joined in order.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import pickle
import signal
import sys
from collections.abc import Callable
from typing import TypeVar

import numba

from evoslam.errors import EvoslamError

T = TypeVar("T")
_used = 0  # 0: not set yet (all available)
_explicit = False  # the number was asked for (--threads N), not left to the default
AUTO_MIN = 2  # by default, worker processes only with this many cores or more


def available() -> int:
    """The most cores a run may use (numba's ``NUMBA_NUM_THREADS``)."""
    return int(numba.config.NUMBA_NUM_THREADS)


def can_fork() -> bool:
    return hasattr(os, "fork") and sys.platform != "darwin"  # macOS: fork is unsafe


def set_threads(n: int) -> int:
    """Use ``n`` cores (0: all available; more than available: all available); returns the
    number used."""
    global _used, _explicit
    _used = available() if n <= 0 else min(int(n), available())
    _explicit = n > 0
    numba.set_num_threads(_used)
    return _used


def threads() -> int:
    """The number of cores in use: :func:`set_threads`'s, else numba's setting of this
    thread (an experiment's runner gives each run its share that way)."""
    return _used or int(numba.get_num_threads())


def workers() -> int:
    """How many processes beside this one a run may start (0: serial): one per core
    beyond the first, from ``AUTO_MIN`` cores (two: since the pose search was compiled, the
    graph process beside the front-end pays there too, Intel 0.87× the wall time of a
    serial run in paired runs; ``docs/decisions.md``), or as many as asked for."""
    if not can_fork():
        return 0
    k = threads()
    return k - 1 if _explicit or k >= AUTO_MIN else 0


class WorkerError(EvoslamError):
    """A forked worker failed (its exception, or it died: killed for memory, say); the
    command reports it as one line, and ``--threads 1`` runs without workers."""


def die_with_parent(parent: int | None = None) -> None:
    """Make this (forked) process end when its parent does, even by ``kill -9``: Linux's
    parent-death signal. Without it a pool's workers wait forever on a pipe that they hold
    open themselves. ``parent``: the parent's pid, to catch a parent that died before the
    signal was armed. Elsewhere nothing is done."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            pr_set_pdeathsig = 1
            ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL)
    if parent is not None and os.getppid() != parent:
        os._exit(1)


def _read_all(fd: int) -> bytes:
    parts = []
    while chunk := os.read(fd, 1 << 20):
        parts.append(chunk)
    os.close(fd)
    return b"".join(parts)


def _fork(fn: Callable[[int, int], T], lo: int, hi: int) -> tuple[int, int]:
    """``fn(lo, hi)`` in a forked child; returns (pid, read end of its result pipe)."""
    r, w = os.pipe()
    parent = os.getpid()
    pid = os.fork()
    if pid == 0:  # the child: compute, send, leave without running the parent's cleanup
        code = 0
        try:
            die_with_parent(parent)
            os.close(r)
            try:
                data = pickle.dumps((True, fn(lo, hi)), protocol=pickle.HIGHEST_PROTOCOL)
            except BaseException as exc:  # anything, KeyboardInterrupt too: to the parent
                data = pickle.dumps((False, f"{type(exc).__name__}: {exc}"))
                code = 1
            view = memoryview(data)
            while view:
                view = view[os.write(w, view) :]
            os.close(w)
        finally:
            os._exit(code)
    os.close(w)
    return pid, r


def chunks(fn: Callable[[int, int], T], n: int, min_chunk: int) -> list[T]:
    """``fn(lo, hi)`` over ``range(n)`` cut into at most :func:`threads` contiguous chunks of
    at least ``min_chunk`` items, the first run here and the others in forked workers (one
    chunk, run here, when that is all there is); the results in order. ``fn`` must only
    compute and return: what a worker changes stays in the worker."""
    k = max(1, min(workers() + 1, n // max(min_chunk, 1)))
    if k == 1:
        return [fn(0, n)]
    bounds = [n * j // k for j in range(k + 1)]
    kids: list[tuple[int, int]] = []
    raw: list[bytes] = []
    try:
        for j in range(1, k):
            kids.append(_fork(fn, bounds[j], bounds[j + 1]))
        first = fn(bounds[0], bounds[1])
        raw = [_read_all(r) for _, r in kids]  # read before waiting: a full pipe blocks
    finally:
        for pid, r in kids:  # whatever happened: no child left running or unreaped
            if len(raw) < len(kids):
                with contextlib.suppress(OSError):
                    os.close(r)
                with contextlib.suppress(OSError):
                    os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, 0)
    out = [first]
    for data in raw:
        try:
            ok, value = pickle.loads(data)
        except Exception as exc:
            raise WorkerError(f"a worker process died without a result ({exc})") from None
        if not ok:
            raise WorkerError(value)
        out.append(value)
    return out
