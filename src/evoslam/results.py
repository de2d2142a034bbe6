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
import sys
import tempfile
from collections.abc import Iterator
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


def check_out(final: Path) -> None:
    """Reject, before any work, a results folder that cannot be written or replaced."""
    if final.name in ("", ".", "..") or final.resolve() in (Path.cwd(), *Path.cwd().parents):
        raise InputError("is the current folder or one above it; give a new folder to "
                         "write the results into (e.g. --out results/run1)", final)
    if final.exists() and not final.is_dir():
        raise InputError("exists and is not a folder", final)
    parent = final.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder ({exc.strerror})", parent) from None
    if not parent.is_dir():
        raise InputError("is not a folder", parent)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError("permission denied: cannot write the results folder here", parent)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def recover(final: Path) -> None:
    """Clean up after runs that were killed: folders they were writing are removed, and a
    folder caught between the two renames of a replacement is put back (``final`` missing,
    its ``.old`` copy there)."""
    for entry in final.parent.glob(f".{final.name}.*"):
        kind, _, rest = entry.name[len(final.name) + 2:].partition("-")
        try:
            pid = int(rest.split("-")[0])
        except ValueError:
            continue
        if kind not in (PART, OLD) or pid == os.getpid() or _alive(pid):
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


@contextmanager
def results_folder(out: str | Path | None, root: str | Path = "results") -> Iterator[Path]:
    """Yield a temporary folder; on success it becomes ``out``, replacing an old one in one
    atomic step where the system allows (else in two renames, undone by :func:`recover` if
    the process dies between them). A run killed mid-way leaves its partial folder, which
    the next run into the same place removes."""
    final = Path(out) if out is not None else default_out(root)
    check_out(final)
    parent = final.parent
    recover(final)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.{PART}-{os.getpid()}-", dir=parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; a results folder is not
    try:
        yield tmp
        if final.is_dir() and not final.is_symlink() and _exchange(tmp, final):
            pass  # tmp now holds the old results, removed below
        elif final.exists():
            old = final.with_name(f".{final.name}.{OLD}-{os.getpid()}")
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except OSError as exc:
        raise InputError(f"cannot write the results ({exc.strerror or exc})", final) from None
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
