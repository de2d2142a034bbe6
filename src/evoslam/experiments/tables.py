"""What every report page is made of: numbers as text, file names, CSV files, and which
fitness a run used."""

from __future__ import annotations

import csv
import io
import re
from pathlib import Path
from typing import Any

import numpy as np


def num(x: Any, fmt: str = ".4f") -> str:
    return "" if x is None else format(x, fmt)


def slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "experiment"


def write_csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    path.write_text(buf.getvalue())


def mean(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.mean(v)) if v else None


def std(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.std(v, ddof=1)) if len(v) > 1 else (0.0 if v else None)


def fitness_kind(run: dict[str, Any]) -> str:
    """Which fitness scored a run: line fitness (LBGAOM) and Layer 1/2 are different scales."""
    m = run.get("metrics") or {}
    return "lines" if "line_segments" in m else f"layer {m.get('layer', '?')}"
