"""The ``evoslam`` command line: info, run, eval, simulate, demo.

Thin: it parses flags, calls the library, prints tables. Every
:class:`~evoslam.errors.EvoslamError` becomes one ``error:`` line on stderr
and exit status 2 — never a traceback.
"""

from __future__ import annotations

import json
import math
import sys
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from evoslam import __version__
from evoslam.errors import ConfigError, EvoslamError, InputError, InputWarning

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  rich_markup_mode=None,
                  help="2D laser SLAM by evolutionary optimisation.")
out_console = Console()
err_console = Console(stderr=True)

LogOpt = Annotated[Path, typer.Argument(help="CARMEN log (.clf, .gz) or ROS bag (.bag, ROS 2 "
                                             "folder)", show_default=False)]
BeamsOpt = Annotated[str | None, typer.Option(help="FLASER beam angles: carmen (start at -90°) "
                                                   "or centered")]
LaserOpt = Annotated[str | None, typer.Option(help="CARMEN laser message to use, e.g. FLASER")]
MaxRangeOpt = Annotated[float | None, typer.Option(help="Maximum range [m] (no-return "
                                                        "readings); default from the log")]
ScanTopicOpt = Annotated[str | None, typer.Option(help="ROS bag LaserScan topic")]
OdomTopicOpt = Annotated[str | None, typer.Option(help="ROS bag Odometry topic")]


@contextmanager
def stage(text: str) -> Iterator[None]:
    """A spinner with elapsed time on stderr while a step runs (none when not a terminal)."""
    if not err_console.is_terminal:
        yield
        return
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(),
                  console=err_console, transient=True) as prog:
        prog.add_task(text, total=None)
        yield


def _log_options(beams: str | None, laser: str | None, max_range: float | None,
                 scan_topic: str | None, odom_topic: str | None) -> dict[str, Any]:
    if beams is not None and beams not in ("carmen", "centered"):
        raise ConfigError(f"--beams must be 'carmen' or 'centered', not {beams!r}")
    if max_range is not None and not max_range > 0:
        raise ConfigError(f"--max-range must be positive, not {max_range}")
    return {"beams": beams, "laser": laser, "max_range": max_range, "scan_topic": scan_topic,
            "odom_topic": odom_topic}


def _read(path: Path, opts: dict[str, Any]):
    from evoslam.io import read_log

    with stage(f"reading {path}"):
        return read_log(path, **opts)


@app.command()
def info(log: LogOpt, beams: BeamsOpt = None, laser: LaserOpt = None,
         max_range: MaxRangeOpt = None, scan_topic: ScanTopicOpt = None,
         odom_topic: OdomTopicOpt = None,
         as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object")] = False
         ) -> None:
    """Summarise a log: scans, beams, field of view, max range, duration, odometry path."""
    lg = _read(log, _log_options(beams, laser, max_range, scan_topic, odom_topic))
    valid = lg.valid_mask()
    # over every scan's own angles (NaN pads the short scans of a per-scan log)
    has_angles = lg.n_beams > 0 and not np.all(np.isnan(lg.angles))
    data = {
        "file": str(log),
        "scans": len(lg),
        "beams": lg.n_beams,
        "fov_deg": math.degrees(lg.field_of_view),
        "angle_min_deg": math.degrees(float(np.nanmin(lg.angles))) if has_angles else None,
        "angle_max_deg": math.degrees(float(np.nanmax(lg.angles))) if has_angles else None,
        "max_range_m": lg.max_range if math.isfinite(lg.max_range) else None,
        "per_scan_geometry": lg.per_scan_geometry,
        "valid_readings": _valid_share(lg, valid),
        "duration_s": lg.duration,
        "start_time": float(lg.times[0]),
        "odometry_samples": len(lg.odometry),
        "odometry_length_m": lg.odometry_length,
        "notes": lg.notes,
        "time_backwards": int(lg.backwards.size),
    }
    if as_json:
        out_console.print_json(json.dumps(data))
        return
    t = Table(title=str(log), show_header=False)
    t.add_row("scans", f"{data['scans']}")
    t.add_row("beams", f"{data['beams']}")
    fov = data["fov_deg"]
    span = (f" ({data['angle_min_deg']:.1f}° … {data['angle_max_deg']:.1f}°)" if has_angles
            else "")
    t.add_row("field of view", f"{fov:.1f}°{span}")
    mr = data["max_range_m"]
    t.add_row("max range", "none (no pile of no-returns)" if mr is None else f"{mr:g} m")
    t.add_row("valid readings", f"{100 * data['valid_readings']:.1f} %")
    t.add_row("duration", f"{data['duration_s']:.1f} s")
    t.add_row("odometry", f"{data['odometry_samples']} samples, "
                          f"{data['odometry_length_m']:.1f} m path")
    if data["time_backwards"]:
        t.add_row("time order", f"[red]{data['time_backwards']} scans stamped before an "
                                "earlier one[/red] (the online pipeline skips them, the path "
                                "pipeline's optimisers refuse the log, eval pairs by time)")
    for n in lg.notes:
        t.add_row("note", escape(n))
    out_console.print(t)


