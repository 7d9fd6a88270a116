"""Resolution around UAS geographical zones: revised plans stay out of active prohibited zones.

A stage of the continuous resolver (``resolve_continuous(..., zones=ZoneStage(...))``), run once
per round after the pair stages, so the result keeps both the separation between drones and the
zones. Only PROHIBITED zones are avoided; a zone counts while it applies (its ED-269 schedule,
in the plan's absolute time).

What is avoided is the zone grown by ``buffer`` (default the safety distance: δ from its outline,
δ under its floor and over its ceiling); detours aim ``clearance`` beyond that (hysteresis, as for
pairs). Every *pass* (consecutive segments of one plan inside one grown volume while its zone
applies) climbs the same kind of chain as a pair of plans:

1. **Detours keeping arrival times**: around the outline on the left or on the right (the pass's
   waypoints shifted across its chord until every segment clears the part of the outline beside
   it: exact for the grown polygon, whatever its shape), over its ceiling or under its floor
   (where the altitude band leaves room). The detour that deviates least is taken and kept for
   :data:`ROUNDS_PER_OPTION` rounds; if the pass is still there, the next one. Moves are spread
   over neighbouring waypoints for max_speed (:func:`~.feasibility.apply_feasible`) and clipped
   to the band; a segment with one fixed end (the first or last waypoint, the freeze window) has
   its other end moved further, so the whole segment clears.
2. **Delay** (a zone that stops applying): the plan flies the segment before the pass more slowly,
   or starts later, by the smallest delay that takes it past the zone's end and causes no other
   infringement nor loss of separation.
3. Else **unresolved**, with the reason. A plan whose first or last waypoint is inside an active
   zone is reported, never moved.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely

from ..plans import SPEED_TOLERANCE, Traffic
from ..zones import PROHIBITED, ZoneIndex, ZonePieces, merge_events, zone_pieces
from ..zones.detect import horizontal_intervals
from .common import Unresolved, unique_sorted
from .continuous import DEFAULT_CLEARANCE, MAX_FIRST_GAIN, _probe_segments
from .feasibility import apply_feasible, asks_no_more
from .waypoint import aggregate

OPTIONS = ("left", "right", "over", "under")
ROUNDS_PER_OPTION = 3  # rounds a pass keeps its detour before the next one is tried
MAX_WIDEN = 32  # waypoints a detour may start earlier / end later than its pass, for max_speed
ROUTE_GROWTH_STEPS = 9  # a route whose chords cut the zone's corner goes round 1, 2, 4 ... 128 m wider
TIME_ROUNDS = 2  # rounds of delay attempts before a pass is reported
RETRIES = 2  # fresh starts for passes given up whose plan has moved since, once every other pass is settled
EPS = 1e-3  # m beyond the target outline


@dataclass
class _Book:
    """Per (plan, volume): rounds on the current detour, detours tried, delay attempts."""

    rounds: int = 0
    option: int = -1
    tried: set[int] = field(default_factory=set)
    time_tries: int = 0
    given_up: bool = False
    version: int = -1  # of its plan when given up (a fresh start only if the plan moved since)


class ZoneStage:
    """Keeps revised plans out of the prohibited zones of ``index`` grown by ``buffer`` m.

    ``starts`` (P,) UTC epoch s of each plan's t = 0 (NaN: unknown; only the zones that always
    apply are avoided then). Detours aim at ``buffer + clearance``; ``trigger`` (m, default
    ``buffer``) is the growth a plan must enter to be revised (the hub triggers a little inside,
    so a drone slightly off its revised plan causes no new revision). ``allow_delay`` False: no
    delay stage (the hub's revisions keep arrival times).
    """

    def __init__(self, index: ZoneIndex, starts: np.ndarray, buffer: float,
                 clearance: float = DEFAULT_CLEARANCE, trigger: float | None = None, allow_delay: bool = True):
        if not (buffer >= 0 and clearance >= 0):
            raise ValueError("zone buffer and clearance must be >= 0")
        self.real = index.select(index.restriction == PROHIBITED)
        trig = buffer if trigger is None else float(trigger)
        if not 0 <= trig <= buffer + clearance:
            raise ValueError("zone trigger must be within [0, buffer + clearance]")
        self.trigger = self.real.buffered(trig)
        self.target = self.real.buffered(buffer + clearance)
        self.starts = np.asarray(starts, dtype=float)
        self.book: dict[tuple[int, int], _Book] = {}
        self.pieces = ZonePieces.empty()
        self.retries = 0
        self.allow_delay = allow_delay
        self.dynamics: Any = None  # the resolver's, from start()

    # -- the hook called by resolve_continuous -------------------------------------------------

    def start(self, traffic: Traffic, points: np.ndarray, frozen: np.ndarray, fixed: np.ndarray,
              band: tuple[float, float] | None, may_start_later: np.ndarray, delays: np.ndarray,
              stages: dict[str, int], dynamics: Any = None) -> bool:
        """Remember the problem; find the first infringements. True when there is work.
        ``dynamics``: the resolver's limits for the over / under moves (:mod:`.feasibility`)."""
        self.dynamics = dynamics
        if self.starts.shape != (traffic.n_plans,):
            raise ValueError(f"zone starts must have shape ({traffic.n_plans},), got {self.starts.shape}")
        self.traffic, self.frozen, self.fixed = traffic, frozen, fixed
        self.band = band if band is not None else (-np.inf, np.inf)
        self.z_limits = band
        self.may_start_later, self.delays, self.stages = may_start_later, delays, stages
        self.infeasible = np.zeros(points.shape[0], dtype=bool)
        self.version = np.zeros(traffic.n_plans, dtype=np.int64)  # bumped whenever a plan moves
        for k in ("zone_horizontal", "zone_vertical", "zone_delay"):
            stages.setdefault(k, 0)
        self._dirty = np.empty(0, dtype=np.int64)
        self.pieces = self._detect(points, None)
        return self.open

    @property
    def open(self) -> bool:
        """Are there passes left that the stage has not given up?"""
        if len(self.pieces) == 0:
            return False
        keys = set(zip(self.pieces.plan.tolist(), self.pieces.volume.tolist()))
        books = [self.book.get(k, _Book()) for k in keys]
        return any(not b.given_up for b in books) or (self.retries < RETRIES and bool(self._moved_since(keys)))

    def _moved_since(self, keys: Any) -> list[tuple[int, int]]:
        """The passes of ``keys`` given up whose plan has moved since."""
        return [k for k in keys if (b := self.book.get(k)) is not None and b.given_up
                and self.version[k[0]] != b.version]

    def _give_up(self, b: _Book, p: int) -> None:
        b.given_up, b.version = True, int(self.version[p])

    def round(self, points: np.ndarray, changed: np.ndarray, monitor: Any, touched: np.ndarray,
              delay: np.ndarray) -> np.ndarray:
        """One round on every pass (in place on ``points``): rows changed. ``changed``: rows the
        other stages changed this round; ``touched`` (P,) plans delayed this round (updated);
        ``delay`` (P,) s per plan (updated)."""
        owner = self.traffic.owner
        dirty = unique_sorted(np.concatenate([owner[np.asarray(changed, dtype=np.int64)], self._dirty]))
        self.version[dirty] += 1
        if dirty.size:
            keep = ~np.isin(self.pieces.plan, dirty)
            self.pieces = ZonePieces.concat([self.pieces.take(np.flatnonzero(keep)), self._detect(points, dirty)])
        self._dirty = np.empty(0, dtype=np.int64)
        if len(self.pieces) == 0:
            return np.empty(0, dtype=np.int64)
        plan, vol, first, last, t_in, t_out = _passes(self.pieces)
        keys = list(zip(plan.tolist(), vol.tolist()))
        if self.retries < RETRIES and all(self.book.get(k, _Book()).given_up for k in keys):
            # everything else is settled: the passes given up whose plan has moved since (the
            # pair stages, another pass) start afresh; the others would only fail the same way
            self.retries += 1
            for k in self._moved_since(keys):
                self.book[k] = _Book()
                self.infeasible[self.traffic.offsets[k[0]]: self.traffic.offsets[k[0] + 1]] = False
        blocked = self.fixed | self.infeasible
        geo, timing = [], []
        for g, key in enumerate(keys):
            b = self.book.setdefault(key, _Book())
            if b.given_up:
                continue
            b.rounds += 1
            # an end of the pass that may not move is inside the zone: no detour clears it
            stuck = (blocked[first[g]] and t_in[g] <= points[first[g], 3] + 1e-6) or \
                    (blocked[last[g] + 1] and t_out[g] >= points[last[g] + 1, 3] - 1e-6)
            if stuck:
                b.tried = set(range(len(OPTIONS)))
            if b.option >= 0 and b.rounds > ROUNDS_PER_OPTION:
                b.tried.add(b.option)
                b.option, b.rounds = -1, 1
            (timing if len(b.tried) >= len(OPTIONS) else geo).append(g)
        changed_rows: list[np.ndarray] = []
        if geo:
            moved = self._detours(points, np.asarray(geo), plan, vol, first, last, blocked)
            if moved.size:
                changed_rows.append(moved)
        if timing:
            moved = self._delays(points, timing, plan, vol, first, t_in, monitor, touched, delay)
            if moved.size:
                changed_rows.append(moved)
        if not changed_rows:
            return np.empty(0, dtype=np.int64)
        rows = unique_sorted(np.concatenate(changed_rows))
        self._dirty = unique_sorted(owner[rows])
        return rows

    def finish(self, points: np.ndarray) -> list[Unresolved]:
        """One :class:`Unresolved` per stay left inside an active prohibited zone (as published,
        not grown), with the reason."""
        tr = self.traffic
        ev = merge_events(zone_pieces(points, tr.owner, tr.offsets, self.starts, self.real))
        if len(ev) == 0:
            return []
        first_row, last_row = tr.offsets[:-1], tr.offsets[1:] - 1
        frozen_until = np.full(tr.n_plans, -np.inf)
        fr = np.flatnonzero(self.frozen)
        if fr.size:
            np.maximum.at(frozen_until, tr.owner[fr], points[fr, 3])
        out = []
        for p, z, row, a, b in zip(ev.plan.tolist(), ev.zone.tolist(), ev.row.tolist(), ev.t_enter.tolist(),
                                   ev.t_exit.tolist()):
            zone = self.real.zones[z]
            where = f"inside prohibited zone {zone.id} from t = {a:.2f} to {b:.2f} s"
            if a <= points[first_row[p], 3] + 1e-6:
                reason = f"{where}: its first waypoint is inside (a take-off or entry point is never moved)"
            elif b >= points[last_row[p], 3] - 1e-6:
                reason = f"{where}: its last waypoint is inside (a landing or exit point is never moved)"
            elif a <= frozen_until[p] + 1e-6:
                reason = f"{where}, within the freeze window"
            else:
                reason = (f"{where}: no detour within max_speed, no pass over or under within the altitude "
                          f"band and no delay up to {float(self.delays.max(initial=0.0)):g} s keeps it out")
            out.append(Unresolved(plan=tr.ids[p], reason=reason, index=int(row - first_row[p]), time=float(a),
                                  zone=zone.id, until=float(b)))
        return out

    # -- internals -----------------------------------------------------------------------------

    def _detect(self, points: np.ndarray, plans: np.ndarray | None) -> ZonePieces:
        tr = self.traffic
        return zone_pieces(points, tr.owner, tr.offsets, self.starts, self.trigger, plans=plans)

    def _detours(self, points: np.ndarray, geo: np.ndarray, plan: np.ndarray, vol: np.ndarray,
                 first: np.ndarray, last: np.ndarray, blocked: np.ndarray) -> np.ndarray:
        """For each pass of ``geo``: its detour (kept, or the least deviating one not yet tried), applied."""
        req = _requirements(points, geo, vol, first, last, blocked, self.target, self.band)
        bound = self._route_bounds(points, geo, vol, first, last, req)
        rows_all, vecs_all, routed = [], [], []
        for g in geo.tolist():
            b = self.book[(int(plan[g]), int(vol[g]))]
            dev = {o: req.deviation[o][g] for o in (2, 3) if o not in b.tried and b.option in (-1, o)}
            routes = {}
            # a route round the outline is costly to find: only where it may deviate less than the
            # best found so far (its bound is below), the more promising side first
            for o in sorted((o for o in (0, 1) if o not in b.tried and b.option in (-1, o)), key=lambda o: bound[g, o]):
                if b.option < 0 and bound[g, o] >= min(dev.values(), default=np.inf):
                    continue
                routes[o] = self._route(points, int(plan[g]), int(vol[g]), int(first[g]), int(last[g]) + 1, o,
                                        self.fixed)
                dev[o] = routes[o][2] if routes[o] else np.inf
            if b.option < 0:
                ok = {o: d for o, d in dev.items() if np.isfinite(d)}
                if not ok:
                    b.tried = set(range(len(OPTIONS)))
                    continue
                b.option, b.rounds = min(ok, key=lambda o: (ok[o], o)), 1
            o = b.option
            if not np.isfinite(dev.get(o, np.inf)):
                b.tried.add(o)
                b.option = -1
                continue
            if o < 2:
                rows, xyz, _ = routes[o]
                routed.append((rows, xyz))
            else:
                rows, vecs = req.moves(o, g)
                rows_all.append(rows), vecs_all.append(vecs)
            self.stages["zone_vertical" if o >= 2 else "zone_horizontal"] += 1
        moved: list[np.ndarray] = []
        done = np.zeros(points.shape[0] + 1, dtype=bool)
        for rows, xyz in routed:  # each checked within max_speed by _route, against the waypoints as they were:
            window = np.arange(rows[0] - 1, rows[-1] + 2)  # so one route per stretch of a plan per round
            if done[window].any():
                continue
            points[rows, :3] = xyz
            done[window] = True
            moved.append(rows)
        if rows_all:
            rows, vecs = np.concatenate(rows_all), np.concatenate(vecs_all)
            nz = np.any(vecs != 0.0, axis=1)
            if nz.any():
                rows, disp = aggregate(rows[nz], vecs[nz])
                _, block, m = apply_feasible(self.traffic, points, rows, disp, self.fixed, partial=True,
                                             z_limits=self.z_limits, dynamics=self.dynamics)
                self.infeasible[block] = True
                moved.append(m)
        return unique_sorted(np.concatenate(moved)) if moved else np.empty(0, dtype=np.int64)

    def _route_bounds(self, points: np.ndarray, geo: np.ndarray, vol: np.ndarray, first: np.ndarray,
                      last: np.ndarray, req: _Requirements) -> np.ndarray:
        """(G, 2) m, per pass and side, what a route round the outline deviates at least (nearly
        always): the deepest waypoint inside the grown zone must reach its outline, and each
        segment must clear the outline beside it."""
        counts = last[geo] - first[geo] + 2
        g_of = np.repeat(geo, counts)
        rows = np.repeat(first[geo] - (np.cumsum(counts) - counts), counts) + np.arange(int(counts.sum()))
        polys = self.target.polys[vol[g_of]]
        xy = points[rows, :2]
        inside = shapely.intersects_xy(polys, xy[:, 0], xy[:, 1])
        depth = np.zeros(rows.shape[0])
        if inside.any():
            depth[inside] = shapely.distance(shapely.get_exterior_ring(polys[inside]), shapely.points(xy[inside]))
        deepest = np.zeros(first.shape[0])
        np.maximum.at(deepest, g_of, depth)
        return np.maximum(np.column_stack([req.deviation[0], req.deviation[1]]), deepest[:, None])

    def _flyable(self, points: np.ndarray, new: np.ndarray, a: int, b: int, lo_row: int, hi_row: int,
                 limit: float) -> bool:
        """Are rows ``a`` .. ``b`` of a plan at ``new`` (m) within ``limit`` (m/s), and, with the
        resolver's ``dynamics``, within PX4's rates, accelerations and jerk with their neighbours?"""
        t = points[a: b + 1, 3]
        if not (np.linalg.norm(np.diff(new, axis=0), axis=1) / np.diff(t) <= limit).all():
            return False
        if self.dynamics is None:
            return True
        lo, hi = max(a - 2, lo_row), min(b + 2, hi_row)
        ext = points[lo: hi + 1, :3].copy()
        ext[a - lo: b - lo + 1] = new
        return asks_no_more(ext, points[lo: hi + 1, :3], np.diff(points[lo: hi + 1, 3]), self.dynamics)

    def _obstacle(self, v: int, z_lo: float, z_hi: float) -> Any:
        """The convex hull of grown volume ``v`` and of every grown volume it touches within the
        altitudes [z_lo, z_hi], transitively: one obstacle to go round."""
        tgt = self.target
        members = {v}
        hull = shapely.convex_hull(tgt.polys[v])
        for _ in range(32):
            cand = [int(c) for c in tgt.tree.query(hull) if int(c) not in members and tgt.z_lo[c] <= z_hi
                    and tgt.z_hi[c] >= z_lo and shapely.intersects(tgt.polys[c], hull)]
            if not cand:
                break
            members.update(cand)
            hull = shapely.convex_hull(shapely.union_all([hull, *tgt.polys[cand]]))
        return hull

    def _route(self, points: np.ndarray, p: int, v: int, i0: int, i1: int, side: int, blocked: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Detour of plan ``p`` round volume ``v`` between waypoint rows ``i0`` and ``i1`` (the pass):
        the taut path along the convex hull of the grown zone (and of the grown zones it touches)
        from the last waypoint before it to the first after it, on the left (``side`` 0) or the
        right (1) of the plan's way, its waypoints placed along that path in proportion to their
        times (arrival times kept). The window widens by a waypoint each side until the path fits
        in max_speed. Returns (rows, (M, 3) new x, y, z, largest horizontal move m), or None. z is
        kept, or, when only that fits in max_speed, the plan's own (an over/under tried before and
        abandoned may have left a climb that eats the speed a route needs)."""
        tr = self.traffic
        lo_row, hi_row = int(tr.offsets[p]), int(tr.offsets[p + 1]) - 1
        zs = points[i0: i1 + 1, 2]
        merged = self._obstacle(v, float(zs.min()), float(zs.max()))
        limit = float(tr.max_speed[p]) * (1 + SPEED_TOLERANCE)
        alone = shapely.convex_hull(self.target.polys[v])
        # the zones it touches taken as one; else this one alone (the others are passes of their
        # own); else with less of the buffer (an end of the plan may lie within it): the buffer is
        # a margin, the zone itself the limit
        real = shapely.convex_hull(self.real.polys[v])
        for base in (merged, alone, shapely.buffer(real, 0.5 * self.target.buffer, quad_segs=4),
                     shapely.buffer(real, min(1.0, self.target.buffer), quad_segs=4)):
            got = self._route_round(points, base, p, i0, i1, side, blocked, lo_row, hi_row, limit)
            if got is not None:
                return got
        return None

    def _route_round(self, points: np.ndarray, base: Any, p: int, i0: int, i1: int, side: int, blocked: np.ndarray,
                     lo_row: int, hi_row: int, limit: float) -> tuple[np.ndarray, np.ndarray, float] | None:
        """:meth:`_route` round the convex obstacle ``base``."""
        shapely.prepare(base)
        base_ring = _ccw_ring(base)
        extra = 0.0
        a, b = i0, i1
        for _ in range(ROUTE_GROWTH_STEPS):
            ring = _ccw_ring(base if extra == 0 else shapely.buffer(base, extra, quad_segs=4))
            ins = _inside(ring, points[lo_row: hi_row + 1, :2])
            # (the window that fitted round a smaller obstacle is the least round a grown one)
            while ins[a - lo_row] and a > lo_row and not blocked[a]:
                a -= 1
            while ins[b - lo_row] and b < hi_row and not blocked[b]:
                b += 1
            if ins[a - lo_row] or ins[b - lo_row] or blocked[a + 1: b].any():
                return None
            step = 1
            for _ in range(MAX_WIDEN + 1):
                xy = _along_hull(ring, points[a: b + 1], side)
                if xy is None:
                    return None
                new = points[a: b + 1, :3].copy()
                new[1:-1, :2] = xy
                if self._flyable(points, new, a, b, lo_row, hi_row, limit):
                    break
                new[1:-1, 2] = self.traffic.points[a + 1: b, 2]
                if self._flyable(points, new, a, b, lo_row, hi_row, limit):
                    break
                earlier, later = a > lo_row and not blocked[a], b < hi_row and not blocked[b]
                if not (earlier or later) or a - i0 + i1 - b < -2 * MAX_WIDEN:
                    return None  # cannot start earlier nor end later
                for _ in range(step):  # 1, 2, 4 ... waypoints more on each side that can give them
                    if a > lo_row and not blocked[a]:
                        a -= 1
                    if b < hi_row and not blocked[b]:
                        b += 1
                step *= 2
            else:
                return None
            rows = np.arange(a + 1, b, dtype=np.int64)
            if rows.size == 0:
                return None  # no waypoint between the two ends: nothing to move
            # waypoints are points of the path, but the chords between them cut its corners:
            # accept the route only if no chord enters the grown zone, else go round wider
            if not shapely.intersects(base, shapely.linestrings(new[:, :2])):  # (prepared; a touch counts)
                dev = float(np.linalg.norm(xy - points[rows, :2], axis=1).max(initial=0.0))
                return rows, new[1:-1], dev
            # wider by how deep the chords cut (at least doubling, so it ends)
            extra = max(1.0, 2 * extra, extra + 1.25 * _chord_depth(base_ring, new[:, :2], side) + 0.5)
        return None

    def _delays(self, points: np.ndarray, timing: list[int], plan: np.ndarray, vol: np.ndarray,
                first: np.ndarray, t_in: np.ndarray, monitor: Any, touched: np.ndarray,
                delay: np.ndarray) -> np.ndarray:
        """The smallest delay that lets each pass's zone end before the plan gets there."""
        tr = self.traffic
        offsets = tr.offsets
        changed = []
        for g in timing:
            p, v = int(plan[g]), int(vol[g])
            b = self.book[(p, v)]
            zone = int(self.trigger.vol_zone[v])
            if self.trigger.always[zone] or b.time_tries >= TIME_ROUNDS or not self.allow_delay:
                self._give_up(b, p)  # no delay lets a zone that always applies go
                continue
            if touched[p]:
                continue  # delayed by another stage this round: next round
            b.time_tries += 1
            a = int(offsets[p])
            shifts = []
            if first[g] >= a + 1 and not self.frozen[first[g] - 1]:
                shifts.append(int(first[g]) - a)  # the segment before the pass flown more slowly
            if self.may_start_later[p] and not self.frozen[a]:
                shifts.append(0)  # or a later start
            if not shifts:
                self._give_up(b, p)
                continue
            opt_first = np.repeat(np.asarray(shifts, dtype=np.int64), self.delays.size)
            opt_delay = np.tile(self.delays, len(shifts))
            n_opt = opt_first.shape[0]
            # zone check of every option at once: each option is a shifted copy of the plan
            plan_pts = points[a: offsets[p + 1]]
            n = plan_pts.shape[0]
            stack = np.tile(plan_pts, (n_opt, 1))
            local = np.tile(np.arange(n), n_opt)
            stack[:, 3] += np.where(local >= np.repeat(opt_first, n), np.repeat(opt_delay, n), 0.0)
            own = np.repeat(np.arange(n_opt), n)
            offs = np.arange(n_opt + 1, dtype=np.int64) * n
            zp = zone_pieces(stack, own, offs, np.full(n_opt, self.starts[p]), self.trigger)
            this = np.bincount(zp.plan[zp.volume == v], minlength=n_opt)
            any_zone = np.bincount(zp.plan, minlength=n_opt)
            # pair check: the shifted segments against every other plan
            probe, seg_opt = _probe_segments(points, offsets, np.full(n_opt, p), opt_first, opt_delay)
            found = monitor.probe(probe)
            losses = np.bincount(seg_opt[found.sa], minlength=n_opt) if len(found) else np.zeros(n_opt, dtype=np.int64)
            order = np.lexsort((np.arange(n_opt), opt_delay, losses, any_zone > 0))
            ok = order[this[order] == 0]
            if ok.size == 0:
                continue
            k = int(ok[0])
            r0 = a + int(opt_first[k])
            points[r0: offsets[p + 1], 3] += opt_delay[k]
            delay[p] += opt_delay[k]
            touched[p] = True
            b.time_tries = 0
            self.stages["zone_delay"] += 1
            changed.append(np.arange(r0, offsets[p + 1]))
        return np.concatenate(changed) if changed else np.empty(0, dtype=np.int64)


def _ccw_ring(poly: Any) -> np.ndarray:
    """(m + 1, 2) vertices of the convex polygon ``poly``, counter-clockwise, the first repeated last."""
    ring = shapely.get_coordinates(shapely.get_exterior_ring(poly))
    x, y = ring[:, 0], ring[:, 1]
    return ring if float(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1])) > 0 else ring[::-1].copy()


