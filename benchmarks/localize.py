"""Localisation on a saved map: global starts and kidnappings, HOM against MCL.

For each log: its map and reference poses come from ``evoslam run LOG --seed 1`` (made
once into ``--work``). Then, for each method (HOM, the thesis' hybrid; MCL, AMCL's scheme
on the same field with the same unit of cost):

- ``--starts`` global starts at random scan indices (unknown pose): the log from there for
  ``TRIAL`` seconds; a success is an estimate within 0.3 m and 5° of the reference no later
  than ``WITHIN`` seconds after the start that stays within it to the trial's end;
- ``--kidnaps`` kidnappings: tracking from the reference pose, then after ``SETTLE``
  seconds the odometry jumps by 5–20 m in a random direction and turns by a random
  heading; recovered likewise within ``WITHIN`` seconds of the jump.

Scans whose reference pose its own scan contradicts (below half the log's median agreement
with the map), and the scans of a stall (the same odometry reading repeated, then a step
that catches up the motion: the reference there is held from before it), are not judged,
for either method; where a scan refutes its reference (a pose beyond the success bounds
fits it clearly better) either pose counts (:func:`trusted`). It prints, and with
``--write`` writes to docs/results/localize/: the success rate, the
time (log seconds and scans) and evaluations to converge (median over the successes), the
tracking error after convergence, and the speed against the log's own pace; and figures.

    python benchmarks/localize.py [--logs intel,aces,mit-csail] [--starts 50] [--kidnaps 20]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from functools import lru_cache
from pathlib import Path

import numpy as np
from real_logs import data_dir, evoslam  # the scripts' shared helpers

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "results" / "localize"
TRIAL = 45.0  # s of log time a trial runs
WITHIN = 30.0  # s of log time to converge
SETTLE = 10.0  # s tracked before a kidnapping
POS, HEAD = 0.3, math.radians(5.0)  # success: within these of the reference
TRUST = 0.5  # a reference pose whose scan fits the map half as well as the log's median: unjudged
STALL_M, STALL_TURN = 0.05, math.radians(2.0)  # a stall's catch-up: its scans unjudged
# a reference pose its own scan refutes: a pose found from it (Gauss–Newton from headings
# every REFIT_STEP within ±REFIT_TURN) beyond the success bounds fits it REFIT_GAIN better
REFIT_TURN, REFIT_STEP, REFIT_GAIN = math.radians(20.0), math.radians(2.0), 0.1


def log_path(name: str) -> Path:
    """A shared log by name (``intel``), a battery building (``battery/fhw``) or a path."""
    d = data_dir()
    for p in (d / f"{name}.clf.gz", d / name / "log.clf.gz", Path(name)):
        if p.exists():
            return p
    raise SystemExit(f"{name}: no such log under {d}")


def make_map(name: str, work: Path) -> Path:
    """The map and poses of ``evoslam run LOG --seed 1`` (made once)."""
    out = work / f"map-{name.replace('/', '-')}"
    if not (out / "metrics.json").exists():
        r = evoslam("run", log_path(name), "--seed", "1", "--out", out)
        if r.returncode != 0:
            raise SystemExit(f"{name}: evoslam run failed:\n{r.stderr}")
    return out


@lru_cache(maxsize=4)
def _inputs(name: str, folder: str):
    import evoslam
    from evoslam.io.mapfile import read_map
    from evoslam.io.trajectory import read_tum
    from evoslam.localize.run import aligned

    log = evoslam.load_log(log_path(name))
    path = Path(folder) / "trajectory.tum"
    tr = read_tum(path)
    ref = aligned(tr.times, tr.poses, log.times, path)  # by time: a row per scan
    image = read_map(Path(folder) / "map.yaml")
    return log, image, ref, *trusted(log, image, ref)


def trusted(log, image, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scans whose reference pose the map agrees with: its scan's mean likelihood there
    (the tracker's measure) at least ``TRUST`` × the log's median. The reference is the
    mapping run's pose at every scan, and at a scan that run did not process itself (a pose
    carried by odometry from its neighbours, re-matched only where its final pass's check
    let it) it can be wrong; a trial is judged at the others. Nor are the scans of a stall
    (:func:`stalls`): the mapping run does not process a scan without motion, so its pose
    there is the last one held, wherever the robot went while the odometry stalled (MIT
    CSAIL turns 85° through such a stall, at scans 1580–1583, where the held reference fits
    its scans 0.31–0.55 and poses turning through it 0.93–0.97). Independent of the method.

    Also, per scan, the pose its own scan puts in the reference's place where it refutes
    it (NaN elsewhere): the best pose Gauss–Newton finds from the reference turned by up to
    ``REFIT_TURN``, when that lies beyond the success bounds and fits the scan
    ``REFIT_GAIN`` better (Intel: scans stamped within 1 ms of each other while the robot
    turns, where the mapping run's pose fits its scan 0.60–0.84 and one 6–15° away
    0.93–0.999; 53 of 13 631 scans). A pose near either is right there (:func:`trial`)."""
    from evoslam.localize import Localizer, localize_settings
    from evoslam.online.mapper import Laser
    from evoslam.online.motion import thin

    loc = Localizer(image, localize_settings({}), Laser.of(log))
    score = np.zeros(len(log))
    refit = np.full((len(log), 3), np.nan)
    turns = np.arange(-REFIT_TURN, REFIT_TURN + 1e-9, REFIT_STEP)
    for i in range(len(log)):
        pts = loc.points(log.ranges[i], log.scan_angles(i))
        if len(pts) < 4:
            continue
        p = thin(pts, 360)
        score[i] = loc.field.climb(ref[i], p, 0)[1]
        q, best = max(
            (loc.field.climb(ref[i] + (0.0, 0.0, t), p, 10) for t in turns), key=lambda qs: qs[1]
        )
        d, h = errors(q[None], ref[i : i + 1])
        far = not (d[0] < POS and h[0] < HEAD)  # beyond the success bounds (trial())
        if far and best >= score[i] + REFIT_GAIN:
            refit[i] = q
    return (score >= TRUST * np.median(score)) & ~stalls(log.odom), refit