def _valid_share(lg: Any, valid: np.ndarray) -> float:
    """Share of the readings that are returns (a per-scan log's padding is no reading)."""
    if not lg.per_scan_geometry:
        return float(valid.mean()) if valid.size else 0.0
    total = int(lg.beam_counts().sum())
    return float(valid.sum()) / total if total else 0.0


@app.command()
def run(
    log: LogOpt,
    method: Annotated[str | None, typer.Option(
        help="Optimiser: hom (online default), ga, lbgaom, rmhc, odometry (path default); "
             "pf, de, es on the path pipeline")] = None,
    pipeline: Annotated[str | None, typer.Option(
        help="online (default: scan matching, submaps, loop closure, pose graph) or path "
             "(the thesis' whole-path optimisation)")] = None,
    out: Annotated[Path | None, typer.Option(help="Results folder [default: "
                                                  "results/<UTC time>/, results/latest]")] = None,
    config: Annotated[Path | None, typer.Option(help="TOML settings file")] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed", min=0)] = None,
    threads: Annotated[int | None, typer.Option(
        help="Cores to use [default: 0, all (NUMBA_NUM_THREADS); worker processes from "
             "3 cores up, or when given]")] = None,
    resolution: Annotated[float | None, typer.Option(help="Map resolution [m]")] = None,
    truth: Annotated[Path | None, typer.Option(help="True trajectory (TUM) [default: "
                                                    "truth.tum beside the log]")] = None,
    truth_map: Annotated[Path | None, typer.Option(help="True map (YAML) [default: "
                                                        "truth_map.yaml beside the log]")] = None,
    layer: Annotated[int | None, typer.Option(help="Map fitness: Layer 1 or 2")] = None,
    generations: Annotated[int | None, typer.Option(help="GA generations")] = None,
    population: Annotated[int | None, typer.Option(help="GA population size")] = None,
    p_crossover: Annotated[float | None, typer.Option(help="Crossover probability")] = None,
    p_mutation: Annotated[float | None, typer.Option(help="Mutation probability per gene")
                          ] = None,
    q: Annotated[int | None, typer.Option("--q", help="Tournament size")] = None,
    crossover: Annotated[str | None, typer.Option(help="uniform, one_point or two_point")
                         ] = None,
    segment_length: Annotated[float | None, typer.Option(help="Path segment length [m]")
                              ] = None,
    max_evaluations: Annotated[int | None, typer.Option(
        help="Evaluation budget of the path optimiser (equal-budget comparisons)")] = None,
    epsilon: Annotated[float | None, typer.Option(help="HOM: spread of the worst-ranked "
                                                       "individual [fraction of bound]")] = None,
    n_mutation: Annotated[int | None, typer.Option(help="HOM: particles per mutation")] = None,
    mutation: Annotated[str | None, typer.Option(help="LBGAOM mutation: gaussian or hom")
                        ] = None,
    beams: BeamsOpt = None, laser: LaserOpt = None, max_range: MaxRangeOpt = None,
    scan_topic: ScanTopicOpt = None, odom_topic: OdomTopicOpt = None,
) -> None:
    """Estimate the robot path of a log, map it, and write the results folder.

    Settings come from the defaults, then --config FILE (TOML, any subset of the
    sections log, grid, fitness, ga), then these flags.
    """
    from evoslam.config import RunConfig, load_config
    from evoslam.results import results_folder
    from evoslam.run import check_ready, find_truth, write_results
    from evoslam.run import run as run_log

    cfg = load_config(RunConfig, config, {
        "method": method, "pipeline": pipeline, "seed": seed, "threads": threads,
        "grid": {"resolution": resolution},
        "fitness": {"layer": layer},
        "ga": {"generations": generations, "population": population, "p_crossover": p_crossover,
               "p_mutation": p_mutation, "q": q, "crossover": crossover,
               "segment_length": segment_length, "max_evaluations": max_evaluations},
        "hom": {"epsilon": epsilon, "n_mutation": n_mutation},
        "lbgaom": {"mutation": mutation},
        "log": _log_options(beams, laser, max_range, scan_topic, odom_topic),
    })
    _check_used(cfg.pipeline, {
        "layer": layer, "generations": generations, "population": population,
        "p-crossover": p_crossover, "p-mutation": p_mutation, "q": q, "crossover": crossover,
        "segment-length": segment_length, "max-evaluations": max_evaluations,
        "epsilon": epsilon, "n-mutation": n_mutation, "mutation": mutation})
    lg = _read(log, cfg.log.model_dump())
    check_ready(lg, cfg)
    gt = find_truth(log, truth, truth_map)
    inputs = [p for p in (log, truth, truth_map, config) if p is not None]
    with results_folder(out, inputs=inputs) as folder:
        with generation_progress(cfg) as progress:
            res = run_log(lg, cfg, gt, progress)
        with stage("writing results"):
            write_results(folder, lg, res, cfg, gt)
    final = out if out is not None else Path("results/latest").resolve()
    for w in res.metrics.get("warnings", []):
        err_console.print(f"warning: {escape(w)}")
    _print_run_summary(res.metrics)
    out_console.print(f"results: {final}")


