"""Thesis-style reports of stored experiments: tables (Markdown, CSV) and figures (PNG).

Per experiment, in ``OUT/<experiment>/``:

- ``runs.csv``: one row per run (test, run, seed, one column per varied
  parameter, best_fitness, evaluations, ate, map_iou, wall_s, status);
- ``tests.csv`` and ``tests.md``: per test the best fitness of each run, their
  average and std, ATE and map IoU (the thesis' tables), failed runs listed;
- ``best_per_generation_<n>.png`` per test (average best fitness per
  generation, each run faint) and ``comparison.png`` (all tests), plus
  ``comparison_fitness1.png``/``comparison_fitness2.png`` for Layer 2 (the
  best individual's f1 and f2, as the thesis' figures 4.13–4.26);

and ``OUT/summary.md`` naming the best test of every experiment.
"""

from __future__ import annotations

import csv
import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from evoslam.experiments.store import Store


def _num(x: Any, fmt: str = ".4f") -> str:
    return "" if x is None else format(x, fmt)


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "experiment"


def _write_csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    path.write_text(buf.getvalue())


def _mean(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.mean(v)) if v else None


def _std(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.std(v, ddof=1)) if len(v) > 1 else (0.0 if v else None)


def fitness_kind(run: dict[str, Any]) -> str:
    """Which fitness scored a run: line fitness (LBGAOM) and Layer 1/2 are different scales."""
    m = run.get("metrics") or {}
    return "lines" if "line_segments" in m else f"layer {m.get('layer', '?')}"


def test_table(runs: list[dict[str, Any]], varied: list[str]) -> list[dict[str, Any]]:
    """Per test (in test order): parameters, per-run best fitness, mean/std, ATE, IoU, failures."""
    tests: dict[str, dict[str, Any]] = {}
    for r in runs:
        t = tests.setdefault(
            r["test"],
            {
                "index": r["test_index"],
                "params": r["params"],
                "fitness": {},
                "ate": [],
                "iou": [],
                "failed": [],
                "evaluations": [],
                "wall": [],
            },
        )
        if r["status"] != "ok":
            t["failed"].append((r["run"], (r["error"] or "").split("\n", 1)[0]))
            continue
        t["fitness"][r["run"]] = r["best_fitness"]
        t["ate"].append(r["ate"])
        t["iou"].append(r["map_iou"])
        t["evaluations"].append(r["evaluations"])
        t["wall"].append(r["wall_s"])
    out = []
    for key, t in sorted(tests.items(), key=lambda kv: kv[1]["index"]):
        f = list(t["fitness"].values())
        out.append(
            {
                "test": key,
                "index": t["index"],
                "params": t["params"],
                "label": ", ".join(f"{k}={t['params'][k]}" for k in varied) or "base",
                "runs": t["fitness"],
                "mean": _mean(f),
                "std": _std(f),
                "ate_mean": _mean(t["ate"]),
                "ate_std": _std(t["ate"]),
                "iou_mean": _mean(t["iou"]),
                "evaluations": _mean(t["evaluations"]),
                "wall_mean": _mean(t["wall"]),
                "failed": t["failed"],
            }
        )
    return out


