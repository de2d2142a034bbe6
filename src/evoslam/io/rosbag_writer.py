"""ROS 1 and ROS 2 bags written from a :class:`~evoslam.log.Log`: LaserScan (each scan's own
geometry; no-returns as +inf, REP 117), odometry and the laser mounting on /tf_static (the
reader: :mod:`evoslam.io.rosbag`)."""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from evoslam import geometry
from evoslam.errors import InputError
from evoslam.io.rosbag import LASERSCAN, NS, ODOMETRY, TFMESSAGE, rosbags_api
from evoslam.limits import MAX_READING
from evoslam.log import Log

WRITE_TYPES = (
    "builtin_interfaces/msg/Time",
    "std_msgs/msg/Header",
    "geometry_msgs/msg/Point",
    "geometry_msgs/msg/Quaternion",
    "geometry_msgs/msg/Pose",
    "geometry_msgs/msg/PoseWithCovariance",
    "geometry_msgs/msg/Vector3",
    "geometry_msgs/msg/Twist",
    "geometry_msgs/msg/TwistWithCovariance",
    "geometry_msgs/msg/Transform",
    "geometry_msgs/msg/TransformStamped",
    LASERSCAN,
    ODOMETRY,
    TFMESSAGE,
)


def _to_ns(t: float) -> int:
    sec = math.floor(t)
    return sec * NS + round((t - sec) * 1e9)


def _scan_geometry(log: Log, path: Path) -> list[tuple[float, float, int]]:
    """angle_min, angle_increment and count of every scan's LaserScan (padding dropped)."""
    if not log.per_scan_geometry:
        b, a = log.n_beams, log.angles
        inc = float(a[-1] - a[0]) / (b - 1) if b > 1 else 0.0
        if np.max(np.abs(a - (a[0] + inc * np.arange(b)))) > 1e-6:
            raise InputError(
                "beam angles are not evenly spaced: a LaserScan cannot hold them", path
            )
        return [(float(a[0]), inc, b)] * len(log)
    out = []
    for i, b in enumerate(log.beam_counts()):
        a = log.angles[i, :b]
        inc = float(a[-1] - a[0]) / (b - 1) if b > 1 else 0.0
        a0 = float(a[0]) if b else 0.0
        if b > 2 and np.max(np.abs(a - (a0 + inc * np.arange(b)))) > 1e-6:
            raise InputError(
                f"the beam angles of scan {i} are not evenly spaced: a LaserScan cannot hold them",
                path,
            )
        out.append((a0, inc, int(b)))
    return out


def _range_max(log: Log) -> float:
    """The LaserScan's range_max: the log's maximum range, or — when the log states none
    (inf: a CARMEN FLASER log whose readings do not pile up at a no-return value) — the
    next float32 above its farthest return, so that every return reads back as one (ROS
    drops readings beyond range_max, evoslam's reader those at it too, and range_max must
    be finite), at most :data:`~evoslam.limits.MAX_READING` (a return of exactly that
    reads back as none)."""
    if log.max_range != math.inf:
        return float(log.max_range)
    top = np.float32(log.farthest_reading() or 0.5)  # every finite reading is a return
    return min(float(np.nextafter(top, np.float32(np.inf))), MAX_READING)


