"""Pictures: maps with trajectories, simulated worlds. Matplotlib, Agg backend, PNG.

Only this module, the CLI and the experiment reports draw.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import NDArray

from evoslam.io.mapfile import FREE, OCCUPIED, UNKNOWN, MapImage

MAX_PIXELS = 3000  # a map drawn larger than this a side is reduced by blocks first

Array = NDArray[np.float64]


def _extent(img: MapImage) -> list[float]:
    h, w = img.data.shape
    x0, y0 = img.origin
    return [x0, x0 + w * img.resolution, y0, y0 + h * img.resolution]


def shown(img: MapImage, most: int = MAX_PIXELS) -> tuple[NDArray[np.uint8], list[float]]:
    """The image reduced by whole blocks to at most ``most`` pixels a side (drawing a large
    map at full size costs gigabytes), each block showing its most telling cell: occupied
    before free before unknown (a wall one cell thick stays visible); and its extent."""
    data = img.data
    k = -(-max(data.shape) // most)
    if k <= 1:
        return data, _extent(img)
    rank = np.full(256, 3, np.uint8)  # anything else: least telling
    rank[[OCCUPIED, FREE, UNKNOWN]] = [0, 1, 2]
    back = np.array([OCCUPIED, FREE, UNKNOWN, UNKNOWN], np.uint8)
    rows, cols = -(-data.shape[0] // k) * k, -(-data.shape[1] // k) * k
    padded = np.full((rows, cols), 3, np.uint8)
    padded[: data.shape[0], : data.shape[1]] = rank[data]
    x0, y0 = img.origin
    r = k * img.resolution
    return back[padded.reshape(rows // k, k, cols // k, k).min(axis=(1, 3))], [
        x0,
        x0 + cols // k * r,
        y0,
        y0 + rows // k * r,
    ]


def _save(fig: plt.Figure, path: str | Path) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.png")
    fig.savefig(tmp, dpi=fig.dpi, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)


def _grey(
    ax: plt.Axes,
    data: NDArray[np.uint8],
    extent: list[float],
    interpolation: str | None,
    **kw: Any,
) -> None:
    """A map's grey levels, resampled to the figure's pixels as they are: through the colour
    map first they would be floating-point RGBA at the figure's size (72 MB for Intel's two
    panels against 31)."""
    ax.imshow(
        data,
        cmap="gray",
        vmin=0,
        vmax=255,
        interpolation_stage="data",
        origin="lower",
        extent=extent,
        interpolation=interpolation,
        **kw,
    )


def _finish(
    fig: plt.Figure,
    ax: plt.Axes,
    path: str | Path,
    xlabel: str,
    ylabel: str,
    title: str,
    loc: str = "best",
    legend_size: int = 8,
    title_size: int = 9,
) -> None:
    """Labels, grid, legend and title of a chart, then save it."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size, loc=loc)
    if title:
        ax.set_title(title, fontsize=title_size)
    _save(fig, path)