def report_experiment(store: Store, exp: dict[str, Any], out: Path) -> dict[str, Any]:
    """Write one experiment's tables and figures; returns its summary."""
    from evoslam.plots import plot_best_per_generation

    name, varied = exp["name"], exp["varied"]
    runs = store.runs(name)
    folder = out / _slug(name)
    folder.mkdir(parents=True, exist_ok=True)
    truth_known = any(r["ate"] is not None for r in runs)
    _write_csv(
        folder / "runs.csv",
        [
            "test",
            "run",
            "seed",
            *varied,
            "best_fitness",
            "evaluations",
            "ate",
            "map_iou",
            "wall_s",
            "status",
        ],
        [
            [
                r["test_index"],
                r["run"],
                r["seed"],
                *(r["params"].get(k) for k in varied),
                r["best_fitness"],
                r["evaluations"],
                r["ate"],
                r["map_iou"],
                None if r["wall_s"] is None else round(r["wall_s"], 3),
                r["status"],
            ]
            for r in runs
        ],
    )
    table = test_table(runs, varied)
    n_runs = max((len(t["runs"]) + len(t["failed"]) for t in table), default=0)
    run_cols = [f"run {i + 1}" for i in range(n_runs)]
    head = ["test", *varied, *run_cols, "average", "std", "evaluations"]
    if truth_known:
        head += ["ATE mean [m]", "ATE std [m]", "map IoU"]
    rows = []
    for t in table:
        row = [
            t["index"],
            *(t["params"].get(k) for k in varied),
            *(t["runs"].get(i) for i in range(n_runs)),
            t["mean"],
            t["std"],
            t["evaluations"],
        ]
        if truth_known:
            row += [t["ate_mean"], t["ate_std"], t["iou_mean"]]
        rows.append(row)
    _write_csv(folder / "tests.csv", head, rows)
    md = [f"# {name}", ""]
    if exp["spec"].get("description"):
        md += [exp["spec"]["description"], ""]
    md += [
        "Best fitness of each run, their average and standard deviation per test"
        + (", and accuracy against the ground truth." if truth_known else "."),
        "",
    ]
    md.append("| " + " | ".join(head) + " |")
    md.append("|" + "---|" * len(head))
    n_params = 1 + len(varied)
    for row in rows:
        cells = [
            "" if v is None else f"{v:g}" if isinstance(v, float) else str(v)
            for v in row[:n_params]
        ]
        cells += [_num(v) for v in row[n_params : n_params + n_runs + 2]]
        cells.append(_num(row[n_params + n_runs + 2], ".0f"))
        cells += [_num(v, ".3f") for v in row[n_params + n_runs + 3 :]]
        md.append("| " + " | ".join(cells) + " |")
    if "method" in varied:
        zipped = {k.split(".")[-1] for k in exp["spec"].get("zip", {})}
        # parameters zipped with the method (a per-method budget) do not split the groups
        tied = {k for k in varied if "method" in zipped and k.split(".")[-1] in zipped}
        md += method_comparison(
            runs,
            [k for k in varied if k not in tied or k == "method"],
            store.history(name),
            folder,
            variants=sorted(tied - {"method"}),
        )
    corr = fitness_accuracy(runs)
    if corr is not None:
        md += [
            "",
            f"Fitness against true accuracy over all {corr['n']} runs: Spearman "
            f"ρ(best fitness, ATE) = {corr['rho']:.3f} (p = {corr['p']:.2g}); a negative ρ "
            "means fitter paths are more accurate.",
        ]
    failed = [(t["label"], run, err) for t in table for run, err in t["failed"]]
    if failed:
        md += ["", f"Failed runs ({len(failed)}):", ""]
        md += [f"- test {label}, run {run + 1}: `{err}`" for label, run, err in failed]
    (folder / "tests.md").write_text("\n".join(md) + "\n")
    hist = store.history(name)
    curves: dict[str, list[tuple[str, list[np.ndarray]]]] = {"best": [], "f1": [], "f2": []}
    for t in table:
        runs_h = [hist[(t["test"], r)] for r in t["runs"] if (t["test"], r) in hist]
        if not runs_h:
            continue
        for what in curves:
            series = [
                np.array(
                    [h["best"] if what == "best" else h["terms"].get(what, np.nan) for h in rh]
                )
                for rh in runs_h
            ]
            if not np.isnan(series[0]).all():
                curves[what].append((t["label"], series))
        plot_best_per_generation(
            folder / f"best_per_generation_{t['index']}.png",
            curves["best"][-1:],
            title=f"{name}: {t['label']}",
        )
    write_generations(folder / "generations.md", name, curves["best"])
    titles = {
        "best": ("comparison.png", "average best fitness"),
        "f1": ("comparison_fitness1.png", "average fitness1 (f1) of the best"),
        "f2": ("comparison_fitness2.png", "average fitness2 (f2) of the best"),
    }
    for what, series in curves.items():
        if series:
            fname, label = titles[what]
            plot_best_per_generation(
                folder / fname, series, ylabel=label, title=f"{name}: {label} per generation"
            )
    ok = [t for t in table if t["mean"] is not None]
    mixed = len({fitness_kind(r) for r in runs if r["status"] == "ok"}) > 1
    # fitness values of different kinds are not comparable: no "best" across them
    best = max(ok, key=lambda t: t["mean"]) if ok and not mixed else None
    best_ate = min(
        (t for t in ok if t["ate_mean"] is not None), key=lambda t: t["ate_mean"], default=None
    )
    return {
        "name": name,
        "folder": folder.name,
        "tests": len(table),
        "runs": len(runs),
        "failed": len(failed),
        "best": best,
        "best_ate": best_ate,
        "corr": corr,
    }