def stalls(odom: np.ndarray) -> np.ndarray:
    """The scans of each run of exactly repeated odometry readings that ends in a step of
    more than ``STALL_M`` or ``STALL_TURN`` (the motion of the run caught up; a robot that
    stood still moves less when it starts again)."""
    from evoslam.geometry import relative

    n = len(odom)
    same = np.zeros(n, dtype=bool)
    same[1:] = (odom[1:] == odom[:-1]).all(axis=1)
    out = np.zeros(n, dtype=bool)
    i = 1
    while i < n:
        if not same[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and same[j + 1]:
            j += 1
        if j + 1 < n:  # the run i..j repeats reading i - 1; reading j + 1 ends it
            step = relative(odom[i - 1], odom[j + 1])
            out[i : j + 1] = math.hypot(step[0], step[1]) > STALL_M or abs(step[2]) > STALL_TURN
        i = j + 1
    return out


def errors(est: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.hypot(est[:, 0] - ref[:, 0], est[:, 1] - ref[:, 1])
    h = np.abs((est[:, 2] - ref[:, 2] + math.pi) % (2 * math.pi) - math.pi)
    return np.where(np.isfinite(d), d, np.inf), np.where(np.isfinite(h), h, np.inf)


def run_trial(task: tuple):
    """Run one global start or kidnapping (``kind``) of ``method`` at scan ``start``: the
    localiser, its seconds, the scan the trial is judged from (the start, or the jump) and
    the scan after its last."""
    from evoslam.geometry import compose, relative
    from evoslam.localize import localize_settings
    from evoslam.localize.run import localize_log

    name, folder, method, kind, start, seed, jump, extra = task
    log, image, ref, _, _ = _inputs(name, folder)
    t = log.times
    cfg = localize_settings({**json.loads(extra), "method": method, "seed": seed})
    odom, initial, first = log.odom, None, start
    if kind == "kidnap":
        initial = ref[start]
        first = int(np.searchsorted(t, t[start] + SETTLE))
        odom = odom.copy()  # the robot is carried off: its odometry jumps at that scan
        base = odom[first - 1]
        odom[first:] = compose(compose(base, jump), relative(base, odom[first:]))
    end = int(np.searchsorted(t, t[first] + TRIAL, side="right"))
    loc, seconds = localize_log(log, image, cfg, initial, range(start, end), odom)
    return loc, seconds, first, end


def trial(task: tuple) -> dict[str, object]:
    """One global start or kidnapping, judged (see the module's docstring)."""
    name, folder, method, kind, start = task[:5]
    log, _, ref, trust, refit = _inputs(name, folder)
    t = log.times
    loc, seconds, first, end = run_trial(task)
    t_from = t[first]
    est = loc.trajectory
    d, h = errors(est, ref[start:end])
    # where its own scan refutes the reference, the nearer of the two poses (trusted())
    alt = refit[start:end]
    has = np.isfinite(alt[:, 0])
    if has.any():
        d2, h2 = errors(est[has], alt[has])
        nearer = np.maximum(d2 / POS, h2 / HEAD) < np.maximum(d[has] / POS, h[has] / HEAD)
        idx = np.flatnonzero(has)[nearer]
        d[idx], h[idx] = d2[nearer], h2[nearer]
    judged = trust[start:end]
    ok = ((d < POS) & (h < HEAD)) | ~judged
    k0 = first - start
    bad = np.flatnonzero(~ok[k0:])
    k = k0 + (int(bad[-1]) + 1 if len(bad) else 0)  # from here on within the bounds ...
    while k < len(ok) and not judged[k]:
        k += 1  # ... from a scan that is judged
    success = k < len(ok) and t[start + k] - t_from <= WITHIN
    ev = np.array(loc.trace.evaluations)
    span = t[end - 1] - t[start]
    return {
        "log": name,
        "method": method,
        "kind": kind,
        "start": start,
        "success": bool(success),
        "seconds": float(t[start + k] - t_from) if success else None,
        "scans": int(k - k0) if success else None,
        "evaluations": int(ev[k0 : k + 1].sum()) if success else None,
        "evaluations_all": int(ev[k0:].sum()),
        "track_m": float(d[k:][judged[k:]].mean()) if success else None,
        "track_deg": float(np.degrees(h[k:][judged[k:]]).mean()) if success else None,
        "track_max_m": float(d[k:][judged[k:]].max()) if success else None,
        "unjudged": int((~judged).sum()),
        "declared": loc.metrics()["converged"],
        "losses": loc.losses,
        "speed": float(span / seconds) if seconds > 0 else None,
        "ms_per_scan": 1000 * seconds / max(end - start, 1),
    }


def tasks(
    name: str, folder: Path, methods: list[str], starts: int, kidnaps: int, seed: int, extra: str
):
    log, _, _, _, _ = _inputs(name, str(folder))
    t = log.times
    rng = np.random.default_rng(seed)
    last = int(np.searchsorted(t, t[-1] - TRIAL - SETTLE)) - 1
    if last < 1:
        raise SystemExit(f"{name}: the log is shorter than a trial ({TRIAL + SETTLE:g} s)")
    g = np.sort(rng.integers(0, last, starts))
    ks = np.sort(rng.integers(0, last, kidnaps))
    r = rng.uniform(5.0, 20.0, kidnaps)
    a = rng.uniform(-math.pi, math.pi, kidnaps)
    jumps = np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(-math.pi, math.pi, kidnaps)])
    out = []
    for m in methods:
        out += [
            (name, str(folder), m, "global", int(s), seed + i, None, extra) for i, s in enumerate(g)
        ]
        out += [
            (name, str(folder), m, "kidnap", int(s), seed + 1000 + i, jumps[i], extra)
            for i, s in enumerate(ks)
        ]
    return out


