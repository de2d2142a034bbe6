"""The building battery: every building, run seeds 1..N, ATE against its reference poses.

Runs ``evoslam run BUILDING/log.clf.gz --seed S`` with the defaults (the reference
``truth.tum`` lies beside each log, so the run's metrics.json holds its ATE) for every
building of the battery (``$EVOSLAM_DATA/battery`` or ``../shared/datasets/battery``)
and run seeds 1..N, and prints a table of ATE (mean [range] over the seeds), odometry's
ATE, the run's own health verdict (computed without the truth: ``health`` in
metrics.json), whether that verdict was right (a run is *broken* when its ATE exceeds
``--broken`` metres) and wall time. With ``--write`` the table, a CSV and one figure of
every building's map (seed 1) go to ``docs/results/battery/``.

``--battery DIR`` runs another realisation of the battery's odometry (the battery's
``make.py SRC OUT SEED`` writes one), ``--config FILE`` runs every log with those
settings, ``--jobs`` runs that many commands at once (the figures of a table are
measured with one), ``--work`` keeps the results folders.

    python benchmarks/battery.py [--seeds 3] [--logs orebro,csail] [--write]
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from real_logs import data_dir, evoslam, spread  # the scripts' shared helpers

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "results" / "battery"
BROKEN = 0.5  # m: a run whose ATE is above this is broken (the verdict must say so)
# GMapping (30 particles) on the shared realisation's files, ATE [m] on the poses it
# processed, measured when the battery was made (2026-12-23): for comparison only
GMAPPING = {
    "acapulco": 0.182,
    "aces": 0.902,
    "belgioioso": 0.256,
    "csail": 0.137,
    "fhw": 0.354,
    "freiburg-campus": 2.09,
    "infinite-corridor": 8.27,
    "intel": 0.163,
    "orebro": 0.499,
}


def battery_dir() -> Path:
    return data_dir() / "battery"


def run_one(
    log: Path, seed: int, work: Path, config: Path | None, broken: float
) -> dict[str, object]:
    name = log.parent.name
    out = work / f"{name}-{seed}"
    extra = ["--config", config] if config else []
    t0 = time.perf_counter()
    r = evoslam("run", log, "--seed", seed, "--out", out, *extra)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        tail = "\n".join(r.stderr.strip().splitlines()[-5:])
        return {"log": name, "seed": seed, "failed": f"exit {r.returncode}: {tail}"}
    m = json.loads((out / "metrics.json").read_text())
    health = m.get("health", {})
    ate = float(m["truth"]["ate_rmse"])
    sound = health.get("verdict", "?") == "sound"
    return {
        "log": name,
        "seed": seed,
        "ate": ate,
        "ate_max": float(m["truth"]["ate_max"]),
        "odometry_ate": float(m["truth_odometry"]["ate_rmse"]),
        "verdict": health.get("verdict", "?"),
        "verdict_right": sound == (ate <= broken),
        "reasons": "; ".join(health.get("reasons", [])),
        "loops": m.get("loops_accepted", 0),
        "wall_s": wall,
        "peak_mb": m["peak_memory_mb"],
        "folder": str(out),
    }


def table(rows: list[dict[str, object]], gmapping: bool = False) -> str:
    """The page's table; ``gmapping``: with GMapping's figures on the shared realisation."""
    lines = [
        "| building | ATE [m], mean [range] over seeds | largest error [m] | odometry ATE [m] | "
        "verdicts (right) | loops | wall [s] (median) | peak [MB] |"
        + (" GMapping ATE [m] |" if gmapping else ""),
        "|---|---|---|---|---|---|---|---|" + ("---|" if gmapping else ""),
    ]
    for name in dict.fromkeys(str(r["log"]) for r in rows):
        rs = [r for r in rows if r["log"] == name]
        ok = [r for r in rs if "failed" not in r]
        if len(ok) < len(rs):
            lines.append(f"| {name} | **{len(rs) - len(ok)} run(s) failed** | | | | | | |")
        if not ok:
            continue
        verdicts = ", ".join(
            f"{r['verdict']}{'' if r['verdict_right'] else ' (wrong)'}" for r in ok
        )
        lines.append(
            f"| {name} | **{spread([float(r['ate']) for r in ok], '.3f')}** | "
            f"{max(float(r['ate_max']) for r in ok):.2f} | {float(ok[0]['odometry_ate']):.2f} | "
            f"{verdicts} | {round(statistics.mean(int(r['loops']) for r in ok))} | "
            f"{statistics.median(float(r['wall_s']) for r in ok):.1f} | "
            f"{max(float(r['peak_mb']) for r in ok):.0f} |"
            + (f" {GMAPPING[name]:.3g} |" if gmapping and name in GMAPPING else "")
            + (" |" if gmapping and name not in GMAPPING else "")
        )
    return "\n".join(lines)


def overview(rows: list[dict[str, object]], path: Path, battery: Path) -> None:
    """One figure of every building's run: its map (map.pgm), the estimate (red) over the
    reference (green), titled with the ATE and the run's own verdict."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from evoslam import geometry
    from evoslam.io.mapfile import read_map
    from evoslam.io.trajectory import read_tum
    from evoslam.metrics import associate

    cols = 3
    fig, axes = plt.subplots((len(rows) + cols - 1) // cols, cols, figsize=(15, 13))
    for ax in axes.flat:
        ax.axis("off")
    for ax, r in zip(axes.flat, rows, strict=False):
        folder = Path(str(r["folder"]))
        m = read_map(folder / "map.yaml")
        h, w = m.data.shape
        x0, y0 = m.origin[0], m.origin[1]
        extent = (x0, x0 + w * m.resolution, y0, y0 + h * m.resolution)
        ax.imshow(m.data, cmap="gray", vmin=0, vmax=255, origin="lower", extent=extent)
        te = read_tum(folder / "trajectory.tum")
        tr = read_tum(battery / str(r["log"]) / "truth.tum")
        i, j = associate(te.times, tr.times)  # by time, as the ATE pairs them
        est, ref = te.poses, tr.poses
        ref_in_map = geometry.compose(geometry.align_se2(ref[j], est[i]), ref)  # map frame
        ax.plot(ref_in_map[:, 0], ref_in_map[:, 1], "-", color="tab:green", lw=1.2)
        ax.plot(est[:, 0], est[:, 1], "-", color="tab:red", lw=0.8)
        pad = 3.0
        lo, hi = est[:, :2].min(0) - pad - 10, est[:, :2].max(0) + pad + 10
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_title(f"{r['log']}: ATE {float(r['ate']):.3f} m, {r['verdict']}", fontsize=11)
    fig.suptitle("estimate (red) over the reference (green), run seed 1", fontsize=12)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="run seeds 1..N")
    ap.add_argument("--logs", default="", help="comma-separated buildings (default: all)")
    ap.add_argument("--battery", type=Path, default=None, help="another realisation's folder")
    ap.add_argument("--config", type=Path, default=None, help="settings for every run")
    ap.add_argument("--jobs", type=int, default=1, help="commands run at once")
    ap.add_argument("--broken", type=float, default=BROKEN, help="ATE of a broken run [m]")
    ap.add_argument("--work", type=Path, default=ROOT / "results" / "battery")
    ap.add_argument("--write", action="store_true", help="write docs/results/battery/")
    args = ap.parse_args()
    folder = args.battery or battery_dir()
    logs = sorted(p for p in folder.glob("*/log.clf*") if (p.parent / "truth.tum").exists())
    if args.logs:
        want = args.logs.split(",")
        logs = [p for p in logs if p.parent.name in want]
    if not logs:
        raise SystemExit(f"no battery logs (NAME/log.clf.gz beside NAME/truth.tum) in {folder}")
    args.work.mkdir(parents=True, exist_ok=True)
    jobs = [(log, s) for log in logs for s in range(1, args.seeds + 1)]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(
            pool.map(lambda j: run_one(j[0], j[1], args.work, args.config, args.broken), jobs)
        )
    for r in rows:
        if "failed" in r:
            print(f"{r['log']} seed {r['seed']}: {r['failed']}", file=sys.stderr)
        else:
            print(
                f"{r['log']:18s} seed {r['seed']}: ATE {float(r['ate']):8.3f} m  "
                f"{r['verdict']:8s} {'' if r['verdict_right'] else 'WRONG '}"
                f"{float(r['wall_s']):6.1f} s  {r['reasons']}"
            )
    text = table(rows)
    print(text)
    ok = [r for r in rows if "failed" not in r]
    right = sum(bool(r["verdict_right"]) for r in ok)
    print(f"verdict right on {right} of {len(ok)} runs; {len(rows) - len(ok)} failed")
    if not args.write:
        return
    if not ok:
        raise SystemExit("every run failed: nothing written")
    write_page(
        ok,
        folder,
        args.seeds,
        args.config,
        args.broken,
        shared=args.battery is None,
        jobs=args.jobs,
    )


