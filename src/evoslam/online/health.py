"""Whether to trust a run: the final map checked against itself, without any truth.

A map that went wrong is rarely wrong everywhere: a region attached at a wrong angle, a
corridor whose second pass lies beside its first, a stretch carried by odometry into the
wrong place. Where such a region overlaps another part of the map seen at another time,
the two disagree — one's walls stand where the other saw free space — and the region fits
the other better somewhere else. So, at the run's final poses:

1. The processed scans are cut into regions of ``health.region`` consecutive scans. For
   every pair of regions apart in time (not neighbours) where one's returns fall where the
   other looked (at least ``health.coverage`` of them), the *contradiction* is the share
   of those returns in cells the other saw as free (two rays or more, no return within
   two cells). Doors that opened, glass and people contradict a little; a misplaced
   region contradicts most of its overlap.
2. A region contradicting others by more than ``health.relocalise`` is *re-localised*
   against the (three) regions it contradicts most: its scans as one local map, matched
   against the other region (a submap of its scans) from where the map has it, with the
   loop search (Gauss–Newton, then the wide evolutionary search at half its population
   and generations). The region is *misplaced* there when it fits poorly where it is
   (mean likelihood below ``health.poor_fit``) and clearly better at a place of its own
   (``health.better_fit`` more, at least loop.min_score, and no more of its returns in the
   other region's free space than ``health.contradiction``) at least ``health.offset_xy``
   or ``health.offset_theta`` away.
3. The verdict is ``broken`` when regions are misplaced by two other regions that agree on
   the correction (a repeated door along a corridor makes one pair look misplaced, not
   two that agree), or when many pairs that overlap each other contradict each other
   *both ways* (``health.contradicted_share``, a map torn everywhere: each region's walls
   in the other's free space). One way only is what glass does — a window is a wall to
   the pass that saw it head-on and free space to one whose beams went through it
   (MIT's Killian Court: 29–38 % of its pairs one way, 11–13 % both ways; a torn map
   contradicts both ways in half its pairs or more) — and doors and people. A map with
   fewer than ``health.min_pairs`` pairs overlapping both ways (a sparse log) is judged
   on its pairs one way. Else ``sound``, with the
   figures either way. A region that overlaps nothing cannot be checked: how much of the
   run could be is reported (``checked_regions``).
4. The last misplaced stretch is moved where its correction says (:func:`mend`,
   ``health.repair``), from the first of its regions to the log's last scan as one rigid
   piece (the step into it is where the run broke), unless a region after it is verified
   in place (a closure put the run right there), and the map is checked again: the move is
   kept only when fewer regions are misplaced, as many are checked, judged the same way,
   with no larger share of contradicting pairs. Misplaced
   regions before it are only reported: moving one alone would tear the trajectory at both
   of its ends.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from evoslam import geometry
from evoslam.config import OnlineConfig
from evoslam.config.online import HealthConfig
from evoslam.grid.raycast import cast_scans
from evoslam.online.kernels import score_poses
from evoslam.online.loops import search_loop
from evoslam.online.motion import thin
from evoslam.online.submap import Submap

Array = NDArray[np.float64]
RES = 0.1  # m: cells of the contradiction test (finer than the residual error of a sound map)
QUERY_POINTS = 600  # a region's local map is matched with at most this many points
NEAR_HIT = 2  # cells: a free cell this near a return of its region is a wall's edge
RELOCALISE = 3  # regions a contradicted region is re-localised against, the worst first


@dataclass
class Health:
    """The verdict and what it rests on (``to_dict`` is metrics.json's ``health``)."""

    verdict: str  # "sound" or "broken"
    reasons: list[str]
    regions: int
    checked_regions: int  # regions that overlap another one apart in time
    pairs: int  # pairs of regions judged (``judged``: overlapping both ways, or one way)
    contradicted: int  # of those, pairs that contradict (both ways, or one way)
    judged: str  # "both ways", or "one way" (too few pairs overlap both ways)
    misplaced: list[dict[str, Any]] = field(default_factory=list)
    # per misplaced region: its first, middle and last processed scan, and its middle
    # scan's correction in its own frame (what :func:`repair` applies; not reported)
    corrections: list[tuple[int, int, int, Array]] = field(default_factory=list)
    # regions whose returns fell where other regions looked and contradicted none of them
    verified: frozenset[int] = frozenset()

    def to_dict(self) -> dict[str, Any]:
        return {
            "verdict": self.verdict,
            "reasons": list(self.reasons),
            "regions": self.regions,
            "checked_regions": self.checked_regions,
            "overlapping_pairs": self.pairs,
            "contradicted_pairs": self.contradicted,
            "pairs_judged": self.judged,
            "misplaced": list(self.misplaced),
        }


@numba.njit(cache=True, nogil=True)
def _count(free, seen, lo, pts):
    """How many of ``pts`` (cell units) land in ``seen`` cells of the grid whose corner is
    ``lo``, and how many of those in ``free`` ones."""
    n_seen = 0
    n_free = 0
    rows, cols = free.shape
    for b in range(pts.shape[0]):
        c = int(np.floor(pts[b, 0] - lo[0]))
        r = int(np.floor(pts[b, 1] - lo[1]))
        if 0 <= r < rows and 0 <= c < cols and seen[r, c]:
            n_seen += 1
            if free[r, c]:
                n_free += 1
    return n_seen, n_free


def _overlaps(
    regs: list[NDArray[np.intp]],
    world: list[Array],
    sensor: Array,
    hits: list[NDArray[np.bool_]],
    hc: HealthConfig,
) -> list[tuple[int, int, float]]:
    """The pairs (region, other region, contradiction) of regions more than two apart
    whose returns the other saw enough of (``health.coverage``): the share of the
    region's returns that fall where the other saw free space. ``world`` and ``sensor``:
    the beams' ends and the sensor's places, in cells."""
    ret = [np.concatenate([world[j][hits[j]] for j in r]) for r in regs]
    # an empty region's box is inverted (inf, -inf): it meets no other
    ret_lo = np.array([p.min(0) if len(p) else (np.inf, np.inf) for p in ret]).reshape(-1, 2)
    ret_hi = np.array([p.max(0) if len(p) else (-np.inf, -np.inf) for p in ret]).reshape(-1, 2)
    boxes = []
    for r in regs:
        seen_by = np.concatenate([*(world[j] for j in r), sensor[r]])  # ends and sensors
        boxes.append((np.floor(seen_by.min(0)) - NEAR_HIT, np.ceil(seen_by.max(0)) + NEAR_HIT))
    pairs: list[tuple[int, int, float]] = []  # (region, other region, contradiction)
    for b, rb in enumerate(regs):
        lo, hi = boxes[b]
        shape = (int(hi[1] - lo[1]), int(hi[0] - lo[0]))
        h = np.zeros(shape, np.int32)
        m = np.zeros(shape, np.int32)
        for j in rb:
            cast_scans(h, m, (sensor[j] - lo)[None], (world[j] - lo)[None], hits[j][None])
        free = (m >= 2) & ~ndimage.binary_dilation(h > 0, iterations=NEAR_HIT)
        seen = (h + m) > 0
        # the other regions whose returns' box meets this one's (tested at once: one by one
        # it cost a second on Intel)
        apart = np.abs(np.arange(len(regs)) - b) > 2
        meets = apart & (ret_hi >= lo).all(1) & (ret_lo <= hi).all(1)
        for a in np.flatnonzero(meets):
            p = ret[a]
            n_seen, n_free = _count(free, seen, lo, p)
            if n_seen >= hc.coverage * len(p):
                pairs.append((int(a), b, n_free / n_seen))
    return pairs


def assess(
    poses: Array,
    ends: list[Array],
    hits: list[NDArray[np.bool_]],
    points: Sequence[Array],
    scans: NDArray[np.intp],
    oc: OnlineConfig,
    method: str,
    rng: np.random.Generator,
) -> Health:
    """The health of a run from its processed scans: final ``poses`` (N, 3), beam ends and
    which are returns (robot frame, as the submaps took them), the matching points, and
    each one's scan number in the log (for the report)."""
    hc = oc.health
    n = len(poses)
    regs = [np.arange(a, min(a + hc.region, n)) for a in range(0, n, hc.region)]
    world = [geometry.transform_points(p, e) / RES for p, e in zip(poses, ends, strict=True)]
    sensor = poses[:, :2] / RES
    pairs = _overlaps(regs, world, sensor, hits, hc)
    checked = {a for a, _, _ in pairs} | {b for _, b, _ in pairs}
    both, flagged, judged = contradicted(pairs, hc.contradiction, hc.min_pairs)
    # each region re-localised against the few regions it contradicts most: a misplaced
    # region needs two that agree, and people walking by contradict a little everywhere
    worst: dict[int, list[tuple[float, int]]] = {}
    for a, b, c in pairs:
        if c > hc.relocalise:
            worst.setdefault(a, []).append((c, b))
    tried = [(a, b) for a, cs in worst.items() for _, b in sorted(cs, reverse=True)[:RELOCALISE]]
    moved = _relocalise(tried, regs, poses, ends, hits, points, oc=oc, method=method, rng=rng)
    misplaced = _agreeing(moved, hc)
    corrections = []
    for r in misplaced:
        reg = regs[r.pop("region")]
        corrections.append((int(reg[0]), int(reg[len(reg) // 2]), int(reg[-1]), r.pop("offset")))
        r["scans"] = [int(scans[reg[0]]), int(scans[reg[-1]])]
    reasons = []
    share = len(flagged) / len(both) if both else 0.0
    if len(both) >= hc.min_pairs and share > hc.contradicted_share:
        reasons.append(
            f"{len(flagged)} of {len(both)} overlapping parts of the map contradict each "
            + (
                "other (each one's walls where the other saw free space)"
                if judged == "both ways"
                else "other (walls where another pass saw free space)"
            )
        )
    for r in misplaced:
        reasons.append(
            f"scans {r['scans'][0]}-{r['scans'][1]} fit the rest of the map better "
            f"{r['offset_m']:.2f} m / {r['offset_deg']:.1f} deg away"
        )
    return Health(
        "broken" if reasons else "sound",
        reasons,
        len(regs),
        len(checked),
        len(both),
        len(flagged),
        judged,
        misplaced,
        corrections,
        frozenset({a for a, _, _ in pairs} - {a for a, _, c in pairs if c > hc.contradiction}),
    )


def repair(
    poses: Array, index: NDArray[np.intp], health: Health, oc: OnlineConfig
) -> tuple[Array, int, Array] | None:
    """The run's poses (every scan's, ``index``: the processed scans' numbers, as
    :func:`assess` was given them) with the stretch from the last misplaced region to the
    log's end moved where that region's correction says (module docstring, step 4), as one
    rigid piece that also takes the misplaced regions right before it whose corrections
    agree with its own (within ``health.offset_xy`` / ``offset_theta``). Returns the poses,
    the first scan moved and the move (a pose: the correction as a transform of the map's
    frame), or None when nothing is misplaced or a region after the last misplaced one is
    verified where it is (a closure put the run right again). The move starts at the
    stretch's first processed scan; scans the motion filter skipped before it stay."""
    if not health.corrections:
        return None
    hc = oc.health
    proc = poses[index]
    by_last = {last: (first, mid, off) for first, mid, last, off in health.corrections}
    end = max(by_last)
    if any(r > end // hc.region for r in health.verified):
        return None
    move: Array | None = None
    start = -1
    while end in by_last:
        first, mid, off = by_last[end]
        # the correction as a move of the map's frame: the middle scan to where it fits
        t = geometry.compose(geometry.compose(proc[mid], off), geometry.inverse(proc[mid]))
        if move is not None:
            # where the stretch's move puts this region against where its own correction
            # does (at the region: as world moves they differ by the lever to the origin)
            d = geometry.relative(
                geometry.compose(move, proc[mid]), geometry.compose(proc[mid], off)
            )
            if np.hypot(d[0], d[1]) >= hc.offset_xy or abs(d[2]) >= hc.offset_theta:
                break  # a region misplaced another way: the stretch begins after it
        else:
            move = t  # the last region's correction moves the whole stretch
        start, end = first, first - 1
    assert move is not None
    first_scan = int(index[start])
    out = poses.copy()
    out[first_scan:] = geometry.compose(move, poses[first_scan:])
    return out, first_scan, move


def mend(
    poses: Array,
    index: NDArray[np.intp],
    ends: list[Array],
    hits: list[NDArray[np.bool_]],
    points: Sequence[Array],
    *,
    oc: OnlineConfig,
    method: str,
    rng: np.random.Generator,
    health: Health,
) -> tuple[Array, Health, dict[str, Any] | None]:
    """:func:`repair` tried on a run judged ``health`` and kept only when the map checked
    again (:func:`assess`, the same inputs) has fewer misplaced regions, as many regions
    checked at least, judged the same way, and no larger share of contradicting pairs (a
    move that took the stretch out of the check's sight would otherwise pass). Returns the
    poses and the health to report, and what was tried (None: nothing to try)."""
    got = repair(poses, index, health, oc)
    if got is None:
        return poses, health, None
    moved, first, _ = got
    again = assess(moved[index], ends, hits, points, index, oc, method, rng)
    kept = (
        len(again.misplaced) < len(health.misplaced)
        and again.checked_regions >= health.checked_regions
        and again.judged == health.judged
        and again.contradicted * max(health.pairs, 1) <= health.contradicted * max(again.pairs, 1)
    )
    tried = {
        "scans": [first, len(poses) - 1],
        "offset_m": round(float(np.hypot(*(moved[first, :2] - poses[first, :2]))), 3),
        "offset_deg": round(
            float(np.degrees(abs(geometry.wrap(moved[first, 2] - poses[first, 2])))), 2
        ),
        "kept": kept,
        "verdict_before": health.verdict,
        "reasons_before": list(health.reasons),
    }
    return (moved, again, tried) if kept else (poses, health, tried)


def contradicted(
    pairs: list[tuple[int, int, float]], limit: float, min_pairs: int
) -> tuple[list[tuple[int, int]], list[tuple[int, int]], str]:
    """The pairs judged, those of them that contradict, and how they were judged ("both
    ways" or "one way"), from the overlapping ``pairs``
    (region, other region, share of its returns in the other's free space). A pair
    contradicts when each region's walls stand in the other's free space (both shares
    above ``limit``): one way only is what glass (a wall to one pass, seen through by
    another), doors and people do. A map with fewer than ``min_pairs`` pairs overlapping
    both ways is judged on its pairs one way (too little to excuse anything)."""
    c_of = {(a, b): c for a, b, c in pairs}
    both = [(a, b) for a, b, _ in pairs if a < b and (b, a) in c_of]
    if len(both) >= min_pairs:
        flagged = [(a, b) for a, b in both if min(c_of[a, b], c_of[b, a]) > limit]
        return both, flagged, "both ways"
    one = [(a, b) for a, b, _ in pairs]
    return one, [(a, b) for a, b, c in pairs if c > limit], "one way"


def _relocalise(
    flagged: list[tuple[int, int]],
    regs: list[NDArray[np.intp]],
    poses: Array,
    ends: list[Array],
    hits: list[NDArray[np.bool_]],
    points: Sequence[Array],
    *,
    oc: OnlineConfig,
    method: str,
    rng: np.random.Generator,
) -> dict[int, list[Array]]:
    """Per region, the corrections (its middle scan's, in its own frame) that the flagged
    pairs found it fits better with (module docstring, step 2)."""
    hc = oc.health
    # the loop search with a quarter of its budget: a region's local map is a large query
    # with a clear answer, and the check runs for every contradicted region
    search = oc.model_copy(
        update={
            "loop": oc.loop.model_copy(
                update={
                    "population": max(2, oc.loop.population // 2),
                    "generations": max(1, oc.loop.generations // 2),
                }
            )
        }
    )
    out: dict[int, list[Array]] = {}
    far = max((float(np.abs(e).max()) for e in ends if len(e)), default=0.0)  # beams' reach
    built: tuple[int, Submap] | None = None
    for a, b in sorted(flagged, key=lambda ab: ab[1]):  # each other region built once
        if built is None or built[0] != b:
            rb = regs[b]
            mid = int(rb[len(rb) // 2])
            # a grid just large enough for the region's scans (not a front-end submap's)
            reach = np.hypot(*(poses[rb, :2] - poses[mid, :2]).T).max() + oc.scan.max_range
            size = min(oc.submap.size, 2 * reach + 2.0)
            sm = Submap.start(mid, poses[mid], oc.submap.model_copy(update={"size": size}), far)
            for j in rb:
                sm.insert(int(j), poses[j], ends[j], hits[j])
            sm.finish(oc.loop.field_sigma)
            built = (b, sm)
        sm = built[1]
        ra = regs[a]
        mid = int(ra[len(ra) // 2])
        query = thin(
            np.concatenate(
                [
                    geometry.transform_points(geometry.relative(poses[mid], poses[j]), points[j])
                    for j in ra
                ]
            ),
            QUERY_POINTS,
        )
        if len(query) < 8:
            continue
        guess = sm.to_local(poses[mid])
        f = sm.fine
        here = float(score_poses(f.values, f.origin, f.res, f.sigma, guess[None], query)[0])
        if here >= hc.poor_fit:
            continue
        window = np.array([hc.window_xy, hc.window_xy, hc.window_theta])
        cl = search_loop(sm, query, guess, method, search, rng, True, window)
        off = geometry.relative(guess, cl.local)
        # the closure's score, but not its free-space test: that bounds one scan's returns
        # in free space at 5 %, a region's many returns seen through doors and past people
        # come near it where it fits; a region that contradicts no more than a sound pair
        # does (health.contradiction) is where it belongs
        if (
            cl.score >= oc.loop.min_score
            and cl.free <= hc.contradiction
            and cl.score >= here + hc.better_fit
            and (np.hypot(off[0], off[1]) >= hc.offset_xy or abs(off[2]) >= hc.offset_theta)
        ):
            out.setdefault(a, []).append(off)
    return out


def _agreeing(moved: dict[int, list[Array]], hc: Any) -> list[dict[str, Any]]:
    """The regions two or more of whose corrections agree (within the offsets that count
    as a correction at all)."""
    out = []
    for a, offs in sorted(moved.items()):
        for i in range(len(offs)):
            for j in range(i + 1, len(offs)):
                d = geometry.relative(offs[i], offs[j])
                if np.hypot(d[0], d[1]) < hc.offset_xy and abs(d[2]) < hc.offset_theta:
                    o = 0.5 * (offs[i] + offs[j])
                    out.append(
                        {
                            "region": a,
                            "offset": o,
                            "offset_m": round(float(np.hypot(o[0], o[1])), 3),
                            "offset_deg": round(float(np.degrees(abs(o[2]))), 2),
                        }
                    )
                    break
            else:
                continue
            break
    return out