def _check_used(pipeline: str, path_flags: dict[str, object]) -> None:
    """Refuse the path optimiser's flags on the online pipeline, which would ignore them
    (its front-end and loop searches have their own settings, in the config's [online])."""
    given = [f"--{name}" for name, value in path_flags.items() if value is not None]
    if pipeline == "online" and given:
        from evoslam.errors import ConfigError

        raise ConfigError(
            f"{', '.join(given)}: {'a setting' if len(given) == 1 else 'settings'} of the path "
            "pipeline's optimiser, which the online pipeline does not use; add --pipeline "
            "path, or set the online search in --config FILE ([online] front_population, "
            "front_generations, loop_population, loop_generations)")


@contextmanager
def generation_progress(cfg: Any) -> Iterator[Any]:
    """A progress bar over generations with the best fitness and an ETA (none for odometry);
    for the online pipeline over scans, with scans per second and loop closures."""
    if not err_console.is_terminal or (cfg.method == "odometry" and cfg.pipeline == "path"):
        yield None
        return
    if cfg.pipeline == "online":
        with online_progress() as update:
            yield update
        return
    from evoslam.evolve.baselines import budget_of

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("best {task.fields[best]}"), TimeElapsedColumn(),
                  TimeRemainingColumn(), console=err_console, transient=True) as prog:
        budget = budget_of(cfg.ga)
        task = prog.add_task(f"{cfg.method} (Layer {cfg.fitness.layer}), evaluations",
                             total=budget, best="-")

        def update(gen: int, row: dict[str, Any]) -> None:
            prog.update(task, completed=min(row["evaluations"], budget),
                        best=f"{row['best']:.4f}")

        yield update


@contextmanager
def online_progress() -> Iterator[Any]:
    """Scans done of the log, scans per second, loop closures accepted."""
    with Progress(TextColumn("online SLAM"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[rate]} scans/s, {task.fields[loops]} loops"),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=err_console,
                  transient=True) as prog:
        task = prog.add_task("scans", total=None, rate="-", loops=0)

        def update(done: int, row: dict[str, Any]) -> None:
            prog.update(task, completed=done, total=row["total"],
                        rate=f"{row['scans_per_s']:.0f}", loops=row["loops"])

        yield update


