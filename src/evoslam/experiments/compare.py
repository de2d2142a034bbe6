"""The methods compared (thesis chapter 5): every method at equal evaluations with
Mann-Whitney tests, time to a given accuracy, and how well fitness ranks paths by accuracy."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from evoslam.experiments.tables import fitness_kind, num, slug, write_csv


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
        fig = f"fitness_vs_evaluations_{slug(label)}.png"
        plot_fitness_vs_evaluations(
            folder / fig,
            curves,
            title=f"{label}: best fitness against evaluations (median, IQR band)",
        )
        md += ["", f"![best fitness against evaluations]({fig})", ""]
    write_csv(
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
            f"{at:.3f} | {num(float(np.median(times)) if times else None, '.2f')} | "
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
