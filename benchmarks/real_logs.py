"""The online pipeline on the real benchmark logs over seeds, against the published numbers.

Runs ``evoslam run LOG --seed S`` (defaults, no per-log flags) for seeds 1..N on every
shared log with a ``.relations`` file (``$EVOSLAM_DATA`` or ``../shared/datasets``),
evaluates each with ``evoslam eval --relations``, and writes
``docs/results/real/README.md``, ``results.csv`` and a map picture per log (seed 1).
Every accuracy figure is the mean over the seeds with their range; wall time is the
median. With ``--faults`` it also runs the logs with ``[faults] false_loops = 0.2`` and
``dropout = 0.2`` (same seeds) and prints each fault's error as a ratio of the error
without it. ``--methods`` adds rows for other front-end methods on MIT CSAIL.

    python benchmarks/real_logs.py [--seeds 3] [--faults] [--logs intel,aces]
        [--methods hom,ga,lbgaom,rmhc]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "results" / "real"
# translational error [m]: Kümmerle et al. 2009 (scan matching, GMapping, graph mapping) and
# Hess et al. 2016, Table II (Cartographer)
PUBLISHED = {
    "intel": {
        "scan matching": 0.220,
        "GMapping": 0.070,
        "graph mapping": 0.031,
        "Cartographer": 0.0229,
    },
    "aces": {
        "scan matching": 0.173,
        "GMapping": 0.060,
        "graph mapping": 0.044,
        "Cartographer": 0.0375,
    },
    "mit-csail": {
        "scan matching": 0.106,
        "GMapping": 0.049,
        "graph mapping": 0.004,
        "Cartographer": 0.0319,
    },
}
FAULTS = {"false_loops": "[faults]\nfalse_loops = 0.2\n", "dropout": "[faults]\ndropout = 0.2\n"}


def data_dir() -> Path:
    env = os.environ.get("EVOSLAM_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "datasets"


def evoslam(*args: str) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("evoslam")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "evoslam.cli"]
    return subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True, check=False)


def run_one(
    log: Path, relations: Path, method: str, seed: int, work: Path, config: Path | None = None
) -> dict[str, object]:
    name = log.name.removesuffix(".gz").removesuffix(".clf")
    tag = f"{name}-{method}-{seed}" + (f"-{config.stem}" if config else "")
    out = work / tag
    extra = ["--config", config] if config else []
    t0 = time.perf_counter()
    r = evoslam("run", log, "--method", method, "--seed", str(seed), "--out", out, *extra)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{log}: evoslam run failed:\n{r.stderr}")
    e = evoslam("eval", out, "--relations", relations, "--json")
    ev = json.loads(e.stdout)
    m = json.loads((out / "metrics.json").read_text())
    return {
        "dataset": name,
        "method": method,
        "seed": seed,
        "faults": config.stem if config else "",
        "trans_mean": ev["trans_mean"],
        "trans_std": ev["trans_std"],
        "trans_max": ev["trans_max"],
        "rot_mean": ev["rot_mean"],
        "relations": ev["n"],
        "wall_s": wall,
        "rtf": m["log_duration_s"] / wall,
        "peak_mb": m["peak_memory_mb"],
        "scans": m["scans"],
        "loops": m.get("loops_accepted"),
        "inconsistent": m.get("loops_inconsistent"),
        "false_accepted": m.get("faults", {}).get("false_loops_accepted", ""),
        "false_injected": m.get("faults", {}).get("false_loops_injected", ""),
        "folder": str(out),
    }


def let_in(rows: list[dict[str, object]]) -> str:
    """False closures accepted / injected per seed ('-' for a fault that injects none)."""
    if rows[0]["false_injected"] == "":
        return "-"
    return ", ".join(f"{r['false_accepted']} / {r['false_injected']}" for r in rows)


def spread(values: list[float], fmt: str = ".4f") -> str:
    return (
        f"{statistics.mean(values):{fmt}} [{min(values):{fmt}}, {max(values):{fmt}}]"
        if len(values) > 1
        else f"{values[0]:{fmt}}"
    )


def table(groups: dict[tuple[str, str], list[dict[str, object]]]) -> str:
    head = (
        "| dataset | method | trans. error [m], mean [range] over seeds | largest [m] | "
        "rot. error [deg] | wall [s] (median) | peak memory [MB] | closures in "
        "(inconsistent) | Cartographer [m] | graph mapping [m] | GMapping [m] |"
    )
    lines = [head, "|" + "---|" * 11]
    for (name, method), rows in groups.items():
        pub = PUBLISHED.get(name, {})
        lines.append(
            f"| {name} | {method} | **{spread([r['trans_mean'] for r in rows])}** | "
            f"{max(r['trans_max'] for r in rows):.3f} | "
            f"{statistics.mean(r['rot_mean'] for r in rows):.2f} | "
            f"{statistics.median(r['wall_s'] for r in rows):.1f} | "
            f"{max(r['peak_mb'] for r in rows):.0f} | "
            f"{round(statistics.mean(r['loops'] for r in rows))} "
            f"({round(statistics.mean(r['inconsistent'] or 0 for r in rows))}) | "
            f"{pub.get('Cartographer', '-')} | {pub.get('graph mapping', '-')} | "
            f"{pub.get('GMapping', '-')} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument(
        "--methods",
        default="hom",
        help="front-end methods run on MIT CSAIL (the first on every log)",
    )
    ap.add_argument("--logs", default="", help="comma-separated names (default: all)")
    ap.add_argument(
        "--faults", action="store_true", help="also run with false_loops = 0.2 and dropout = 0.2"
    )
    ap.add_argument("--work", type=Path, default=ROOT / "results" / "real")
    args = ap.parse_args()
    methods = args.methods.split(",")
    logs = sorted(
        p
        for p in data_dir().glob("*.clf*")
        if p.with_name(p.name.split(".")[0] + ".relations").exists()
    )
    if args.logs:
        logs = [p for p in logs if p.name.split(".")[0] in args.logs.split(",")]
    if not logs:
        raise SystemExit(f"no logs with .relations files in {data_dir()}")
    args.work.mkdir(parents=True, exist_ok=True)
    seeds = range(1, args.seeds + 1)
    groups: dict[tuple[str, str], list[dict[str, object]]] = {}
    fault_rows: list[dict[str, object]] = []
    for log in logs:
        rel = log.with_name(log.name.split(".")[0] + ".relations")
        for method in methods if log.name.startswith("mit") else methods[:1]:
            rows = [run_one(log, rel, method, s, args.work) for s in seeds]
            groups[(str(rows[0]["dataset"]), method)] = rows
            print(table({(str(rows[0]["dataset"]), method): rows}).splitlines()[-1], flush=True)
        if args.faults:
            for fault, text in FAULTS.items():
                cfg = args.work / f"{fault}.toml"
                cfg.write_text(text)
                fault_rows += [run_one(log, rel, methods[0], s, args.work, cfg) for s in seeds]
    OUT.mkdir(parents=True, exist_ok=True)
    rows_all = [r for rows in groups.values() for r in rows] + fault_rows
    with (OUT / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(
            fh, fieldnames=[k for k in rows_all[0] if k != "folder"], extrasaction="ignore"
        )
        w.writeheader()
        w.writerows(rows_all)
    pics = []
    for (name, method), rows in groups.items():
        pic = f"{name}-{method}.png"
        shutil.copyfile(Path(str(rows[0]["folder"])) / "map.png", OUT / pic)
        pics.append(f"![{name} {method}]({pic})")
    text = table(groups)
    fault_text = ""
    if fault_rows:
        lines = [
            "| dataset | fault | trans. error [m] with it | without | ratio (per seed) | "
            "false closures let in / injected, per seed |",
            "|---|---|---|---|---|---|",
        ]
        for (name, _method), rows in groups.items():
            for fault in FAULTS:
                fr = [r for r in fault_rows if r["dataset"] == name and r["faults"] == fault]
                if not fr:
                    continue
                ratios = [f["trans_mean"] / b["trans_mean"] for f, b in zip(fr, rows, strict=True)]
                lines.append(
                    f"| {name} | {fault} = 0.2 | {spread([r['trans_mean'] for r in fr])}"
                    f" | {spread([r['trans_mean'] for r in rows])} | "
                    f"{spread(ratios, '.3f')} | "
                    f"{let_in(fr)} |"
                )
        fault_text = "\n\n## Under faults\n\n" + "\n".join(lines)
        print(fault_text)
    print(text)
    (OUT / "README.md").write_text(
        "# The online pipeline on the real benchmark logs\n\n"
        f"`python benchmarks/real_logs.py --seeds {args.seeds}"
        f"{' --faults' if args.faults else ''}`: `evoslam run LOG --seed S` with the "
        "defaults, then `evoslam eval --relations` (the metric of Kümmerle et al. 2009), "
        f"seeds 1-{args.seeds}. Wall time is the whole command (reading, SLAM, map, writing) "
        "on a shared 2-core machine; peak memory is the process's maximum resident set. "
        "Published: Cartographer from Hess et al. 2016 (Table II), the others from "
        "Kümmerle et al. 2009. Settings were chosen on MIT CSAIL and ACES; Intel was "
        "judged, except the form of one setting (`online.front.doubt`: docs/decisions.md, "
        '"Generalisation"). Quiet, repeated timings: [speed](speed.md).\n\n'
        + text
        + fault_text
        + "\n\n"
        + "\n".join(pics)
        + "\n"
    )


if __name__ == "__main__":
    main()