def write_page(
    ok: list[dict[str, object]],
    folder: Path,
    seeds: int,
    config: Path | None,
    broken: float,
    shared: bool,
    jobs: int = 1,
) -> None:
    """docs/results/battery/: README.md (the table), results.csv and overview.png (every
    building's map, seed 1; each run's own map.png stays in its results folder)."""
    OUT.mkdir(parents=True, exist_ok=True)
    with (OUT / "results.csv").open("w", newline="") as fh:
        keys = [k for k in ok[0] if k != "folder"]
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(ok)
    overview([r for r in ok if r["seed"] == 1], OUT / "overview.png", folder)
    right = sum(bool(r["verdict_right"]) for r in ok)
    (OUT / "README.md").write_text(
        "# The building battery\n\n"
        f"`python benchmarks/battery.py --seeds {seeds} --write`: `evoslam run "
        "BUILDING/log.clf.gz --seed S` "
        + (f"with the settings of `{config.name}`" if config else "with the defaults")
        + " on each building of the battery "
        + ("" if shared else f"(the realisation in {folder.name}) ")
        + "(real scans of nine public buildings, simulated odometry, reference poses from "
        "GMapping's correction; docs/decisions.md says which buildings chose settings and "
        f"which judged them), run seeds 1-{seeds}, "
        + ("one command" if jobs == 1 else f"{jobs} commands")
        + " at a time on a 2-core machine (quiet timings: [speed](../real/speed.md)). "
        "ATE: SE(2) alignment onto the reference, RMSE of positions; the "
        "reference is good to a few centimetres, so below about 0.05 m the figures do not "
        "rank. The verdict is the run's own (metrics.json `health`, computed without the "
        f"reference); a run above {broken} m is broken, and the verdict is right when it "
        "says `broken` exactly then (runs broken on purpose, and the verdict on them: "
        "`tests/test_health.py`). Wall time: the whole command; peak: its resident set."
        + (
            " GMapping (30 particles) on the same files, for comparison: ATE on the poses "
            "it processed."
            if shared
            else ""
        )
        + "\n\n"
        + table(ok, gmapping=shared)
        + f"\n\nVerdict right on {right} of {len(ok)} runs.\n\n"
        + "![every building's map, seed 1: estimate over the reference](overview.png)\n"
    )


if __name__ == "__main__":
    main()
