"""Fetching the standard logs (:mod:`evoslam.datasets`): verified downloads through
``pooch``, and the CARMEN copy of a log whose bag spreads its beams over the full 180°."""

from __future__ import annotations

import gzip
import math
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evoslam.datasets import (
    CACHE_ENV,
    URL_ENV,
    Dataset,
    Remote,
    converted_ok,
    converted_path,
    local_path,
    sha256_of,
    source_url,
)
from evoslam.errors import InputError
from evoslam.results import alive

TIMEOUT_S = 60.0  # per connection attempt and between bytes, not for the whole file


@dataclass
class Fetched:
    remote: Remote
    path: Path
    downloaded: bool


def fetch(ds: Dataset, on_file: Callable[[Remote, str], Any] | None = None) -> list[Fetched]:
    """Download (or find verified in the cache) every file of ``ds``, and make the CARMEN
    copy of a ``carmen_beams`` log; ``on_file(remote, url)`` is called before each
    download."""
    for folder in {local_path(r).parent for r in ds.files}:
        remove_leftovers(folder)
    got = [_fetch_file(r, on_file) for r in ds.files]
    converted = converted_path(ds)
    if converted is not None and (
        got[0].downloaded or not converted_ok(converted, ds.carmen_sha256)
    ):
        to_carmen(got[0].path, converted, ds.carmen_sha256)
    return got


STALE_S = 3600.0  # a temporary download file untouched this long belongs to no live fetch


def remove_leftovers(folder: Path) -> list[Path]:
    """Remove what killed fetches left in a cache folder: pooch's temporary downloads
    (``tmp*``, untouched for :data:`STALE_S`) and conversions of processes that no longer
    run (``.NAME.PID.clf`` / ``.gz``); returns what was removed."""
    import time

    gone: list[Path] = []
    if not folder.is_dir():
        return gone
    now = time.time()
    for p in folder.iterdir():
        parts = p.name.split(".")
        stale_tmp = p.name.startswith("tmp") and now - p.stat().st_mtime > STALE_S
        dead_copy = (
            p.name.startswith(".")
            and len(parts) >= 4
            and parts[-1] in ("clf", "gz")
            and parts[-2].isdigit()
            and not alive(int(parts[-2]))
        )
        if p.is_file() and (stale_tmp or dead_copy):
            p.unlink(missing_ok=True)
            gone.append(p)
    return gone


