"""Reading speed of the CARMEN reader on every shared log (for the record; no threshold).

Prints lines per second and scans per second, with the time to merely
decompress and split the lines (the baseline floor, measured in the same process).

    python benchmarks/read_logs.py [DATA_DIR]
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from evoslam.io.carmen import read_carmen
from evoslam.io.files import text_lines


def data_dir() -> Path:
    if len(sys.argv) > 1:
        return Path(sys.argv[1])
    default = Path(__file__).resolve().parent.parent.parent / "shared" / "datasets"
    return Path(os.environ.get("EVOSLAM_DATA", default))


def main() -> None:
    logs = sorted(data_dir().glob("*.clf*"))
    if not logs:
        sys.exit(f"no CARMEN logs in {data_dir()}")
    print(
        f"{'log':<18} {'lines':>7} {'scans':>6} {'read s':>7} {'lines/s':>9} {'scans/s':>8} "
        f"{'split s':>7} {'ratio':>6}"
    )
    for path in logs:
        t0 = time.perf_counter()
        n_lines = sum(1 for _, line in text_lines(path) if line.split())
        t_split = time.perf_counter() - t0
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            log = read_carmen(path)
            best = min(best, time.perf_counter() - t0)
        print(
            f"{path.name:<18} {n_lines:>7} {len(log):>6} {best:>7.2f} {n_lines / best:>9.0f} "
            f"{len(log) / best:>8.0f} {t_split:>7.2f} {best / t_split:>6.1f}"
        )


if __name__ == "__main__":
    main()
