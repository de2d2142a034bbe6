"""Readers and writers: CARMEN logs, ROS bags, maps (PGM+YAML, PNG), TUM trajectories.

:func:`read_log` guesses the loader from the path: a ``.bag`` file, a ROS 2
bag folder (or its ``metadata.yaml``/``.db3``/``.mcap``) goes to the ROS bag
reader, anything else is read as a CARMEN log (plain or gzip).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from evoslam.errors import InputError
from evoslam.log import Log

ROSBAG_SUFFIXES = (".bag", ".db3", ".mcap")


def is_rosbag(path: str | Path) -> bool:
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").exists()
    return p.suffix in ROSBAG_SUFFIXES or p.name == "metadata.yaml"


def read_log(path: str | Path, **options: Any) -> Log:
    """Read a laser log from a CARMEN file or a ROS 1/2 bag.

    Options go to the reader: for CARMEN ``laser``, ``beams``, ``max_range``;
    for bags ``scan_topic``, ``odom_topic``, ``odom_source``. ``laser`` on a bag and the
    topics on a CARMEN log are errors (``beams`` always has a value: a bag states its beam
    angles, so it does not apply there).
    """
    p = Path(path)
    if not p.exists():
        raise InputError("file not found", p)
    if is_rosbag(p):
        from evoslam.io.rosbag import read_bag

        opts = {
            k: options[k]
            for k in ("scan_topic", "odom_topic", "odom_source")
            if options.get(k) is not None
        }
        if options.get("laser") is not None:
            raise InputError(
                "is a ROS bag: --laser (log.laser) names a CARMEN message type; "
                "choose the bag's LaserScan topic with --scan-topic",
                p,
            )
        log = read_bag(p, **opts)
        if options.get("max_range") is not None:
            log.max_range = float(options["max_range"])
        return log
    from evoslam.io.carmen import read_carmen

    for key in ("scan_topic", "odom_topic"):
        if options.get(key) is not None:
            flag = "--" + key.replace("_", "-")
            raise InputError(
                f"is a CARMEN log, which has no topics: {flag} (log.{key}) "
                "applies to ROS bags only",
                p,
            )
    opts = {
        k: options[k]
        for k in ("laser", "beams", "max_range", "pose_field")
        if options.get(k) is not None
    }
    return read_carmen(p, **opts)