def _print_run_summary(m: dict[str, Any]) -> None:
    t = Table(show_header=True)
    t.add_column("")
    t.add_column(m["method"])
    has_raw = "truth_odometry" in m or "fitness_odometry" in m
    if has_raw:
        t.add_column("raw odometry")
    t.add_row("scans", f"{m['scans']} ({m['beams']} beams)", *([""] if has_raw else []))
    if "fitness" in m:
        kind = "lines" if m["method"] == "lbgaom" else f"Layer {m['layer']}"
        t.add_row(f"fitness ({kind})", f"{m['fitness']['fitness']:.4f}",
                  f"{m['fitness_odometry']['fitness']:.4f}")
        t.add_row("evaluations", f"{m['evaluations']} ({m['ms_per_evaluation']:.2f} ms each)",
                  "")
    if "processed_scans" in m:
        t.add_row("processed scans", f"{m['processed_scans']} ({m['submaps']} submaps)",
                  *([""] if has_raw else []))
        t.add_row("loop closures", f"{m['loops_accepted']} accepted, "
                  f"{m['loops_rejected']} rejected", *([""] if has_raw else []))
        t.add_row("peak memory", f"{m['peak_memory_mb']:.0f} MB", *([""] if has_raw else []))
    t.add_row("wall time", f"{m['wall_s']:.2f} s", *([""] if has_raw else []))
    for k, v in m.get("truth", {}).items():
        if isinstance(v, float):
            raw = [f"{m['truth_odometry'][k]:.4f}"] if "truth_odometry" in m else []
            t.add_row(k, f"{v:.4f}", *raw)
    out_console.print(t)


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
    lg = read_log(result, beams=beams, pose_field="estimate") if not is_rosbag(result) else \
        read_log(result)
    if lg.backwards.size:  # the metrics pair poses by time: order does not matter to them
        warnings.warn(InputWarning(f"{result}: {lg.backwards.size} scans are stamped before "
                                   "an earlier one; poses are paired with the truth by time"),
                      stacklevel=2)
    return lg.times, lg.odom, image


