"""A run as an MCAP file with Foxglove's schemas, to scrub through in Foxglove.

Channels (log times are the log's own scan times):

``/scan``          foxglove.LaserScan, one per scan, in the robot's frame ``base_link`` (the
                   laser's mount as the scan's pose);
``/tf``            foxglove.FrameTransform ``map`` → ``base_link``, one per scan: the
                   estimated pose, so every scan is drawn where the run put it;
``/loop_closures`` foxglove.SceneUpdate, one per closure the graph took, when it took it: a
                   line between the two scans' estimated positions (injected false ones red);
``/trajectory``    foxglove.PosesInFrame, the whole estimated path, at the last scan;
``/odometry``      foxglove.PosesInFrame, raw odometry's path, at the last scan;
``/map``           foxglove.Grid, the final occupancy map (its PGM values: 0 occupied, 254
                   free, 205 unknown), at the last scan.

The file is written beside its target and moved into place when complete. Writing needs
the Foxglove SDK (``pip install 'evoslam[replay]'``).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam.errors import ConfigError, InputError
from evoslam.io.mapfile import MapImage
from evoslam.log import Log

Array = NDArray[np.float64]
TOPICS = ("/scan", "/tf", "/loop_closures", "/trajectory", "/odometry", "/map")


def _sdk(flag: str = "--record") -> tuple[Any, Any, Any]:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            import foxglove
            import foxglove.channels as channels
            import foxglove.messages as messages
    except ImportError:
        raise ConfigError(f"{flag} needs the Foxglove SDK: pip install 'evoslam[replay]'") from None
    return foxglove, channels, messages


# Foxglove messages of a run, for the recording and the live view (``m``: foxglove.messages)


def stamp(m: Any, t: float) -> Any:
    ns = _ns(t)
    return m.Timestamp(sec=ns // 10**9, nsec=ns % 10**9)


def turn(m: Any, theta: float) -> Any:
    h = 0.5 * theta
    return m.Quaternion(x=0.0, y=0.0, z=float(np.sin(h)), w=float(np.cos(h)))


def pose3(m: Any, p: Array) -> Any:
    return m.Pose(
        position=m.Vector3(x=float(p[0]), y=float(p[1]), z=0.0), orientation=turn(m, float(p[2]))
    )


def transform(m: Any, t: float, pose: Array) -> Any:
    """``map`` → ``base_link`` at ``pose``."""
    return m.FrameTransform(
        timestamp=stamp(m, t),
        parent_frame_id="map",
        child_frame_id="base_link",
        translation=m.Vector3(x=float(pose[0]), y=float(pose[1]), z=0.0),
        rotation=turn(m, float(pose[2])),
    )


def laser_scan(
    m: Any, t: float, ranges: Array, angles: Array, max_range: float, mount: Array
) -> Any:
    """One scan in ``base_link``: returns only (no-returns and invalid readings NaN)."""
    r = np.asarray(ranges, dtype=np.float64)
    ok = np.isfinite(angles)
    rr = np.where((r > 0) & (r < max_range), r, np.nan)[ok]
    a = angles[ok]
    return m.LaserScan(
        timestamp=stamp(m, t),
        frame_id="base_link",
        pose=pose3(m, mount),
        start_angle=float(a[0]) if a.size else 0.0,
        end_angle=float(a[-1]) if a.size else 0.0,
        ranges=rr.tolist(),
        intensities=[],
    )


def closure_line(m: Any, t: float, ends: Array, false: bool, n: int) -> Any:
    """A loop closure as a line between two positions (``ends``: (2, 2)); injected false
    ones red."""
    line = m.LinePrimitive(
        type=m.LinePrimitiveLineType.LineList,
        thickness=0.05,
        points=[m.Point3(x=float(p[0]), y=float(p[1]), z=0.05) for p in ends],
        color=m.Color(r=1.0, g=0.1, b=0.1, a=1.0) if false else m.Color(r=0.1, g=0.8, b=0.2, a=0.8),
    )
    entity = m.SceneEntity(timestamp=stamp(m, t), frame_id="map", id=f"loop-{n}", lines=[line])
    return m.SceneUpdate(entities=[entity])


def poses_in_frame(m: Any, t: float, poses: Array) -> Any:
    return m.PosesInFrame(timestamp=stamp(m, t), frame_id="map", poses=[pose3(m, p) for p in poses])


def grid(m: Any, t: float, image: MapImage) -> Any:
    """The map's PGM values (0 occupied, 254 free, 205 unknown) as a foxglove.Grid."""
    cols = image.data.shape[1]
    return m.Grid(
        timestamp=stamp(m, t),
        frame_id="map",
        pose=pose3(m, np.array([image.origin[0], image.origin[1], 0.0])),
        column_count=cols,
        cell_size=m.Vector2(x=image.resolution, y=image.resolution),
        row_stride=cols,
        cell_stride=1,
        fields=[
            m.PackedElementField(
                name="occupancy", offset=0, type=m.PackedElementFieldNumericType.Uint8
            )
        ],
        data=np.ascontiguousarray(image.data, dtype=np.uint8).tobytes(),
    )


