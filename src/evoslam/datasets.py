"""The standard benchmark logs by name: a registry, a verified download cache, a resolver.

The logs are the 2D laser benchmarks of Kümmerle et al., "On measuring the accuracy of SLAM
algorithms", Autonomous Robots 27(4), 2009, as published with their relations files in the
repository INESCTEC/ricoslam (folder ``inesctec_mrdt_slam_2d_datasets``, a pinned commit):
credit both when publishing numbers on them.

``evoslam data get NAME`` (:mod:`evoslam.download`) fetches a log's ROS bag and its
relations through ``pooch`` (a temporary file in the cache folder, renamed into place only
when its sha256 matches, so a damaged download leaves nothing behind) into
:func:`cache_dir`. Bags are read as published, except those whose 180 beams the bag's
converter spread over the full 180° (Intel, ACES): they are converted once to a CARMEN log
with CARMEN's FLASER beam angles, the geometry of the logs the relations and the published
results were made on (docs/decisions.md, *Standard logs by name*). ``evoslam run intel`` and
``evoslam eval R --relations intel`` find the cached files through :func:`resolve_log` and
:func:`resolve_relations`; nothing is downloaded implicitly.

Environment: ``EVOSLAM_CACHE`` (the cache folder; default the platform's user cache,
``pooch.os_cache("evoslam")``) and ``EVOSLAM_DATA_URL`` (a mirror laid out as the source:
``URL/bag/NAME.orig.bag``, ``URL/data/NAME.relations``).
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

from evoslam.errors import InputError

COMMIT = "52bfaa91c8e5e56f119265d409b1692ca29d48d2"
SOURCE = (
    f"https://raw.githubusercontent.com/INESCTEC/ricoslam/{COMMIT}/inesctec_mrdt_slam_2d_datasets"
)
CREDIT = (
    "Kümmerle et al. 2009 (On measuring the accuracy of SLAM algorithms, Autonomous Robots "
    "27(4)); ROS bags and relations from github.com/INESCTEC/ricoslam"
)
CACHE_ENV = "EVOSLAM_CACHE"
URL_ENV = "EVOSLAM_DATA_URL"


@dataclass(frozen=True)
class Remote:
    """One published file: its path under the source folder, byte count and sha256."""

    path: str
    size: int
    sha256: str


@dataclass(frozen=True)
class Dataset:
    """A standard log: its bag, its relations, and what is known of it (None: not known
    here; scans and durations of intel, aces and mit-csail measured on their bags)."""

    name: str
    place: str
    log: Remote
    relations: Remote
    scans: int | None = None
    duration_s: float | None = None
    note: str = ""
    carmen_beams: bool = False  # read as a CARMEN log with FLASER's beam angles (see above)
    # the sha256 of that CARMEN copy's text, as this version of evoslam writes it: a copy
    # made otherwise (damaged, or by another version's writer) is made again
    carmen_sha256: str = ""

    @property
    def files(self) -> tuple[Remote, Remote]:
        return (self.log, self.relations)

    @property
    def size(self) -> int:
        return self.log.size + self.relations.size


DATASETS: dict[str, Dataset] = {
    d.name: d
    for d in (
        Dataset(
            "intel",
            "Intel Research Lab, Seattle",
            Remote(
                "bag/intel.orig.bag",
                3954281,
                "b37cdd3988b49893edb7afe353d55739327a6e68196f257e62e7fb287860fb5d",
            ),
            Remote(
                "data/intel.relations",
                265713,
                "330378f153eeae652d6756c1746f335801f66c3e097d90611548e6c4f593c359",
            ),
            13631,
            2691.3,
            note="the bag spreads its 180 beams over 180°; read as a CARMEN copy, 1° apart",
            carmen_beams=True,
            carmen_sha256="8e2a719846607ce368798175a80f303e6e7a05e06a893b5afb04614bc5c28521",
        ),
        Dataset(
            "aces",
            "ACES building, Austin",
            Remote(
                "bag/aces.orig.bag",
                1377795,
                "f94635f90d6f91e06a557bfe7d544cdd560067128b2b7825dcbc645f941247bd",
            ),
            Remote(
                "data/aces.relations",
                99426,
                "11a15800a751b6f9413078a021d49c7cda85a768c2a465433b4fae7ef57b03d5",
            ),
            7374,
            1365.5,
            note="the bag spreads its 180 beams over 180°; read as a CARMEN copy, 1° apart",
            carmen_beams=True,
            carmen_sha256="9a3537e5df206f41ab17970abcd7ec33ac4e5922655a8885266356203890c47f",
        ),
        Dataset(
            "mit-csail",
            "MIT CSAIL building",
            Remote(
                "bag/mit-csail.orig.bag",
                775841,
                "d8fde828fa92b605769fac7521cf24111b8f14cdde51b983c8a0614671f76b93",
            ),
            Remote(
                "data/mit-csail.relations",
                98468,
                "ffd7ebe97fa1738913931e39ca643ee0a1b67de80499b0197a3d01abad0f589d",
            ),
            1988,
            424.0,
        ),
        Dataset(
            "fr079",
            "Freiburg, building 079",
            Remote(
                "bag/fr079.orig.bag",
                2235503,
                "50d56192e2d30ca502810b81d00f08a1a6097cf5c8ee172d5dac29a0b2e7abd2",
            ),
            Remote(
                "data/fr079.relations",
                133044,
                "7e7f06b4aca455cb68f1f23d04e7c7316c5e17773e872734c860ed7a274cdfc7",
            ),
        ),
        Dataset(
            "fr-clinic",
            "Freiburg, hospital",
            Remote(
                "bag/fr-clinic_robotlaser.orig.bag",
                2396166,
                "0b5c3f5b24d277e2a0e38b385f6c09c6cf12e490f6ae7990978f0743bf1aebaf",
            ),
            Remote(
                "data/fr-clinic.relations",
                260314,
                "583b7bba8c1a3ef1f7ad41221c151534333e71b52f5fc267d5e343c79355300c",
            ),
            note="an interlaced laser: four start angles per cycle, 180 or 181 readings",
        ),
        Dataset(
            "mit-killian",
            "MIT Killian Court",
            Remote(
                "bag/mit-killian.clf2bag.bag",
                3040898,
                "03ed49fe8a7532440d2811bb9f1763684df0a043946c2e4cc8db7be30ee0f223",
            ),
            Remote(
                "data/mit-killian.relations",
                426269,
                "0b0f8dfc0746f9dee20b9d6d2a47a805674fd2f5be94f0ba11876bc6e97fab4b",
            ),
            17480,
            note="the bag is re-stamped at 0.1 s steps: its relations cannot be matched by time",
        ),
    )
}


def known() -> str:
    return ", ".join(DATASETS)


def dataset(name: str) -> Dataset:
    """The registry entry of ``name``; an error naming the known ones otherwise."""
    if name not in DATASETS:
        raise InputError(f"not a standard log; the known ones: {known()} (evoslam data list)", name)
    return DATASETS[name]


def cache_dir() -> Path:
    """``$EVOSLAM_CACHE``, else the platform's user cache folder for evoslam."""
    env = os.environ.get(CACHE_ENV, "").strip()
    if env:
        return Path(env).expanduser()
    import pooch

    return Path(pooch.os_cache("evoslam"))


