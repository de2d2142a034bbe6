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

from pathlib import Path
from typing import Any

import numpy as np

from evoslam.experiments.compare import fitness_accuracy, method_comparison
from evoslam.experiments.store import Store
from evoslam.experiments.tables import fitness_kind, mean, num, slug, std, write_csv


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
                "mean": mean(f),
                "std": std(f),
                "ate_mean": mean(t["ate"]),
                "ate_std": std(t["ate"]),
                "iou_mean": mean(t["iou"]),
                "evaluations": mean(t["evaluations"]),
                "wall_mean": mean(t["wall"]),
                "failed": t["failed"],
            }
        )
    return out


def report_experiment(store: Store, exp: dict[str, Any], out: Path) -> dict[str, Any]:
    """Write one experiment's tables and figures; returns its summary."""
    from evoslam.plots import plot_best_per_generation

    name, varied = exp["name"], exp["varied"]
    runs = store.runs(name)
    folder = out / slug(name)
    folder.mkdir(parents=True, exist_ok=True)
    truth_known = any(r["ate"] is not None for r in runs)
    write_csv(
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
    write_csv(folder / "tests.csv", head, rows)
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
        cells += [num(v) for v in row[n_params : n_params + n_runs + 2]]
        cells.append(num(row[n_params + n_runs + 2], ".0f"))
        cells += [num(v, ".3f") for v in row[n_params + n_runs + 3 :]]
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
