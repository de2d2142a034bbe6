"""Localisation on a saved map, one scan at a time: :class:`Localizer`.

Two states. *Global*: the pose is unknown (no initial pose, or it was lost); the global
search (HOM or MCL, :mod:`evoslam.localize.search`) runs on every scan until it converges.
*Tracking* (HOM only; MCL keeps filtering, as AMCL does): each scan is matched on the map
from the odometry's prediction by the online pipeline's pose search and Gauss–Newton
(:func:`evoslam.online.matcher.match`); a run of matches that disagree with the map
(below ``track.lost``, or well below the matches that agreed lately; ``track.lost_after``
in a row) means the robot is lost — a kidnapping, or a wrong convergence — and the global
search starts again over the whole map, the last pose one of its hypotheses; a hypothesis
elsewhere that the population finds clearly better takes over ("relocalised").

Odometry can stall: the same reading for a few scans while the robot moves, then the whole
motion in one step. A scan whose odometry repeats the last reading exactly (at most
``track.stall`` in a row) is matched from the estimate's own last motion instead, and
counts neither for nor against the pose; the step that catches up is applied from the
pose before the stall, so that the motion the matches followed is not counted twice.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from evoslam import beams, geometry
from evoslam.config.base import deep_update, load_config, read_toml
from evoslam.config.localize import LocalizeConfig
from evoslam.errors import ConfigError, InputError
from evoslam.io.mapfile import MapImage, read_map
from evoslam.localize.field import MapField, map_field
from evoslam.localize.search import MCL, HOMSearch, one_hypothesis
from evoslam.online.mapper import Laser
from evoslam.online.matcher import Search, match
from evoslam.online.motion import single, thin
from evoslam.online.quality import odometry_cov
from evoslam.streams import Streams

Array = NDArray[np.float64]
MIN_POINTS = 4  # returns a scan needs to be scored at all
GLOBAL, TRACKING = "global", "tracking"

Settings = LocalizeConfig | dict[str, Any] | str | Path | None


def challenge(
    count: int,
    rival: tuple[Array, Array] | None,
    pose: Array,
    leader: Array,
    ahead: bool,
    apart: float,
) -> tuple[int, tuple[Array, Array] | None]:
    """A verification's challenge to the tracked ``pose``: the verifications in a row
    (``count``) that a place elsewhere, ``leader``, fitted clearly better (``ahead``), and
    ``rival``, that place and the tracked pose at the last one (None when none was ahead).
    It counts on only as the same place, moved as the tracked pose moved since (one
    hypothesis, as the global search's convergence judges it): along an aliased corridor
    the best place elsewhere jumps from one alias to the next (ACES scans 3440–3470: four
    places 2–40 m apart, each ahead of the right pose for a verification or two), which is
    no place to go to."""
    if not ahead:
        return 0, None
    same = rival is not None and one_hypothesis(
        geometry.compose(rival[0], geometry.relative(rival[1], pose)), leader, apart
    )
    return (count + 1 if same else 1), (leader.copy(), pose.copy())


def localize_settings(
    config: Settings = None, overrides: dict[str, Any] | None = None
) -> LocalizeConfig:
    """``config`` as :class:`LocalizeConfig`: itself, a dict of its keys, or a TOML file
    (its ``[localize]`` table, or the whole file when it has none); ``overrides`` (the
    command line's flags; None values dropped) win over it."""
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    if isinstance(config, LocalizeConfig) and not overrides:
        return config
    if isinstance(config, LocalizeConfig):
        config = config.model_dump()
    if config is None or isinstance(config, dict):
        return load_config(LocalizeConfig, None, deep_update(config or {}, overrides))
    if isinstance(config, str | Path):
        data = read_toml(config)
        data = data.get("localize", data)
        if not isinstance(data, dict):
            raise ConfigError(f"{config}: localize is {data!r}, expected a table of settings")
        try:
            return load_config(LocalizeConfig, None, deep_update(data, overrides))
        except ConfigError as exc:  # name the file the setting came from
            raise ConfigError(f"{config}: {exc}") from None
    raise ConfigError(
        f"settings must be a LocalizeConfig, a dict or a TOML file, not {type(config).__name__}"
    )


@dataclass
class Trace:
    """What the localiser did, scan by scan."""

    times: list[float] = field(default_factory=list)
    poses: list[Array] = field(default_factory=list)
    states: list[str] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)
    evaluations: list[int] = field(default_factory=list)
    events: list[tuple[int, str]] = field(
        default_factory=list
    )  # (scan, converged/lost/relocalised)


class Localizer:
    """A robot's pose on a fixed map, scan by scan (see the module's docstring).

    ``map``: a :class:`~evoslam.io.mapfile.MapImage` or a map_server YAML; ``laser``: an
    :class:`evoslam.Laser`; ``initial``: a pose (x, y, θ) on the map to track from, or None
    for a global start. ``add(stamp, ranges, odometry)`` returns the pose estimate."""

    def __init__(
        self,
        map: MapImage | str | Path,
        settings: Settings = None,
        laser: Laser | None = None,
        initial: Any = None,
        name: str = "localizer",
    ) -> None:
        from evoslam.api import check_laser  # the Mapper's checks of a laser

        self.config = cfg = localize_settings(settings)
        where = str(map) if isinstance(map, str | Path) else "map"
        image = read_map(map) if isinstance(map, str | Path) else map
        if not isinstance(image, MapImage):
            raise ConfigError(f"map must be a MapImage or a map YAML, not {type(map).__name__}")
        if laser is None:
            raise ConfigError("a Localizer needs laser=evoslam.Laser(angles, max_range, pose)")
        self.laser = check_laser(laser)
        self.field: MapField = map_field(image, cfg.field, where)
        self.name = name
        self.rng = Streams(cfg.seed).main()
        alpha = tuple(cfg.odometry_noise)
        self.search = (
            HOMSearch(cfg.hom, self.field, alpha, self.rng)
            if cfg.method == "hom"
            else MCL(cfg.mcl, self.field, alpha, self.rng)
        )
        if isinstance(self.search, MCL):
            lr = self.laser.max_range
            self.search.reach = min(cfg.max_range, lr) if math.isfinite(lr) else cfg.max_range
        t = cfg.track
        self._track = Search(
            "hom", t.population, t.generations, np.array([*t.window[:1], *t.window])
        )
        self.trace = Trace()
        self.state = GLOBAL
        self.pose: Array | None = None
        self._odom: Array | None = None
        self._window: deque[tuple[Array, Array]] = deque(maxlen=cfg.hom.window)
        self._bad = 0
        self._challenge = 0
        self._rival: tuple[Array, Array] | None = None  # the challenger, and the pose then
        self._held = 0  # scans in a row whose odometry repeated the last reading
        self._anchor: Array | None = None  # the tracked pose when the odometry stalled
        self._motion = np.zeros(3)  # the tracked pose's last step
        # odometry's own pose after a match that left the search window (see _track_scan)
        self._second: Array | None = None
        self._good: deque[float] = deque(maxlen=cfg.track.typical)
        self.bad_odometry = 0
        self.stalled_odometry = 0  # scans matched as odometry stalled (see _stalled)
        self._found = False  # converged (or given a pose) and not lost since
        self.losses = 0
        self.recoveries = 0
        if initial is not None:
            self.reset(initial)

    def reset(self, pose: Any = None) -> None:
        """Track from ``pose`` (x, y, θ on the map), or with None search the whole map again."""
        if pose is None:
            self.state, self._bad, self._found = GLOBAL, 0, False
            self._challenge, self._rival = 0, None
            self._good.clear()
            self.search.reset(self.pose)
            self._window.clear()
            self._anchor, self._motion, self._second = None, np.zeros(3), None
            return
        p = np.array(pose, dtype=np.float64)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ConfigError(f"the initial pose is {p.tolist()}, expected finite x, y, θ")
        f = self.field
        _, _, inside = f.cells(p[None, :2])
        if not inside[0]:
            w, h = f.extent
            o = f.field.origin
            raise InputError(
                f"the initial pose ({p[0]:g}, {p[1]:g}) is outside the map, which spans "
                f"x {o[0]:g} to {o[0] + w:g} m, y {o[1]:g} to {o[1] + h:g} m",
                self.name,
            )
        if not f.on_free(p[None])[0]:
            raise InputError(
                f"the initial pose ({p[0]:g}, {p[1]:g}) is not on the map's free space",
                self.name,
            )
        p[2] = float(geometry.wrap(p[2]))
        self.pose, self._bad, self._challenge, self._rival = p, 0, 0, None
        self._anchor, self._motion, self._second = None, np.zeros(3), None
        self._good.clear()
        self.state = TRACKING
        self._found = True  # a pose given counts as found: a convergence after a loss recovers
        if self.config.method == "mcl":  # AMCL's initial pose: its particles around it
            self.search.particles = self.pose + self.rng.normal(
                0.0, [0.25, 0.25, 0.1], (self.config.mcl.min_particles, 3)
            )
            n = len(self.search.particles)
            self.search.weights = np.full(n, 1.0 / n)

    def points(self, ranges: Array, angles: Array) -> Array:
        """The scan's returns (K, 2) in the robot frame."""
        c, lp = self.config, self.laser.pose
        r = single(ranges)
        ok = np.isfinite(r) & (r >= c.min_range) & (r < min(c.max_range, self.laser.max_range))
        a = np.round(single(angles), 6)[ok] + lp[2]
        return np.ascontiguousarray(beams.ends(lp[0], lp[1], a, r[ok]))

    def add(self, stamp: Any, ranges: Any, odometry: Any, angles: Any = None) -> Array:
        """Take one scan (as :meth:`evoslam.Mapper.add` does); returns the pose estimate."""
        from evoslam.api import check_scan

        n = len(self.trace.times)
        t, r, a, o = check_scan(
            self.laser, f"{self.name}, scan {n}", stamp, ranges, odometry, angles
        )
        moved = np.isfinite(o).all()
        if not moved:  # as evoslam run: this scan's odometry says nothing (no motion)
            self.bad_odometry += 1
        step = np.zeros(3) if self._odom is None or not moved else geometry.relative(self._odom, o)
        c = self.config
        # odometry that repeats the last reading exactly: a robot standing still, or
        # odometry that stalled while the robot moved, to catch up later in one step (a
        # reading that says nothing, inside a stall, is part of it)
        if moved:
            repeated = self._odom is not None and np.array_equal(o, self._odom)
        else:
            repeated = self._anchor is not None
        tracking = self.state == TRACKING and c.method == "hom"
        stalled = repeated and tracking and self._held < c.track.stall
        self._held = self._held + 1 if repeated else 0
        before, events = self.pose, len(self.trace.events)
        if moved:
            self._odom = o
        pts = self.points(r, a)
        self._last_pts = pts
        if math.hypot(step[0], step[1]) > c.jump or abs(step[2]) > 1.0:
            self._window.clear()  # odometry that jumped cannot place the last scans
        if self._odom is not None and not stalled:  # (a scan before any odometry: none)
            self._window.append((self._odom, pts))
        score, evals, leapt = math.nan, 0, False
        if stalled:
            assert self.pose is not None
            self.search.predict(step)
            score, evals = self._stalled(pts)
            self.stalled_odometry += 1
        elif tracking:
            assert self.pose is not None
            # the step odometry reports after a stall covers the stall's scans too (a stall
            # longer than ``track.stall`` included: its scans past that are matched as still)
            base = self.pose
            if self._anchor is not None and moved and not repeated:
                base, self._anchor, self._second = self._anchor, None, None
            pred = geometry.compose(base, step)
            if len(pts) >= MIN_POINTS:
                self.pose, score, evals, leapt = self._track_scan(pts, base, step)
                self._bad = self._bad + 1 if self._disagrees(score) else 0
                if self._bad == 0:
                    self._good.append(score)
                self.search.predict(step)
                if self._bad == 0:
                    evals += self._verify(n, pts)
                else:
                    self._challenge, self._rival = 0, None
            else:
                self.search.predict(step)
                self.pose, self._second = pred, None
            if self._bad >= c.track.lost_after:
                self.losses += 1
                self.trace.events.append((n, "lost"))
                self.reset(None)
        else:
            self.search.predict(step)
            if len(pts) >= MIN_POINTS:
                got = self.search.update(
                    self._cloud() if c.method == "hom" else thin(pts, c.beams), pts
                )
                self.pose, score, evals = got.pose, got.score, got.evaluations
                self._converge(got.converged, n)
            elif self.pose is not None:
                self.pose = geometry.compose(self.pose, step)
        if tracking and self.state == TRACKING and len(self.trace.events) == events:
            assert before is not None and self.pose is not None
            # across a leap (to where a scan out of step was taken, or back from there) the
            # pose's own motion, which a stall extrapolates, is odometry's
            self._motion = step if leapt else geometry.relative(before, self.pose)
        else:  # a convergence, a loss, a relocalisation's leap, MCL: no motion known
            self._motion = np.zeros(3)
        pose = self.pose if self.pose is not None else np.full(3, np.nan)
        tr = self.trace
        tr.times.append(t)
        tr.poses.append(pose.copy())
        tr.states.append(self.state)
        tr.scores.append(score)
        tr.evaluations.append(evals)
        return pose.copy()

    def _track_scan(self, pts: Array, base: Array, step: Array) -> tuple[Array, float, int, bool]:
        """One tracked scan matched from ``base`` moved by odometry's ``step``: its pose,
        score and evaluations, and whether it leapt (left the window, or came back to it
        from odometry's pose). A match that leaves the search window around the prediction
        (Gauss–Newton walked out of it) is a turn or a shift odometry did not report; or a
        scan stamped out of step with its odometry reading, taken where the robot was a
        moment before or after (Intel: three scans within 1 ms while turning, one matched
        16° from where odometry and the next scans put it). Its pose stands for its scan,
        and the next scan is matched from both that pose and odometry's own (the
        prediction carried on): the better fit goes on."""
        search = self._tracking(step)
        pose, score, evals = self._match(pts, geometry.compose(base, step), search)
        second, self._second = self._second, None
        if second is not None:
            alt = geometry.compose(second, step)
            p2, s2, e2 = self._match(pts, alt, search)
            evals += e2
            if s2 > score:
                pose, score, base = p2, s2, second
        pred = geometry.compose(base, step)
        off = geometry.relative(pred, pose)
        w = self.config.track.window
        if max(abs(off[0]), abs(off[1])) > w[0] or abs(off[2]) > w[1]:
            self._second = pred
        return pose, score, evals, self._second is not None or base is second

    def _stalled(self, pts: Array) -> tuple[float, int]:
        """A scan whose odometry stalled: matched from the tracked pose moved on by its last
        step (the odometry says nothing of this scan's motion), kept if the match agrees with
        the map, the prediction otherwise; the pose before the stall is kept for the step
        that catches up. Returns the match's score and the evaluations it took."""
        assert self.pose is not None
        if self._anchor is None:
            self._anchor = self.pose.copy()
        self._second = None  # (the motion through a stall is the pose's own)
        pred = geometry.compose(self.pose, self._motion)
        if len(pts) < MIN_POINTS:
            self.pose = pred
            return math.nan, 0
        pose, score, evals = self._match(pts, pred, self._tracking(self._motion))
        self.pose = pred if self._disagrees(score) else pose
        return score, evals

    def _disagrees(self, score: float) -> bool:
        """Is a tracked match's ``score`` one that disagrees with the map: below the floor, or
        well below the matches that agreed lately (once ``track.settled`` have)?"""
        t = self.config.track
        if score < t.lost:
            return True
        return len(self._good) >= t.settled and score < t.drop * float(np.median(self._good))

    def _match(self, pts: Array, start: Array, search: Search) -> tuple[Array, float, int]:
        """The scan matched on the map from ``start`` (the online matcher: ``search``, then
        Gauss–Newton): its pose, score and the evaluations it took, in units of ``beams``
        points (the candidates and the Gauss–Newton steps)."""
        c = self.config
        dense = thin(pts, c.track.beams)
        pose, score, found = match(
            self.field.field, dense, start, start, search, self.rng, c.track.iterations
        )
        pose[2] = float(geometry.wrap(pose[2]))
        evals = round((found.evaluations + c.track.iterations + 1) * len(dense) / c.beams)
        return pose, score, evals

    def _tracking(self, step: Array) -> Search:
        """The tracker's search for one odometry step: its window, and the prediction's pull
        by the odometry error model (as the online front-end's)."""
        t = self.config.track
        odo = odometry_cov(step, t.odom_noise)
        w_xy, w_th = t.prior / (2 * odo[0, 0]), t.prior / (2 * odo[2, 2])
        return replace(self._track, w_xy=w_xy, w_th=w_th)

    def _verify(self, n: int, pts: Array) -> int:
        """While tracking, HOM's population keeps searching the map (one generation every
        ``track.verify_every`` scans, the tracked pose one of its individuals): a hypothesis
        elsewhere that explains the window clearly better than the tracked pose, for
        ``hom.confirm`` such scans in a row, takes over — a wrong convergence, or a
        kidnapping after which the scans still agree with the map where the pose is.
        Returns the evaluations it took."""
        c, s, f = self.config, self.search, self.field
        if n % c.track.verify_every:
            return 0
        cloud = self._cloud()
        got = s.update(cloud, pts, generations=1, keep=self.pose, size=c.hom.population)
        _, own = f.climb(self.pose, cloud, 0)
        away = np.hypot(*(s.leaders[:, :2] - self.pose[:2]).T) > c.hom.apart
        best = int(np.argmax(np.where(away, s.sharp, -1.0)))
        ahead = bool(away.any()) and s.sharp[best] - own >= c.hom.margin
        self._challenge, self._rival = challenge(
            self._challenge, self._rival, self.pose, s.leaders[best], ahead, c.hom.apart
        )
        if self._challenge >= c.hom.confirm:
            self._challenge, self._rival = 0, None
            self._good.clear()
            self.losses += 1
            self.recoveries += 1
            self.trace.events.append((n, "relocalised"))
            self.pose, _, extra = self._match(pts, s.leaders[best].copy(), self._track)
            # a stall's pose before it, and odometry's own, were the track given up
            self._anchor = self._second = None
            return got.evaluations + 1 + extra
        return got.evaluations + 1

    def _converge(self, converged: bool, n: int) -> None:
        """Note a convergence (HOM then tracks; one after a loss is a recovery); MCL's loss
        is its cluster thinning out again."""
        if converged and not self._found:
            was = self.trace.events[-1][1] if self.trace.events else None
            self.trace.events.append((n, "converged"))
            if was == "lost":
                self.recoveries += 1
            self._found = True
            self.state, self._bad = TRACKING, 0
        elif not converged and self._found and self.config.method == "mcl":
            self.losses += 1
            self.trace.events.append((n, "lost"))
            self._found = False
            self.state = GLOBAL

    def _cloud(self) -> Array:
        """HOM's fitness points: the window's scans in the current scan's frame, by odometry,
        ``beams`` of them evenly."""
        o = self._odom
        if o is None or not self._window:
            return thin(self._last_pts, self.config.beams)
        parts = [
            pts
            if k == len(self._window) - 1
            else geometry.transform_points(geometry.relative(o, ok), pts)
            for k, (ok, pts) in enumerate(self._window)
        ]
        return thin(np.ascontiguousarray(np.concatenate(parts)), self.config.beams)

    @property
    def trajectory(self) -> Array:
        return np.array(self.trace.poses).reshape(-1, 3)

    def metrics(self) -> dict[str, Any]:
        """metrics.json's ``localize`` section (see docs/usage.md)."""
        tr = self.trace
        t0 = tr.times[0] if tr.times else 0.0
        first = next((k for k, e in tr.events if e == "converged"), None)
        ev = np.array(tr.evaluations, dtype=np.int64)
        sc = np.array(tr.scores)
        return {
            "method": self.config.method,
            "scans": len(tr.times),
            "converged": first is not None,
            "first_convergence": None
            if first is None
            else {"scan": first, "seconds": round(tr.times[first] - t0, 3)},
            "losses": self.losses,
            "recoveries": self.recoveries,
            "bad_odometry": self.bad_odometry,
            "stalled_odometry": self.stalled_odometry,
            "evaluations": int(ev.sum()),
            "evaluations_to_convergence": None if first is None else int(ev[: first + 1].sum()),
            "score_mean": None if not np.isfinite(sc).any() else round(float(np.nanmean(sc)), 4),
            "events": [{"scan": k, "event": e} for k, e in tr.events],
            "per_scan": {
                "state": list(tr.states),
                "score": [None if not math.isfinite(s) else round(s, 4) for s in tr.scores],
                "evaluations": [int(e) for e in ev],
            },
        }
