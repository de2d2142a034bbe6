"""``evoslam run``: a log to a results folder; the flags checked against what the run reads."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from evoslam.cli.common import (
    BeamsOpt,
    LaserOpt,
    LogOpt,
    MaxRangeOpt,
    OdomTopicOpt,
    ScanTopicOpt,
    err_console,
    log_options,
    out_console,
    read_input,
    stage,
)
from evoslam.errors import ConfigError
from evoslam.outcome import RunMetrics


def run(
    log: LogOpt,
    method: Annotated[
        str | None,
        typer.Option(
            help="Optimiser: hom (online default), ga, lbgaom, rmhc, odometry (path default); "
            "pf, de, es on the path pipeline"
        ),
    ] = None,
    pipeline: Annotated[
        str | None,
        typer.Option(
            help="online (default: scan matching, submaps, loop closure, pose graph) or path "
            "(the thesis' whole-path optimisation)"
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(help="Results folder [default: results/<UTC time>/, results/latest]"),
    ] = None,
    config: Annotated[Path | None, typer.Option(help="TOML settings file")] = None,
    record: Annotated[
        Path | None,
        typer.Option(
            help="Also write the run as MCAP (Foxglove schemas: scans in their estimated "
            "frames, trajectory, loop closures, map) to scrub through in Foxglove"
        ),
    ] = None,
    realtime: Annotated[
        float | None,
        typer.Option(
            help="Replay the log at its own pace, RATE times faster (1: real time), scan by "
            "scan through the live mapper: latencies and dropped scans in metrics.json",
            metavar="RATE",
        ),
    ] = None,
    live: Annotated[
        int | None,
        typer.Option(
            help="Serve the run as it happens over the Foxglove WebSocket protocol on "
            "127.0.0.1:PORT (0: any free port): scans, poses, loop closures, the map",
            metavar="PORT",
        ),
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Random seed", min=0)] = None,
    threads: Annotated[
        int | None,
        typer.Option(
            help="Cores to use [default: 0, all (NUMBA_NUM_THREADS); worker processes from "
            "2 cores up]"
        ),
    ] = None,
    resolution: Annotated[float | None, typer.Option(help="Map resolution [m]")] = None,
    truth: Annotated[
        Path | None, typer.Option(help="True trajectory (TUM) [default: truth.tum beside the log]")
    ] = None,
    truth_map: Annotated[
        Path | None, typer.Option(help="True map (YAML) [default: truth_map.yaml beside the log]")
    ] = None,
    layer: Annotated[int | None, typer.Option(help="Map fitness: Layer 1 or 2")] = None,
    generations: Annotated[int | None, typer.Option(help="GA generations")] = None,
    population: Annotated[int | None, typer.Option(help="GA population size")] = None,
    p_crossover: Annotated[float | None, typer.Option(help="Crossover probability")] = None,
    p_mutation: Annotated[float | None, typer.Option(help="Mutation probability per gene")] = None,
    q: Annotated[int | None, typer.Option("--q", help="Tournament size")] = None,
    crossover: Annotated[str | None, typer.Option(help="uniform, one_point or two_point")] = None,
    segment_length: Annotated[float | None, typer.Option(help="Path segment length [m]")] = None,
    max_evaluations: Annotated[
        int | None,
        typer.Option(help="Evaluation budget of the path optimiser (equal-budget comparisons)"),
    ] = None,
    epsilon: Annotated[
        float | None,
        typer.Option(help="HOM: spread of the worst-ranked individual [fraction of bound]"),
    ] = None,
    n_mutation: Annotated[int | None, typer.Option(help="HOM: particles per mutation")] = None,
    mutation: Annotated[str | None, typer.Option(help="LBGAOM mutation: gaussian or hom")] = None,
    beams: BeamsOpt = None,
    laser: LaserOpt = None,
    max_range: MaxRangeOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
) -> None:
    """Estimate the robot path of a log, map it, and write the results folder.

    Settings come from the defaults, then --config FILE (TOML, any subset of the
    sections; see docs/usage.md), then these flags.
    """
    from evoslam.config import RunConfig, load_config

    cfg = load_config(
        RunConfig,
        config,
        {
            "method": method,
            "pipeline": pipeline,
            "seed": seed,
            "threads": threads,
            "grid": {"resolution": resolution},
            "fitness": {"layer": layer},
            "ga": {
                "generations": generations,
                "population": population,
                "p_crossover": p_crossover,
                "p_mutation": p_mutation,
                "q": q,
                "crossover": crossover,
            },
            "chromosome": {"segment_length": segment_length},
            "budget": {"max_evaluations": max_evaluations},
            "hom": {"epsilon": epsilon, "n_mutation": n_mutation},
            "lbgaom": {"mutation": mutation},
            "log": log_options(beams, laser, max_range, scan_topic, odom_topic),
        },
    )
    _check_used(
        cfg,
        config,
        {
            "layer": ("fitness.layer", layer),
            "generations": ("ga.generations", generations),
            "population": ("ga.population", population),
            "p-crossover": ("ga.p_crossover", p_crossover),
            "p-mutation": ("ga.p_mutation", p_mutation),
            "q": ("ga.q", q),
            "crossover": ("ga.crossover", crossover),
            "segment-length": ("chromosome.segment_length", segment_length),
            "max-evaluations": ("budget.max_evaluations", max_evaluations),
            "epsilon": ("hom.epsilon", epsilon),
            "n-mutation": ("hom.n_mutation", n_mutation),
            "mutation": ("lbgaom.mutation", mutation),
        },
    )
    if realtime is not None and not 0 < realtime <= 1e6:
        raise ConfigError(f"--realtime {realtime:g}: expected a speed-up in (0, 1e6]")
    for flag, given in (("--realtime", realtime), ("--live", live)):
        if given is not None and cfg.pipeline != "online":
            raise ConfigError(f"{flag} feeds the log through the online pipeline's mapper")
    if record is not None:
        from evoslam.io.mcap_writer import check_record

        check_record(record, [p for p in (log, truth, truth_map, config) if p is not None])
    with ExitStack() as stack:
        view = None
        if live is not None:  # the port and the SDK before any work
            from evoslam.io.live import LiveView

            view = LiveView(live)
            stack.callback(view.close)
        res = _mapped(log, cfg, truth, truth_map, config, out, realtime, view)
    if record is not None:
        from evoslam.io.mcap_writer import write_mcap

        with stage(f"recording {record}"):
            closures = res.metrics.online.closures if res.metrics.online else []
            write_mcap(record, res.log, res.poses, res.map, closures)  # the scans it took
    final = out if out is not None else Path("results/latest").resolve()
    for w in res.metrics.warnings:
        err_console.print(f"warning: {escape(w)}")
    _print_run_summary(res.metrics)
    out_console.print(f"results: {final}")


def _mapped(
    log: Path,
    cfg: Any,
    truth: Path | None,
    truth_map: Path | None,
    config: Path | None,
    out: Path | None,
    realtime: float | None,
    view: Any,
) -> Any:
    """Read, check, run (batch, replayed, or live with ``view``) and write the results."""
    from evoslam.api import replay, slam
    from evoslam.results import results_folder
    from evoslam.run import check_ready
    from evoslam.truth import find_truth

    lg = read_input(log, cfg.log.model_dump())
    check_ready(lg, cfg)
    gt = find_truth(log, truth, truth_map)
    inputs = [p for p in (log, truth, truth_map, config) if p is not None]
    with results_folder(out, inputs=inputs) as folder:
        if view is not None:
            err_console.print(
                f"live view: {view.url} (Foxglove: Open connection → Foxglove WebSocket)"
            )
            pace = f" at {realtime:g}× the log's pace" if realtime else ""
            with stage("mapping live" + pace):
                res = replay(lg, cfg, realtime, gt, watch=view.scan)
            try:
                view.finish(res)  # the final path and map
            except Exception as exc:  # the view is a picture: the run's results stand
                err_console.print(f"warning: the live view's last messages: {escape(str(exc))}")
        elif realtime is not None:
            with stage(f"replaying at {realtime:g}× the log's pace"):
                res = replay(lg, cfg, realtime, gt)  # the live mapper, fed as a robot would
        else:
            with generation_progress(cfg) as progress:
                res = slam(lg, cfg, gt, progress)  # the Python API's run (evoslam.api)
        with stage("writing results"):
            res.write(folder)
    return res


def _check_used(cfg: Any, config: Path | None, flags: dict[str, tuple[str, object]]) -> None:
    """Refuse what the run would ignore: flags (name: setting, value) of settings the
    pipeline and method do not read (exit 2, naming them), and such settings of the
    ``--config`` file that differ from their defaults (a results folder's own config.toml
    passes)."""
    from evoslam.config import read_toml, reads, unused_settings, used_sections

    used = used_sections(cfg)
    given = [
        f"--{name}"
        for name, (key, value) in flags.items()
        if value is not None and not reads(cfg, key, used)
    ]
    in_file = unused_settings(cfg, read_toml(config)) if config is not None else []
    if not given and not in_file:
        return
    what = (
        f"{cfg.method} on the {cfg.pipeline} pipeline"
        if cfg.pipeline == "path"
        else "the online pipeline"
    )
    where = (
        "; the online search is set in --config FILE ([online.front] population, "
        "generations, [online.loop] population, generations, [online.search])"
        if cfg.pipeline == "online"
        else ""
    )
    names = [*given, *(f"{config}: {k}" for k in in_file)]
    raise ConfigError(
        f"{', '.join(names)}: {'a setting' if len(names) == 1 else 'settings'} "
        f"that {what} does not use (it reads {', '.join(sorted(used))}); remove "
        f"{'it' if len(names) == 1 else 'them'}, or choose the pipeline or "
        f"method that uses {'it' if len(names) == 1 else 'them'}{where}"
    )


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
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("best {task.fields[best]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=True,
    ) as prog:
        budget = cfg.evaluations()
        task = prog.add_task(
            f"{cfg.method} ({'lines' if cfg.method == 'lbgaom' else f'Layer {cfg.fitness.layer}'}),"
            " evaluations",
            total=budget,
            best="-",
        )

        def update(gen: int, row: dict[str, Any]) -> None:
            prog.update(task, completed=min(row["evaluations"], budget), best=f"{row['best']:.4f}")

        yield update


@contextmanager
def online_progress() -> Iterator[Any]:
    """Scans done of the log, scans per second, loop closures accepted."""
    with Progress(
        TextColumn("online SLAM"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]} scans/s, {task.fields[loops]} loops"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=True,
    ) as prog:
        task = prog.add_task("scans", total=None, rate="-", loops=0)

        def update(done: int, row: dict[str, Any]) -> None:
            prog.update(
                task,
                completed=done,
                total=row["total"],
                rate=f"{row['scans_per_s']:.0f}",
                loops=row["loops"],
            )

        yield update


def _print_run_summary(m: RunMetrics) -> None:
    t = Table(show_header=True)
    t.add_column("")
    t.add_column(m.method)
    has_raw = m.truth_odometry is not None or m.path is not None
    if has_raw:
        t.add_column("raw odometry")
    blank = [""] if has_raw else []
    t.add_row("scans", f"{m.scans} ({m.beams} beams)", *blank)
    if (p := m.path) is not None:
        kind = "lines" if p.layer is None else f"Layer {p.layer}"
        t.add_row(
            f"fitness ({kind})",
            f"{p.fitness['fitness']:.4f}",
            f"{p.fitness_odometry['fitness']:.4f}",
        )
        t.add_row("evaluations", f"{p.evaluations} ({p.ms_per_evaluation:.2f} ms each)", "")
    if (o := m.online) is not None:
        t.add_row("processed scans", f"{o.processed_scans} ({o.submaps} submaps)", *blank)
        t.add_row(
            "loop closures",
            f"{o.counts['loops_accepted']} accepted, {o.counts['loops_rejected']} rejected",
            *blank,
        )
        if (h := o.health) is not None:
            note = f" ({h['checked_regions']} of {h['regions']} regions checked)"
            t.add_row("health", f"{h['verdict']}{note}", *blank)
        t.add_row("peak memory", f"{m.peak_memory_mb:.0f} MB", *blank)
    if (rt := m.realtime) is not None:
        t.add_row(
            f"latency at {rt.rate:g}×",
            f"p50 {rt.p50_ms:.1f}, p99 {rt.p99_ms:.1f}, max {rt.max_ms:.0f} ms "
            f"(the mapper's own: p99 {rt.add_p99_ms:.1f}); {rt.skipped} of {rt.scans} "
            "scans dropped",
            *blank,
        )
    t.add_row("wall time", f"{m.wall_s:.2f} s", *blank)
    raw = m.truth_odometry.to_dict() if m.truth_odometry is not None else {}
    for k, v in (m.truth.to_dict() if m.truth is not None else {}).items():
        if isinstance(v, float):
            t.add_row(k, f"{v:.4f}", *([f"{raw[k]:.4f}"] if k in raw else []))
    out_console.print(t)
