"""Accuracy metrics: the relations metric, ATE/RPE against a true trajectory, map quality.

The relations metric follows Kümmerle et al. 2009 exactly as
``shared/datasets/README.md`` states it: nearest estimated pose per relation
endpoint, carried with odometry when more than 0.1 s away and an odometry
stream is given; errors of the relative motion; mean, sample std, min, max.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from evoslam import geometry
from evoslam.errors import EvoslamError, InputError, InputWarning
from evoslam.io.files import number, text_lines
from evoslam.io.mapfile import FREE, MapImage
from evoslam.limits import MAX_TIME
from evoslam.log import OdometryStream, nearest_index

Array = NDArray[np.float64]
CARRY_THRESHOLD = 0.1  # s: farther than this from an estimate, carry it with odometry
PLANAR = 1e-3  # z [m], roll and pitch [rad] of a planar relation are 0, up to print rounding
MAX_MOTION = 1e4  # m: no relation between two poses of one log is longer
MAX_PAIR_GAP = 2.0  # s: a relation end farther than this from every estimate is not scored
MAX_CARRY_GAP = 60.0  # s: ... or, with odometry to carry it, this (within the odometry)
MAX_UNPAIRED = 0.1  # more relations than this share unscored: they are of another log


@dataclass
class Relations:
    """Ground-truth relative motions: ``t1``, ``t2`` (M,) and motions (M, 3) in the frame at t1."""

    t1: Array
    t2: Array
    motion: Array


def read_relations(path: str | Path) -> Relations:
    """Read ``t1 t2 x y z roll pitch yaw`` lines (``#`` comments allowed)."""
    rows = []
    for lineno, text in text_lines(path, "relations file"):
        fields = text.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) != 8:
            raise InputError(
                f"relation has {len(fields)} fields, expected 8 (t1 t2 x y z roll pitch yaw)",
                path,
                lineno,
            )
        try:
            v = [number(f) for f in fields]
        except ValueError:
            raise InputError("relation holds a field that is not a number", path, lineno) from None
        if not np.all(np.isfinite(v)):
            raise InputError("relation holds a NaN or infinite value", path, lineno)
        if max(abs(v[0]), abs(v[1])) > MAX_TIME:
            raise InputError(
                f"relation times {v[0]:g}, {v[1]:g}: beyond {MAX_TIME:g} s", path, lineno
            )
        if max(abs(v[4]), abs(v[5]), abs(v[6])) > PLANAR:
            raise InputError(
                f"relation has z, roll, pitch = {v[4]:g}, {v[5]:g}, {v[6]:g}; "
                "evoslam scores planar relations (all three 0)",
                path,
                lineno,
            )
        if max(abs(v[2]), abs(v[3])) > MAX_MOTION or abs(v[7]) > 4 * np.pi:
            raise InputError(
                f"relation motion x, y, yaw = {v[2]:g}, {v[3]:g}, {v[7]:g} is "
                f"beyond {MAX_MOTION:g} m or 4π rad",
                path,
                lineno,
            )
        rows.append(v)
    if not rows:
        raise InputError("no relations in file", path)
    a = np.array(rows)
    return Relations(a[:, 0], a[:, 1], a[:, [2, 3, 7]])


def poses_at(times: Array, poses: Array, t: Array, odometry: OdometryStream | None = None) -> Array:
    """Estimated poses at times ``t``: nearest estimate, carried by odometry if > 0.1 s away."""
    order = np.argsort(times, kind="stable")
    times, poses = times[order], poses[order]
    i = nearest_index(times, t)
    out = poses[i].copy()
    if odometry is not None and len(odometry):
        far = np.abs(times[i] - t) > CARRY_THRESHOLD
        if np.any(far):
            o_est = odometry.nearest(times[i][far])
            o_t = odometry.nearest(t[far])
            out[far] = geometry.compose(out[far], geometry.relative(o_est, o_t))
    return out


def _summary(x: Array) -> tuple[float, float, float, float]:
    std = float(np.std(x, ddof=1)) if len(x) > 1 else 0.0
    return float(np.mean(x)), std, float(np.min(x)), float(np.max(x))


def relations_error(
    times: Array, poses: Array, rel: Relations, odometry: OdometryStream | None = None
) -> dict[str, float | int]:
    """The relations metric: translational [m] and rotational [deg] error statistics.

    A relation whose ends lie more than ``MAX_PAIR_GAP`` from every estimate (with
    ``odometry``: ``MAX_CARRY_GAP``, and within the odometry's time span) cannot be scored
    (relations of another log, a trajectory that covers part of the log): such relations
    are left out with a warning, and when they are more than ``MAX_UNPAIRED`` of all, the
    estimate and the relations do not belong together — an error."""
    order = np.argsort(times, kind="stable")
    ts = times[order]
    gap = np.maximum(
        np.abs(ts[nearest_index(ts, rel.t1)] - rel.t1),
        np.abs(ts[nearest_index(ts, rel.t2)] - rel.t2),
    )
    limit = MAX_PAIR_GAP
    far = gap > limit
    if odometry is not None and len(odometry):  # odometry carries estimates to the ends
        limit = MAX_CARRY_GAP
        ot = odometry.times
        far = (
            (gap > limit)
            | (np.minimum(rel.t1, rel.t2) < ot[0] - MAX_PAIR_GAP)
            | (np.maximum(rel.t1, rel.t2) > ot[-1] + MAX_PAIR_GAP)
        )
    if far.mean() > MAX_UNPAIRED:
        raise EvoslamError(
            f"{int(far.sum())} of {len(far)} relations have an end more than "
            f"{limit:g} s from every estimated pose (estimate {ts[0]:.3f}–{ts[-1]:.3f} "
            f"s, relations {min(rel.t1.min(), rel.t2.min()):.3f}–"
            f"{max(rel.t1.max(), rel.t2.max()):.3f} s): are they of another log?"
        )
    if far.any():
        warnings.warn(
            InputWarning(
                f"{int(far.sum())} of {len(far)} relations have an end more "
                f"than {limit:g} s from every estimated pose; they "
                "are left out"
            ),
            stacklevel=2,
        )
        rel = Relations(rel.t1[~far], rel.t2[~far], rel.motion[~far])
    p1 = poses_at(times, poses, rel.t1, odometry)
    p2 = poses_at(times, poses, rel.t2, odometry)
    d = geometry.relative(p1, p2)
    trans = np.hypot(d[:, 0] - rel.motion[:, 0], d[:, 1] - rel.motion[:, 1])
    rot = np.degrees(np.abs(geometry.wrap(d[:, 2] - rel.motion[:, 2])))
    tm, ts, tmin, tmax = _summary(trans)
    rm, rs, rmin, rmax = _summary(rot)
    return {
        "trans_mean": tm,
        "trans_std": ts,
        "trans_min": tmin,
        "trans_max": tmax,
        "rot_mean": rm,
        "rot_std": rs,
        "rot_min": rmin,
        "rot_max": rmax,
        "n": len(trans),
    }


