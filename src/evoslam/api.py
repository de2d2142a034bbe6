"""The Python API: what ``evoslam run`` does, as three functions and a result.

    import evoslam

    log = evoslam.load_log("intel.clf.gz")            # a CARMEN log or a ROS bag
    result = evoslam.slam(log, {"seed": 2, "online": {"loop": {"every": 2}}})
    result.poses                                        # (N, 3): x, y, θ of every scan
    result.map                                          # the occupancy map (MapImage)
    result.metrics.online.counts["loops_accepted"]      # typed: evoslam.outcome
    result.save("results/intel")                        # the results folder, whole or not at all

Settings are a :class:`~evoslam.config.RunConfig`, a dict of its sections, or a TOML file
(as ``--config``); the command line builds them the same way and runs the same steps:
:func:`evoslam.run.check_ready`, :func:`evoslam.run.run`, :func:`evoslam.write.write_results`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam.config import RunConfig, load_config, read_toml, unused_settings, used_sections
from evoslam.errors import ConfigError, InputError
from evoslam.io.mapfile import MapImage
from evoslam.log import Log
from evoslam.outcome import RunMetrics
from evoslam.run import Progress, RunOutput, check_ready, run
from evoslam.truth import Truth, find_truth

Settings = RunConfig | dict[str, Any] | str | Path | None


def settings(config: Settings = None) -> RunConfig:
    """A run's settings from a RunConfig (as it is), a dict of sections or a TOML file
    (defaults for whatever it leaves out), or the defaults (None)."""
    if isinstance(config, RunConfig):
        return config
    if config is None:
        return RunConfig()
    if isinstance(config, dict):
        cfg, data, where = load_config(RunConfig, None, config), config, "settings"
    elif isinstance(config, str | Path):
        cfg, data, where = load_config(RunConfig, config), read_toml(config), str(config)
    else:
        raise ConfigError(
            f"settings must be a RunConfig, a dict or a TOML file's path, not "
            f"{type(config).__name__}"
        )
    unused = unused_settings(cfg, data)  # as evoslam run refuses them
    if unused:
        raise ConfigError(
            f"{where}: {', '.join(unused)}: not used by "
            + (
                f"{cfg.method} on the path pipeline"
                if cfg.pipeline == "path"
                else "the online pipeline"
            )
            + f" (it reads {', '.join(sorted(used_sections(cfg)))}); remove them or choose "
            "the pipeline or method that uses them"
        )
    return cfg


def load_log(path: str | Path, config: Settings = None) -> Log:
    """A log file (CARMEN, plain or gzipped, or a ROS 1/2 bag), or a standard log's name
    once ``evoslam data get NAME`` cached it, with the ``[log]`` settings of ``config``
    (which laser, topics, beam convention, maximum range)."""
    from evoslam.datasets import resolve_log
    from evoslam.io import read_log

    return read_log(resolve_log(Path(path)), **settings(config).log.model_dump())


@dataclass
class Result:
    """A run's poses, map and metrics, with what it ran on; :meth:`save` writes the results
    folder ``evoslam run`` writes."""

    log: Log
    config: RunConfig
    output: RunOutput
    truth: Truth | None = None
    inputs: list[Path] = field(default_factory=list)  # files the folder must not hold

    @property
    def poses(self) -> NDArray[np.float64]:
        return self.output.poses

    @property
    def map(self) -> MapImage:
        return self.output.image

    @property
    def metrics(self) -> RunMetrics:
        return self.output.metrics

    @property
    def history(self) -> list[dict[str, Any]]:
        """The path search's best, mean and worst fitness per generation (path pipeline)."""
        return self.output.history

    def write(self, folder: str | Path) -> None:
        """Write the results' files into an existing ``folder``, as they are (see
        :meth:`save` for a folder that appears whole or not at all)."""
        from evoslam.write import write_results

        folder = Path(folder)
        if not folder.is_dir():  # checked before any file is written
            raise InputError(
                "is not an existing folder: Result.write writes into one "
                "(Result.save makes its folder)",
                folder,
            )
        write_results(folder, self.log, self.output, self.config, self.truth)

    def save(self, folder: str | Path | None = None) -> Path:
        """Write the results folder ``folder`` (default ``results/<UTC time>``) in one step:
        it appears whole, or an old one stays; returns its path."""
        from evoslam.results import default_out, results_folder

        final = Path(folder) if folder is not None else default_out()
        with results_folder(final, inputs=self.inputs) as tmp:
            self.write(tmp)
        return final


def slam(
    log: Log | str | Path,
    config: Settings = None,
    truth: Truth | None = None,
    progress: Progress | None = None,
) -> Result:
    """Estimate every scan's pose, map the log and measure the run (against ``truth``; for a
    log given by its path, the simulator's truth files beside it are found as the command
    line finds them). The log and the settings are checked before any work."""
    cfg = settings(config)
    inputs: list[Path] = []
    if isinstance(log, Log):
        if log.source and Path(log.source).exists():  # save() must not replace its folder
            inputs.append(Path(log.source))
    elif isinstance(log, str | Path):
        from evoslam.datasets import resolve_log

        path = resolve_log(Path(log))
        inputs.append(path)
        if truth is None:
            truth = find_truth(path)
        log = load_log(path, cfg)
    else:
        raise ConfigError(f"log must be a Log or a log file's path, not {type(log).__name__}")
    check_ready(log, cfg)
    out = run(log, cfg, truth if truth else None, progress)
    return Result(log, cfg, out, truth if truth else None, inputs)
