"""The ``evoslam`` command line: a module per command (info, run, eval, simulate, demo,
convert, lines, experiment, report, data, localize) on one typer app.

Thin: it parses flags, calls the library, prints tables. Every
:class:`~evoslam.errors.EvoslamError` becomes one ``error:`` line on stderr
and exit status 2 — never a traceback; anything else (a bug) one ``error:
internal error`` line naming a file that holds the traceback, and exit status 3.
"""

from __future__ import annotations

import os
import sys
import warnings
from typing import Annotated

import numpy as np
import typer

from evoslam import __version__
from evoslam.cli import data, evaluate, experiment, info, localize, run, sim, tools
from evoslam.cli.common import app, err_console, out_console
from evoslam.errors import ConfigError, EvoslamError, InputWarning

# the commands, in the order ``evoslam --help`` lists them
app.command()(info.info)
app.command()(run.run)
app.command("eval")(evaluate.eval_)
app.command()(localize.localize)
app.command()(sim.simulate)
app.command()(sim.demo)
app.command()(tools.convert)
app.command()(tools.lines)
app.command()(experiment.experiment)
app.command()(experiment.report)
app.add_typer(data.data_app, name="data")


def _version(value: bool) -> None:
    if value:
        out_console.print(f"evoslam {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version")
    ] = False,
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
        ok = is_number(value) and (
            not numeric[name].startswith("integer") or value.lstrip("+-").isdigit()
        )
        if not ok:
            what = "a whole number" if numeric[name].startswith("integer") else "a number"
            raise ConfigError(f"{name}: {value!r} is not {what} (plain digits, e.g. 180)")


def main() -> None:
    warnings.showwarning = _show_warning
    try:
        _run()
    except Exception as exc:  # a bug: one line, the traceback in a file, never on screen
        path = _crash_report(exc)
        first = (str(exc).strip().splitlines() or [""])[0]
        sys.stderr.write(
            f"error: internal error (a bug in evoslam; please report it with the file "
            f"named here): {type(exc).__name__}: {first} (traceback: {path})\n"
        )
        sys.exit(3)


def _crash_report(exc: BaseException) -> str:
    """The traceback of ``exc`` in a file of the temporary folder; its path."""
    import tempfile
    import traceback

    fd, path = tempfile.mkstemp(prefix="evoslam-crash-", suffix=".txt")
    with os.fdopen(fd, "w") as fh:
        fh.write(f"evoslam {__version__}: {' '.join(sys.argv)}\n")
        fh.write("".join(traceback.format_exception(exc)))
    return path


def _run() -> None:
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
        sys.stderr.write(
            "error: out of memory (a grid or a log larger than this machine "
            "holds; try a coarser resolution)\n"
        )
        sys.exit(2)


if __name__ == "__main__":
    main()