def to_carmen(bag: Path, out: Path, expect: str = "") -> None:
    """The bag's scans and odometry as a gzip CARMEN log whose 180 beams have FLASER's angles
    (1° apart from −90°) instead of the bag's (180° / 179 apart from −90° to +90°); the
    file and its ``.sha256`` (of the file, then of its text) appear only when complete; with
    ``expect``, a text of another sha256 is an error (the bag or the writer is not the one
    the registry was made with)."""
    from evoslam.io import read_log
    from evoslam.io.carmen import flaser_angles
    from evoslam.io.carmen_writer import write_carmen
    from evoslam.log import Log

    lg = read_log(bag)
    spread = -math.pi / 2 + math.pi / 179 * np.arange(180)
    if lg.per_scan_geometry or lg.n_beams != 180 or not np.allclose(lg.angles, spread, atol=1e-6):
        raise InputError(
            "expected 180 beams spread from -90° to +90° to convert to CARMEN's FLASER angles",
            bag,
        )
    flaser = Log(
        lg.times,
        lg.ranges,
        flaser_angles(180),
        lg.odom,
        lg.max_range,
        lg.laser_pose,
        lg.odometry,
        str(bag),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    plain = out.with_name(f".{out.name}.{os.getpid()}.clf")
    packed = out.with_name(f".{out.name}.{os.getpid()}.gz")
    mark = out.with_name(out.name + ".sha256")
    try:
        write_carmen(plain, flaser, odometry=True, header=f"converted by evoslam from {bag.name}")
        text = sha256_of(plain)
        if expect and text != expect:
            raise InputError(
                f"its CARMEN copy has sha256 {text}, expected {expect} (evoslam's CARMEN "
                "writer or this bag differs from the ones the registry was made with)",
                bag,
            )
        packed.write_bytes(gzip.compress(plain.read_bytes(), compresslevel=6, mtime=0))
        mark.unlink(missing_ok=True)  # no stale mark beside a new file
        os.replace(packed, out)
        mark.write_text(f"{sha256_of(out)}  {text}  {out.name}\n")
    except OSError as exc:
        raise InputError(f"cannot write the CARMEN copy ({exc.strerror or exc})", out) from None
    finally:
        plain.unlink(missing_ok=True)
        packed.unlink(missing_ok=True)


def _fetch_file(remote: Remote, on_file: Callable[[Remote, str], Any] | None) -> Fetched:
    import pooch
    import requests

    pooch.get_logger().setLevel("WARNING")  # evoslam says what it fetches
    url = f"{source_url()}/{remote.path}"
    target = local_path(remote)
    if target.is_file() and sha256_of(target) == remote.sha256:
        return Fetched(remote, target, False)
    if on_file is not None:
        on_file(remote, url)
    got: dict[str, int] = {}
    http = pooch.HTTPDownloader(timeout=TIMEOUT_S)

    def download(u: str, output: str, pup: Any) -> None:
        """pooch's HTTP download, noting how many bytes arrived (for the error message)."""
        try:
            http(u, output, pup)
        finally:
            got["bytes"] = os.path.getsize(output) if os.path.exists(output) else 0

    expected = f"expected {remote.size} bytes with sha256 {remote.sha256}"
    kept = f"nothing was kept in {target.parent}"
    try:
        path = pooch.retrieve(
            url,
            known_hash=f"sha256:{remote.sha256}",
            fname=target.name,
            path=target.parent,
            downloader=download,
            progressbar=False,
        )
    except requests.exceptions.InvalidURL as exc:  # a ValueError too: before pooch's
        raise InputError(f"not a valid URL ({exc}); check {URL_ENV}", url) from None
    except ValueError:  # pooch's hash check: it has deleted the download
        n = got.get("bytes", 0)
        what = (
            f"the download is incomplete: {n} of {remote.size} bytes arrived"
            if n < remote.size
            else f"the download does not match: {n} bytes arrived with another sha256"
        )
        raise InputError(f"{what} ({expected}); {kept}", url) from None
    except requests.exceptions.HTTPError as exc:
        code = exc.response.status_code if exc.response is not None else "?"
        reason = exc.response.reason if exc.response is not None else ""
        raise InputError(f"HTTP {code} {reason}".rstrip() + f" ({expected})", url) from None
    except requests.exceptions.RequestException as exc:
        raise InputError(
            f"{_network_reason(exc)} after {got.get('bytes', 0)} of {remote.size} bytes "
            f"({expected}); {kept}",
            url,
        ) from None
    except OSError as exc:
        raise InputError(
            f"cannot write the cache ({exc.strerror or exc}); set {CACHE_ENV} to a writable folder",
            target.parent,
        ) from None
    return Fetched(remote, Path(path), True)


def _network_reason(exc: Exception) -> str:
    """requests' long messages reduced to their cause: 'connection refused', 'timed out'."""
    import requests

    text = str(exc)
    errno = re.search(r"\[Errno -?\d+\] ([^'\")]+)", text)
    if isinstance(exc, requests.exceptions.Timeout):
        return f"no answer within {TIMEOUT_S:g} s"
    if isinstance(exc, requests.exceptions.ChunkedEncodingError):
        return "the connection broke off"
    if isinstance(exc, requests.exceptions.ConnectionError):
        return f"cannot connect ({errno.group(1).strip().lower()})" if errno else "cannot connect"
    return f"{type(exc).__name__}: {text}"