def _view(
    img: MapImage, paths: Sequence[Array], pad: float = 1.0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Lower-left and upper-right corners of the observed cells and the trajectories."""
    seen = img.data != UNKNOWN
    rows, cols = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
    if rows.size == 0:
        rows, cols = np.array([0, img.data.shape[0] - 1]), np.array([0, img.data.shape[1] - 1])
    lo = img.origin + np.array([cols.min(), rows.min()]) * img.resolution
    hi = img.origin + np.array([cols.max() + 1, rows.max() + 1]) * img.resolution
    for p in paths:
        lo = np.minimum(lo, p[:, :2].min(0))
        hi = np.maximum(hi, p[:, :2].max(0))
    return lo - pad, hi + pad


def _size(lo: NDArray[np.float64], hi: NDArray[np.float64], panels: int = 1) -> tuple[float, float]:
    w, h = hi - lo
    width = min(7.0 * panels, 14.0)
    return width, max(3.0, min(0.92 * width / panels * h / max(w, 1e-9) + 0.6, 12.0))


Panel = tuple[str, MapImage, Sequence[tuple[str, Array, str]]]


def plot_maps(path: str | Path, panels: Sequence[Panel]) -> None:
    """Maps side by side, each with its title and labelled trajectories
    ``(label, poses (N, ≥2), colour)``."""
    views = [_view(img, [p for _, p, _ in paths]) for _, img, paths in panels]
    lo = np.min([v[0] for v in views], axis=0)
    hi = np.max([v[1] for v in views], axis=0)
    fig, axes = plt.subplots(
        1, len(panels), figsize=_size(lo, hi, len(panels)), dpi=150, squeeze=False
    )
    for ax, (sub, img, paths) in zip(axes[0], panels, strict=True):
        data, extent = shown(img)
        _grey(ax, data, extent, "antialiased")
        for label, p, colour in paths:
            ax.plot(p[:, 0], p[:, 1], "-", color=colour, lw=1.0, label=label, alpha=0.9)
            ax.plot(p[0, 0], p[0, 1], "o", color=colour, ms=4)
        lo, hi = _view(img, [p for _, p, _ in paths])
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        if paths:
            ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal")
        ax.set_title(sub, fontsize=9)
    _save(fig, path)


def plot_map(
    path: str | Path, img: MapImage, paths: Sequence[tuple[str, Array, str]] = (), title: str = ""
) -> None:
    """One map with labelled trajectories."""
    plot_maps(path, [(title, img, paths)])


def plot_convergence(path: str | Path, history: Sequence[dict], title: str = "") -> None:
    """Best and mean fitness per generation (the thesis' convergence figures)."""
    gen = np.array([h["generation"] for h in history])
    fig, ax = plt.subplots(figsize=(6.4, 3.8), dpi=130)
    ax.plot(gen, [h["best"] for h in history], "-", color="tab:red", label="best")
    ax.plot(gen, [h["mean"] for h in history], "-", color="tab:blue", label="mean", alpha=0.8)
    ax.fill_between(
        gen,
        [h["worst"] for h in history],
        [h["best"] for h in history],
        color="tab:blue",
        alpha=0.12,
        label="worst … best",
    )
    _finish(fig, ax, path, "generation", "fitness", title, title_size=10)


def plot_world(
    path: str | Path,
    occupied: NDArray[np.bool_],
    resolution: float,
    origin: Array,
    truth: Array,
    odometry: Array | None = None,
    waypoints: Array | None = None,
    title: str = "",
) -> None:
    """A simulated world: walls and obstacles, the true path, the odometry, the waypoints."""
    img = MapImage(np.where(occupied, 0, 254).astype(np.uint8), resolution, origin)
    lo, hi = _view(img, [truth] + ([] if odometry is None else [odometry]))
    fig, ax = plt.subplots(figsize=_size(lo, hi), dpi=150)
    _grey(ax, img.data, _extent(img), "nearest")
    ax.plot(truth[:, 0], truth[:, 1], "-", color="tab:green", lw=1.2, label="true path")
    if odometry is not None:
        ax.plot(
            odometry[:, 0],
            odometry[:, 1],
            "-",
            color="tab:red",
            lw=0.9,
            alpha=0.8,
            label="odometry",
        )
    if waypoints is not None and len(waypoints):
        ax.plot(waypoints[:, 0], waypoints[:, 1], "x", color="tab:blue", ms=5, label="waypoints")
    ax.plot(truth[0, 0], truth[0, 1], "o", color="tab:green", ms=6)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    if title:
        ax.set_title(title, fontsize=10)
    _save(fig, path)


def plot_best_per_generation(
    path: str | Path,
    tests: Sequence[tuple[str, Sequence[Array]]],
    title: str = "",
    ylabel: str = "average best fitness",
) -> None:
    """Average best fitness per generation per test (the thesis' experiment figures).

    ``tests``: (label, [best fitness per generation of each run]). With one
    test, each run is drawn faintly behind the average.
    """
    fig, ax = plt.subplots(figsize=(6.8, 4.0), dpi=130)
    colours = plt.cm.viridis(np.linspace(0, 0.9, max(len(tests), 1)))
    for (label, runs), colour in zip(tests, colours, strict=True):
        n = min(len(r) for r in runs)
        stack = np.stack([r[:n] for r in runs])
        if len(tests) == 1:
            for r in stack:
                ax.plot(np.arange(n), r, "-", color="0.6", lw=0.7, alpha=0.6)
        ax.plot(
            np.arange(n), stack.mean(0), "-", color=colour, lw=1.6, label=f"{label} (n={len(runs)})"
        )
    _finish(fig, ax, path, "generation", ylabel, title, loc="lower right", legend_size=7)


def plot_fitness_vs_evaluations(
    path: str | Path, curves: dict[str, Sequence[Sequence[dict]]], title: str = ""
) -> None:
    """Best fitness against evaluations per method: median over runs and IQR band.

    ``curves``: method → per run its history rows (``evaluations``, ``best``). The
    particle filter's intermediate rows score partial paths, so only its final
    value is drawn (a marker with its IQR).
    """
    fig, ax = plt.subplots(figsize=(6.8, 4.0), dpi=130)
    colours = dict(zip(curves, plt.cm.tab10(np.arange(len(curves))), strict=True))
    for method, runs in curves.items():
        if not runs:
            continue
        if method == "pf":
            ev = np.median([r[-1]["evaluations"] for r in runs])
            q = np.percentile([r[-1]["best"] for r in runs], [25, 50, 75])
            ax.errorbar(
                [ev],
                [q[1]],
                yerr=[[q[1] - q[0]], [q[2] - q[1]]],
                fmt="o",
                color=colours[method],
                label=f"{method} (final, n={len(runs)})",
            )
            continue
        top = min(r[-1]["evaluations"] for r in runs)
        grid = np.linspace(min(r[0]["evaluations"] for r in runs), top, 200)
        ys = np.stack(
            [
                np.interp(
                    grid,
                    [h["evaluations"] for h in r],
                    np.maximum.accumulate([h["best"] for h in r]),
                )
                for r in runs
            ]
        )
        q = np.percentile(ys, [25, 50, 75], axis=0)
        ax.plot(grid, q[1], "-", color=colours[method], lw=1.5, label=f"{method} (n={len(runs)})")
        ax.fill_between(grid, q[0], q[2], color=colours[method], alpha=0.18)
    _finish(fig, ax, path, "fitness evaluations", "best fitness", title, loc="lower right")


def plot_scan_lines(path: str | Path, points: Array, segments: Array, title: str = "") -> None:
    """One scan's points (K, 2) and its extracted segments (M, ≥5: scan, x1, y1, x2, y2), laser
    frame (thesis figure 6.4)."""
    fig, ax = plt.subplots(figsize=(6.4, 5.2), dpi=130)
    ax.plot(points[:, 0], points[:, 1], ".", color="0.45", ms=3, label=f"{len(points)} points")
    colours = plt.cm.tab10(np.arange(max(len(segments), 1)) % 10)
    for s, c in zip(segments, colours, strict=False):
        ax.plot([s[1], s[3]], [s[2], s[4]], "-", color=c, lw=2.2)
    ax.plot([], [], "-", color="tab:blue", lw=2.2, label=f"{len(segments)} lines")
    ax.plot(0, 0, "^", color="k", ms=8, label="laser")
    ax.set_aspect("equal")
    _finish(fig, ax, path, "x [m] (forward)", "y [m] (left)", title, loc="upper right")


def plot_paths_and_profiles(
    path: str | Path,
    img: MapImage,
    truth: Array,
    paths: dict[str, Array],
    marks: Array,
    profiles: dict[str, Array],
    ylabel: str,
    title: str = "",
) -> None:
    """Left: the world with the true path (numbered at ``marks``, indices into it) and one
    path per label. Right: a profile per label against the mark number (its x axis)."""
    lo, hi = _view(img, [truth, *paths.values()])
    width, height = _size(lo, hi, panels=2)
    fig, (ax, bx) = plt.subplots(
        1, 2, figsize=(width, height), dpi=130, gridspec_kw={"width_ratios": [1.2, 1.0]}
    )
    _grey(ax, img.data, _extent(img), "nearest", alpha=0.5)
    ax.plot(truth[:, 0], truth[:, 1], "-", color="black", lw=1.4, label="true path")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for (label, p), c in zip(paths.items(), colours, strict=False):
        ax.plot(p[:, 0], p[:, 1], "-", color=c, lw=0.9, label=label)
    for k, i in enumerate(marks):
        if k % 5 == 0:
            ax.annotate(
                str(k),
                truth[i, :2],
                fontsize=7,
                color="black",
                xytext=(2, 2),
                textcoords="offset points",
            )
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=7, loc="upper right", framealpha=0.8)
    for (label, prof), c in zip(profiles.items(), colours, strict=False):
        bx.plot(np.arange(len(prof)), prof, "-", color=c, lw=1.2, label=label)
    if title:
        fig.suptitle(title, fontsize=9)
    _finish(fig, bx, path, "segment", ylabel, "", legend_size=7)


def track_breaks(poses: Array, lost: Sequence[int]) -> NDArray[np.bool_]:
    """Where a localisation's drawn track breaks: at each of the ``lost`` scans (lost or
    relocalised) and at a step over five times the run's median step (and over 1 m: a
    sparse log's scans are a metre apart)."""
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    typical = float(np.nanmedian(step)) if np.isfinite(step).any() else 0.0
    jump = np.r_[False, step > max(1.0, 5.0 * typical)]
    jump[[k for k in lost if 0 <= k < len(jump)]] = True
    return jump


def plot_localization(
    path: str | Path,
    img: MapImage,
    poses: Array,
    searching: NDArray[np.bool_],
    lost: Sequence[int],
    reference: Array | None = None,
    title: str = "",
) -> None:
    """A localisation run on its map: the estimate while the global search ran (dots) and
    while it tracked (line, broken where it jumped), where it was lost or relocalised
    (crosses), and a reference path if given."""
    ok = np.isfinite(poses).all(axis=1)
    paths = [] if reference is None else [reference]
    lo, hi = _view(img, [*paths, poses[ok]] if ok.any() else paths)
    fig, ax = plt.subplots(figsize=_size(lo, hi), dpi=150)
    data, extent = shown(img)
    _grey(ax, data, extent, None)  # matplotlib's default
    if reference is not None:
        ax.plot(reference[:, 0], reference[:, 1], "-", color="0.6", lw=2.5, label="reference")
    track = np.where(ok & ~searching, 1.0, np.nan)[:, None] * poses
    track[track_breaks(poses, lost)] = np.nan  # a relocalisation is not a path
    ax.plot(track[:, 0], track[:, 1], "-", color="tab:blue", lw=1.0, label="tracking")
    g = ok & searching
    if g.any():
        ax.plot(poses[g, 0], poses[g, 1], ".", color="tab:red", ms=3, label="global search")
    if len(lost):
        k = np.asarray(lost)
        ax.plot(poses[k, 0], poses[k, 1], "x", color="k", ms=7, label="lost / relocalised")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    _finish(fig, ax, path, "x [m]", "y [m]", title, loc="upper right", legend_size=7)
