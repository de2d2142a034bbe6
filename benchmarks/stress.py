"""The online pipeline on simulated logs of the shapes real logs break it with, and under faults.

Each case is a simulated log (world, simulator settings) and, for some, a ``[faults]``
section; every case runs over seeds 1-3 (the simulation's and the run's seed alike) with
the defaults and with the match judgement turned off (``evoslam.config.UNJUDGED``: the
pipeline as it was without it, in the same process), and reports ATE RMSE after SE(2)
alignment, the largest error of one step between consecutive poses (a jump), the loop
closures and what the judgement did. Writes ``docs/results/robustness/README.md``,
``results.csv`` and one picture per case (seed 1).

    python benchmarks/stress.py [--seeds 3] [--cases building,corridor,...]

Development history, for honesty about what was tuned where: the building and corridor
worlds (simulation seeds 1 and 2) are where the failure mechanisms were found; every
setting was then chosen on the shared MIT CSAIL and ACES logs. The other cases and seed 3
were not looked at before this benchmark ran, except ``wide-laser`` (seed 1), where the
rule that keeps a contradicted closure out of consensus was found.
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evoslam import faults, geometry, metrics
from evoslam.config import UNJUDGED, RunConfig
from evoslam.io.trajectory import Trajectory
from evoslam.plots import plot_maps
from evoslam.run.steps import run
from evoslam.run.truth import Truth
from evoslam.sim import SimConfig, load_world, simulate

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "results" / "robustness"


@dataclass(frozen=True)
class Case:
    name: str
    world: str
    what: str
    sim: dict[str, Any] = field(default_factory=dict)
    faults: dict[str, Any] = field(default_factory=dict)


CASES = [
    Case("building", "building", "dead-end corridors, turn-arounds 0.8 m from the end walls"),
    Case("corridor", "corridor", "a featureless 32 m corridor, there and back"),
    Case(
        "loops",
        "loops",
        "the reference for the three below: six blocks, loops at seven places, no fault",
    ),
    Case(
        "interlaced",
        "loops",
        "a laser interlacing four start angles (181/180 readings)",
        sim={"interlace": 4},
    ),
    Case("dropout", "loops", "20 % of the readings removed", faults={"dropout": 0.2}),
    Case("slip", "loops", "10 odometry slip bursts (0.5 m, 0.2 rad each)", faults={"slip": 10}),
    Case(
        "wide-laser",
        "building",
        "a 270° laser of 1081 beams: the corridor's doors repeat within one view",
        sim={"fov": 1.5 * math.pi, "n_beams": 1081},
    ),
    Case(
        "false-loops",
        "building",
        "false loop closures at 20 % of the accepted ones",
        faults={"false_loops": 0.2},
    ),
]


def one(case: Case, seed: int, judged: bool) -> dict[str, Any]:
    """One run of a case; its figures."""
    sim = simulate(load_world(case.world), SimConfig(**case.sim) if case.sim else None, seed)
    cfg = RunConfig(seed=seed, online={} if judged else UNJUDGED, faults=case.faults)
    truth = Truth(Trajectory(sim.log.times, sim.truth))
    t0 = time.perf_counter()
    out = run(sim.log, cfg, truth)
    wall = time.perf_counter() - t0
    m = out.metrics.to_dict()
    est, tru = out.poses, sim.truth
    step = geometry.relative(est[:-1], est[1:]) - geometry.relative(tru[:-1], tru[1:])
    seen = faults.inject(sim.log, cfg.faults, seed)[0]  # the odometry the run saw
    raw, _ = metrics.trajectory_error(sim.log.times, seen.odom, sim.log.times, sim.truth)
    return {
        "case": case.name,
        "seed": seed,
        "judged": judged,
        "ate": m["truth"]["ate_rmse"],
        "odometry_ate": raw["ate_rmse"],
        "max_step_error": float(np.hypot(step[:, 0], step[:, 1]).max()),
        "loops": m["loops_accepted"],
        "inconsistent": m.get("loops_inconsistent", 0),
        "degenerate": m.get("front_degenerate", 0),
        "rescued": m.get("front_rescued", 0),
        "fallback": m.get("front_fallback", 0),
        "false_accepted": m.get("faults", {}).get("false_loops_accepted", ""),
        "wall_s": wall,
        "_out": out,
        "_sim": sim,
    }


def false_in(case: Case, rows: list[dict[str, Any]]) -> str:
    """False closures let in, per seed ('-' for a case without them)."""
    if "false_loops" not in case.faults:
        return "-"
    return "/".join(str(r["false_accepted"]) for r in rows)


def summary(rows: list[dict[str, Any]], key: str) -> str:
    v = np.array([r[key] for r in rows], dtype=float)
    return f"{v.mean():.3f} [{v.min():.3f}, {v.max():.3f}]"


def picture(case: Case, judged: dict[str, Any], unjudged: dict[str, Any]) -> str:
    """Both maps of seed 1 with the truth carried into each estimate's frame."""
    panels = []
    for title, r in (("without the judgement", unjudged), ("defaults", judged)):
        out, sim = r["_out"], r["_sim"]
        _, align = metrics.trajectory_error(sim.log.times, out.poses, sim.log.times, sim.truth)
        truth = geometry.compose(geometry.inverse(align), sim.truth)
        panels.append(
            (
                f"{case.name}, {title}: ATE {r['ate']:.3f} m",
                out.image,
                [("truth", truth, "tab:green"), ("estimate", out.poses, "tab:red")],
            )
        )
    name = f"{case.name}.png"
    plot_maps(OUT / name, panels)
    return name


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--cases", default=",".join(c.name for c in CASES))
    args = ap.parse_args()
    wanted = args.cases.split(",")
    OUT.mkdir(parents=True, exist_ok=True)
    lines = [
        "| case | what | raw odometry ATE [m] | ATE without the judgement [m] | ATE "
        "[m] | largest step error without / with [m] | closures let in (inconsistent) "
        "| degenerate / rescued / fallback front-end matches | false closures let in |",
        "|" + "---|" * 9,
    ]
    rows_csv, pics = [], []
    for case in (c for c in CASES if c.name in wanted):
        runs = {j: [one(case, s, j) for s in range(1, args.seeds + 1)] for j in (False, True)}
        d, u = runs[True], runs[False]
        lines.append(
            f"| {case.name} | {case.what} | {summary(d, 'odometry_ate')} | "
            f"{summary(u, 'ate')} | **{summary(d, 'ate')}** | "
            f"{max(r['max_step_error'] for r in u):.3f} / "
            f"{max(r['max_step_error'] for r in d):.3f} | "
            f"{sum(r['loops'] for r in d)} ({sum(r['inconsistent'] for r in d)}) | "
            f"{sum(r['degenerate'] for r in d)} / {sum(r['rescued'] for r in d)} / "
            f"{sum(r['fallback'] for r in d)} | "
            f"{false_in(case, d)} |"
        )
        print(lines[-1], flush=True)
        pics.append(picture(case, d[0], u[0]))
        rows_csv += [{k: v for k, v in r.items() if not k.startswith("_")} for r in u + d]
    with (OUT / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows_csv[0]))
        w.writeheader()
        w.writerows(rows_csv)
    (OUT / "README.md").write_text(
        "# Robustness: the online pipeline on simulated failure shapes and faults\n\n"
        f"`python benchmarks/stress.py --seeds {args.seeds}`: every case over simulation and "
        "run seeds 1-"
        f"{args.seeds} (mean [min, max]), with the defaults and with the "
        "match judgement off (`evoslam.config.UNJUDGED`, the pipeline as it was before it). "
        "ATE: RMSE after SE(2) alignment; step error: the largest error of one step between "
        "consecutive poses. Counts are summed over the seeds. How the judgement works: "
        "[docs/decisions.md](../../decisions.md), section *Robustness*.\n\n"
        + "\n".join(lines)
        + "\n\n"
        + "\n".join(f"![{p}]({p})" for p in pics)
        + "\n"
    )


if __name__ == "__main__":
    main()
