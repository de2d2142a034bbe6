"""Results folders that appear whole or not at all.

Files are written into a hidden temporary folder beside the target, which is
swapped into place only when everything succeeded; a failure leaves nothing, and
a kill leaves either the old results or the new ones, never neither.
With no ``--out``, the folder is ``results/<UTC time>/`` and ``results/latest``
points at it.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import socket
import sys
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from evoslam.errors import InputError


def default_out(root: str | Path = "results") -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    return Path(root) / stamp


PART = "part"  # .NAME.part-PID-XXXX: a folder being written by process PID
OLD = "old"  # .NAME.old-PID: the folder it replaces, between the two renames
MARK = ".evoslam"  # in every folder evoslam writes: "HOST PID" of the process writing it
# what an older evoslam's results or simulation folder holds (folders from before the mark)
KNOWN = ("metrics.json", "config.toml", "log.clf")
MAX_PID = 2**22  # Linux's pid_max ceiling: a larger number in a name is not a pid


def _resolve(p: Path) -> Path:
    try:
        return p.resolve()
    except (OSError, RuntimeError) as exc:  # a symlink loop
        raise InputError(f"cannot be resolved ({exc})", p) from None


def check_out(final: Path, inputs: Sequence[str | Path] = (), make: bool = True) -> None:
    """Reject, before any work, a results folder that cannot be written, or whose
    replacement would lose what is not evoslam's: the current folder or one above it, a
    folder evoslam did not write, a folder holding one of the run's ``inputs``. ``make``:
    create the folders it goes in (else only check that they could be: a run refused
    later leaves nothing behind)."""
    here = Path.cwd()
    if final.name in ("", ".", "..") or _resolve(final) in (here, *here.parents):
        raise InputError(
            "is the current folder or one above it; give a new folder to "
            "write the results into (e.g. --out results/run1)",
            final,
        )
    if final.is_symlink() and not final.exists():
        raise InputError("is a symbolic link to nothing; give a folder", final)
    if final.exists() and not final.is_dir():
        raise InputError("exists and is not a folder", final)
    if final.is_dir() and not final.is_symlink():
        names = {e.name for e in final.iterdir()}
        if names and MARK not in names and not names & set(KNOWN):
            raise InputError(
                "exists and is not an evoslam results folder (it would be "
                "replaced); give a new folder or remove it first",
                final,
            )
        target = _resolve(final)
        for src in inputs:
            if target in _resolve(Path(src)).parents:
                raise InputError(
                    f"holds an input of this run ({src}), which replacing it "
                    "would delete; give another folder",
                    final,
                )
    top = final.parent  # the folder the results go in (unmade: the nearest that exists)
    if make:
        try:
            top.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"cannot create output folder ({exc.strerror})", top) from None
    else:
        while not top.exists() and top != top.parent:
            top = top.parent
    if not top.is_dir():
        raise InputError("is not a folder", top)
    if not os.access(top, os.W_OK | os.X_OK):
        raise InputError("permission denied: cannot write the results folder here", top)


def alive(pid: int) -> bool:
    """Is process ``pid`` running (on this host)?"""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def _ours_and_dead(entry: Path, name_pid: str) -> bool:
    """Whether ``entry`` was made by evoslam on this host (its mark) and the process named
    in its name (the one writing or replacing it) is gone."""
    try:
        host = (entry / MARK).read_text().split()[0]
        n = int(name_pid)
    except (OSError, ValueError, IndexError):
        return False  # not made by evoslam (or not readable): never touched
    return host == socket.gethostname() and 0 < n < MAX_PID and n != os.getpid() and not alive(n)


def recover(final: Path) -> None:
    """Clean up after runs killed on this host: folders they were writing are removed, and
    a folder caught between the two renames of a replacement is put back (``final``
    missing, its ``.old`` copy there). Only folders that carry evoslam's mark are touched."""
    if os.name != "posix" or not final.parent.is_dir():
        return
    prefix = f".{final.name}."
    for entry in final.parent.iterdir():
        if not entry.name.startswith(prefix) or entry.is_symlink():
            continue
        kind, _, rest = entry.name[len(prefix) :].partition("-")
        if kind not in (PART, OLD) or not _ours_and_dead(entry, rest.split("-")[0]):
            continue
        if kind == OLD and not final.exists() and not final.is_symlink():
            os.replace(entry, final)  # the replacement never happened: the old results
        else:
            shutil.rmtree(entry, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux renameat2 RENAME_EXCHANGE); False where
    the system or file system cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def _remove(p: Path) -> None:
    if p.is_symlink():
        p.unlink()
    else:
        shutil.rmtree(p, ignore_errors=True)


def _swap_in(tmp: Path, final: Path) -> None:
    """Put ``tmp`` in ``final``'s place; the old ``final`` (if any) ends up in ``tmp``'s
    name or removed. Never leaves neither in place."""
    if final.is_dir() and not final.is_symlink() and _exchange(tmp, final):
        return  # tmp now holds the old results, removed by the caller
    if not final.exists() and not final.is_symlink():
        os.replace(tmp, final)
        return
    old = final.with_name(f".{final.name}.{OLD}-{os.getpid()}")
    os.replace(final, old)
    try:
        os.replace(tmp, final)
    except BaseException:
        os.replace(old, final)  # undo: the old results stay
        raise
    _remove(old)


@contextmanager
def results_folder(
    out: str | Path | None, root: str | Path = "results", inputs: Sequence[str | Path] = ()
) -> Iterator[Path]:
    """Yield a temporary folder; on success it becomes ``out``, replacing an old one in one
    atomic step where the system allows (else in two renames, undone at once if the second
    fails and by :func:`recover` if the process dies between them). A run killed mid-way
    leaves its partial folder, which the next run into the same place removes. ``inputs``:
    the run's input files, which must not lie in ``out`` (see :func:`check_out`)."""
    final = Path(out) if out is not None else default_out(root)
    check_out(final, inputs)
    parent = final.parent
    recover(final)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.{PART}-{os.getpid()}-", dir=parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; a results folder is not
    (tmp / MARK).write_text(f"{socket.gethostname()} {os.getpid()}\n")
    try:
        yield tmp
        try:
            _swap_in(tmp, final)
        except OSError as exc:
            raise InputError(
                f"cannot put the results in place ({exc.strerror or exc})", final
            ) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    if out is None:
        link = Path(root) / "latest"
        tmp_link = link.with_name(f".latest.{os.getpid()}")
        if tmp_link.is_symlink():
            tmp_link.unlink()
        tmp_link.symlink_to(final.name)
        os.replace(tmp_link, link)


def jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(jsonable(data), indent=2, sort_keys=False) + "\n")


def write_toml(path: Path, data: dict[str, Any]) -> None:
    path.write_text(tomli_w.dumps(jsonable(data)))
