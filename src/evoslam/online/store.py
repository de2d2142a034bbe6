"""Finished submaps kept compactly for the loop-closure search.

A finished submap is never written again; the loop-closure search reads its two
fields and two masks. Kept as they are they cost 10 bytes a cell and the run's
memory would grow with the area covered; packed (16-bit fields, bit masks, deflated)
they cost about 0.3 bytes a cell, and the few submaps searched near the robot's
place are kept unpacked (an LRU cache).
"""

from __future__ import annotations

import copy
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam.online.submap import Field, Submap

CACHE = 8  # finished submaps kept unpacked (searches near one place reuse them; 48 took
# 150 MB more on ACES for 17 fewer unpackings of 929 searches, 0.1 s)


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
        return cls(
            light, shape, fine, fs, coarse, cs, sm.coarse.sigma, _bits(sm.free), _bits(sm.known)
        )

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
        sm.coarse = Field(field(self.coarse, self.coarse_step), f.origin, f.res, self.coarse_sigma)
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