def write_generations(
    path: Path, name: str, series: list[tuple[str, list[np.ndarray]]], columns: int = 9
) -> None:
    """The average best fitness of each test at evenly spaced generations (the thesis'
    per-generation tables); each test's runs are cut to its shortest run."""
    if not series:
        return
    lengths = {len(s) for _, runs in series for s in runs}
    same = len({min(len(s) for s in runs) for _, runs in series}) == 1
    head = [f"{round(100 * i / (columns - 1))} %" for i in range(columns)]
    md = [
        f"# {name}: average best fitness per generation",
        "",
        "Columns: generation as a share of each test's shortest run"
        + (f" ({min(lengths) - 1} generations)." if same else " (generation in brackets)."),
        "",
        "| test | " + " | ".join(head) + " |",
        "|---|" + "---|" * columns,
    ]
    for label, runs in series:
        n = min(len(s) for s in runs)
        mean = np.mean([s[:n] for s in runs], axis=0)
        gens = [round(i * (n - 1) / (columns - 1)) for i in range(columns)]
        cells = [f"{mean[g]:.4f}" if same else f"{mean[g]:.4f} ({g})" for g in gens]
        md.append(f"| {label} | " + " | ".join(cells) + " |")
    path.write_text("\n".join(md) + "\n")


def _q(x: list[float]) -> tuple[float, float, float]:
    a = np.asarray(x, dtype=float)
    return tuple(float(v) for v in np.percentile(a, [50, 25, 75]))  # type: ignore[return-value]


def method_label(runs: list[dict[str, Any]], variants: list[str]) -> dict[int, str]:
    """Label per run index: its method, plus the ``variants`` parameters in which runs of the
    same method differ (e.g. ``lbgaom (mutation=hom)``)."""
    values: dict[str, dict[str, set]] = {}
    for r in runs:
        for k in variants:
            values.setdefault(r["params"]["method"], {}).setdefault(k, set()).add(
                json.dumps(r["params"].get(k))
            )
    labels = {}
    for i, r in enumerate(runs):
        m = r["params"]["method"]
        extra = [
            f"{k.split('.')[-1]}={r['params'].get(k)}" for k in variants if len(values[m][k]) > 1
        ]
        labels[i] = f"{m} ({', '.join(extra)})" if extra else m
    return labels