def source_url() -> str:
    """The folder URL files are fetched from: ``$EVOSLAM_DATA_URL`` or the pinned source."""
    env = os.environ.get(URL_ENV, "").strip()
    if not env:
        return SOURCE
    if not re.match(r"^https?://[^/]", env):
        raise InputError(f"must be an http:// or https:// URL of a folder, not {env!r}", URL_ENV)
    return env.rstrip("/")


def local_path(remote: Remote) -> Path:
    return cache_dir() / remote.path


def converted_path(ds: Dataset) -> Path | None:
    """Where the CARMEN copy of a ``carmen_beams`` log goes (None for the others); its
    sha256 is kept beside it, so that a damaged copy is noticed."""
    return cache_dir() / "clf" / f"{ds.name}.clf.gz" if ds.carmen_beams else None


def converted_ok(path: Path, text_sha256: str = "") -> bool:
    """The CARMEN copy is there, undamaged (the sha256 its mark records for the file), and
    its text is the one expected (the mark's second sha256, when ``text_sha256`` is given)."""
    mark = path.with_name(path.name + ".sha256")
    if not (path.is_file() and mark.is_file()):
        return False
    fields = mark.read_text().split()
    if text_sha256 and fields[1:2] != [text_sha256]:
        return False
    return fields[:1] == [sha256_of(path)]


def is_cached(remote: Remote) -> bool:
    """Present in the cache with the published byte count (``get`` checks the sha256)."""
    p = local_path(remote)
    return p.is_file() and p.stat().st_size == remote.size


def is_intact(remote: Remote) -> bool:
    """Present in the cache with the published byte count and sha256."""
    return is_cached(remote) and sha256_of(local_path(remote)) == remote.sha256


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cached_file(ds: Dataset, remote: Remote) -> Path:
    """The verified cached copy of one of ``ds``'s files; an error saying how to get it."""
    p = local_path(remote)
    if not p.is_file():
        raise InputError(
            f"a standard log that is not downloaded yet (no {p}): "
            f"run `evoslam data get {ds.name}` first",
            ds.name,
        )
    size = p.stat().st_size
    if size != remote.size or sha256_of(p) != remote.sha256:
        raise InputError(
            f"the cached {p} is damaged ({size} bytes; expected {remote.size} bytes with "
            f"sha256 {remote.sha256}): run `evoslam data get {ds.name}` again",
            ds.name,
        )
    return p


def _is_name(path: Path) -> bool:
    """A bare word (no folder, no suffix) that is not an existing file."""
    return not path.exists() and path.parent == Path(".") and not path.suffix


def resolve_log(path: Path | None) -> Path | None:
    """An existing path as it is; a standard log's name as its cached bag."""
    if path is None or not _is_name(path):
        return path
    name = str(path)
    if name not in DATASETS:
        raise InputError(f"file not found, nor a standard log ({known()})", path)
    ds = DATASETS[name]
    converted = converted_path(ds)
    if converted is None:
        return cached_file(ds, ds.log)
    if not converted_ok(converted, ds.carmen_sha256):
        cached_file(ds, ds.log)  # not downloaded, or damaged: that error first
        raise InputError(
            f"its CARMEN copy {converted} is missing or damaged: run `evoslam data get "
            f"{ds.name}` again",
            ds.name,
        )
    return converted


def resolve_relations(path: Path | None) -> Path | None:
    """An existing path as it is; a standard log's name as its cached relations file."""
    if path is None or not _is_name(path):
        return path
    name = str(path)
    if name not in DATASETS:
        raise InputError(f"file not found, nor a standard log ({known()})", path)
    ds = DATASETS[name]
    return cached_file(ds, ds.relations)