def associate(t_est: Array, t_ref: Array, max_dt: float = 0.02) -> tuple[NDArray, NDArray]:
    """Index pairs (est, ref) matching each estimate to the nearest reference within ``max_dt``."""
    order = np.argsort(t_ref, kind="stable")
    j = order[nearest_index(t_ref[order], t_est)]
    ok = np.abs(t_ref[j] - t_est) <= max_dt
    return np.flatnonzero(ok), j[ok]


def trajectory_error(
    t_est: Array, est: Array, t_ref: Array, ref: Array, max_dt: float = 0.02
) -> tuple[dict[str, float | int], Array]:
    """ATE (RMSE after SE(2) alignment) and RPE between consecutive matched poses.

    Returns the metrics and the alignment (a pose: estimate frame → truth frame).
    RPE is over consecutive matched pairs, translational [m] and rotational [deg].
    """
    i, j = associate(t_est, t_ref, max_dt)
    if len(i) < 2:
        raise InputError(
            f"only {len(i)} estimated poses have a true pose within {max_dt} s; "
            "are the two trajectories from the same log?"
        )
    e, r = est[i], ref[j]
    align = geometry.align_se2(e, r)
    e_al = geometry.compose(align, e)
    err = np.hypot(*(e_al[:, :2] - r[:, :2]).T)
    de, dr = geometry.increments(e), geometry.increments(r)
    rel = geometry.relative(dr, de)
    metrics = {
        "ate_rmse": float(np.sqrt(np.mean(err**2))),
        "ate_mean": float(np.mean(err)),
        "ate_max": float(np.max(err)),
        "rpe_trans_mean": float(np.mean(np.hypot(rel[:, 0], rel[:, 1]))),
        "rpe_rot_mean": float(np.degrees(np.mean(np.abs(rel[:, 2])))),
        "matched": len(i),
    }
    return metrics, align


def surface_cells(truth: MapImage) -> NDArray[np.bool_]:
    """True occupied cells a laser can see: occupied with a free 4-neighbour."""
    occ = truth.occupied
    free = truth.data == FREE
    near_free = ndimage.binary_dilation(free, structure=ndimage.generate_binary_structure(2, 1))
    return occ & near_free


def map_quality(
    estimate: MapImage, truth: MapImage, align: Array | None = None, tolerance: int = 1
) -> dict[str, float]:
    """Precision, recall and IoU of occupied cells against a true map.

    Estimated occupied cells are carried into the truth grid by ``align``
    (estimate frame → truth frame, e.g. from :func:`trajectory_error`). A cell
    matches when a cell of the other map lies within ``tolerance`` cells.
    tp = matched estimated cells, fp = unmatched estimated cells, fn = visible
    true cells (:func:`surface_cells`) with no estimate near; IoU = tp/(tp+fp+fn).
    """
    pts = estimate.cell_centers(estimate.occupied)
    if align is not None:
        pts = geometry.transform_points(align, pts)
    cells = np.floor((pts - truth.origin) / truth.resolution).astype(np.int64)
    shape = truth.data.shape
    inside = (
        (cells[:, 0] >= 0)
        & (cells[:, 0] < shape[1])
        & (cells[:, 1] >= 0)
        & (cells[:, 1] < shape[0])
    )
    est = np.zeros(shape, dtype=bool)
    est[cells[inside, 1], cells[inside, 0]] = True
    true = surface_cells(truth)
    k = np.ones((2 * tolerance + 1,) * 2, dtype=bool)
    true_near = ndimage.binary_dilation(truth.occupied, structure=k)
    est_near = ndimage.binary_dilation(est, structure=k)
    tp = int(np.count_nonzero(est & true_near))
    fp = int(np.count_nonzero(est)) - tp + int(np.count_nonzero(~inside))
    fn = int(np.count_nonzero(true & ~est_near))
    n_true = int(np.count_nonzero(true))
    return {
        "map_precision": tp / (tp + fp) if tp + fp else 0.0,
        "map_recall": (n_true - fn) / n_true if n_true else 0.0,
        "map_iou": tp / (tp + fp + fn) if tp + fp + fn else 0.0,
    }
