"""Speed of the whole ``evoslam run`` command: threads, a busy machine, and a long log.

Every figure is the wall time of the whole command (a subprocess: reading, SLAM, map,
writing) and the peak resident memory it reports; ratios are against a baseline run by
this script in the same invocation, on the same machine:

1. **threads**: a log (default Intel) with the default threads against
   ``NUMBA_NUM_THREADS=1``;
2. **load**: a log (default MIT CSAIL) quiet, against beside one single-threaded busy
   Python loop this script starts (default threads and one thread);
3. **scale**: the simulator's ``loops`` world driven round its route ``--laps`` times
   (default 7: about 2.2 km, 15 700 scans; simulated once, kept in ``results/speed/``),
   with time and memory per 1000 scans along the log (the run's ``trace`` in
   ``metrics.json``), plotted to ``docs/results/real/scale.png``;
4. **killian**: MIT Killian Court (``bags/mit-killian.clf2bag.bag``: 17 480 scans, 1.9 km),
   wall time, peak memory and the run's own health verdict, time and memory per 1000
   scans along it, and its map (``docs/results/real/killian.png``).

Writes ``docs/results/real/speed.md``.

    python benchmarks/speed.py [--repeat 1] [--only threads,load,scale,killian] [--laps 7]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "results" / "real"
WORK = ROOT / "results" / "speed"
WORLDS = ROOT / "src" / "evoslam" / "sim" / "worlds"


def data_dir() -> Path:
    env = os.environ.get("EVOSLAM_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "datasets"


def evoslam_cmd() -> list[str]:
    exe = Path(sys.executable).with_name("evoslam")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "evoslam.cli"]


def run(
    log: Path, tag: str, env: dict[str, str] | None = None, args: list[str] | None = None
) -> dict[str, float]:
    """One whole ``evoslam run``: wall [s], peak memory [MB], and its metrics."""
    out = WORK / tag
    t0 = time.perf_counter()
    base = {k: v for k, v in os.environ.items() if k != "NUMBA_NUM_THREADS"}  # the default
    r = subprocess.run(
        [*evoslam_cmd(), "run", str(log), "--out", str(out), *(args or [])],
        capture_output=True,
        text=True,
        env={**base, **(env or {})},
        check=False,
    )
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{log}: evoslam run failed:\n{r.stderr}")
    m = json.loads((out / "metrics.json").read_text())
    return {
        "wall": wall,
        "peak_mb": m["peak_memory_mb"],
        "threads": m.get("threads", 0),
        "scans": m["scans"],
        "metrics": m,
    }


def median_run(
    log: Path,
    tag: str,
    repeat: int,
    env: dict[str, str] | None = None,
    args: list[str] | None = None,
) -> dict[str, float]:
    runs = [run(log, tag, env, args) for _ in range(repeat)]
    best = sorted(runs, key=lambda r: r["wall"])[len(runs) // 2]
    return {**best, "wall": statistics.median(r["wall"] for r in runs)}


class Busy:
    """One single-threaded busy Python loop beside the runs (a context manager)."""

    def __enter__(self) -> Busy:
        self.proc = subprocess.Popen([sys.executable, "-c", "while True:\n    pass"])
        time.sleep(0.5)
        return self

    def __exit__(self, *exc: object) -> None:
        self.proc.kill()
        self.proc.wait()


def threads_section(log: Path, repeat: int) -> list[str]:
    one = median_run(log, "threads-1", repeat, {"NUMBA_NUM_THREADS": "1"})
    default = median_run(log, "threads-default", repeat)
    cores = os.cpu_count() or 1
    every = median_run(log, "threads-all", repeat, args=["--threads", str(cores)])
    return [
        f"### Threads: `{log.name}`",
        "",
        "| threads | wall [s] | peak memory [MB] |",
        "|---|---|---|",
        f"| 1 (`NUMBA_NUM_THREADS=1`) | {one['wall']:.1f} | {one['peak_mb']:.0f} |",
        f"| default ({default['threads']}) | {default['wall']:.1f} | {default['peak_mb']:.0f} |",
        f"| `--threads {cores}` (graph process beside the front-end) | {every['wall']:.1f} | "
        f"{every['peak_mb']:.0f} |",
        "",
        f"Default threads are **{one['wall'] / default['wall']:.2f}×** as fast as one, "
        f"`--threads {cores}` **{one['wall'] / every['wall']:.2f}×** (target ≥ 1.5×).",
        "",
    ]


def load_section(log: Path, repeat: int) -> list[str]:
    rows = []
    cores = str(os.cpu_count() or 1)
    for label, env, args in (
        ("default", None, None),
        ("1 thread", {"NUMBA_NUM_THREADS": "1"}, None),
        (f"`--threads {cores}`", None, ["--threads", cores]),
    ):
        quiet = median_run(log, "load-quiet", repeat, env, args)
        with Busy():
            busy = median_run(log, "load-busy", repeat, env, args)
        rows.append(
            f"| {label} | {quiet['wall']:.1f} | {busy['wall']:.1f} | "
            f"**{busy['wall'] / quiet['wall']:.2f}×** |"
        )
    return [
        f"### Beside a busy process: `{log.name}`",
        "",
        "| threads | quiet [s] | beside one busy loop [s] | ratio |",
        "|---|---|---|---|",
        *rows,
        "",
        "Target: at most 1.3× with the default threads.",
        "",
    ]


def long_log(laps: int) -> Path:
    """The ``loops`` world with its route driven ``laps`` times, simulated once."""
    folder = WORK / f"loops-x{laps}"
    if (folder / "log.clf").exists():
        return folder / "log.clf"
    plan = (WORLDS / "loops.txt").read_text()
    route = re.search(r"^route: (.*)$", plan, re.M)
    assert route is not None
    stops = route.group(1).split()
    long = " ".join(stops + stops[1:] * (laps - 1))
    world = WORK / f"loops-x{laps}.txt"
    WORK.mkdir(parents=True, exist_ok=True)
    world.write_text(
        plan.replace(route.group(0), f"route: {long}").replace(
            "name: loops", f"name: loops-x{laps}"
        )
    )
    r = subprocess.run(
        [*evoslam_cmd(), "simulate", "--world", str(world), "--seed", "1", "--out", str(folder)],
        capture_output=True,
        text=True,
        check=False,
    )
    if r.returncode != 0:
        raise SystemExit(f"simulating {world} failed:\n{r.stderr}")
    return folder / "log.clf"


def scale_section(laps: int) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    log = long_log(laps)
    r = run(log, f"scale-x{laps}")
    m = r["metrics"]
    tr = np.array(m["trace"], dtype=float)  # scans done, seconds, resident MB
    per = np.diff(tr[:, 1]) / np.diff(tr[:, 0]) * 1000  # s per 1000 scans of the log
    mid = 0.5 * (tr[1:, 0] + tr[:-1, 0])
    half = len(per) // 2
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot(mid, per, ".-")
    ax[0].set(
        xlabel="scans of the log",
        ylabel="s per 1000 scans",
        ylim=(0, None),
        title="time per scan along the log",
    )
    ax[1].plot(tr[:, 0], tr[:, 2], ".-")
    ax[1].set(
        xlabel="scans of the log",
        ylabel="resident memory [MB]",
        ylim=(0, None),
        title="resident memory along the log",
    )
    fig.suptitle(
        f"loops world x{laps}: {m['scans']} scans, {r['wall']:.0f} s, peak "
        f"{r['peak_mb']:.0f} MB (the graph process's "
        f"{m.get('worker_memory_mb', 0):.0f} MB included)"
    )
    fig.tight_layout()
    OUT.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT / "scale.png", dpi=110)
    plt.close(fig)
    return [
        f"### A long log: the `loops` world driven {laps} times",
        "",
        "| scans | wall [s] | peak memory [MB] (graph process's) | s per 1000 scans, first / "
        "second half | memory growth per 1000 scans, second half [MB] |",
        "|---|---|---|---|---|",
        f"| {m['scans']} | {r['wall']:.1f} | {r['peak_mb']:.0f} "
        f"({m.get('worker_memory_mb', 0):.0f}) | "
        f"{per[:half].mean():.2f} / {per[half:].mean():.2f} | "
        f"{np.polyfit(tr[half:, 0], tr[half:, 2], 1)[0] * 1000:.1f} |",
        "",
        "![time and memory along a long log](scale.png)",
        "",
    ]


def per_thousand(trace: list[list[float]], bins: int = 6) -> list[tuple[int, int, float, float]]:
    """The run's trace (scans done, seconds, resident MB) cut into ``bins`` stretches of the
    log: (first scan, last scan, s per 1000 scans, resident MB at the end)."""
    import numpy as np

    tr = np.array(trace, dtype=float)
    cut = np.linspace(0, len(tr) - 1, bins + 1).round().astype(int)
    return [
        (
            int(tr[a, 0]),
            int(tr[b, 0]),
            (tr[b, 1] - tr[a, 1]) / (tr[b, 0] - tr[a, 0]) * 1000,
            tr[b, 2],
        )
        for a, b in itertools.pairwise(cut)
        if b > a
    ]


def killian_section(repeat: int) -> list[str]:
    log = data_dir() / "bags" / "mit-killian.clf2bag.bag"
    r = median_run(log, "killian", repeat, args=["--seed", "1"])
    m = r["metrics"]
    h = m.get("health") or {}
    OUT.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(WORK / "killian" / "map.png", OUT / "killian.png")
    rows = [f"| {a}–{b} | {t:.2f} | {mb:.0f} |" for a, b, t, mb in per_thousand(m["trace"])]
    half = per_thousand(m["trace"], 2)
    return [
        f"### MIT Killian Court: `{log.name}`",
        "",
        "| scans | processed | wall [s] | peak memory [MB] | health | loop closures |",
        "|---|---|---|---|---|---|",
        f"| {m['scans']} | {m['processed_scans']} | {r['wall']:.1f} | {r['peak_mb']:.0f} | "
        f"{h.get('verdict', '-')} | {m.get('loops_accepted', '-')} |",
        "",
        "Time and resident memory along the log (the main loop; the final passes come after "
        "its last row):",
        "",
        "| scans of the log | s per 1000 scans | resident memory at the end [MB] |",
        "|---|---|---|",
        *rows,
        "",
        f"Second half against first: **{half[1][2] / half[0][2]:.2f}×** the time per scan.",
        "",
        "![Killian Court: raw odometry and the map](killian.png)",
        "",
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1, help="runs per figure (median)")
    ap.add_argument("--only", default="threads,load,scale,killian")
    ap.add_argument("--threads-log", default="intel.clf.gz")
    ap.add_argument("--load-log", default="mit-csail.clf.gz")
    ap.add_argument("--laps", type=int, default=7)
    args = ap.parse_args()
    parts = args.only.split(",")
    WORK.mkdir(parents=True, exist_ok=True)
    text = [
        "# Speed: threads, load and scale",
        "",
        f"`python benchmarks/speed.py --repeat {args.repeat}` on this machine "
        f"({os.cpu_count()} cores): wall time of the whole `evoslam run` command "
        "(median of the repeats) and its peak resident memory.",
        "",
    ]
    if "threads" in parts:
        text += threads_section(data_dir() / args.threads_log, args.repeat)
        print("\n".join(text[-10:]), flush=True)
    if "load" in parts:
        text += load_section(data_dir() / args.load_log, args.repeat)
        print("\n".join(text[-10:]), flush=True)
    if "scale" in parts:
        text += scale_section(args.laps)
        print("\n".join(text[-7:]), flush=True)
    if "killian" in parts:
        text += killian_section(args.repeat)
        print("\n".join(text[-20:]), flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "speed.md").write_text("\n".join(text))


if __name__ == "__main__":
    main()