@app.command("eval")
def eval_(
    result: Annotated[Path, typer.Argument(help="Results folder, CARMEN log or TUM file",
                                           show_default=False)],
    relations: Annotated[Path | None, typer.Option(help="Ground-truth relations file")] = None,
    odom: Annotated[Path | None, typer.Option(help="Log whose odometry carries estimates to "
                                                   "relation times")] = None,
    truth: Annotated[Path | None, typer.Option(help="True trajectory (TUM)")] = None,
    map_: Annotated[Path | None, typer.Option("--map", help="True map (map_server YAML) "
                                                "[default: truth_map.yaml beside --truth]")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object")] = False,
) -> None:
    """Evaluate a result against relations (Kümmerle et al.) or a true trajectory and map."""
    from evoslam import metrics
    from evoslam.io import read_log
    from evoslam.io.mapfile import read_map
    from evoslam.io.trajectory import read_tum

    if (relations is None) == (truth is None):
        raise ConfigError("give exactly one of --relations FILE or --truth TRUTH.tum")
    with stage(f"reading {result}"):
        times, poses, image = _load_estimate(result, None)
    if relations is not None:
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
        t.add_row("translation \\[m]", *(f"{m['trans_' + s]:.3f}" for s in
                                       ("mean", "std", "min", "max")))
        t.add_row("rotation \\[deg]", *(f"{m['rot_' + s]:.3f}" for s in
                                      ("mean", "std", "min", "max")))
        out_console.print(t)
        out_console.print(f"{m['n']} relations")
        return
    tr = read_tum(truth)
    m, align = metrics.trajectory_error(times, poses, tr.times, tr.poses)
    data = {"ate_rmse": m["ate_rmse"], "rpe_trans_mean": m["rpe_trans_mean"],
            "rpe_rot_mean": m["rpe_rot_mean"], "map_iou": None}
    beside = truth.parent / "truth_map.yaml"
    if map_ is None and image is not None and beside.exists():
        map_ = beside  # the simulator writes the true map beside the true trajectory
    if map_ is not None:
        if image is None:
            raise InputError("--map needs a results folder with map.yaml to compare", result)
        q = metrics.map_quality(image, read_map(map_), align)
        data.update(map_iou=q["map_iou"], map_precision=q["map_precision"],
                    map_recall=q["map_recall"])
    data["matched"] = m["matched"]
    if as_json:
        out_console.print_json(json.dumps(data))
        return
    t = Table(title=f"{result} vs {truth.name}", show_header=False)
    t.add_row("ATE RMSE \\[m]", f"{data['ate_rmse']:.4f}")
    t.add_row("RPE translation mean \\[m]", f"{data['rpe_trans_mean']:.4f}")
    t.add_row("RPE rotation mean \\[deg]", f"{data['rpe_rot_mean']:.4f}")
    if data["map_iou"] is not None:
        t.add_row("map precision / recall / IoU", f"{data['map_precision']:.3f} / "
                  f"{data['map_recall']:.3f} / {data['map_iou']:.3f}")
    t.add_row("matched poses", str(data["matched"]))
    out_console.print(t)


@app.command()
def simulate(
    world: Annotated[str, typer.Option(help="Built-in world name or a floor plan / PGM / PNG "
                                            "file")] = "thesis",
    seed: Annotated[int, typer.Option(help="Random seed", min=0)] = 1,
    out: Annotated[Path | None, typer.Option(help="Output folder")] = None,
    config: Annotated[Path | None, typer.Option(help="TOML simulator settings")] = None,
) -> None:
    """Simulate a robot with odometry and laser in a world (thesis chapter 3)."""
    from evoslam.results import results_folder
    from evoslam.simulate import write_simulation

    inputs = [p for p in (config, Path(world)) if p is not None and Path(p).exists()]
    with results_folder(out, inputs=inputs) as folder, stage(f"simulating {world}"):
        res = write_simulation(folder, world, seed, config)
    final = out if out is not None else Path("results/latest").resolve()
    out_console.print(f"simulated {res.log.source}: {len(res.log)} scans, "
                      f"{res.log.odometry_length:.1f} m odometry path")
    out_console.print(f"written: {final}/ (log.clf, truth.tum, truth_map.pgm, truth_map.yaml, "
                      "world.png)")


@app.command()
def demo(
    out: Annotated[Path | None, typer.Option(help="Output folder [default: results/<UTC "
                                                  "time>/]")] = None,
    seed: Annotated[int, typer.Option(help="Random seed", min=0)] = 1,
) -> None:
    """Simulate the thesis world, run the best available method, evaluate it against the truth."""
    from evoslam.config import RunConfig
    from evoslam.results import results_folder
    from evoslam.run import find_truth, write_results
    from evoslam.run import run as run_log
    from evoslam.simulate import write_simulation

    t0 = time.perf_counter()
    with results_folder(out) as folder:
        with stage("simulating the thesis world"):
            write_simulation(folder / "world", "thesis", seed, None, make_dir=True)
        from evoslam.io import read_log

        lg = read_log(folder / "world" / "log.clf")
        gt = find_truth(folder / "world" / "log.clf")
        rows = []
        for method in ("odometry", "ga"):
            cfg = RunConfig(pipeline="path", method=method, seed=seed)
            with generation_progress(cfg) as progress:
                res = run_log(lg, cfg, gt, progress)
                (folder / method).mkdir()
                write_results(folder / method, lg, res, cfg, gt)
            rows.append((method, res.metrics))
    final = out if out is not None else Path("results/latest").resolve()
    t = Table(title=f"evoslam demo: thesis world, seed {seed}")
    for c in ("method", "ATE RMSE \\[m]", "RPE \\[m]", "map IoU", "wall \\[s]"):
        t.add_column(c)
    for method, m in rows:
        tm = m["truth"]
        t.add_row(method, f"{tm['ate_rmse']:.3f}", f"{tm['rpe_trans_mean']:.4f}",
                  f"{tm['map_iou']:.3f}", f"{m['wall_s']:.2f}")
    out_console.print(t)
    folders = ", ".join(f"{r[0]}/" for r in rows)
    out_console.print(f"results: {final}/ (world/: simulated log and truth; {folders}: "
                      f"results folders) in {time.perf_counter() - t0:.1f} s")


@app.command()
def convert(
    log: LogOpt,
    out: Annotated[Path, typer.Argument(help="Output: .clf (CARMEN), .bag (ROS 1) or a folder "
                                             "name ending in _ros2 / with --ros2 (ROS 2)",
                                        show_default=False)],
    ros2: Annotated[bool, typer.Option("--ros2", help="Write a ROS 2 bag folder")] = False,
    beams: BeamsOpt = None, laser: LaserOpt = None, max_range: MaxRangeOpt = None,
    scan_topic: ScanTopicOpt = None, odom_topic: OdomTopicOpt = None,
) -> None:
    """Convert a log between CARMEN and ROS 1/2 bags (LaserScan + Odometry)."""
    from evoslam.io.carmen import write_carmen
    from evoslam.io.rosbag import write_bag

    lg = _read(log, _log_options(beams, laser, max_range, scan_topic, odom_topic))
    with stage(f"writing {out}"):
        if ros2 or out.name.endswith("_ros2"):
            write_bag(lg, out, version=2)
        elif out.suffix == ".bag":
            write_bag(lg, out, version=1)
        elif out.suffix in (".clf", ".log", ".txt"):
            write_carmen(out, lg, odometry=True, header=f"converted by evoslam from {log}")
        else:
            raise ConfigError(f"{out}: cannot tell the output format; use .clf, .bag or --ros2")
    out_console.print(f"wrote {out}: {len(lg)} scans of {lg.n_beams} beams")


@app.command()
def lines(
    log: LogOpt,
    scan: Annotated[int, typer.Option(help="Scan index (0-based)")] = 0,
    out: Annotated[Path, typer.Option(help="Output picture (PNG)")] = Path("lines.png"),
    beams: BeamsOpt = None, laser: LaserOpt = None, max_range: MaxRangeOpt = None,
    scan_topic: ScanTopicOpt = None, odom_topic: OdomTopicOpt = None,
) -> None:
    """Draw one scan with the lines split-and-merge extracts from it (thesis figure 6.4)."""
    import numpy as np

    from evoslam.lines import LineConfig, extract_lines
    from evoslam.plots import plot_scan_lines

    lg = _read(log, _log_options(beams, laser, max_range, scan_topic, odom_topic))
    if not 0 <= scan < len(lg):
        raise ConfigError(f"--scan {scan} is outside the log's {len(lg)} scans (0..{len(lg) - 1})")
    sub = lg.subset(np.array([scan]))
    segs = extract_lines(sub, LineConfig()).table
    r, a = sub.ranges[0], sub.scan_angles(0)
    ok = (r > 0) & (r < sub.max_range)
    pts = np.c_[r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])]
    plot_scan_lines(out, pts, segs, title=f"{log.name}, scan {scan}: split-and-merge")
    t = Table(title=f"{log.name} scan {scan}: {len(segs)} lines from {len(pts)} points")
    for c in ("line", "x1", "y1", "x2", "y2", "length", "r", "α [deg]", "points", "rms [m]"):
        t.add_column(c)
    for i, s in enumerate(segs):
        length = float(np.hypot(s[3] - s[1], s[4] - s[2]))
        t.add_row(str(i), *(f"{v:.3f}" for v in s[1:5]), f"{length:.3f}", f"{s[5]:.3f}",
                  f"{np.degrees(s[6]):.1f}", f"{int(s[7])}", f"{s[8]:.4f}")
    out_console.print(t)
    out_console.print(f"picture: {out}")


