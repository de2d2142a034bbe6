"""``evoslam eval``: a result against relations or a true path."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from evoslam.cli.common import (
    out_console,
    stage,
)
from evoslam.errors import ConfigError, InputError, InputWarning


def _load_estimate(result: Path, beams: str | None):
    """Times and poses of a results folder, a CARMEN log (its FLASER x y θ) or a TUM file."""
    from evoslam.io import is_rosbag, read_log
    from evoslam.io.mapfile import read_map
    from evoslam.io.trajectory import read_tum

    if not result.exists():
        raise InputError("file not found", result)
    image = None
    if result.is_dir() and not is_rosbag(result):
        tum = result / "trajectory.tum"
        if not tum.exists():
            raise InputError("not a results folder: trajectory.tum missing", result)
        if (result / "map.yaml").exists():
            image = read_map(result / "map.yaml")
        tr = read_tum(tum)
        return tr.times, tr.poses, image
    if result.suffix == ".tum" or result.name.endswith(".txt"):
        tr = read_tum(result)
        return tr.times, tr.poses, image
    lg = (
        read_log(result, beams=beams, pose_field="estimate")
        if not is_rosbag(result)
        else read_log(result)
    )
    if lg.backwards.size:  # the metrics pair poses by time: order does not matter to them
        warnings.warn(
            InputWarning(
                f"{result}: {lg.backwards.size} scans are stamped before "
                "an earlier one; poses are paired with the truth by time"
            ),
            stacklevel=2,
        )
    return lg.times, lg.odom, image


def eval_(
    result: Annotated[
        Path, typer.Argument(help="Results folder, CARMEN log or TUM file", show_default=False)
    ],
    relations: Annotated[Path | None, typer.Option(help="Ground-truth relations file")] = None,
    odom: Annotated[
        Path | None, typer.Option(help="Log whose odometry carries estimates to relation times")
    ] = None,
    truth: Annotated[Path | None, typer.Option(help="True trajectory (TUM)")] = None,
    map_: Annotated[
        Path | None,
        typer.Option(
            "--map", help="True map (map_server YAML) [default: truth_map.yaml beside --truth]"
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object")] = False,
) -> None:
    """Evaluate a result against relations (Kümmerle et al.) or a true trajectory and map."""
    from evoslam.datasets import resolve_log, resolve_relations

    if (relations is None) == (truth is None):
        raise ConfigError("give exactly one of --relations FILE or --truth TRUTH.tum")
    relations, odom = resolve_relations(relations), resolve_log(odom)  # or standard log names
    with stage(f"reading {result}"):
        times, poses, image = _load_estimate(result, None)
    if relations is not None:
        _against_relations(result, times, poses, relations, odom, as_json)
    else:
        assert truth is not None  # exactly one of the two was given
        _against_truth(result, times, poses, image, truth, map_, as_json)


def _against_relations(
    result: Path, times: Any, poses: Any, relations: Path, odom: Path | None, as_json: bool
) -> None:
    """The relations error of an estimate (Kümmerle et al.), printed."""
    from evoslam import metrics
    from evoslam.io import read_log

    rel = metrics.read_relations(relations)
    odometry = read_log(odom).odometry if odom is not None else None
    m: dict[str, Any] = metrics.relations_error(times, poses, rel, odometry)
    keys = ["trans_mean", "trans_std", "trans_min", "trans_max", "rot_mean", "rot_std", "n"]
    data = {k: m[k] for k in keys}
    if as_json:
        out_console.print_json(json.dumps(data))
        return
    t = Table(title=f"{result} vs {relations.name}")
    for c in ("", "mean", "std", "min", "max"):
        t.add_column(c)
    t.add_row(
        "translation \\[m]", *(f"{m['trans_' + s]:.3f}" for s in ("mean", "std", "min", "max"))
    )
    t.add_row("rotation \\[deg]", *(f"{m['rot_' + s]:.3f}" for s in ("mean", "std", "min", "max")))
    out_console.print(t)
    out_console.print(f"{m['n']} relations")


def _against_truth(
    result: Path,
    times: Any,
    poses: Any,
    image: Any,
    truth: Path,
    map_: Path | None,
    as_json: bool,
) -> None:
    """The trajectory error against a true trajectory, and the map's against a true map
    (given, or the simulator's beside the trajectory), printed."""
    from evoslam import metrics
    from evoslam.io.mapfile import read_map
    from evoslam.io.trajectory import read_tum

    tr = read_tum(truth)
    m, align = metrics.trajectory_error(times, poses, tr.times, tr.poses)
    data = {
        "ate_rmse": m["ate_rmse"],
        "rpe_trans_mean": m["rpe_trans_mean"],
        "rpe_rot_mean": m["rpe_rot_mean"],
        "map_iou": None,
    }
    from evoslam.simulate import TRUTH_MAP

    beside = truth.parent / TRUTH_MAP
    if map_ is None and image is not None and beside.exists():
        map_ = beside  # the simulator writes the true map beside the true trajectory
    if map_ is not None:
        if image is None:
            raise InputError("--map needs a results folder with map.yaml to compare", result)
        q = metrics.map_quality(image, read_map(map_), align)
        data.update(
            map_iou=q["map_iou"], map_precision=q["map_precision"], map_recall=q["map_recall"]
        )
    data["matched"] = m["matched"]
    if as_json:
        out_console.print_json(json.dumps(data))
        return
    t = Table(title=f"{result} vs {truth.name}", show_header=False)
    t.add_row("ATE RMSE \\[m]", f"{data['ate_rmse']:.4f}")
    t.add_row("RPE translation mean \\[m]", f"{data['rpe_trans_mean']:.4f}")
    t.add_row("RPE rotation mean \\[deg]", f"{data['rpe_rot_mean']:.4f}")
    if data["map_iou"] is not None:
        t.add_row(
            "map precision / recall / IoU",
            f"{data['map_precision']:.3f} / {data['map_recall']:.3f} / {data['map_iou']:.3f}",
        )
    t.add_row("matched poses", str(data["matched"]))
    out_console.print(t)
