"""``evoslam run``: a log to a results folder; the flags checked against what the run reads."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterator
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
from evoslam.config.methods import fitness_name
from evoslam.errors import ConfigError
from evoslam.outcome import RunMetrics


def setting_flags(fn: Callable[..., None]) -> Callable[..., None]:
    """``fn`` (a command taking ``**flags``) with an option for each setting of
    :data:`~evoslam.config.flags.RUN_FLAGS` after its first parameter: typer reads the
    options from the signature, and ``fn`` gets them in ``flags``."""
    from evoslam.config.flags import RUN_FLAGS

    sig = inspect.signature(fn, eval_str=True)
    params = list(sig.parameters.values())
    assert params[-1].kind is inspect.Parameter.VAR_KEYWORD
    made = [
        inspect.Parameter(
            name,
            inspect.Parameter.KEYWORD_ONLY,
            default=None,
            annotation=Annotated[f.type | None, typer.Option(*f.names, help=f.help, **f.option)],
        )
        for name, f in RUN_FLAGS.items()
    ]
    rest = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in params[1:-1]]
    fn.__signature__ = sig.replace(parameters=[params[0], *made, *rest])  # type: ignore[attr-defined]
    fn.__annotations__ = {**fn.__annotations__, **{p.name: p.annotation for p in made}}
    return fn


@setting_flags
def run(
    log: LogOpt,
    *,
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
    truth: Annotated[
        Path | None, typer.Option(help="True trajectory (TUM) [default: truth.tum beside the log]")
    ] = None,
    truth_map: Annotated[
        Path | None, typer.Option(help="True map (YAML) [default: truth_map.yaml beside the log]")
    ] = None,
    beams: BeamsOpt = None,
    laser: LaserOpt = None,
    max_range: MaxRangeOpt = None,
    scan_topic: ScanTopicOpt = None,
    odom_topic: OdomTopicOpt = None,
    **flags: Any,
) -> None:
    """Estimate the robot path of a log, map it, and write the results folder.

    Settings come from the defaults, then --config FILE (TOML, any subset of the
    sections; see docs/usage.md), then these flags.
    """
    from evoslam.api import settings

    logs = {"log": log_options(beams, laser, max_range, scan_topic, odom_topic)}
    cfg = settings(config, flags, logs)
    inputs = [p for p in (log, truth, truth_map, config) if p is not None]
    _check_modes(cfg, realtime, live, record, inputs)
    with ExitStack() as stack:
        view = None
        if live is not None:  # the port and the SDK before any work
            from evoslam.io.live import LiveView

            view = LiveView(live)
            stack.callback(view.close)
        res = _mapped(log, cfg, truth, truth_map, inputs, out, realtime, view)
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


def _check_modes(
    cfg: Any,
    realtime: float | None,
    live: int | None,
    record: Path | None,
    inputs: list[Path],
) -> None:
    """The replay, live and recording flags checked before any work: a replay's speed-up,
    the online pipeline for the first two, a recording that replaces none of the run's
    ``inputs``."""
    if realtime is not None and not 0 < realtime <= 1e6:
        raise ConfigError(f"--realtime {realtime:g}: expected a speed-up in (0, 1e6]")
    for flag, given in (("--realtime", realtime), ("--live", live)):
        if given is not None and cfg.pipeline != "online":
            raise ConfigError(f"{flag} feeds the log through the online pipeline's mapper")
    if record is not None:
        from evoslam.io.mcap_writer import check_record

        check_record(record, inputs)


def _mapped(
    log: Path,
    cfg: Any,
    truth: Path | None,
    truth_map: Path | None,
    inputs: list[Path],
    out: Path | None,
    realtime: float | None,
    view: Any,
) -> Any:
    """Read, run (batch, replayed, or live with ``view``) and write the results. The run
    checks the log against its settings before any work (:func:`evoslam.run.steps.check_ready`,
    in the API's ``slam`` and ``replay``) and the results folder is checked here before it;
    the folder is made when there are results to put in it."""
    from evoslam.api import replay, slam
    from evoslam.results import check_out, default_out, results_folder
    from evoslam.run.truth import find_truth

    # where the results go, checked before the work (made only when they are there)
    check_out(out if out is not None else default_out(), inputs, make=False)
    lg = read_input(log, cfg.log.model_dump())
    gt = find_truth(log, truth, truth_map)
    if view is not None:
        err_console.print(f"live view: {view.url} (Foxglove: Open connection → Foxglove WebSocket)")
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
    with results_folder(out, inputs=inputs) as folder, stage("writing results"):
        res.write(folder)
    return res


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
            f"{cfg.method} ({fitness_name(cfg)}), evaluations",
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
