"""The loop-closure search beside the main loop, in a worker holding the finished submaps.

The main loop (front-end, submaps, graph) and the loop-closure search take about
the same time on a long log, and neither waits for the other within a few scans:
the main loop prepares a search (:class:`LoopJob`: the candidates, their guesses from
the graph, the query), hands it over, and takes its closures when it prepares the
next one. With a spare core the searches run in a process forked at the start of
the run, which receives each submap once, when it is finished, and keeps it
(the main process then drops the submap's fields: it never reads them again);
otherwise the same code runs in the main process when the closures are asked for.
Either way every search draws from its own generator and its closures enter the
graph at the same point, so the results do not depend on where it ran.
"""

from __future__ import annotations

import copy
import multiprocessing
import os
import queue
import signal
import time
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
import psutil
from numpy.typing import NDArray

from evoslam import parallel
from evoslam.config import OnlineConfig
from evoslam.online.frontend import judge
from evoslam.online.loops import Closure, search_loop
from evoslam.online.quality import to_local
from evoslam.online.submap import Field, Submap

Array = NDArray[np.float64]
Found = list[tuple[Closure, Array | None]]
CACHE = 48  # finished submaps kept unpacked (searches near one place reuse them)


@dataclass
class LoopJob:
    """The loop-closure search of node ``k`` (see the module docstring)."""

    k: int
    recent: int  # submaps before this one are old enough to close loops with
    cands: list[int]  # candidate submaps (their numbers)
    guesses: list[Array]  # node k's pose in each candidate's frame, from the graph
    wide: list[bool]  # whether each may run the wide search
    query: Array
    rng: np.random.Generator


def loop_cov(oc: OnlineConfig) -> Array:
    """The constant covariance of a loop closure (loop_sigma_xy, loop_sigma_theta)."""
    return np.diag([oc.loop_sigma_xy] * 2 + [oc.loop_sigma_theta]) ** 2


def _pack(values: NDArray[np.float32]) -> tuple[bytes, float]:
    """A field as 16-bit steps of its largest value (the fine field's: 5 µm; the coarse
    one's: well under a millimetre), deflated (most of a field is its cap)."""
    step = max(float(values.max(initial=0.0)), 1e-6) / 65535.0
    return zlib.compress(np.round(values / step).astype(np.uint16).tobytes(), 1), step


def _bits(mask: NDArray[Any]) -> bytes:
    return zlib.compress(np.packbits(mask.astype(bool), axis=None).tobytes(), 1)


@dataclass
class Packed:
    """A finished submap kept compactly: both fields in 16 bits and the masks as bits, all
    deflated (about 0.3 bytes a cell on the shared logs instead of 10); the submap itself
    without its fields and masks."""

    light: Submap
    shape: tuple[int, int]
    fine: bytes
    fine_step: float
    coarse: bytes
    coarse_step: float
    coarse_sigma: float
    free: bytes
    known: bytes

    @classmethod
    def of(cls, sm: Submap) -> Packed:
        assert sm.finished and sm.coarse is not None and sm.free is not None
        assert sm.known is not None
        fine, fs = _pack(sm.fine.values)
        coarse, cs = _pack(sm.coarse.values)
        light = copy.copy(sm)
        light.release()
        shape = (int(sm.fine.values.shape[0]), int(sm.fine.values.shape[1]))
        return cls(light, shape, fine, fs, coarse, cs, sm.coarse.sigma, _bits(sm.free),
                   _bits(sm.known))

    @property
    def nbytes(self) -> int:
        return len(self.fine) + len(self.coarse) + len(self.free) + len(self.known)

    def unpack(self) -> Submap:
        sm = copy.copy(self.light)
        f = sm.fine
        n = self.shape[0] * self.shape[1]

        def field(blob: bytes, step: float) -> NDArray[np.float32]:
            q = np.frombuffer(zlib.decompress(blob), dtype=np.uint16).reshape(self.shape)
            return (q * np.float32(step)).astype(np.float32)

        def mask(blob: bytes) -> NDArray[np.uint8]:
            bits = np.frombuffer(zlib.decompress(blob), dtype=np.uint8)
            return np.unpackbits(bits, count=n).reshape(self.shape)

        sm.fine = Field(field(self.fine, self.fine_step), f.origin, f.res, f.sigma)
        sm.coarse = Field(field(self.coarse, self.coarse_step), f.origin, f.res,
                          self.coarse_sigma)
        sm.free = mask(self.free).astype(bool)
        sm.known = mask(self.known)
        return sm


class SubmapStore:
    """The finished submaps a search may use: packed, the recently used ones unpacked."""

    def __init__(self, cache: int = CACHE) -> None:
        self.packed: dict[int, Packed] = {}
        self.cache: OrderedDict[int, Submap] = OrderedDict()
        self.size = cache

    def add(self, j: int, sm: Submap) -> None:
        self.packed[j] = Packed.of(sm)

    def __getitem__(self, j: int) -> Submap:
        if j in self.cache:
            self.cache.move_to_end(j)
            return self.cache[j]
        sm = self.cache[j] = self.packed[j].unpack()
        if len(self.cache) > self.size:
            self.cache.popitem(last=False)
        return sm