def write_bag(
    log: Log,
    path: str | Path,
    version: int = 1,
    scan_topic: str = "/scan",
    odom_topic: str | None = "/odom",
    laser_frame: str = "laser",
    tf: bool = False,
    odom_frame: str = "odom",
    base_frame: str = "base_link",
) -> Path:
    """Write ``log`` as a ROS 1 .bag (``version=1``) or ROS 2 sqlite3 bag directory (2).

    LaserScan on ``scan_topic`` at every scan; the odometry stream as
    nav_msgs/Odometry on ``odom_topic`` (none when None), or as /tf
    ``odom_frame`` -> ``base_frame`` when ``tf``; the laser mounting on
    /tf_static. Written beside ``path`` and renamed, so a failure leaves no bag.
    """
    rb = rosbags_api(path, "writing")
    path = Path(path)
    if version not in (1, 2):
        raise InputError(f"bag version must be 1 or 2, not {version!r}", path)
    if version == 1 and path.suffix != ".bag":
        raise InputError("a ROS 1 bag must be named *.bag", path)
    if path.is_dir() and not (path / "metadata.yaml").exists():
        raise InputError("exists and is not a ROS 2 bag: not overwriting", path)
    if len(log) == 0:
        raise InputError("the log has no scans to write", path)
    geometry_of = _scan_geometry(log, path)

    ts_mod = rb.typesys
    ros1 = version == 1
    ts = ts_mod.get_typestore(ts_mod.Stores.ROS1_NOETIC if ros1 else ts_mod.Stores.ROS2_HUMBLE)
    if ros1:  # the Noetic store lacks tf2_msgs
        ts.register(
            ts_mod.get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TFMESSAGE)
        )
    T = {name.rsplit("/", 1)[-1]: ts.types[name] for name in WRITE_TYPES}

    def header(ns: int, frame: str) -> Any:
        stamp = T["Time"](sec=ns // NS, nanosec=ns % NS)
        return T["Header"](stamp=stamp, frame_id=frame, **({"seq": 0} if ros1 else {}))

    def transform(ns: int, parent: str, child: str, p: np.ndarray) -> Any:
        q = T["Quaternion"](*geometry.yaw_to_quaternion(p[2]))
        tr = T["Transform"](translation=T["Vector3"](p[0], p[1], 0.0), rotation=q)
        return T["TFMessage"](
            transforms=[
                T["TransformStamped"](header=header(ns, parent), child_frame_id=child, transform=tr)
            ]
        )

    msgs: list[tuple[int, str, str, Any]] = []
    valid = log.valid_mask()
    range_max = _range_max(log)
    for t, r, ok, (a0, inc, b) in zip(log.times, log.ranges, valid, geometry_of, strict=True):
        ns = _to_ns(float(t))
        msgs.append(
            (
                ns,
                scan_topic,
                LASERSCAN,
                T["LaserScan"](
                    header=header(ns, laser_frame),
                    angle_min=a0,
                    angle_max=a0 + inc * (b - 1),
                    angle_increment=inc,
                    time_increment=0.0,
                    scan_time=0.0,
                    range_min=0.0,
                    range_max=range_max,
                    ranges=np.where(ok, r, np.inf)[:b].astype(np.float32),
                    intensities=np.zeros(0, np.float32),
                ),
            )
        )
    assert log.odometry is not None
    for t, p in zip(log.odometry.times, log.odometry.poses, strict=True):
        ns = _to_ns(float(t))
        if tf:
            msgs.append((ns, "/tf", TFMESSAGE, transform(ns, odom_frame, base_frame, p)))
        elif odom_topic is not None:
            q = T["Quaternion"](*geometry.yaw_to_quaternion(p[2]))
            pose = T["Pose"](position=T["Point"](p[0], p[1], 0.0), orientation=q)
            zero = T["Vector3"](0.0, 0.0, 0.0)
            msgs.append(
                (
                    ns,
                    odom_topic,
                    ODOMETRY,
                    T["Odometry"](
                        header=header(ns, odom_frame),
                        child_frame_id=base_frame,
                        pose=T["PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                        twist=T["TwistWithCovariance"](
                            twist=T["Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
                        ),
                    ),
                )
            )
    t0 = min(m[0] for m in msgs)
    msgs.append(
        (
            t0,
            "/tf_static",
            TFMESSAGE,
            transform(t0, base_frame, laser_frame, np.asarray(log.laser_pose)),
        )
    )

    tmpdir = path.parent / f".{path.name}.{os.getpid()}.tmp"
    shutil.rmtree(tmpdir, ignore_errors=True)
    try:
        tmpdir.mkdir(parents=True)
        tmp = tmpdir / path.name
        serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
        writer = rb.rosbag1.Writer(tmp) if ros1 else rb.rosbag2.Writer(tmp, version=9)
        with writer:
            conns: dict[str, Any] = {}
            for ns, topic, msgtype, msg in sorted(msgs, key=lambda m: m[0]):
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
                writer.write(conns[topic], ns, serialize(msg, msgtype))
        if path.is_dir():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except Exception as err:  # rosbags or I/O: report as a bad output path, not a traceback
        raise InputError(f"cannot write ROS bag: {err}", path) from err
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    return path