def median(values: list) -> float | None:
    v = [x for x in values if x is not None]
    return statistics.median(v) if v else None


def summary(rows: list[dict[str, object]]) -> list[dict[str, object]]:
    out = []
    keys = sorted({(r["log"], r["kind"], r["method"]) for r in rows}, key=str)
    for log, kind, method in keys:
        rs = [r for r in rows if (r["log"], r["kind"], r["method"]) == (log, kind, method)]
        ok = [r for r in rs if r["success"]]
        out.append(
            {
                "log": log,
                "kind": kind,
                "method": method,
                "trials": len(rs),
                "success": len(ok) / len(rs),
                "seconds": median([r["seconds"] for r in ok]),
                "scans": median([r["scans"] for r in ok]),
                "evaluations": median([r["evaluations"] for r in ok]),
                "evaluations_mean_all": statistics.mean(r["evaluations_all"] for r in rs),
                "track_m": median([r["track_m"] for r in ok]),
                "track_deg": median([r["track_deg"] for r in ok]),
                "speed": median([r["speed"] for r in rs]),
            }
        )
    return out


def fmt(v: object, f: str) -> str:
    return "–" if v is None else format(v, f)


def table(summ: list[dict[str, object]]) -> str:
    lines = [
        "| log | trial | method | success | time to converge [s] (scans) | evaluations to "
        "converge | tracking error [m / °] | × log pace |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in summ:
        lines.append(
            f"| {s['log']} | {s['kind']} | {s['method'].upper()} | {s['success']:.0%} "
            f"({s['trials']}) | {fmt(s['seconds'], '.1f')} ({fmt(s['scans'], '.0f')}) | "
            f"{fmt(s['evaluations'], ',.0f')} | {fmt(s['track_m'], '.3f')} / "
            f"{fmt(s['track_deg'], '.2f')} | {fmt(s['speed'], '.0f')} |"
        )
    return "\n".join(lines)


def plot(rows: list[dict[str, object]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logs = sorted({r["log"] for r in rows})
    fig, axes = plt.subplots(2, len(logs), figsize=(4 * len(logs), 6.5), squeeze=False)
    for col, log in enumerate(logs):
        for row, (kind, key, label) in enumerate(
            [("global", "seconds", "log seconds"), ("global", "evaluations", "evaluations")]
        ):
            ax = axes[row, col]
            for method, colour in (("hom", "tab:blue"), ("mcl", "tab:red")):
                rs = [r for r in rows if (r["log"], r["kind"], r["method"]) == (log, kind, method)]
                if not rs:
                    continue
                v = np.sort([r[key] for r in rs if r["success"]])
                y = np.arange(1, len(v) + 1) / len(rs)
                ax.step(np.r_[0, v], np.r_[0, y], where="post", color=colour, label=method.upper())
            ax.set_xscale("log" if key == "evaluations" else "linear")
            ax.set_ylim(0, 1.02)
            ax.set_xlabel(label)
            ax.set_ylabel("share localised")
            ax.set_title(f"{log}: global start", fontsize=9)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def examples(name: str, folder: Path, seed: int) -> None:
    """Two pictures for the docs: one global start and one kidnapping on ``name``'s map
    (HOM), drawn as a benchmark of one of each would draw them."""
    from evoslam.plots import plot_localization

    _, image, ref, _, _ = _inputs(name, str(folder))
    for task in tasks(name, folder, ["hom"], 1, 1, seed, "{}"):
        _, _, _, kind, start, tseed, jump, _ = task
        loc, _, _, end = run_trial(task)
        states = np.array(loc.trace.states)
        lost = [k for k, e in loc.trace.events if e in ("lost", "relocalised")]
        what = "global start" if kind == "global" else f"kidnapped {np.hypot(*jump[:2]):.0f} m"
        plot_localization(
            OUT / f"{name}-{kind}.png",
            image,
            loc.trajectory,
            states == "global",
            lost,
            ref[start:end],
            title=f"{name}: {what} at scan {start} (HOM, seed {tseed})",
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", default="intel,aces,mit-csail")
    ap.add_argument("--methods", default="hom,mcl")
    ap.add_argument("--starts", type=int, default=50)
    ap.add_argument("--kidnaps", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--work", type=Path, default=Path("/tmp/evoslam-localize"))
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--tag", default="", help="suffix of the rows file in --work")
    ap.add_argument(
        "--examples", action="store_true", help="only draw one global start and one kidnapping"
    )
    ap.add_argument(
        "--settings", default="{}", help="localisation settings as JSON, e.g. '{\"beams\": 60}'"
    )
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    methods = a.methods.split(",")
    todo = []
    for name in a.logs.split(","):
        folder = make_map(name, a.work)
        if a.examples:
            OUT.mkdir(parents=True, exist_ok=True)
            examples(name, folder, a.seed)
            continue
        todo += tasks(name, folder, methods, a.starts, a.kidnaps, a.seed, a.settings)
    if a.examples:
        return
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.jobs) as pool:
        rows = list(pool.map(trial, todo, chunksize=4))
    summ = summary(rows)
    text = table(summ)
    print(text)
    print(f"{len(rows)} trials in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    (a.work / f"rows{a.tag}.json").write_text(json.dumps(rows, indent=1))
    if a.write:
        OUT.mkdir(parents=True, exist_ok=True)
        with open(OUT / "results.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        (OUT / "table.md").write_text(text + "\n")
        plot(rows, OUT / "convergence.png")


if __name__ == "__main__":
    main()
