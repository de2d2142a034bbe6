"""ROS 1 and ROS 2 bags <-> :class:`~evoslam.log.Log`, through the ``rosbags`` package.

Reading takes one ``sensor_msgs/LaserScan`` topic and odometry from a
``nav_msgs/Odometry`` topic or from ``/tf`` (odom -> base_link/base_footprint).
Decisions:

- Time: the header stamp (sec + nanosec, kept as integer nanoseconds until the
  end so epoch times lose nothing); a zero stamp falls back to the record time.
  Scans and odometry are sorted by time.
- Beams: angle_min + i * angle_increment; fov = |angle_max - angle_min|;
  max_range = range_max of the first scan. Messages that differ in angle_min,
  angle_increment or count give a log with per-scan geometry (one NaN-padded
  row of angles per scan, fov the largest); the writer writes each scan's own.
  NaN, inf and readings outside [range_min, range_max] become max_range (no
  return). The writer stores no-returns as +inf (REP 117).
- Odometry at a scan: linear in x, y and the unwrapped heading between
  samples; scans outside the odometry time span take the nearest sample
  (counted in ``log.notes``).
- Laser mounting: transforms from /tf_static (then /tf) chained from the scan's
  frame up to the base frame, reduced to (x, y, yaw); zeros when absent.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from evoslam import geometry
from evoslam.errors import InputError
from evoslam.limits import MAX_COORD, MAX_READING
from evoslam.log import Log, OdometryStream, geometry_note, pad_rows

LASERSCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
TF_TYPES = (TFMESSAGE, "tf/msg/tfMessage")  # old ROS 1 bags use tf/tfMessage, same layout
BASE_FRAMES = ("base_link", "base_footprint")
NS = 10**9


def rosbags_api(path: str | Path, verb: str) -> Any:
    try:
        import rosbags.highlevel
        import rosbags.rosbag1
        import rosbags.rosbag2
        import rosbags.typesys
    except ImportError as err:
        raise InputError(
            f"{verb} ROS bags needs the 'rosbags' package: pip install rosbags", path
        ) from err
    return rosbags


def bag_path(p: Path) -> Path:
    """What AnyReader opens: a .bag file, a ROS 2 directory or a bare .db3/.mcap."""
    if not p.exists():
        raise InputError("no such file or directory", p)
    if p.is_dir():
        if (p / "metadata.yaml").exists():
            return p
        raise InputError("not a ROS bag: a ROS 2 bag directory needs a metadata.yaml", p)
    if p.name == "metadata.yaml":
        return p.parent
    if p.suffix in (".db3", ".mcap"):
        return p.parent if (p.parent / "metadata.yaml").exists() else p
    if p.suffix == ".bag":
        with p.open("rb") as f:
            if f.read(13) != b"#ROSBAG V2.0\n":
                raise InputError("not a ROS 1 bag: the file does not start with '#ROSBAG V2.0'", p)
        return p
    raise InputError(
        "not a ROS bag: expected a .bag file, a ROS 2 bag directory "
        "(metadata.yaml with .db3 or .mcap) or a .db3/.mcap file",
        p,
    )


def _seconds(ns: list[int]) -> np.ndarray:
    a = np.asarray(ns, dtype=np.int64)
    return (a // NS).astype(np.float64) + (a % NS) * 1e-9


def _pose2d(position: Any, q: Any) -> tuple[float, float, float]:
    """x, y, yaw of a pose; the yaw is NaN for a quaternion far from unit length (e.g. all
    zeros, which has no heading), so that the checks of finite poses catch it."""
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    yaw = float(geometry.quaternion_to_yaw([q.x, q.y, q.z, q.w])) if 0.9 < norm < 1.1 else math.nan
    return (position.x, position.y, yaw)


def _check_pose(pose: Any, where: str, source: str) -> None:
    """A pose (x, y, yaw) from a bag must be finite, within ``MAX_COORD``, and have had a
    unit quaternion (:func:`_pose2d`'s NaN yaw otherwise); else an InputError naming it."""
    if not (all(math.isfinite(v) for v in pose) and max(abs(pose[0]), abs(pose[1])) <= MAX_COORD):
        raise InputError(
            f"{where} holds a NaN or infinite value, a coordinate beyond "
            f"{MAX_COORD:g} m or a quaternion that is not of unit length",
            source,
        )


def _listing(types: dict[str, str]) -> str:
    return ", ".join(f"{n} ({t})" for n, t in sorted(types.items())) or "none"


def _pick(types: dict[str, str], msgtype: str, wanted: str | None, flag: str) -> str:
    found = sorted(n for n, t in types.items() if t == msgtype)
    listing = ", ".join(found) or "none"
    if wanted is not None:
        if wanted not in types and "/" + wanted.lstrip("/") in types:
            wanted = "/" + wanted.lstrip("/")
        if types.get(wanted) == msgtype:
            return wanted
        problem = "is not in the bag" if wanted not in types else f"is {types[wanted]}"
        raise InputError(f"topic {wanted!r} {problem}; {msgtype} topics: {listing}")
    if len(found) == 1:
        return found[0]
    if not found:
        raise InputError(f"no {msgtype} topic; topics in the bag: {_listing(types)}")
    raise InputError(f"several {msgtype} topics: {listing}; choose one with {flag}")


def _mount(mounts: dict[str, tuple[str, Any]], laser: str, base: str) -> np.ndarray | None:
    """base -> laser pose, chaining parent links up from the laser frame."""
    pose, frame = np.zeros(3), laser
    for _ in range(64):  # bound: a tf tree with a cycle is corrupt
        if frame == base:
            return pose
        if frame not in mounts:
            return None
        frame, link = mounts[frame]
        pose = geometry.compose(link, pose)
    return None


def _check_scan(msg: Any, k: int, topic: str, source: str) -> None:
    """A LaserScan whose geometry can place its beams, or an InputError naming it."""
    where = f"message {k} of {topic}"

    def bad(what: str) -> InputError:
        return InputError(f"{where}: {what}", source)

    if len(msg.ranges) == 0:
        raise bad("a scan with no ranges, expected at least one beam")
    if not (math.isfinite(msg.range_max) and 0 < msg.range_max <= MAX_READING):
        raise bad(
            f"range_max is {msg.range_max}, expected a finite range in (0, {MAX_READING:g}] m"
        )
    if not (math.isfinite(msg.range_min) and 0 <= msg.range_min < msg.range_max):
        raise bad(
            f"range_min is {msg.range_min}, expected a finite range in "
            f"[0, range_max = {msg.range_max})"
        )
    if not (math.isfinite(msg.angle_increment) and msg.angle_increment != 0):
        raise bad(f"angle_increment is {msg.angle_increment}, expected a finite non-zero angle")
    if not (math.isfinite(msg.angle_min) and math.isfinite(msg.angle_max)):
        raise bad(
            f"angle_min / angle_max are {msg.angle_min} / {msg.angle_max}, expected finite angles"
        )


def read_bag(
    path: str | Path,
    scan_topic: str | None = None,
    odom_topic: str | None = None,
    odom_source: str = "auto",
    odom_frame: str | None = None,
    base_frame: str | None = None,
) -> Log:
    """Read a ROS 1 ``.bag`` or ROS 2 bag (directory, metadata.yaml, .db3, .mcap) as a Log.

    ``odom_source``: "topic" (nav_msgs/Odometry), "tf" (/tf, ``odom_frame`` ->
    ``base_frame``, default odom -> base_link or base_footprint) or "auto"
    (the Odometry topic when there is one, else /tf).
    """
    if odom_source not in ("auto", "topic", "tf"):
        raise InputError(f"odom_source must be 'auto', 'topic' or 'tf', not {odom_source!r}", path)
    rb = rosbags_api(path, "reading")
    try:
        bag = bag_path(Path(path))
        store = rb.typesys.get_typestore(rb.typesys.Stores.ROS2_HUMBLE)
        with rb.highlevel.AnyReader([bag], default_typestore=store) as reader:
            return _read(
                reader, str(path), scan_topic, odom_topic, odom_source, odom_frame, base_frame
            )
    except InputError as err:
        if err.path is None:
            raise InputError(err.message, path) from None
        raise
    except Exception as err:  # rosbags, sqlite, yaml, I/O: all mean an unreadable bag
        raise InputError(f"cannot read ROS bag: {' '.join(str(err).split())}", path) from err


def _read(
    reader: Any,
    source: str,
    scan_topic: str | None,
    odom_topic: str | None,
    odom_source: str,
    odom_frame: str | None,
    base_frame: str | None,
) -> Log:
    types = {name: info.msgtype for name, info in reader.topics.items()}
    scan = _pick(types, LASERSCAN, scan_topic, "--scan-topic")
    has_tf = types.get("/tf") in TF_TYPES
    odoms = [n for n, t in types.items() if t == ODOMETRY]
    use_tf = odom_source == "tf" or (odom_source == "auto" and odom_topic is None and not odoms)
    if use_tf and not has_tf:
        raise InputError(
            f"no odometry: no {ODOMETRY} topic and no /tf ({TFMESSAGE}); "
            f"topics in the bag: {_listing(types)}"
        )
    odom = None if use_tf else _pick(types, ODOMETRY, odom_topic, "--odom-topic")
    wanted = {scan, odom} | {t for t in ("/tf", "/tf_static") if types.get(t) in TF_TYPES}

    scan_ns: list[int] = []
    ranges: list[np.ndarray] = []
    geometry_of: list[tuple[float, float, float]] = []  # angle_min, increment, max per scan
    first: Any = None
    odo_ns: list[int] = []
    odo: list[tuple[float, float, float]] = []
    odo_child = ""
    tf_series: dict[tuple[str, str], list[tuple[int, tuple[float, float, float]]]] = {}
    static: dict[str, tuple[str, Any]] = {}
    unstamped = 0
    conns = [c for c in reader.connections if c.topic in wanted]
    for conn, rec_ns, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        if conn.topic in ("/tf", "/tf_static"):
            for tr in msg.transforms:
                ns = tr.header.stamp.sec * NS + tr.header.stamp.nanosec or rec_ns
                key = (tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"))
                pose = _pose2d(tr.transform.translation, tr.transform.rotation)
                if conn.topic == "/tf_static":
                    static[key[1]] = (key[0], pose)
                else:
                    tf_series.setdefault(key, []).append((ns, pose))
            continue
        ns = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
        unstamped += ns == 0
        ns = ns or rec_ns
        if conn.topic == odom:
            pose = _pose2d(msg.pose.pose.position, msg.pose.pose.orientation)
            _check_pose(pose, f"message {len(odo_ns) + 1} of {odom}: the pose", source)
            odo_ns.append(ns)
            odo.append(pose)
            odo_child = odo_child or msg.child_frame_id.lstrip("/")
            continue
        _check_scan(msg, len(scan_ns) + 1, scan, source)
        if first is None:
            first = msg
        scan_ns.append(ns)
        ranges.append(np.asarray(msg.ranges, dtype=np.float64))
        geometry_of.append((float(msg.angle_min), float(msg.angle_increment), float(msg.angle_max)))
    if first is None:
        raise InputError(f"topic {scan} has no messages")

    # each message states its own angles; the log is per-scan only when they differ
    per_scan = any(
        len(r) != len(ranges[0]) or g[:2] != geometry_of[0][:2]
        for r, g in zip(ranges, geometry_of, strict=True)
    )
    counts = [len(r) for r in ranges]
    beams = f"{min(counts)}–{max(counts)}" if min(counts) != max(counts) else f"{len(first.ranges)}"
    notes = [f"scans from {scan}: {len(ranges)} scans of {beams} beams"]
    odom_frame = (odom_frame or "odom").lstrip("/")
    base_frame = base_frame.lstrip("/") if base_frame else None
    if use_tf:
        base_choices = (base_frame,) if base_frame else BASE_FRAMES
        key = next(((odom_frame, b) for b in base_choices if (odom_frame, b) in tf_series), None)
        if key is None:
            pairs = ", ".join(f"{p}->{c}" for p, c in sorted(tf_series)) or "none"
            raise InputError(
                f"no odometry on /tf: no transform {odom_frame} -> "
                f"{' or '.join(base_choices)} (set odom_frame/base_frame); "
                f"transforms on /tf: {pairs}"
            )
        odo_ns = [ns for ns, _ in tf_series[key]]
        odo = [p for _, p in tf_series[key]]
        for j, pose in enumerate(odo):
            _check_pose(pose, f"transform {j + 1} of {key[0]} -> {key[1]} on /tf", source)
        base = key[1]
        notes.append(f"odometry from /tf {key[0]} -> {key[1]}: {len(odo)} samples")
    else:
        base = base_frame or odo_child or "base_link"
        notes.append(f"odometry from {odom}: {len(odo)} samples")
    if not odo:
        raise InputError(f"odometry {odom or '/tf'} has no messages")
    if unstamped:
        notes.append(f"{unstamped} messages with a zero header stamp: record time used")

    order = np.argsort(np.asarray(odo_ns, dtype=np.int64), kind="stable")
    stream = OdometryStream(_seconds(odo_ns)[order], np.asarray(odo, dtype=np.float64)[order])
    order = np.argsort(np.asarray(scan_ns, dtype=np.int64), kind="stable")
    times = _seconds(scan_ns)[order]
    if per_scan:
        r = pad_rows(ranges)[order]
        angles = pad_rows(
            [g[0] + np.arange(len(x)) * g[1] for x, g in zip(ranges, geometry_of, strict=True)]
        )[order]
        fov = max(abs(g[2] - g[0]) for g in geometry_of)
    else:
        r = np.stack(ranges)[order]
        angles = first.angle_min + np.arange(len(first.ranges)) * float(first.angle_increment)
        fov = abs(float(first.angle_max) - float(first.angle_min))
    max_range = float(first.range_max)
    bad = ~np.isfinite(r) | (r < first.range_min) | (r > first.range_max)
    if per_scan:
        bad &= ~np.isnan(angles)  # the padding of short scans stays NaN
    r[bad] = max_range
    if bad.any():
        notes.append(
            f"{int(bad.sum())} readings inf, NaN or outside [range_min, range_max]: "
            f"no return (max_range)"
        )
    outside = int(np.sum((times < stream.times[0]) | (times > stream.times[-1])))
    if outside:
        notes.append(
            f"{outside} scans outside the odometry time span: odometry clamped to "
            f"the nearest sample"
        )

    # /tf_static wins over /tf; old ROS 1 bags publish mountings on /tf only
    mounts = {c: (p, series[0][1]) for (p, c), series in tf_series.items()} | static
    laser = first.header.frame_id.lstrip("/")
    laser_pose = _mount(mounts, laser, base)
    if laser_pose is not None:
        _check_pose(laser_pose, f"the transform {base} -> {laser}", source)
    if laser_pose is None:
        notes.append(f"no transform {base} -> {laser} in /tf_static or /tf: laser pose zero")
        laser_pose = np.zeros(3)
    log = Log(
        times=times,
        ranges=r,
        angles=angles,
        odom=stream.interpolate(times),
        max_range=max_range,
        laser_pose=laser_pose,
        odometry=stream,
        source=source,
        fov=fov,
        notes=notes,
    )
    if per_scan:
        log.notes.append(geometry_note(log))
    return log
