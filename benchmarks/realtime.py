"""Live use: a log replayed through ``evoslam.Mapper`` at its own pace, and ``map()`` mid-run.

1. **replay** (``evoslam.replay``, what ``evoslam run LOG --realtime RATE`` runs): each scan
   arrives at its stamp on a clock ``RATE`` times faster than the log's; the figures are its
   latency from arrival to pose (waits behind earlier scans included: a log's scans come in
   bursts), the mapper's own time per scan (``Mapper.add``), the scans dropped because the
   mapper fell more than a second of the log behind, and the ratio of the p99 latency to the
   laser's mean period at that rate (the budget a live mapper has per scan). With nothing
   dropped, the run is the batch run (the same scans, the same poses): the script checks it.
2. **map**: the log fed as fast as the mapper takes it, ``map()`` every ``--map-every`` scans:
   its cost per call, against the whole map drawn at once at the end (the baseline, in the
   same process).

Writes ``docs/results/real/realtime.md``.

    python benchmarks/realtime.py [--log intel] [--rates 1,20] [--map-every 100]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

import evoslam
from evoslam.online.mapper import Laser

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "results" / "real" / "realtime.md"


def data_dir() -> Path:
    env = os.environ.get("EVOSLAM_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "datasets"


def replay_row(name: str, log: evoslam.log.Log, rate: float, seed: int) -> str:
    res = evoslam.replay(log, {"seed": seed}, rate)
    rt = res.metrics.realtime
    assert rt is not None
    period_ms = 1000.0 * log.duration / max(len(log) - 1, 1) / rate
    same = "—"
    if rt.skipped == 0:
        same = "yes" if np.array_equal(res.poses, evoslam.slam(log, {"seed": seed}).poses) else "NO"
    row = (
        f"| {name} | {rate:g}× | {rt.scans} | {rt.skipped} | {rt.p50_ms:.1f} / {rt.p99_ms:.1f} / "
        f"{rt.max_ms:.0f} | {rt.add_p50_ms:.1f} / {rt.add_p99_ms:.1f} / {rt.add_max_ms:.0f} | "
        f"{period_ms:.0f} | {rt.p99_ms / period_ms:.2f} | {res.metrics.wall_s:.0f} | {same} |"
    )
    print(row, flush=True)
    return row


def map_row(name: str, log: evoslam.log.Log, every: int, seed: int) -> str:
    cost: list[float] = []
    with evoslam.Mapper({"seed": seed}, laser=Laser.of(log)) as mapper:
        for i in range(len(log)):
            mapper.add(log.times[i], log.ranges[i], log.odom[i])
            if i % every == every - 1:
                t0 = time.perf_counter()
                mapper.map()
                cost.append(time.perf_counter() - t0)
        image = mapper.map()
        m = mapper._m
        t0 = time.perf_counter()  # the baseline: the same grid drawn whole, at once
        m.live.to_image(mapper.config.grid)
        whole = time.perf_counter() - t0
    ms = np.array(cost) * 1000.0
    assert image is not None
    rows, cols = image.data.shape
    row = (
        f"| {name} | every {every} scans ({len(ms)} calls) | {np.median(ms):.1f} / "
        f"{np.percentile(ms, 99):.1f} / {ms.max():.0f} | {whole * 1000:.0f} | "
        f"{np.median(ms) / (whole * 1000):.2f} | {cols} × {rows} |"
    )
    print(row, flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", default="intel")
    ap.add_argument("--rates", default="1,20")
    ap.add_argument("--map-every", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    path = data_dir() / f"{a.log}.clf.gz"
    log = evoslam.load_log(path)
    rates = [float(r) for r in a.rates.split(",") if r]
    head = (
        "| log | rate | scans | dropped | latency p50 / p99 / max [ms] | the mapper's own "
        "p50 / p99 / max [ms] | laser period at that rate [ms] | p99 / period | wall [s] | "
        "poses = batch run's |\n|" + "---|" * 10
    )
    print(head)
    replays = [replay_row(a.log, log, r, a.seed) for r in rates]
    mhead = (
        "| log | map() | cost p50 / p99 / max [ms] | whole map drawn at once [ms] | "
        "ratio | map [cells] |\n|---|---|---|---|---|---|"
    )
    print(mhead)
    maps = [map_row(a.log, log, a.map_every, a.seed)]
    OUT.write_text(
        "# Live use: real-time replay and the map mid-run\n\n"
        f"`python benchmarks/realtime.py --log {a.log} --rates {a.rates} --map-every "
        f"{a.map_every}` on a 2-core machine, run seed {a.seed}. A replay (`evoslam run LOG "
        "--realtime RATE`, `evoslam.replay`) feeds `evoslam.Mapper` each scan at its stamp on "
        "a clock RATE times faster than the log's. Latency: from a scan's arrival to its pose, "
        "waits behind earlier scans included (Intel's log stores its scans in bursts of up to "
        "14 within a few milliseconds); the mapper's own: the time of `Mapper.add` (a "
        "processed scan's inserts run on a thread after its pose is out, beside the scans that "
        "follow; what is left of them when the next processed scan comes is waited for in "
        "its `add`). A scan is "
        "dropped when the mapper is more than 1 s of the log behind it. How it works: "
        "[design](../../design.md), *The online pipeline*; why: "
        "[decisions](../../decisions.md), *Live*.\n\n"
        + head
        + "\n"
        + "\n".join(replays)
        + "\n\n`map()` while the log is fed as fast as the mapper takes it: each call casts the "
        "scans since the last and draws only the cells they touched; the baseline is the same "
        "map drawn whole.\n\n" + mhead + "\n" + "\n".join(maps) + "\n"
    )


if __name__ == "__main__":
    main()
