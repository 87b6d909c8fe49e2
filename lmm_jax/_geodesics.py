"""Geodesic paths traced back along a distance map (paper section 3.2, eq. 28).

From the current point the path steps against the surface gradient of the distance, so it
solves ``dX/ds = -grad_M d``. As in the paper the path is not restricted to cloud points: at each
step a local PCA frame and moving-least-squares (MLS) fits of the surface, ``z(x, y)`` with
``n - 2`` normal components, and of the distance ``d(x, y)`` give the gradient and the next point
on the fitted surface. Departures from the paper, all for accuracy (measured on its Table 2):
the step is a fixed fraction of the ring spacing instead of the exit point of the local first
ring, and a midpoint (second-order Runge-Kutta) step within the chart, so the polyline's chord
deficit falls like the step squared; the distance is fitted over a wider, smoothly weighted
neighbourhood than the surface, because the upwind distance map has first-order errors that
vary from point to point, which a narrow fit turns into a wandering path (on i.i.d. random
spheres in R^10 a 12-neighbour fit of both misses pi by up to 0.11%). Where a smooth fit cannot
represent the distance, at its kinks, the path does not follow the fit: within the fit's reach
of the source (a cone) it descends a fit of the squared distance, which is smooth there, and
within the ring spacing it ends at the source; where the fitted gradient is below 0.95 (the
cut locus: the antipode of a sphere's source, the ridge along a symmetric shape, where the fit
would lead along the ridge) it goes straight on while that descends if it started there and
has not left it yet, or else towards the neighbour of steepest descent, or where the gradient
is below 0.6 down the rings, from point to ring neighbour of least distance, by a step. Where
the fits lead nowhere (the fitted distance falls by less than half the path's
length over 8 steps: a dip of the fit at a crease), it goes down the rings by the fit's reach,
and goes on from there. A step whose surface fit bends away by more than
the step (a quadratic extrapolated wildly) stays in the chart's plane. A step whose nearest
cloud point has a larger distance than the last one's, or a smaller one by more than the step
allows (it left the surface for another face within the fits), is taken back for a way down
the rings by a step. In R^3 the fits leave out the points that face the path's nearest point
across the outside (the other face of a gap below their reach: ring normals more than 90
degrees apart, each on the outer side of the other); near two unit spheres 0.01-0.04 apart
the paths were 0.7-9% long, now at most 0.8%. Measured: pi within
0.015% on the paper's spheres and on random spheres in R^10 (worst of 3 seeds, 1004 to 16004
points); from the tail of spot (on its symmetry plane) 0.09% against 7% when following the
fit; over 60 random pairs on spot a median of 0.12%, a mean of 0.23% and a worst of 1.6%
against the exact polyhedral geodesic (22% before the rules of the surface fit's bend and
the steepest neighbour, 10% when a path that ran into a ridge went straight on along it), on
cheburashka (creases, touching parts) a median of 0.70% over 40 pairs (4.2%, and 7 never
arrived, before the rules from the squared distance on; 1.1% before the last two).
This runs on the host (NumPy/SciPy): a path is a short sequence of small least-squares fits, not
a kernel over the cloud, and it is not differentiated.
"""

from __future__ import annotations

import numbers

import jax
import numpy as np
from scipy.spatial import cKDTree

from . import _validate
from ._eikonal import _sources
from ._rings import Rings, _facing, _oriented_units, _ring_normals

__all__ = ["geodesic_path"]

_KINK = 0.95  # |grad d| of the fit below this: it straddles a kink of d (a ridge, a peak)
_CREASE = 0.6  # |grad d| of the fit below this, met after the start: down the rings
_WIDTH = 4.0  # surface fit weight exp(-4 r^2 / r_k^2): measured best of 1, 2, 4, 8 on Table 2
_MIN_STEP = 1e-3  # the smallest step, relative to the mean ring edge
_STALL = 8  # steps over which the fitted distance must fall by half their length
_CLIMB = 0.1  # a step whose nearest point is farther by this (in ring edges): back, and down