def method_comparison(
    runs: list[dict[str, Any]],
    varied: list[str],
    hist: dict[tuple[str, int], list[dict[str, Any]]],
    folder: Path,
    reference: str = "hom",
    variants: list[str] | None = None,
) -> list[str]:
    """Methods compared within each setting of the other varied parameters.

    Runs of one method that differ in a ``variants`` parameter (zipped with the method)
    are compared as separate entries.

    Median and interquartile range of best fitness and ATE per method, a two-sided
    Mann–Whitney U test of ``reference`` against each other method, and a figure of
    best fitness against evaluations (median and IQR band) per method.
    """
    from scipy.stats import mannwhitneyu

    from evoslam.plots import plot_fitness_vs_evaluations

    others = [k for k in varied if k != "method"]
    label_of = method_label(runs, variants or [])
    groups: dict[tuple, dict[str, list[dict[str, Any]]]] = {}
    for i, r in enumerate(runs):
        if r["status"] != "ok":
            continue
        g = tuple(r["params"].get(k) for k in others)
        groups.setdefault(g, {}).setdefault(label_of[i], []).append(r)
    md = [
        "",
        "## Comparison of methods",
        "",
        f"Median [interquartile range] over runs; p: two-sided Mann–Whitney U test of "
        f"{reference} against each method.",
        "",
    ]
    rows_csv = []
    for g, by_method in groups.items():
        label = ", ".join(f"{k}={v}" for k, v in zip(others, g, strict=True)) or "all"
        ref = by_method.get(reference)
        md += [
            f"### {label}",
            "",
            "| method | runs | evaluations | best fitness | p (fitness) | ATE [m] | p (ATE) |",
            "|---|---|---|---|---|---|---|",
        ]
        curves = {}
        for method, rs in by_method.items():
            fit = [r["best_fitness"] for r in rs]
            ate = [r["ate"] for r in rs if r["ate"] is not None]
            fm, f25, f75 = _q(fit)
            p_f = p_a = None
            if ref is not None and method != reference:
                if fitness_kind(ref[0]) == fitness_kind(rs[0]):  # only on the same scale
                    p_f = float(
                        mannwhitneyu(
                            [r["best_fitness"] for r in ref], fit, alternative="two-sided"
                        ).pvalue
                    )
                ref_ate = [r["ate"] for r in ref if r["ate"] is not None]
                if ate and ref_ate:
                    p_a = float(mannwhitneyu(ref_ate, ate, alternative="two-sided").pvalue)
            ate_txt = "—"
            am = a25 = a75 = None
            if ate:
                am, a25, a75 = _q(ate)
                ate_txt = f"{am:.3f} [{a25:.3f}, {a75:.3f}]"
            evals = float(np.median([r["evaluations"] for r in rs]))
            md.append(
                f"| {method} | {len(rs)} | {evals:.0f} | {fm:.4f} [{f25:.4f}, {f75:.4f}] "
                f"| {'' if p_f is None else f'{p_f:.2g}'} | {ate_txt} | "
                f"{'' if p_a is None else f'{p_a:.2g}'} |"
            )
            rows_csv.append([label, method, len(rs), evals, fm, f25, f75, p_f, am, a25, a75, p_a])
            curves[method] = [
                hist[(r["test"], r["run"])] for r in rs if (r["test"], r["run"]) in hist
            ]
        md += time_to_accuracy(by_method, hist)
        fig = f"fitness_vs_evaluations_{_slug(label)}.png"
        plot_fitness_vs_evaluations(
            folder / fig,
            curves,
            title=f"{label}: best fitness against evaluations (median, IQR band)",
        )
        md += ["", f"![best fitness against evaluations]({fig})", ""]
    _write_csv(
        folder / "methods.csv",
        [
            "group",
            "method",
            "runs",
            "evaluations",
            "fitness_median",
            "fitness_q25",
            "fitness_q75",
            "p_fitness",
            "ate_median",
            "ate_q25",
            "ate_q75",
            "p_ate",
        ],
        rows_csv,
    )
    return md


def _ate_at(h: list[dict[str, Any]], t: float) -> float:
    """ATE of the best path found within ``t`` seconds (the start's if none)."""
    ate = h[0]["terms"]["ate"]
    for g in h:
        if g["terms"]["wall_s"] > t:
            break
        ate = g["terms"]["ate"]
    return ate


def _time_to(h: list[dict[str, Any]], level: float) -> float | None:
    """Seconds until the best path's ATE first fell to ``level`` (None: never)."""
    return next((g["terms"]["wall_s"] for g in h if g["terms"]["ate"] <= level), None)


