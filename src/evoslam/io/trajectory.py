"""TUM trajectories: ``t x y z qx qy qz qw`` per line, z = 0, yaw-only quaternion.

Readable by evo (``evo_ape tum ...``). Time stamps keep microseconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from evoslam import geometry
from evoslam.errors import InputError
from evoslam.io.files import atomic_write_text, number, text_lines
from evoslam.limits import MAX_COORD, MAX_TIME

Array = NDArray[np.float64]


@dataclass
class Trajectory:
    """Time-stamped SE(2) poses, sorted by time."""

    times: Array
    poses: Array

    def __len__(self) -> int:
        return len(self.times)


def write_tum(path: str | Path, times: Array, poses: Array) -> None:
    """Write poses (N, 3) at ``times`` (N,) as a TUM file."""
    q = geometry.yaw_to_quaternion(poses[:, 2])
    rows = [
        f"{t:.6f} {p[0]:.6f} {p[1]:.6f} 0.000000 {qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f}"
        for t, p, qq in zip(times, poses, q, strict=True)
    ]
    atomic_write_text(Path(path), "# timestamp x y z qx qy qz qw\n" + "\n".join(rows) + "\n")


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM file; the yaw is taken from the quaternion."""
    times, poses = [], []
    for lineno, text in text_lines(path, "TUM trajectory"):
        fields = text.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != 8:
            raise InputError(
                f"TUM line has {len(fields)} fields, expected 8 (t x y z qx qy qz qw)", path, lineno
            )
        try:
            v = np.array([number(f) for f in fields], dtype=np.float64)
        except ValueError:
            raise InputError("TUM line holds a field that is not a number", path, lineno) from None
        if not np.all(np.isfinite(v)):
            raise InputError("TUM line holds a NaN or infinite value", path, lineno)
        if abs(v[0]) > MAX_TIME or np.abs(v[1:4]).max() > MAX_COORD:
            raise InputError(
                f"TUM time or position beyond {MAX_TIME:g} s / {MAX_COORD:g} m", path, lineno
            )
        norm = float(np.linalg.norm(v[4:8]))
        if not 0.9 < norm < 1.1:
            raise InputError(
                f"TUM quaternion (qx qy qz qw) has norm {norm:.3g}, expected a unit quaternion",
                path,
                lineno,
            )
        times.append(v[0])
        poses.append([v[1], v[2], geometry.quaternion_to_yaw(v[4:8])])
    if not times:
        raise InputError("no poses in TUM file", path)
    t = np.array(times)
    order = np.argsort(t, kind="stable")
    return Trajectory(t[order], np.array(poses)[order])