def check_record(path: Path, inputs: Sequence[Path] = ()) -> None:
    """Refuse, before any work, a recording that cannot be written: no SDK, a folder, a
    missing parent folder, one of the run's ``inputs`` (it would be overwritten)."""
    _sdk()
    if any(p.exists() and path.exists() and path.samefile(p) for p in inputs):
        raise InputError("is an input of this run; --record writes a new file", path)
    if path.is_dir():
        raise InputError("is a folder; --record takes a file to write (e.g. run.mcap)", path)
    if not path.parent.is_dir():
        raise InputError(f"its folder {path.parent} does not exist", path)


def _ns(t: float) -> int:
    return max(0, round(t * 1e9))


def write_mcap(
    path: Path,
    log: Log,
    poses: Array,
    image: MapImage,
    closures: Sequence[tuple[int, int, int, bool]] = (),
) -> dict[str, int]:
    """Write the run (``poses`` of every scan of ``log``, its map, the closures by scan
    index: see :class:`evoslam.outcome.OnlineRun`) to ``path``; returns the messages per
    topic."""
    foxglove, ch, m = _sdk()
    ctx = foxglove.Context()
    tmp = path.with_name(f".{path.name}.part-{os.getpid()}")
    counts = dict.fromkeys(TOPICS, 0)

    try:
        writer = foxglove.open_mcap(tmp, allow_overwrite=True, context=ctx)
        try:
            scan_ch = ch.LaserScanChannel("/scan", context=ctx)
            tf_ch = ch.FrameTransformChannel("/tf", context=ctx)
            loop_ch = ch.SceneUpdateChannel("/loop_closures", context=ctx)
            traj_ch = ch.PosesInFrameChannel("/trajectory", context=ctx)
            odom_ch = ch.PosesInFrameChannel("/odometry", context=ctx)
            map_ch = ch.GridChannel("/map", context=ctx)
            by_scan: dict[int, list[tuple[int, int, bool]]] = {}
            for i, k, at, false in closures:
                by_scan.setdefault(at, []).append((i, k, false))
            n_loop = 0
            for s in range(len(log)):
                t = float(log.times[s])
                tf_ch.log(transform(m, t, poses[s]), log_time=_ns(t))
                scan_ch.log(
                    laser_scan(
                        m, t, log.ranges[s], log.scan_angles(s), log.max_range, log.laser_pose
                    ),
                    log_time=_ns(t),
                )
                counts["/tf"] += 1
                counts["/scan"] += 1
                for i, k, false in by_scan.get(s, []):
                    loop_ch.log(
                        closure_line(m, t, poses[[i, k], :2], false, n_loop), log_time=_ns(t)
                    )
                    n_loop += 1
                    counts["/loop_closures"] += 1
            t_end = float(log.times[-1])
            traj_ch.log(poses_in_frame(m, t_end, poses), log_time=_ns(t_end))
            odom_ch.log(poses_in_frame(m, t_end, log.odom), log_time=_ns(t_end))
            counts["/trajectory"] = counts["/odometry"] = 1
            map_ch.log(grid(m, t_end, image), log_time=_ns(t_end))
            counts["/map"] = 1
        finally:
            writer.close()
        os.replace(tmp, path)
    except OSError as exc:
        raise InputError(f"cannot write the recording ({exc.strerror or exc})", path) from None
    except RuntimeError as exc:  # the SDK's own I/O errors (FoxgloveError), e.g. a full disk
        raise InputError(f"cannot write the recording ({exc})", path) from None
    finally:
        if tmp.exists():
            tmp.unlink()
    return counts