def _inside(ring: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(n,) are the points ``xy`` (n, 2) inside the convex ccw closed ``ring`` or on its outline?"""
    v, e = ring[:-1], np.diff(ring, axis=0)
    cross = e[None, :, 0] * (xy[:, None, 1] - v[None, :, 1]) - e[None, :, 1] * (xy[:, None, 0] - v[None, :, 0])
    return (cross >= 0).all(axis=1)


def _with_point(ring: np.ndarray, pt: np.ndarray) -> np.ndarray | None:
    """The convex hull of the convex ccw closed ``ring`` and ``pt`` (ccw, closed, ``pt`` first);
    None when ``pt`` is inside or on the outline."""
    v, e = ring[:-1], np.diff(ring, axis=0)
    seen = np.flatnonzero(e[:, 0] * (pt[1] - v[:, 1]) - e[:, 1] * (pt[0] - v[:, 0]) < 0)  # edges facing it
    if seen.size == 0:
        return None
    m, k = v.shape[0], seen.size
    gaps = np.flatnonzero(np.diff(seen) > 1)
    if gaps.size > 1:
        return None  # (numerically broken: the edges facing a point are one run)
    first = int(seen[gaps[0] + 1]) if gaps.size else int(seen[0])  # the run wraps round the closing vertex
    keep = (first + k + np.arange(m - k + 1)) % m  # the vertices not hidden behind it
    return np.vstack([pt[None, :], v[keep], pt[None, :]])


def _chord_depth(ring: np.ndarray, path: np.ndarray, side: int) -> float:
    """m, how far the convex ccw closed ``ring`` reaches beyond the chords of ``path`` ((n, 2), a
    way round it on ``side`` 0: clockwise, 1: counter-clockwise), 0 where no chord cuts it."""
    a, d = path[:-1], np.diff(path, axis=0)
    length = np.linalg.norm(d, axis=1)
    u = d / np.maximum(length, 1e-12)[:, None]
    out = np.column_stack([u[:, 1], -u[:, 0]]) * (1.0 if side == 1 else -1.0)  # away from the obstacle
    rel = ring[None, :-1, :] - a[:, None, :]
    along = np.einsum("kmj,kj->km", rel, u)
    beyond = np.einsum("kmj,kj->km", rel, out)
    within = (along > 0) & (along < length[:, None])
    return float(np.where(within, beyond, 0.0).max(initial=0.0))


def _along_hull(ring: np.ndarray, window: np.ndarray, side: int) -> np.ndarray | None:
    """Waypoints 1 .. n-2 of ``window`` ((n, 4) x, y, z, t) placed on the convex hull of the
    obstacle (convex ccw ``ring``) and the window's two ends, along it from the first end to the
    last on the side given (0: left of the way, i.e. clockwise round the obstacle), at path lengths
    proportional to their times. None when an end is not on that hull (no route from there)."""
    A, B = window[0, :2], window[-1, :2]
    with_b = _with_point(ring, B)
    hull = None if with_b is None else _with_point(with_b, A)
    if hull is None or not np.all(hull[1:] == B, axis=1).any():
        return None  # an end is not on the hull (hidden behind the other)
    hull = hull[:-1]  # A first, B somewhere after it, counter-clockwise
    ib = int(np.flatnonzero(np.all(hull == B, axis=1))[0])
    # left of the way: clockwise round the obstacle, from A back through the end of the ring to B
    path = np.vstack([hull[:1], hull[:ib - 1:-1]]) if side == 0 else hull[:ib + 1]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    t = window[:, 3]
    at = s[-1] * (t[1:-1] - t[0]) / (t[-1] - t[0])
    return np.column_stack([np.interp(at, s, path[:, 0]), np.interp(at, s, path[:, 1])])


def _passes(pc: ZonePieces) -> tuple[np.ndarray, ...]:
    """Group pieces into passes (consecutive segments of one plan in one volume): per pass the
    plan, volume, first and last segment rows, earliest entry and latest exit (plan time, s)."""
    o = np.lexsort((pc.row, pc.volume, pc.plan))
    pc = pc.take(o)
    new = np.r_[True, (pc.plan[1:] != pc.plan[:-1]) | (pc.volume[1:] != pc.volume[:-1]) | (pc.row[1:] > pc.row[:-1] + 1)]
    s = np.flatnonzero(new)
    t_in = np.minimum.reduceat(pc.t_enter, s)
    t_out = np.maximum.reduceat(pc.t_exit, s)
    return pc.plan[s], pc.volume[s], pc.row[s], np.maximum.reduceat(pc.row, s), t_in, t_out


@dataclass
class _Requirements:
    """Per pass and detour: the deviation (m, inf when impossible) and the waypoint moves."""

    deviation: list[np.ndarray]  # per option, (G,)
    seg_pass: np.ndarray  # (S,) pass of each pass segment
    seg_row: np.ndarray  # (S,) its first waypoint row
    need: np.ndarray  # (S, 4 options, 2 ends) m the end must move (0: not at all)
    normal: np.ndarray  # (G, 2) left normal of each pass's chord

    def moves(self, option: int, g: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, (M, 3) displacements) of detour ``option`` for pass ``g``."""
        k = np.flatnonzero(self.seg_pass == g)
        rows = np.concatenate([self.seg_row[k], self.seg_row[k] + 1])
        amount = np.concatenate([self.need[k, option, 0], self.need[k, option, 1]])
        vec = np.zeros((rows.shape[0], 3))
        if option < 2:
            vec[:, :2] = amount[:, None] * self.normal[g] * (1.0 if option == 0 else -1.0)
        else:
            vec[:, 2] = amount * (1.0 if option == 2 else -1.0)
        # one move per waypoint: the largest of its two segments' needs
        order = np.lexsort((-np.abs(amount), rows))
        keep = np.r_[True, rows[order][1:] != rows[order][:-1]]
        return rows[order][keep], vec[order][keep]


def _requirements(points: np.ndarray, geo: np.ndarray, vol_of: np.ndarray, first: np.ndarray, last: np.ndarray,
                  blocked: np.ndarray, target: ZoneIndex, band: tuple[float, float]) -> _Requirements:
    """How far each waypoint of the passes ``geo`` must move for each detour (vectorised over all
    their segments): the grown polygon clipped to the band beside each segment (perpendicular to
    the pass's chord) bounds a left / right shift; the grown ceiling / floor a climb / descent."""
    n_pass = int(first.shape[0])
    counts = last[geo] - first[geo] + 1
    seg_pass = np.repeat(geo, counts)
    seg_row = np.repeat(first[geo] - (np.cumsum(counts) - counts), counts) + np.arange(int(counts.sum()))
    vol = vol_of[seg_pass]
    pa, pb = points[seg_row, :3], points[seg_row + 1, :3]
    # the pass's chord u and its left normal n (a pass that does not move sideways: away from the centre)
    chord = points[last + 1, :2] - points[first, :2]
    cn = np.linalg.norm(chord, axis=1)
    away = points[first, :2] - target.center[vol_of]
    an = np.linalg.norm(away, axis=1)
    away = np.where((an > 1e-9)[:, None], away / np.maximum(an, 1e-12)[:, None], np.array([1.0, 0.0]))
    u = np.where((cn > 1e-6)[:, None], chord / np.maximum(cn, 1e-12)[:, None], np.column_stack([away[:, 1], -away[:, 0]]))
    normal = np.column_stack([-u[:, 1], u[:, 0]])
    us, ns = u[seg_pass], normal[seg_pass]
    ua, ub = np.einsum("ij,ij->i", pa[:, :2], us), np.einsum("ij,ij->i", pb[:, :2], us)
    na, nb = np.einsum("ij,ij->i", pa[:, :2], ns), np.einsum("ij,ij->i", pb[:, :2], ns)
    lo, hi = np.minimum(ua, ub) - 1e-3, np.maximum(ua, ub) + 1e-3
    bb = target.bounds[vol]
    reach = np.hypot(bb[:, 2] - bb[:, 0], bb[:, 3] - bb[:, 1]) + np.hypot(
        pa[:, 0] - 0.5 * (bb[:, 0] + bb[:, 2]), pa[:, 1] - 0.5 * (bb[:, 1] + bb[:, 3])) + 1.0
    corners = np.stack([us * lo[:, None] - ns * reach[:, None], us * hi[:, None] - ns * reach[:, None],
                        us * hi[:, None] + ns * reach[:, None], us * lo[:, None] + ns * reach[:, None]], axis=1)
    band_rect = shapely.polygons(np.concatenate([corners, corners[:, :1]], axis=1))
    xy, which = shapely.get_coordinates(shapely.intersection(target.polys[vol], band_rect), return_index=True)
    n_seg = seg_row.shape[0]
    span = ub - ua
    f = np.where(np.abs(span[which]) > 1e-9, (np.einsum("ij,ij->i", xy, us[which]) - ua[which]) / np.where(
        np.abs(span[which]) > 1e-9, span[which], 1.0), 0.5)
    f = np.clip(f, 0.0, 1.0)
    h = np.einsum("ij,ij->i", xy, ns[which]) - (na[which] + f * (nb[which] - na[which]))  # across, m
    gain_min = 1.0 / MAX_FIRST_GAIN
    need = np.zeros((n_seg, len(OPTIONS), 2))
    free_a, free_b = ~blocked[seg_row], ~blocked[seg_row + 1]
    for o, sign in ((0, 1.0), (1, -1.0)):
        hh = sign * h + EPS
        both = np.full(n_seg, -np.inf)
        from_a = np.full(n_seg, -np.inf)  # a fixed: b must move this far
        from_b = np.full(n_seg, -np.inf)
        np.maximum.at(both, which, hh)
        np.maximum.at(from_a, which, hh / np.maximum(f, gain_min))
        np.maximum.at(from_b, which, hh / np.maximum(1.0 - f, gain_min))
        both, from_a, from_b = (np.maximum(x, 0.0) for x in (both, from_a, from_b))
        need[:, o, 0] = np.where(free_a & free_b, both, np.where(free_a, from_b, 0.0))
        need[:, o, 1] = np.where(free_a & free_b, both, np.where(free_b, from_a, 0.0))
        need[~free_a & ~free_b, o, :] = np.where(both[~free_a & ~free_b, None] > 0, np.inf, 0.0)
    # over / under: the horizontal stretch of each segment inside the grown outline
    ci, fa, fb = horizontal_intervals(pa[:, :2], pb[:, :2], vol, target)
    f_in = np.ones(n_seg)
    f_out = np.zeros(n_seg)
    np.minimum.at(f_in, ci, fa)
    np.maximum.at(f_out, ci, fb)
    f_in, f_out = np.minimum(f_in, f_out), np.maximum(f_in, f_out)
    for o, level, sign in ((2, target.z_hi[vol] + EPS, 1.0), (3, target.z_lo[vol] - EPS, -1.0)):
        za, zb = pa[:, 2], pb[:, 2]
        gap_a = np.maximum(sign * (level - za), 0.0)
        gap_b = np.maximum(sign * (level - zb), 0.0)
        # a fixed: the line from a must be past the level from f_in on
        move_b = np.maximum(sign * (level - za) / np.maximum(f_in, gain_min) - sign * (zb - za), 0.0)
        move_a = np.maximum(sign * (level - zb) / np.maximum(1.0 - f_out, gain_min) - sign * (za - zb), 0.0)
        need[:, o, 0] = np.where(free_a & free_b, gap_a, np.where(free_a, move_a, 0.0))
        need[:, o, 1] = np.where(free_a & free_b, gap_b, np.where(free_b, move_b, 0.0))
        both_fixed = ~free_a & ~free_b
        need[both_fixed, o, :] = np.where((np.maximum(gap_a, gap_b) > 0)[both_fixed, None], np.inf, 0.0)
        inside_band = (level <= band[1]) if o == 2 else (level >= band[0])
        need[~(inside_band & np.isfinite(level)), o, :] = np.inf
    deviation = []
    for o in range(len(OPTIONS)):
        d = np.full(n_pass, np.inf)
        m = need[:, o, :].max(axis=1)
        dg = np.full(n_pass, -np.inf)
        np.maximum.at(dg, seg_pass, m)
        d[geo] = dg[geo]
        deviation.append(d)
    return _Requirements(deviation, seg_pass, seg_row, need, normal)