def time_to_accuracy(
    by_method: dict[str, list[dict[str, Any]]], hist: dict[tuple[str, int], list[dict[str, Any]]]
) -> list[str]:
    """Search space, speed and accuracy against wall time per method, from runs recorded
    with ``ga.track_truth`` (per-generation ATE and wall time); empty without them.

    The level is the worst method's median final ATE (so every method reaches it in about
    half of its runs or more) and the time budget the fastest method's median run time.
    """
    tracked = {
        m: [
            hist[(r["test"], r["run"])]
            for r in rs
            if (r["test"], r["run"]) in hist
            and "wall_s" in hist[(r["test"], r["run"])][-1]["terms"]
        ]
        for m, rs in by_method.items()
    }
    untracked = sorted(m for m, hs in tracked.items() if not hs)
    tracked = {m: hs for m, hs in tracked.items() if hs}
    if not tracked:
        return []
    final = {m: float(np.median([h[-1]["terms"]["ate"] for h in hs])) for m, hs in tracked.items()}
    wall = {
        m: float(np.median([h[-1]["terms"]["wall_s"] for h in hs])) for m, hs in tracked.items()
    }
    level, budget = max(final.values()), min(wall.values())
    md = [
        "",
        f"Accuracy against wall time (per-generation ATE of the best path): ATE at "
        f"{budget:.2f} s (the fastest method's median run time), and the time to reach an ATE "
        f"of {level:.3f} m (the worst method's median final ATE).",
        "",
        "| method | primitives per evaluation | evaluations/s | run time [s] | final ATE [m] "
        f"| ATE at {budget:.2f} s [m] | time to {level:.3f} m [s] | runs reaching it |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m, hs in tracked.items():
        rs = by_method[m]
        prim = np.median([r["metrics"].get("primitives_per_evaluation", np.nan) for r in rs])
        speed = np.median(
            [r["evaluations"] / max(r["metrics"].get("optimise_s", np.nan), 1e-9) for r in rs]
        )
        times = [t for t in (_time_to(h, level) for h in hs) if t is not None]
        at = float(np.median([_ate_at(h, budget) for h in hs]))
        md.append(
            f"| {m} | {prim:.0f} | {speed:.0f} | {wall[m]:.2f} | {final[m]:.3f} | "
            f"{at:.3f} | {_num(float(np.median(times)) if times else None, '.2f')} | "
            f"{len(times)}/{len(hs)} |"
        )
    if untracked:
        md += [
            "",
            f"Not tracked (GA, HOM and LBGAOM record per-generation ATE): {', '.join(untracked)}.",
        ]
    return md


def fitness_accuracy(runs: list[dict[str, Any]]) -> dict[str, float] | None:
    """Spearman correlation of best fitness and ATE over the successful runs (None: no truth)."""
    from scipy.stats import spearmanr

    ok = [r for r in runs if r["status"] == "ok"]
    if len({fitness_kind(r) for r in ok}) > 1:
        return None  # line and pixel fitness are different scales
    pairs = [
        (r["best_fitness"], r["ate"])
        for r in ok
        if r["ate"] is not None and r["best_fitness"] is not None
    ]
    if len(pairs) < 3:
        return None
    f, a = np.array(pairs).T
    if np.ptp(f) == 0 or np.ptp(a) == 0:
        return None
    res = spearmanr(f, a)
    return {"rho": float(res.statistic), "p": float(res.pvalue), "n": len(pairs)}


def write_report(db: str | Path, out: str | Path) -> list[dict[str, Any]]:
    """Report every experiment in the store ``db`` into folder ``out``."""
    store = Store(db)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        summaries = [report_experiment(store, e, out) for e in store.experiments()]
    finally:
        store.close()
    md = [
        "# Experiment summary",
        "",
        "| experiment | tests | runs | failed | best test "
        "(average best fitness) | lowest mean ATE | ρ(fitness, ATE) |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        b, a, c = s["best"], s["best_ate"], s["corr"]
        best = f"{b['label']} ({b['mean']:.4f})" if b else "—"
        low = f"{a['label']} ({a['ate_mean']:.3f} m)" if a else "—"
        rho = f"{c['rho']:.2f} (p = {c['p']:.1g})" if c else "—"
        md.append(
            f"| [{s['name']}]({s['folder']}/tests.md) | {s['tests']} | {s['runs']} | "
            f"{s['failed']} | {best} | {low} | {rho} |"
        )
    (out / "summary.md").write_text("\n".join(md) + "\n")
    return summaries