@app.command()
def experiment(
    file: Annotated[Path, typer.Argument(help="Experiment file (TOML)", show_default=False)],
    set_: Annotated[list[str] | None, typer.Option("--set", help="Override a key of the file, "
                                                   "KEY=VALUE (repeatable)")] = None,
    db: Annotated[Path | None, typer.Option(help="SQLite store [default: "
                                                 "results/experiments/<name>.db]")] = None,
    workers: Annotated[int | None, typer.Option(help="Local worker processes [default: all "
                                                     "cores]")] = None,
    scheduler: Annotated[str | None, typer.Option(help="Dask scheduler, e.g. "
                                                       "tcp://127.0.0.1:8786")] = None,
) -> None:
    """Run an experiment sweep; every run is stored as it finishes, re-running resumes."""
    from evoslam.experiments.runner import run_experiment
    from evoslam.experiments.spec import load_experiment
    from evoslam.experiments.store import Store

    exp = load_experiment(file, set_ or [])
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be ≥ 1, not {workers}")
    path = db or Path("results") / "experiments" / f"{exp.name}.db"
    store = Store(path)
    n_tests = len(exp.tests())
    err_console.print(f"{exp.name}: {n_tests} tests × {exp.runs} runs → {path}")
    try:
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("{task.fields[failed]} failed"), TimeElapsedColumn(),
                      TimeRemainingColumn(), console=err_console,
                      disable=not err_console.is_terminal) as prog:
            bar = prog.add_task("runs", total=n_tests * exp.runs, failed=0)
            done = len(store.finished(exp.name))
            prog.update(bar, completed=done)
            failed = 0

            def tick(result: dict[str, Any]) -> None:
                nonlocal failed
                failed += result["status"] != "ok"
                prog.update(bar, advance=1, failed=failed)

            counts = run_experiment(exp, store, workers, scheduler, tick)
    finally:
        store.close()
    out_console.print(f"{exp.name}: {counts['ok']} runs done, {counts['error']} failed, "
                      f"{counts['skipped']} already stored (of {counts['total']}); store: {path}")
    if counts["stale"]:
        sys.stderr.write(f"warning: {counts['stale']} stored runs were made with other settings "
                         f"than these (e.g. {counts['stale_example']}); they are kept — delete "
                         "them or use a new --db to re-run them\n")
    if counts["error"] and not counts["ok"] and not counts["skipped"]:
        raise EvoslamError(f"{exp.source}: every run failed ({counts['error']}); see "
                           f"`evoslam report {path}` for their errors")


