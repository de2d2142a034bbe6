"""Results folders that appear whole or not at all.

Files are written into a hidden temporary folder beside the target, which is
renamed into place only when everything succeeded; a failure leaves nothing.
With no ``--out``, the folder is ``results/<UTC time>/`` and ``results/latest``
points at it.
"""

from __future__ import annotations

import json
import os
import shutil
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


@contextmanager
def results_folder(out: str | Path | None, root: str | Path = "results") -> Iterator[Path]:
    """Yield a temporary folder; on success it becomes ``out`` (replacing an old one)."""
    final = Path(out) if out is not None else default_out(root)
    parent = final.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder ({exc.strerror})", parent) from None
    if final.exists() and not final.is_dir():
        raise InputError("exists and is not a folder", final)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; a results folder is not
    try:
        yield tmp
        old = None
        if final.exists():
            old = final.with_name(f".{final.name}.old{os.getpid()}")
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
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
