"""The online pipeline on the real benchmark logs, against the published numbers (issue #7).

Runs ``evoslam run LOG`` (defaults, no per-log flags) on every shared log with
a ``.relations`` file (``$EVOSLAM_DATA`` or ``../shared/datasets``), evaluates
it with ``evoslam eval --relations``, and writes ``docs/results/real/README.md``,
``results.csv`` and a map picture per run. One row per front-end method on
MIT CSAIL (the shortest log), the default method on the others.

    python benchmarks/real_logs.py [--methods hom,ga,lbgaom,rmhc] [--all-methods]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "results" / "real"
# Kümmerle et al. 2009, translational error [m]: scan matching, RBPF (GMapping), graph mapping
PUBLISHED = {
    "intel": ("0.220 ± 0.296", "0.070 ± 0.083", "0.031 ± 0.026"),
    "aces": ("0.173 ± 0.614", "0.060 ± 0.049", "0.044 ± 0.044"),
    "mit-csail": ("0.106 ± 0.325", "0.049 ± 0.049", "0.004 ± 0.009"),
}
TARGET = {"intel": (0.031, 50.0), "aces": (0.044, 19.0), "mit-csail": (0.030, 34.0)}


def data_dir() -> Path:
    env = os.environ.get("EVOSLAM_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "datasets"


def evoslam(*args: str) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("evoslam")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "evoslam.cli"]
    return subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True, check=False)


def run_one(log: Path, relations: Path, method: str, work: Path) -> dict[str, object]:
    name = log.name.removesuffix(".gz").removesuffix(".clf")
    out = work / f"{name}-{method}"
    t0 = time.perf_counter()
    r = evoslam("run", log, "--method", method, "--out", out)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{log}: evoslam run failed:\n{r.stderr}")
    e = evoslam("eval", out, "--relations", relations, "--json")
    ev = json.loads(e.stdout)
    m = json.loads((out / "metrics.json").read_text())
    OUT.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(out / "map.png", OUT / f"{name}-{method}.png")
    return {"dataset": name, "method": method,
            "trans_mean": ev["trans_mean"], "trans_std": ev["trans_std"],
            "rot_mean": ev["rot_mean"], "rot_std": ev["rot_std"], "relations": ev["n"],
            "wall_s": wall, "rtf": m["log_duration_s"] / wall,
            "peak_mb": m["peak_memory_mb"], "scans": m["scans"],
            "processed": m.get("processed_scans"), "loops": m.get("loops_accepted"),
            "rejected": m.get("loops_rejected")}


def table(rows: list[dict[str, object]]) -> str:
    head = ("| dataset | method | trans. error [m] | rot. error [deg] | wall [s] | real-time "
            "factor | peak memory [MB] | loops acc./rej. | target (m, s) | published: scan "
            "matching / GMapping / graph mapping [m] |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        tgt = TARGET.get(str(r["dataset"]))
        pub = " / ".join(PUBLISHED.get(str(r["dataset"]), ("-", "-", "-")))
        lines.append(
            f"| {r['dataset']} | {r['method']} | {r['trans_mean']:.3f} ± {r['trans_std']:.3f} "
            f"| {r['rot_mean']:.2f} ± {r['rot_std']:.2f} | {r['wall_s']:.1f} | {r['rtf']:.1f} "
            f"| {r['peak_mb']:.0f} | {r['loops']}/{r['rejected']} | "
            f"{'≤ {:.3f}, ≤ {:.0f}'.format(*tgt) if tgt else '-'} | {pub} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="hom,ga,lbgaom,rmhc",
                    help="front-end methods run on MIT CSAIL (the first on every log)")
    ap.add_argument("--all-methods", action="store_true", help="every method on every log")
    ap.add_argument("--work", type=Path, default=ROOT / "results" / "real")
    args = ap.parse_args()
    methods = args.methods.split(",")
    logs = sorted(p for p in data_dir().glob("*.clf*")
                  if p.with_name(p.name.split(".")[0] + ".relations").exists())
    if not logs:
        raise SystemExit(f"no logs with .relations files in {data_dir()}")
    rows = []
    for log in logs:
        rel = log.with_name(log.name.split(".")[0] + ".relations")
        todo = methods if (args.all_methods or log.name.startswith("mit")) else methods[:1]
        for method in todo:
            rows.append(run_one(log, rel, method, args.work))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    text = table(rows)
    print(text)
    OUT.mkdir(parents=True, exist_ok=True)
    with (OUT / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    pics = "\n".join(f"![{r['dataset']} {r['method']}]({r['dataset']}-{r['method']}.png)"
                     for r in rows)
    (OUT / "README.md").write_text(
        "# The online pipeline on the real benchmark logs\n\n"
        "`python benchmarks/real_logs.py`: `evoslam run LOG` with the defaults (only "
        "`--method` varies), then `evoslam eval --relations` (Kümmerle et al. 2009). Wall time "
        "is the whole command (reading, SLAM, map, writing) on a shared 2-core machine; "
        "real-time factor = log duration / wall time; peak memory is the process's maximum "
        "resident set.\n\n" + text + "\n\n" + pics + "\n")


if __name__ == "__main__":
    main()