def search_loops(job: LoopJob, submaps: SubmapStore, method: str,
                 oc: OnlineConfig) -> Found:
    """Each candidate's closure and, when accepted, its covariance (node k's frame)."""
    out: Found = []
    for j, guess, wide in zip(job.cands, job.guesses, job.wide, strict=True):
        sm = submaps[j]
        cl = search_loop(sm, job.query, guess, method, oc, job.rng, wide)
        cov = None
        if cl.accepted:
            cov = loop_cov(oc)
            if oc.loop_covariance == "match":
                q = judge(sm.fine, cl.used, cl.local, oc)
                cov = to_local(q.cov, float(cl.local[2]))
        out.append((cl, cov))
    return out


def _serve(requests: Any, results: Any, method: str, oc: OnlineConfig, parent: int) -> None:
    """The worker process: keep the submaps it is sent, answer the jobs in order; at the
    end, report the memory it added to the run (its unique pages)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    parallel.die_with_parent(parent)  # and a kill of it ends this process too
    submaps = SubmapStore()
    while True:
        msg = requests.get()
        if msg is None:
            results.put(("memory", psutil.Process().memory_full_info().uss / 2**20))
            return
        kind, payload = msg
        if kind == "submap":
            submaps.add(*payload)
            continue
        try:
            t0 = time.perf_counter()
            found = search_loops(payload, submaps, method, oc)
            results.put((True, (found, time.perf_counter() - t0)))
        except Exception as exc:  # reported to the main process, which raises it
            results.put((False, f"{type(exc).__name__}: {exc}"))


class LoopWorker:
    """Loop-closure searches, beside the main loop when there is a spare core (a context
    manager: the process ends with it)."""

    def __init__(self, submaps: list[Submap], method: str, oc: OnlineConfig,
                 start: bool = True) -> None:
        """``start``: whether the run searches at all (else no process is started and
        finished submaps are only released)."""
        self.submaps, self.method, self.oc = submaps, method, oc
        self.searching = start
        self.store = SubmapStore()  # when the searches run here
        self.proc: Any = None
        self.job: LoopJob | None = None
        self.search_s = 0.0  # time spent searching [s], wherever it ran
        self.wait_s = 0.0  # time the main loop waited for the worker [s]
        self.memory_mb = 0.0  # what the worker process added to the run's memory [MB]
        # a daemonic process (e.g. a Dask worker) may not start processes: search here
        if start and parallel.workers() > 0 and not multiprocessing.current_process().daemon:
            ctx = multiprocessing.get_context("fork")
            self.requests, self.results = ctx.Queue(), ctx.Queue()
            self.proc = ctx.Process(target=_serve, args=(self.requests, self.results, method,
                                                         oc, os.getpid()), daemon=True)
            self.proc.start()

    def __enter__(self) -> LoopWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc is None:
            return
        proc, self.proc = self.proc, None
        if proc.is_alive():
            self.requests.put(None)
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:  # skip a result nobody took (an error)
                try:
                    msg = self.results.get(timeout=max(deadline - time.monotonic(), 0.01))
                except queue.Empty:
                    break
                if msg[0] == "memory":
                    self.memory_mb = float(msg[1])
                    break
            proc.join(timeout=max(deadline - time.monotonic(), 0.1))
        if proc.is_alive():
            proc.kill()
            proc.join()
        if proc.exitcode != 0:  # what it did not read would keep this process from exiting
            self.requests.cancel_join_thread()
            self.results.cancel_join_thread()
        self.requests.close()
        self.results.close()

    def finished(self, j: int) -> None:
        """Submap ``j`` is finished: the worker gets it, the main process keeps only what
        it reads of it (anchor, centre)."""
        if self.proc is not None:
            # a shallow copy: the queue pickles it later, after release() below
            self.requests.put(("submap", (j, copy.copy(self.submaps[j]))))
        elif self.searching:
            self.store.add(j, self.submaps[j])
        self.submaps[j].release()

    def submit(self, job: LoopJob) -> None:
        """Start ``job`` (one at a time: take the previous one's closures first)."""
        assert self.job is None
        self.job = job
        if self.proc is not None:
            self.requests.put(("job", job))

    def take(self) -> tuple[LoopJob, Found] | None:
        """The last submitted job and its closures (None if there is none)."""
        job, self.job = self.job, None
        if job is None:
            return None
        if self.proc is None:
            t0 = time.perf_counter()
            found = search_loops(job, self.store, self.method, self.oc)
            self.search_s += time.perf_counter() - t0
            return job, found
        t0 = time.perf_counter()
        while True:
            try:
                ok, value = self.results.get(timeout=1.0)
                break
            except queue.Empty:
                if not self.proc.is_alive():
                    raise parallel.WorkerError("the loop-closure worker died") from None
        self.wait_s += time.perf_counter() - t0
        if not ok:
            raise parallel.WorkerError(value)
        self.search_s += value[1]
        return job, value[0]
