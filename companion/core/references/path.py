"""The reference of a path phase: a C1 curve through mission items with a limited speed profile."""

from __future__ import annotations

import math

import numpy as np

from companion.core.references.base import body_reference, move_to_branch
from companion.core.references.path_spec import PathOrbit, PathPoint, PathSpec
from companion.core.references.profiles import turn_profile, turn_time

#: Depth changes of an orbit are blended over this much of the orbit at each end [rad].
ORBIT_BLEND_RAD = 0.5
#: Largest node spacing of a path's table [m] (finer where the heading turns: <= 0.01 rad per node).
TABLE_STEP_M = 0.05
#: The change of curvature that limits the speed (yaw acceleration) is taken over this arc length [m].
YAW_WINDOW_M = 0.5
_EPS = 1e-6  # [m]: shorter chords are treated as zero


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else np.zeros_like(v)


def _hermite(a, b, ma, mb, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite positions and d/du at u (n,) between a and b with end derivatives ma, mb."""
    u = u[:, None]
    u2, u3 = u * u, u * u * u
    p = (2 * u3 - 3 * u2 + 1) * a + (u3 - 2 * u2 + u) * ma + (3 * u2 - 2 * u3) * b + (u3 - u2) * mb
    d = (6 * u2 - 6 * u) * a + (3 * u2 - 4 * u + 1) * ma + (6 * u - 6 * u2) * b + (3 * u2 - 2 * u) * mb
    return p, d


def _node_tangent(a: np.ndarray, p: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Catmull-Rom-like tangent at a pass-through point p between a and b (chord-length, |t| <= 1).

    The horizontal part is dropped next to a vertical leg and the vertical part where the depth does not
    change monotonically through p (and limited to 3x the chords' slopes), so that the curve neither
    swings sideways into a dive nor overshoots in depth; a zero tangent makes p a corner (stop, turn).
    """
    c0, c1 = p - a, b - p
    l0, l1 = float(np.linalg.norm(c0)), float(np.linalg.norm(c1))
    if l0 < _EPS and l1 < _EPS:
        return np.zeros(3)
    if l0 < _EPS:
        return c1 / l1
    if l1 < _EPS:
        return c0 / l0
    t = (b - a) / (l0 + l1)
    if math.hypot(c0[0], c0[1]) <= 1e-3 * l0 or math.hypot(c1[0], c1[1]) <= 1e-3 * l1:
        t[:2] = 0.0
    z0, z1 = c0[2], c1[2]
    if z0 * z1 <= 0 or abs(z0) <= 1e-3 * l0 or abs(z1) <= 1e-3 * l1:
        t[2] = 0.0
    else:
        t[2] = math.copysign(min(abs(t[2]), 3 * abs(z0) / l0, 3 * abs(z1) / l1), t[2])
    return t if float(np.linalg.norm(t)) > 1e-9 else np.zeros(3)


def _circle_point(o: PathOrbit, phi: float, z: float) -> np.ndarray:
    return np.array([o.centre[0] + o.radius * math.cos(phi), o.centre[1] + o.radius * math.sin(phi), z])


def _circle_tangent(o: PathOrbit, phi: float) -> np.ndarray:
    return np.array([-o.direction * math.sin(phi), o.direction * math.cos(phi), 0.0])


def _tangent_angle(o: PathOrbit, q: np.ndarray, entering: bool) -> float | None:
    """Angle of the point of the circle whose tangent line (in the orbit's direction) passes through q.

    Entering: the line from q arrives there; leaving: the line leaves from there toward q. None when q
    is inside the circle.
    """
    dx, dy = q[0] - o.centre[0], q[1] - o.centre[1]
    dist = math.hypot(dx, dy)
    if dist <= o.radius * (1 + 1e-9):
        return None
    theta, beta = math.atan2(dy, dx), math.acos(o.radius / dist)
    for phi in (theta + beta, theta - beta):
        chord = _circle_point(o, phi, 0.0)[:2] - q[:2]
        along = float(chord @ _circle_tangent(o, phi)[:2])
        if (along > 0) == entering:
            return phi
    return theta + beta  # unreachable: one of the two tangent points always fits


def _anchors(els: tuple, start: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray], list[float], list[float]]:
    """Entry and exit points of each element of a path from ``start``, and each orbit's entry / exit angle."""
    m = len(els)

    def rough(k: int) -> np.ndarray:
        el = els[k]
        return np.asarray(el.position if isinstance(el, PathPoint) else el.centre, dtype=float)

    entry: list[np.ndarray] = [rough(k) for k in range(m)]
    exit_: list[np.ndarray] = [rough(k) for k in range(m)]
    phi_in = [0.0] * m
    phi_out = [0.0] * m
    orbits = [k for k in range(m) if isinstance(els[k], PathOrbit)]
    for _ in range(4 if orbits else 1):
        for k in orbits:
            o = els[k]
            assert isinstance(o, PathOrbit)
            prev = start if k == 0 else exit_[k - 1]
            phi = _tangent_angle(o, prev, entering=True)
            if phi is None:  # coming from inside the circle: a quarter turn ahead of it
                dx, dy = prev[0] - o.centre[0], prev[1] - o.centre[1]
                base = math.atan2(dy, dx) if math.hypot(dx, dy) > _EPS else 0.0
                phi = base + o.direction * math.pi / 2
            phi_in[k] = phi
            entry[k] = _circle_point(o, phi, o.centre[2])
            end = phi + o.direction * 2 * math.pi * o.turns
            phi_out[k] = end
            if k + 1 < m:
                nxt = entry[k + 1]
                out = _tangent_angle(o, nxt, entering=False)
                if out is None:
                    dx, dy = nxt[0] - o.centre[0], nxt[1] - o.centre[1]
                    out = math.atan2(dy, dx) - o.direction * math.pi / 2 if math.hypot(dx, dy) > _EPS else end
                extra = (o.direction * (out - end)) % (2 * math.pi)
                if extra > 2 * math.pi - 1e-6:
                    extra = 0.0
                phi_out[k] = end + o.direction * extra
            exit_[k] = _circle_point(o, phi_out[k], o.z_end)
    return entry, exit_, phi_in, phi_out


