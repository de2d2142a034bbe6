"""``evoslam data list`` and ``evoslam data get``: the standard logs by name
(registry, cache and download: :mod:`evoslam.datasets`)."""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from evoslam.cli.common import err_console, out_console, stage
from evoslam.errors import ConfigError, EvoslamError, InputError

data_app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    help="The standard benchmark logs by name: list them, download them.",
)


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB"


@data_app.command("list")
def list_(
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object")] = False,
) -> None:
    """The standard logs: scans, duration, download size, and whether they are cached."""
    from evoslam import datasets as ds

    cache = ds.cache_dir()
    rows = []
    for d in ds.DATASETS.values():
        have = [ds.is_intact(r) for r in d.files]  # sha256 checked: a few MB each
        converted = ds.converted_path(d)
        if converted is not None:
            have.append(ds.converted_ok(converted, d.carmen_sha256))
        rows.append(
            {
                "name": d.name,
                "place": d.place,
                "scans": d.scans,
                "duration_s": d.duration_s,
                "bytes": d.size,
                "cached": "yes" if all(have) else "part" if any(have) else "no",
                "log": str(converted or ds.local_path(d.log)),
                "bag": str(ds.local_path(d.log)),
                "relations": str(ds.local_path(d.relations)),
                "note": d.note,
            }
        )
    if as_json:
        out_console.print_json(json.dumps({"cache": str(cache), "logs": rows}))
        return
    t = Table(title="standard logs")
    for c in ("name", "place", "scans", "duration", "size", "cached"):
        t.add_column(c)
    for r in rows:
        t.add_row(
            r["name"],
            r["place"],
            "?" if r["scans"] is None else str(r["scans"]),
            "?" if r["duration_s"] is None else f"{r['duration_s']:.0f} s",
            _mb(r["bytes"]),
            r["cached"],
        )
    out_console.print(t)
    for r in rows:
        if r["note"]:
            out_console.print(f"{r['name']}: {escape(r['note'])}")
    out_console.print(
        f"cache: {escape(str(cache))} (set {ds.CACHE_ENV} to move it)", soft_wrap=True
    )
    out_console.print(f"credit: {escape(ds.CREDIT)}")


@data_app.command()
def get(
    names: Annotated[
        list[str] | None,
        typer.Argument(help="Standard log names (evoslam data list)", show_default=False),
    ] = None,
    all_: Annotated[bool, typer.Option("--all", help="Every standard log")] = False,
) -> None:
    """Download standard logs and their relations into the cache, checking every sha256.

    A file already cached and intact is not fetched again.
    """
    from evoslam import datasets as ds
    from evoslam.download import fetch

    if all_ and names:
        raise ConfigError("give names or --all, not both")
    if not all_ and not names:
        raise ConfigError(f"give one or more names ({ds.known()}) or --all")
    chosen = list(ds.DATASETS.values()) if all_ else [ds.dataset(n) for n in dict.fromkeys(names)]
    url = ds.source_url()  # checked before anything is fetched
    failed: list[str] = []
    for d in chosen:
        try:
            with stage(f"{d.name}: fetching from {url}"):
                got = fetch(
                    d,
                    lambda r, u: err_console.print(
                        f"downloading {escape(u)} ({_mb(r.size)})", soft_wrap=True
                    ),
                )
        except EvoslamError as exc:  # the others are still fetched; the exit says it
            if len(chosen) == 1:
                raise
            err_console.print(f"error: {escape(str(exc))}", soft_wrap=True)
            failed.append(d.name)
            continue
        new = [f for f in got if f.downloaded]
        what = "downloaded" if len(new) == len(got) else "partly downloaded" if new else "cached"
        converted = ds.converted_path(d)
        read = f"; read as {converted} (CARMEN beam angles)" if converted is not None else ""
        out_console.print(
            escape(
                f"{d.name}: {what}, sha256 verified: {got[0].path}, {got[1].path}{read}",
            ),
            soft_wrap=True,
        )
    if failed:
        raise InputError(
            f"{len(failed)} of {len(chosen)} logs could not be fetched: {', '.join(failed)} "
            "(the others are cached)"
        )
