"""evoslam: 2D laser SLAM by evolutionary optimisation.

The Python API (:mod:`evoslam.api`): :func:`load_log`, :func:`slam` (a :class:`Result`:
poses, map, typed metrics, ``save``), :func:`settings` and :class:`RunConfig`; the same
pipeline a scan at a time: :class:`Mapper` (with a :class:`Laser`) and :func:`replay` (a log
at its own pace, with latencies); a robot on a saved map: :class:`Localizer`. Beside it:
:mod:`evoslam.geometry` (SE(2) pose arrays), :mod:`evoslam.sim` (the thesis' simulator),
:mod:`evoslam.metrics`. ``import evoslam`` stays light: these load when first used.
"""

from typing import Any

__version__ = "0.1.0"
__all__ = [
    "Laser",
    "Localizer",
    "Mapper",
    "Result",
    "RunConfig",
    "load_log",
    "replay",
    "settings",
    "slam",
]


def __getattr__(name: str) -> Any:
    if name in ("Laser", "Mapper", "Result", "load_log", "replay", "settings", "slam"):
        from evoslam import api

        return getattr(api, name)
    if name == "Localizer":
        from evoslam.localize import Localizer

        return Localizer
    if name == "RunConfig":
        from evoslam.config import RunConfig

        return RunConfig
    raise AttributeError(f"module 'evoslam' has no attribute {name!r}")


def _numba_cache() -> None:
    """Compiled kernels are cached beside the sources (numba's ``cache=True``); where that
    folder is not writable (a system-wide install) and numba's user-wide fallback is not
    either (no writable home), numba refuses to import the kernels at all. Then the cache
    goes to a private folder of the temporary directory instead."""
    import os
    import tempfile

    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    here = os.path.dirname(os.path.abspath(__file__))
    cache = os.path.join(here, "__pycache__")
    target = cache if os.path.isdir(cache) else here
    home_cache = os.path.join(os.path.expanduser("~"), ".cache")
    if os.access(target, os.W_OK) or (os.path.isdir(home_cache) and os.access(home_cache, os.W_OK)):
        return
    uid = getattr(os, "getuid", lambda: 0)()
    path = os.path.join(tempfile.gettempdir(), f"evoslam-numba-{uid}")
    try:  # a folder of this user's own that no one else may write (numba unpickles from it)
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.lstat(path)
        if not (
            os.path.isdir(path)
            and not os.path.islink(path)
            and getattr(st, "st_uid", uid) == uid
            and not st.st_mode & 0o022
        ):
            raise PermissionError(path)
    except OSError:
        path = tempfile.mkdtemp(prefix="evoslam-numba-")  # private, for this process only
    os.environ["NUMBA_CACHE_DIR"] = path


_numba_cache()