class PathReference:
    """The reference of a :class:`PathSpec`, built at phase begin from the vehicle's position and heading.

    About 300 lines in one class: the table's build is one pass (geometry, headings, speed caps, the
    forward-backward pass, the time table) whose steps share a dozen arrays that evaluation reads.

    Geometry: cubic Hermite segments between the points (tangents from :func:`_node_tangent`, scaled to
    the chord), orbits entered and left along their tangent lines; sampled into a table over arc length
    s (nodes <= TABLE_STEP_M apart, finer where the heading turns), interpolated with Hermite cubics in s.
    Heading: the horizontal tangent direction, held where it vanishes (at the start: the vehicle's
    heading); at a corner (zero tangent) the reference stops and turns on the spot. Speed: a
    forward-backward pass on v(s)^2 under the path speed of each piece, the horizontal, vertical and yaw
    rate limits, ``max_turn`` and ``max_yaw_step``, with ``accel``; constant acceleration between nodes.
    Evaluation is a table look-up (vectorised).

    Attributes:
        duration_s: time of the reference from start to rest at the end [s].
        end: the end point (3,).
        marks: ((t, seq), ...) when the reference reaches each item before the stop, in order.
        element_times: ((seq, t_begin, t_end), ...) per element: for an orbit the entry and the end of
            its turns, for a point the time it is passed (twice).
    """

    def __init__(self, spec: PathSpec, start: np.ndarray, start_psi: float) -> None:
        self.spec = spec
        self.start = np.asarray(start, dtype=float).copy()
        self._build(float(start_psi))

    # -- geometry ----------------------------------------------------------------------------------
    def _build(self, start_psi: float) -> None:
        spec = self.spec
        els = spec.elements
        m = len(els)
        entry, exit_, phi_in, phi_out = _anchors(els, self.start)
        # Tangent at each element's entry and exit.
        t_in: list[np.ndarray] = []
        t_out: list[np.ndarray] = []
        for k, el in enumerate(els):
            prev = self.start if k == 0 else exit_[k - 1]
            if isinstance(el, PathOrbit):
                t_in.append(_circle_tangent(el, phi_in[k]))
                t_out.append(_circle_tangent(el, phi_out[k]))
            elif k + 1 < m:
                t = _node_tangent(prev, entry[k], entry[k + 1])
                t_in.append(t)
                t_out.append(t)
            else:
                t = _unit(entry[k] - prev)
                t_in.append(t)
                t_out.append(t)
        t_start = _unit(entry[0] - self.start)
        if not t_start.any():
            t_start = t_in[0]
        # Rough length for the table resolution.
        est = float(np.linalg.norm(entry[0] - self.start))
        for k, el in enumerate(els):
            if isinstance(el, PathOrbit):
                est += el.radius * 2 * math.pi * (el.turns + 1) + abs(el.z_end - el.centre[2])
            if k + 1 < m:
                est += float(np.linalg.norm(entry[k + 1] - exit_[k]))
        ds = max(TABLE_STEP_M, est / 200_000)
        # Segments: (positions (n, 3), unit tangents (n, 3), piece = the element whose speed applies).
        segs: list[tuple[np.ndarray, np.ndarray, int]] = []
        mark_seg: list[int] = []  # per element: it is reached where segment mark_seg[k] begins
        begin_seg: list[int] = []  # per orbit: its turns begin where segment begin_seg[k] begins

        def hermite(a, b, ta, tb, piece):
            length = float(np.linalg.norm(b - a))
            if length < _EPS:
                return
            ma, mb = length * ta, length * tb
            pc, dc = _hermite(a, b, ma, mb, np.linspace(0.0, 1.0, 65))
            arc = float(np.linalg.norm(np.diff(pc, axis=0), axis=1).sum())
            hd = np.arctan2(dc[:, 1], dc[:, 0])
            turn = float(np.abs(np.diff(np.unwrap(hd))).sum())
            n = max(5, math.ceil(arc / ds) + 1, math.ceil(turn / 0.01) + 1)
            u = np.linspace(0.0, 1.0, n)
            p, d = _hermite(a, b, ma, mb, u)
            # Where a tangent is zero (a corner) the direction is the limit from inside the segment.
            small = np.linalg.norm(d, axis=1) < 1e-9 * length
            if small.any():
                d[small] = _hermite(a, b, ma, mb, np.clip(u[small], 1e-6, 1 - 1e-6))[1]
            p[0], p[-1] = a, b
            segs.append((p, _unit_rows(d), piece))

        def orbit(o: PathOrbit, phi0: float, lam_total: float, z0: float, z1: float, blend: bool, piece: int):
            if lam_total <= 1e-12:
                return
            n = max(5, math.ceil(lam_total * max(o.radius, 1.0) / ds) + 1, math.ceil(lam_total / 0.01) + 1)
            lam = np.linspace(0.0, lam_total, n)
            phi = phi0 + o.direction * lam
            z, dz = _blended_depth(lam, lam_total, z0, z1, blend)
            p = np.column_stack([o.centre[0] + o.radius * np.cos(phi), o.centre[1] + o.radius * np.sin(phi), z])
            d = np.column_stack([-o.direction * o.radius * np.sin(phi), o.direction * o.radius * np.cos(phi), dz])
            segs.append((p, _unit_rows(d), piece))

        prev_pt, prev_t = self.start, t_start
        for k, el in enumerate(els):
            begin_seg.append(len(segs))
            hermite(prev_pt, entry[k], prev_t, t_in[k], k)
            if isinstance(el, PathOrbit):
                begin_seg[-1] = len(segs)
                lam = 2 * math.pi * el.turns
                orbit(el, phi_in[k], lam, el.centre[2], el.z_end, True, k)
                mark_seg.append(len(segs))
                if k + 1 < m:
                    extra = el.direction * (phi_out[k] - phi_in[k]) - lam
                    orbit(el, phi_in[k] + el.direction * lam, extra, el.z_end, el.z_end, False, k + 1)
            else:
                mark_seg.append(len(segs))
            prev_pt, prev_t = exit_[k], t_out[k]
        self._table(segs, mark_seg, begin_seg, start_psi)

    def _table(self, segs, mark_seg, begin_seg, start_psi: float) -> None:
        spec = self.spec
        els = spec.elements
        if segs:
            p = np.concatenate([s[0] for s in segs])
            tan = np.concatenate([s[1] for s in segs])
            piece = np.concatenate([np.full(len(s[0]), s[2]) for s in segs])
            seg_end = np.cumsum([len(s[0]) for s in segs]) - 1  # node index of each segment's end
        else:
            p, tan, piece = self.start[None, :].copy(), np.zeros((1, 3)), np.zeros(1, dtype=int)
            seg_end = np.zeros(0, dtype=int)
        # Heading: the horizontal tangent direction, held where it vanishes.
        horiz = np.hypot(tan[:, 0], tan[:, 1])
        raw = np.arctan2(tan[:, 1], tan[:, 0])
        defined = horiz > 1e-6
        idx = np.maximum.accumulate(np.where(defined, np.arange(len(raw)), -1))
        raw = np.where(idx >= 0, raw[np.maximum(idx, 0)], start_psi)
        psi = np.unwrap(np.concatenate([[start_psi], raw]))[1:]
        # Merge duplicate nodes at smooth joins; keep corners (direction or heading changes) as zero-length
        # intervals: the reference stops there and turns on the spot.
        n = len(p)
        keep = np.ones(n, dtype=bool)
        stop = np.zeros(n, dtype=bool)
        if n > 1:
            same_place = np.linalg.norm(np.diff(p, axis=0), axis=1) < 1e-9
            same_dir = (np.einsum("ij,ij->i", tan[1:], tan[:-1]) > 1 - 1e-9) & (np.abs(np.diff(psi)) < 1e-6)
            dup = same_place & same_dir
            keep[1:] = ~dup
            corner = same_place & ~same_dir
            stop[1:] |= corner
            stop[:-1] |= corner
        # The piece at a merged join is the later one but its speed cap is the lower of the two.
        speeds = np.array([el.speed for el in els])
        cap_piece = speeds[piece]
        for i in np.flatnonzero(~keep):
            cap_piece[i - 1] = min(cap_piece[i - 1], cap_piece[i])
        new_index = np.cumsum(keep) - 1
        p, tan, psi, piece, cap_piece, stop = (a[keep] for a in (p, tan, psi, piece, cap_piece, stop))
        stop[0] = stop[-1] = True
        dsn = np.linalg.norm(np.diff(p, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(dsn)])
        K = len(s)
        dpsi = np.diff(psi)
        motion = dsn > 0
        kappa = np.where(motion, dpsi / np.where(motion, dsn, 1.0), 0.0)
        # Speed caps at the nodes.
        hmax, vmax, rmax = spec.max_speed
        th = np.hypot(tan[:, 0], tan[:, 1])
        tz = np.abs(tan[:, 2])
        k_abs = np.zeros(K)
        jump = np.zeros(K)
        if K > 1:
            k_abs[:-1] = np.abs(kappa)
            k_abs[1:] = np.maximum(k_abs[1:], np.abs(kappa))
            both = np.zeros(K, dtype=bool)
            both[1:-1] = motion[:-1] & motion[1:]
            jump[1:-1] = np.where(both[1:-1], np.abs(np.diff(kappa)), 0.0)
        # Curvature in 3D (the turn of the tangent per metre): the normal acceleration v^2 k3 <= max_turn,
        # in the vertical plane as well as the horizontal one.
        k3 = np.zeros(K)
        if K > 1:
            bend = np.where(motion, np.linalg.norm(np.diff(tan, axis=0), axis=1) / np.where(motion, dsn, 1.0), 0.0)
            k3[:-1] = bend
            k3[1:] = np.maximum(k3[1:], bend)
        # Yaw acceleration r' = a kappa + v^2 kappa': kappa' over a window (a second difference of the
        # heading turned while moving), and the path acceleration lowered where kappa is large.
        alpha = spec.yaw_accel
        turned = np.concatenate([[0.0], np.cumsum(np.where(motion, dpsi, 0.0))])
        w = YAW_WINDOW_M
        dkappa = np.abs(np.interp(s + w, s, turned) - 2 * turned + np.interp(s - w, s, turned)) / w**2
        with np.errstate(divide="ignore"):
            cap = np.minimum.reduce([
                cap_piece,
                hmax / th,
                vmax / tz,
                rmax / k_abs,
                np.sqrt(spec.max_turn / (th * k_abs)),
                np.sqrt(spec.max_turn / k3),
                spec.max_yaw_step / jump,
                np.sqrt(alpha / dkappa),
            ]) * (1 - 1e-6)
            accel = np.minimum(spec.accel, alpha / np.abs(kappa)) if K > 1 else np.zeros(0)
        cap = np.maximum(cap, 1e-4)
        cap[stop] = 0.0
        c = cap**2
        # Forward-backward pass: v_k^2 <= v_j^2 + 2 int_j^k a ds for j < k (and backwards), in closed form.
        reach = np.concatenate([[0.0], np.cumsum(2 * accel * dsn)])
        fwd = reach + np.minimum.accumulate(c - reach)
        rev = reach[-1] - reach
        bwd = rev + np.minimum.accumulate((c - rev)[::-1])[::-1]
        v = np.sqrt(np.maximum(np.minimum(fwd, bwd), 0.0))
        # Time table: constant acceleration on motion intervals, yaw trapezoids on the spot.
        self._rot_rate = rmax
        dt = np.empty(K - 1)
        acc = np.zeros(K - 1)
        if K > 1:
            vs = v[:-1] + v[1:]
            dt[motion] = 2 * dsn[motion] / np.maximum(vs[motion], 1e-12)
            acc[motion] = (v[1:][motion] ** 2 - v[:-1][motion] ** 2) / (2 * dsn[motion])
            dt[~motion] = turn_time(np.abs(dpsi[~motion]), rmax, spec.yaw_accel)
        t = np.concatenate([[0.0], np.cumsum(dt)])
        self._s, self._p, self._tan, self._psi, self._piece = s, p, tan, psi, piece
        self._v, self._t, self._ds, self._acc, self._dpsi = v, t, dsn, acc, dpsi
        self._motion = motion
        self._any_turn = bool((~motion).any())
        self._kappa = kappa
        # Hermite cubics in s per interval, as polynomial coefficients of x = (s - s_k) / ds_k.
        if K > 1:
            p0, p1 = p[:-1], p[1:]
            m0, m1 = tan[:-1] * dsn[:, None], tan[1:] * dsn[:, None]
            coef = np.empty((K - 1, 4, 3))
            coef[:, 0], coef[:, 1] = p0, m0
            coef[:, 2] = 3 * (p1 - p0) - 2 * m0 - m1
            coef[:, 3] = 2 * (p0 - p1) + m0 + m1
            self._coef = coef
        self.duration_s = float(t[-1])
        self.length_m = float(s[-1])
        self.end = p[-1].copy()

        def node_time(seg_index: int) -> float:
            if seg_index == 0 or len(seg_end) == 0:
                return 0.0
            return float(t[new_index[seg_end[seg_index - 1]]])

        marks = [(0.0, seq) for seq in spec.start_items]
        times = []
        for k, el in enumerate(els):
            t_mark = node_time(mark_seg[k])
            t_begin = node_time(begin_seg[k]) if isinstance(el, PathOrbit) else t_mark
            times.append((el.seq, t_begin, t_mark))
            if k + 1 < len(els):
                marks += [(t_mark, seq) for seq in (el.seq, *el.also)]
        self.marks = tuple(marks)
        self.element_times = tuple(times)

    # -- evaluation --------------------------------------------------------------------------------
    @property
    def nodes(self) -> np.ndarray:
        """The table's points along the path (K, 3) (a copy)."""
        return self._p.copy()

    @property
    def node_elements(self) -> np.ndarray:
        """Index of the element each node's piece of path leads to (K,)."""
        return self._piece.copy()

    def element_at(self, tau: np.ndarray) -> np.ndarray:
        """Index of the element the reference is heading for (or flying) at times ``tau``."""
        tq = np.clip(np.atleast_1d(np.asarray(tau, dtype=float)), 0.0, self.duration_s)
        k = np.clip(np.searchsorted(self._t, tq, side="right") - 1, 0, len(self._t) - 1)
        k1 = np.minimum(k + 1, len(self._t) - 1)
        return self._piece[k1]

    def states(self, tau: np.ndarray, psi_branch: float) -> np.ndarray:
        tau = np.atleast_1d(np.asarray(tau, dtype=float))
        K = len(self._t)
        if K == 1:
            n = len(tau)
            psi = move_to_branch(np.full(n, self._psi[0]), psi_branch)
            return body_reference(np.tile(self._p[0], (n, 1)), np.zeros((n, 3)), psi, np.zeros(n))
        tq = np.clip(tau, 0.0, self.duration_s)
        k = np.clip(np.searchsorted(self._t, tq, side="right") - 1, 0, K - 2)
        dt = tq - self._t[k]
        motion = self._motion[k]
        v0, acc = self._v[k], self._acc[k]
        vel = np.maximum(v0 + acc * dt, 0.0)  # 0 on turns on the spot (v0 = acc = 0 there)
        ds = self._ds[k]
        x = np.minimum((v0 * dt + 0.5 * acc * dt * dt) / np.where(motion, ds, 1.0), 1.0)[:, None]
        c = self._coef[k]
        p = ((c[:, 3] * x + c[:, 2]) * x + c[:, 1]) * x + c[:, 0]
        d = (3 * c[:, 3] * x + 2 * c[:, 2]) * x + c[:, 1]
        norm = np.sqrt(np.einsum("ij,ij->i", d, d))
        d = np.where((norm > 1e-12)[:, None], d / np.maximum(norm, 1e-300)[:, None], self._tan[k])
        psi = self._psi[k] + x[:, 0] * self._dpsi[k]
        r = vel * self._kappa[k]
        if self._any_turn and not motion.all():
            # Turns on the spot: yaw trapezoids.
            turn = ~motion
            dpsi = self._dpsi[k[turn]]
            theta, omega = turn_profile(np.abs(dpsi), dt[turn], self._rot_rate, self.spec.yaw_accel)
            psi[turn] = self._psi[k[turn]] + np.sign(dpsi) * theta
            r[turn] = np.sign(dpsi) * omega
        h = np.hypot(d[:, 0], d[:, 1])
        dp = np.empty((len(tau), 3))
        dp[:, 0] = vel * h * np.cos(psi)
        dp[:, 1] = vel * h * np.sin(psi)
        dp[:, 2] = vel * d[:, 2]
        psi = move_to_branch(psi, psi_branch)
        return body_reference(p, dp, psi, r)


def _unit_rows(d: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return np.where(n > 1e-12, d / np.where(n > 1e-12, n, 1.0), 0.0)


def _blended_depth(lam: np.ndarray, total: float, z0: float, z1: float, blend: bool):
    """Depth and d depth / d angle over an orbit: linear, blended to level at both ends."""
    if not blend or z1 == z0:
        return np.full(len(lam), float(z0)), np.zeros(len(lam))
    b = min(ORBIT_BLEND_RAD, total / 4)
    rate = (z1 - z0) / (total - b)
    first = lam < b
    last = lam > total - b
    tail = (total - b) - (total - lam) ** 2 / (2 * b)
    integral = np.where(first, lam**2 / (2 * b), np.where(last, tail, lam - b / 2))
    ramp = np.where(first, lam / b, np.where(last, (total - lam) / b, 1.0))
    z = z0 + rate * integral
    z[-1] = z1
    return z, rate * ramp