def _quadratic_basis(uv: np.ndarray) -> np.ndarray:
    x, y = uv[..., 0], uv[..., 1]
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=-1)


def _basis_derivatives(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y = uv[0], uv[1]
    zero, one = 0.0 * x, 1.0 + 0.0 * x
    return (
        np.array([zero, one, zero, 2 * x, y, zero]),
        np.array([zero, zero, one, zero, x, 2 * y]),
    )


def _wendland(q: np.ndarray) -> np.ndarray:
    """A smooth weight with compact support: neighbours enter and leave the fit continuously."""
    return np.where(q < 1, (1 - q) ** 4 * (4 * q + 1), 0.0)


class _Chart:
    """The MLS fit around one path point: a PCA frame and a quadratic fit of the surface's
    normal offsets ``z(x, y)`` from the ``k`` nearest neighbours, and quadratic fits of the
    distance ``d(x, y)`` and of its square from all points within ``radius``."""

    def __init__(self, centre, near, far, far_values, radius):
        rel = near - centre
        cov = (rel - rel.mean(axis=0)).T @ (rel - rel.mean(axis=0))
        _, vecs = np.linalg.eigh(cov)
        self.centre = centre
        self.tangent = vecs[:, ::-1][:, :2]  # (n, 2)
        self.normal = vecs[:, ::-1][:, 2:]  # (n, n - 2)
        uv = rel @ self.tangent
        r2 = np.sum(uv * uv, axis=1)
        weights = np.sqrt(np.exp(-_WIDTH * r2 / r2.max()))[:, None]
        self.z = np.linalg.lstsq(
            _quadratic_basis(uv) * weights, rel @ self.normal * weights, rcond=None
        )[0]  # (6, n - 2)
        # The distance map carries first-order errors that vary on the scale of the spacing, so
        # its gradient is only as good as the averaging: a wider, smoothly weighted fit (the
        # surface fit stays narrow, where a quadratic is accurate).
        rel = far - centre
        weights = np.sqrt(_wendland(np.linalg.norm(rel, axis=1) / radius))
        basis = _quadratic_basis(rel @ self.tangent) * weights[:, None]
        values = np.stack([far_values, far_values**2], axis=1) * weights[:, None]
        self.d, self.d2 = np.linalg.lstsq(basis, values, rcond=None)[0].T  # (6,) each

    def point(self, uv: np.ndarray) -> np.ndarray:
        return self.centre + self.tangent @ uv + self.normal @ (_quadratic_basis(uv) @ self.z)

    def metric(self, uv: np.ndarray) -> np.ndarray:
        bx, by = _basis_derivatives(uv)
        zx, zy = bx @ self.z, by @ self.z
        return np.array([[1 + zx @ zx, zx @ zy], [zx @ zy, 1 + zy @ zy]])

    def unit(self, uv: np.ndarray) -> np.ndarray:
        """``uv`` scaled to unit length in the surface metric at the centre."""
        return uv / np.sqrt(uv @ self.metric(np.zeros(2)) @ uv)

    def gradient(self) -> np.ndarray:
        """``(d_x, d_y)`` of the fitted distance at the chart's centre."""
        return self.d[1:3]

    def descent(self, uv: np.ndarray, squared: bool = False) -> tuple[np.ndarray, float]:
        """``-G^{-1} grad d`` at ``uv`` in chart coordinates, scaled to unit length in the
        surface metric ``G``, and ``|grad_M d|`` (1 for a distance, less where the fit
        straddles a kink of it); with ``squared``, of the fit of ``d^2`` (its size is then
        about ``2 d``)."""
        bx, by = _basis_derivatives(uv)
        metric = self.metric(uv)
        coef = self.d2 if squared else self.d
        direction = -np.linalg.solve(metric, np.array([bx @ coef, by @ coef]))
        size = float(np.sqrt(max(direction @ metric @ direction, 0.0)))
        return (direction / size if size > 0 else direction), size


def _down_the_rings(dist, nbrs, nmask, start: int, drop: float) -> list:
    """Ring neighbours of least distance from ``start`` on, until the distance has dropped by
    ``drop`` (or at a source): the way out where the fits lead nowhere. Every point's upwind
    value came from ring neighbours of less distance, so each step descends; empty where
    none does."""
    down, i = [], start
    while dist[i] > max(dist[start] - drop, 0.0):
        ring = nbrs[i][nmask[i]]
        j = ring[np.argmin(dist[ring])]
        if not dist[j] < dist[i]:
            break
        down.append(j)
        i = j
    return down


def _same_side(pts, unit_normal, centre: int, idx: np.ndarray) -> np.ndarray:
    """``idx`` less the points that face ``centre`` across the outside (ring normals more
    than 90 degrees apart, each point on the outer side of the other: the other face of a gap
    below the fits' reach, see ``_rings._facing``), unless fewer than 6 would remain. The
    back-to-back faces of a thin part are kept: a path round its rim needs both."""
    away = _facing(pts, unit_normal, centre, idx, 0.0, True)
    return idx[~away] if np.count_nonzero(~away) >= 6 else idx


def _check_units(pts, dist, nbrs, nmask) -> None:
    """The distance map's change along the ring edges against their lengths: a distance in
    the points' units changes by 0.6-0.8 of an edge's length at the median (``|cos|`` of
    the angle between the edge and the gradient, over directions in the plane), a map in
    other units by far more or less."""
    rows = np.broadcast_to(np.arange(len(pts))[:, None], nbrs.shape)
    i, j = rows[nmask], nbrs[nmask]
    # Not the edges within a source region (no change there), those to unreachable points,
    # nor those of points moved onto each other (0 / 0: a NaN rate refused the map).
    length = np.linalg.norm(pts[i] - pts[j], axis=1)
    ok = np.isfinite(dist[i]) & np.isfinite(dist[j]) & ((dist[i] > 0) | (dist[j] > 0))
    ok &= length > 0
    if np.count_nonzero(ok) < 10:
        return
    rate = np.median(np.abs(dist[i[ok]] - dist[j[ok]]) / length[ok])
    if not 0.2 <= rate <= 2.0:
        raise ValueError(
            f"distance changes by {rate:.3g} times the length of a ring edge at the median "
            "(a distance in the points' units: 0.6-0.8); give the distance in the units of "
            "points, e.g. from lmm_jax.distance(points, rings, source)"
        )


def geodesic_path(
    points,
    rings: Rings,
    distance,
    start,
    *,
    step: float | None = None,
    k: int | None = None,
    radius: float | None = None,
    max_steps: int | None = None,
    sources=None,
) -> np.ndarray:
    """Trace a geodesic from ``start`` back to the source of a distance map (eq. 28).

    Args:
        points: ``(N, n)`` coordinates the distance map was computed on.
        rings: their rings (for the shape check and the default step).
        distance: ``(N,)`` distance map, e.g. from :func:`distance`; its zeros are the sources
            (unless ``sources`` is given). In the points' units (a distance of gradient 1): the
            path's rules compare its gradient with 1, so one in other units is refused (where
            its median change along the ring edges is not 0.2-2 times their length, against
            0.6-0.8 for a distance: a map off by a factor of 3 or more).
        start: a point index, or an ``(n,)`` float point on (or near) the sampled surface
            (within a mean ring edge ``h``; it is joined to the surface by the first step).
        step: step length along the surface; default half the mean ring edge length ``h``,
            at least ``h / 1000`` and at most ``radius``.
        k: neighbours in the MLS fit of the surface (at least 6 for a quadratic); default
            ``min(12, N)``.
        radius: support of the MLS fit of the distance (a Wendland weight); default ``3 h``.
        max_steps: a bound on the number of steps (a positive integer); default four times the
            start's distance in steps, plus 100.
        sources: where the path ends, as :func:`distance` takes them (point indices, or
            source points ``(n,)`` or ``(m, n)`` on the surface): for a map from source points
            that are not cloud points, which has no zeros. Default: the zeros of ``distance``.

    Returns:
        float64 ``(m, n)`` polyline from ``start`` to the nearest source, its inner points on the
        local MLS surfaces; its last segment, to the source, is at most ``max(step, h)``. Its
        length ``np.linalg.norm(np.diff(path, axis=0), axis=1).sum()`` approximates the
        geodesic distance. Not differentiable (a host computation). Scaling the points and
        the distance by ``c`` scales the path by ``c`` (the fits are made in units of the ring
        spacing).

    Raises:
        ValueError: bad arguments, or ``start`` has infinite distance (not connected to a
            source).
        RuntimeError: the source was not reached within ``max_steps``.
    """
    pts = _validate.host_points(points, "geodesic_path")
    _validate.check_shape(pts, rings)
    _validate.check_match(pts, rings)
    if isinstance(distance, jax.core.Tracer):
        raise TypeError(
            "geodesic_path runs on the host and cannot be traced: pass a concrete distance map "
            "(call it outside jax.jit / jax.grad; the path is not differentiable)"
        )
    dist = np.asarray(distance)
    _validate.check_dtype("distance", dist.dtype, allow_int=True)
    dist = dist.astype(np.float64)
    if dist.shape != (rings.n_points,):
        raise ValueError(f"distance must have shape ({rings.n_points},), got {dist.shape}")
    if np.isnan(dist).any():
        raise ValueError("distance contains NaN; compute it from finite points")
    if (dist < 0).any():
        raise ValueError(
            f"distance has {np.count_nonzero(dist < 0)} negative values (the least "
            f"{dist.min():.3g}): give a distance map, zero at its sources and positive elsewhere"
        )
    if sources is None:
        ends = pts[dist == 0]
        if len(ends) == 0:
            raise ValueError(
                "distance has no zeros, so no source to trace back to; a map from source points "
                "that are not cloud points has none: pass them as sources="
            )
    else:
        marked, _ = _sources(sources, pts, rings)  # indices, or points on the surface
        # Points are taken from the caller's array: the checked copy is in JAX's dtype.
        ends = pts[marked] if marked.any() else np.asarray(sources, np.float64)
        ends = ends.reshape(-1, rings.dim)
    if rings.n_points < 6:
        raise ValueError(
            f"geodesic_path fits quadratics to at least 6 points; this cloud has {rings.n_points}"
        )
    k = _validate.integer("k", min(12, rings.n_points) if k is None else k, 6, rings.n_points)
    index = np.ndim(start) == 0 and np.asarray(start).dtype.kind in "iu"  # 0-d arrays too
    if index or (isinstance(start, numbers.Integral) and not isinstance(start, bool)):
        start_index = _validate.integer("start", int(start), 0, rings.n_points - 1)
        current = pts[start_index]
    else:
        current = np.asarray(start)
        # Integers are indices, as in distance's sources: [0, 0, -1] is not a point.
        if current.dtype.kind != "f" or current.ndim == 0:
            raise TypeError(
                f"start must be a point index (an int) or a point of shape ({rings.dim},) of "
                f"floats, got {start!r}"
            )
        current = current.astype(np.float64)
        if current.shape != (rings.dim,) or not np.isfinite(current).all():
            raise ValueError(
                f"start must be a point index or a finite point of shape ({rings.dim},)"
            )
    tri = np.asarray(rings.triangles)
    mask = np.asarray(rings.triangle_mask)
    edge = float(np.linalg.norm(pts[tri[..., 1]] - pts[tri[..., 0]], axis=-1)[mask].mean())
    step = 0.5 * edge if step is None else step
    radius = 3.0 * edge if radius is None else radius
    step, radius = (_validate.real(name, v) for name, v in (("step", step), ("radius", radius)))
    for name, value in (("step", step), ("radius", radius)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive length, got {value!r}")
    if step > radius:
        # A step beyond the fits' support left the surface: step=2 on a unit sphere returned
        # the chord between start and source.
        raise ValueError(
            f"step={step:.3g} is above radius={radius:.3g}, the support of the fits that keep "
            "the path on the surface: give a smaller step (None for the default, half the "
            "mean ring edge) or a larger radius"
        )
    if step < _MIN_STEP * edge:
        # step=1e-9 on a unit sphere made a default max_steps of 8e9: it ran for hours.
        raise ValueError(
            f"step={step:.3g} is below {_MIN_STEP:g} of the mean ring edge {edge:.3g}: the "
            "path would take that many times more steps than its default and be no more "
            "accurate (the fits' errors stay); give step >= "
            f"{_MIN_STEP * edge:.3g}, or None for the default"
        )
    nbrs, nmask = np.asarray(rings.neighbors), np.asarray(rings.neighbor_mask)
    _check_units(pts, dist, nbrs, nmask)
    # From here on in units of the ring spacing, a power of two near it (exact): in the
    # caller's units the fits' quadratic terms left lstsq's range, and a sphere's path came
    # out 46% long at a scale of 1e8 (0.3% short at 1e-8).
    unit = 2.0 ** int(np.frexp(edge)[1])
    pts, dist, current, ends = pts / unit, dist / unit, current / unit, ends / unit
    step, radius, edge = step / unit, radius / unit, edge / unit
    tree, source_tree = cKDTree(pts), cKDTree(ends)
    if sources is not None:  # the map must start there: within an edge of each source
        at = dist[tree.query(ends)[1]].max()
        if at > edge:
            raise ValueError(
                f"distance is {at * unit:.3g} at a point of the sources given, more than the "
                f"mean ring edge {edge * unit:.3g}: pass the sources the map was computed from"
            )
    unit_normal = _oriented_units(_ring_normals(pts, tri), False) if rings.dim == 3 else None
    reachable = np.isfinite(dist)
    off, nearest_point = tree.query(current, k=1)
    if off > edge:  # the first fits would be of points far away (and of few: "raise radius")
        raise ValueError(
            f"start is {off * unit:.3g} from the nearest point of the cloud, more than the "
            f"mean ring edge {edge * unit:.3g}: give a point on (or near) the sampled surface, "
            "or a point index"
        )
    d_start = dist[nearest_point]
    if not np.isfinite(d_start):
        raise ValueError(
            f"start is not connected to any source (distance inf at point {nearest_point})"
        )
    if max_steps is None:
        max_steps = int(4 * d_start / step) + 100
    max_steps = _validate.integer("max_steps", max_steps, 1, 2**62)
    # ``last``: the nearest point of the path's last point after a step in a chart (None
    # after a way down the rings), at ``last_off`` from it.
    path, smooth_seen, fits, last, last_off = [current], False, [], None, 0.0
    for _ in range(max_steps):
        gap, nearest = source_tree.query(current, k=1)
        if gap <= max(step, edge):
            path.append(ends[nearest])
            return np.asarray(path) * unit
        offs, near = tree.query(current, k=k)
        if last is not None:
            # A step that climbed the distance map left the surface for another face within
            # the fits (touching parts of cheburashka, 0.02 up at a spacing of 0.015, where
            # that face's distances are 0.05 too low through rings across the gap) or crossed
            # a crease the wrong way; one that fell by more than it moved (with the offsets of
            # the nearest points) jumped through a thin part. Back, and down the rings by a
            # step.
            change = dist[near[0]] - dist[last]
            moved = np.linalg.norm(current - path[-2]) + offs[0] + last_off
            if not -moved - _CLIMB * edge <= change <= _CLIMB * edge:
                down = _down_the_rings(dist, nbrs, nmask, last, step)
                if down:
                    path[-1:] = pts[down]
                    current, fits, last = pts[down[-1]], [], None
                    continue
        last, last_off = near[0], offs[0]
        far = np.asarray(tree.query_ball_point(current, radius), dtype=np.int64)
        far = far[reachable[far]]
        if unit_normal is not None:
            near, far = (_same_side(pts, unit_normal, near[0], x) for x in (near, far))
        if far.size < 6:
            raise ValueError(
                f"fewer than 6 reachable points within radius={radius * unit:.3g} of the path; "
                "raise radius"
            )
        chart = _Chart(current, pts[near], pts[far], dist[far], radius)
        direction, slope = chart.descent(np.zeros(2))
        # Down the rings, from point to ring neighbour of least distance, where the fits
        # mislead. Steps down the fitted gradient lower the fitted distance by about their
        # length; by less than half of it over _STALL steps the fits lead nowhere (on
        # cheburashka, 4 of 40 paths circled a dip of the fit at a crease, never arriving): by
        # the fit's reach. At a crease met after the start (the fit's gradient below _CREASE,
        # see the kinks below), by a step.
        fits.append(chart.d[0])
        stalled = len(fits) > _STALL and fits[-1 - _STALL] - fits[-1] < 0.5 * _STALL * step
        crease = smooth_seen and slope < _CREASE and gap > radius
        drop = radius if stalled else step if crease else 0.0
        down = _down_the_rings(dist, nbrs, nmask, near[0], drop) if drop else []
        if down:
            path.extend(pts[down])
            current, fits, last = pts[down[-1]], [], None
            continue
        # Whether the path has left the kinks it may have started on (see below).
        smooth_seen = smooth_seen or (slope > _KINK and gap > radius)
        if gap <= radius:
            # Within the fit's reach of the source the distance is a cone, which a quadratic
            # fits badly; its square is smooth there (|x - s|^2 where flat): descend that.
            towards = chart.descent(np.zeros(2), squared=True)[0]
            uv = chart.descent(0.5 * step * towards, squared=True)[0]
        elif slope > _KINK:
            uv = chart.descent(0.5 * step * direction)[0]  # the midpoint rule
        else:
            # The fit straddles a kink of the distance, its cut locus (the far side of a
            # sphere, the ridge along a symmetric shape), where it is unreliable and on a
            # ridge points along it. From a start on the cut locus every way is a geodesic:
            # keep going straight while that descends. A ridge met later is left towards the
            # neighbour of steepest descent (not one under the path: that gives no
            # direction); going straight on rode it along (a path on spot 10% long, where the
            # distance map is 0.4% long). Where the fit's gradient is below _CREASE that
            # zigzagged across creases, which go down the rings instead (above: on cheburashka
            # paths 1.35% long at the median, not 1.09%; at all kinks, spot's paths 0.30%
            # long on average, not 0.25%).
            ahead = (current - path[-2]) @ chart.tangent if len(path) > 1 else np.zeros(2)
            if not smooth_seen and ahead @ chart.gradient() < 0:
                uv = chart.unit(ahead)
            else:
                span = np.linalg.norm(pts[far] - current, axis=1)
                rate = np.where(span > 0.25 * step, dist[far] - chart.d[0], np.inf)
                down = far[np.argmin(rate / np.maximum(span, 0.5 * step))]
                uv = chart.unit((pts[down] - current) @ chart.tangent)
        uv = step * uv
        # A surface fit that bends by more than the step over it extrapolates wildly (a
        # step on spot jumped 0.11 off the surface, at a spacing of 0.048): the chart's plane.
        move = chart.tangent @ uv
        current = chart.point(uv)
        if np.linalg.norm(current - chart.centre - move) > step:
            current = chart.centre + move
        path.append(current)
    raise RuntimeError(
        f"the path did not reach a source within max_steps={max_steps}; raise max_steps or check "
        "that the distance map decreases towards its source"
    )