@app.command()
def report(
    db: Annotated[Path, typer.Argument(help="SQLite store of experiments", show_default=False)],
    out: Annotated[Path, typer.Option(help="Output folder")] = Path("report"),
) -> None:
    """Write thesis-style tables and figures for every experiment in a store."""
    from evoslam.experiments.report import write_report

    if not db.exists():
        raise InputError("file not found", db)
    summaries = write_report(db, out)
    t = Table(title=f"{db} → {out}")
    for c in ("experiment", "tests", "runs", "failed", "best test (avg best fitness)"):
        t.add_column(c)
    for s in summaries:
        b = s["best"]
        t.add_row(s["name"], str(s["tests"]), str(s["runs"]), str(s["failed"]),
                  escape(f"{b['label']} ({b['mean']:.4f})") if b else "—")
    out_console.print(t)
    out_console.print(f"report: {out}/summary.md")


def _version(value: bool) -> None:
    if value:
        out_console.print(f"evoslam {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: Annotated[bool, typer.Option("--version", callback=_version,
                                                is_eager=True, help="Show the version")] = False
          ) -> None:
    """2D laser SLAM by evolutionary optimisation."""


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Input warnings are one line for the user; others keep Python's format."""
    if issubclass(category, InputWarning):
        sys.stderr.write(f"warning: {message}\n")
    else:
        _python_showwarning(message, category, filename, lineno, file, line)


_python_showwarning = warnings.showwarning


def _check_numbers(argv: list[str]) -> None:
    """Numeric options take plain ASCII numbers: click's int() / float() would also read
    ``1_80`` as 180 and non-ASCII digits as digits."""
    from evoslam.io.files import is_number

    cmd = getattr(typer.main.get_command(app), "commands", {}).get(argv[0]) if argv else None
    numeric: dict[str, str] = {}
    for p in getattr(cmd, "params", []):
        kind = getattr(getattr(p, "type_descriptor", None), "annotation", None)
        if getattr(p, "param_type_name", "") == "option" and kind in (int, float):
            for name in p.opts:
                numeric[name] = "integer" if kind is int else "float"
    for j, tok in enumerate(argv[1:], start=1):
        name, eq, value = tok.partition("=")
        if name not in numeric:
            continue
        if not eq:
            if j + 1 >= len(argv):
                continue
            value = argv[j + 1]
        ok = is_number(value) and (not numeric[name].startswith("integer")
                                    or value.lstrip("+-").isdigit())
        if not ok:
            what = "a whole number" if numeric[name].startswith("integer") else "a number"
            raise ConfigError(f"{name}: {value!r} is not {what} (plain digits, e.g. 180)")


def main() -> None:
    warnings.showwarning = _show_warning
    try:
        _check_numbers(sys.argv[1:])
        app()
    except EvoslamError as exc:
        sys.stderr.write(f"error: {exc}\n")
        sys.exit(2)
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)
    except np.linalg.LinAlgError as exc:  # degenerate input to alignment
        sys.stderr.write(f"error: {exc}\n")
        sys.exit(2)
    except (MemoryError, SystemError) as exc:  # numba wraps a MemoryError in a SystemError
        if not isinstance(exc, MemoryError) and not isinstance(exc.__cause__, MemoryError):
            raise
        sys.stderr.write("error: out of memory (a grid or a log larger than this machine "
                         "holds; try a coarser resolution)\n")
        sys.exit(2)


if __name__ == "__main__":
    main()
