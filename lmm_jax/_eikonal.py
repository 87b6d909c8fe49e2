"""Eikonal distance maps on the first rings (paper section 3.2, eq. 27).

The discrete equations. ``d = 0`` at the sources and, at every other point ``i``,
``d_i = min_T U_T(d_j, d_k)`` over the ring triangles ``T = (i, j, k)``: the monotone upwind
triangle update of Kimmel-Sethian and Qian-Zhang-Zhao, which the paper adopts. Each triangle is
handled in its own plane (only its edge lengths enter, so it is the same in any R^n):

- ``scheme="planar"`` (the paper's update): a plane wave through ``(x_j, d_j)`` and
  ``(x_k, d_k)``, in Hopf-Lax form ``min_t (1 - t) d_j + t d_k + |x_i - x_t|`` over the points
  ``x_t`` of the opposite edge;
- ``scheme="circular"`` (the default; a departure): a circular wave from the virtual point source
  at distances ``d_j, d_k`` from ``x_j, x_k``, ``U = |x_i - s|`` when the ray from ``s`` to ``x_i``
  crosses the edge. It is exact for a point source on a flat triangle, where the plane wave's
  linear interpolation along the edge overestimates; on i.i.d. random spheres its error is 11x
  smaller (``benchmarks/eikonal.py``).

Either falls back to the edge updates ``d_j + |x_i - x_j|`` outside the upwind range, and is
clamped to at least ``max(d_j, d_k)``: at an obtuse angle a triangle update can fall below the
values it comes from, which breaks causality (and, for the circular wave, undershoots). With the
clamp the scheme is monotone and causal, so the solution is unique and every method below
reaches the same one: fast marching (exact in one pass), ordered Gauss-Seidel sweeps, and the
fast iterative method (parallel updates of the active band).

Differentiation. At the solution each point has an active triangle and branch, so
``d = F(d, x)`` holds with ``F`` smooth nearby and ``dd = A dd + B dx``, where ``A`` holds the
upwind weights. The vector-Jacobian product solves ``(I - A)^T lam = g`` (a Neumann series that
terminates along the upwind chains: ``A`` is nilpotent up to ties, by causality) and pulls
``lam`` back through ``B``: implicit differentiation of the converged equations, never unrolling
the solver. Every quantity is finite: the sources are constants (zero), square roots are guarded
("double where"), and a length between two points that coincide has a zero derivative.
"""

from __future__ import annotations

import functools
import numbers
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _validate
from ._rings import Rings, unfolded

__all__ = ["distance", "DISTANCE_METHODS"]

DISTANCE_METHODS = ("fmm", "sweep", "parallel")


class _Edges(NamedTuple):
    """The opposite edge of every ring triangle ``(i, j, k)`` in the triangle's own plane: ``x_j``
    at the origin, ``x_k`` at ``(length, 0)`` and ``x_i`` at ``(a, h)`` with ``h >= 0``. Only
    lengths enter, so the update is intrinsic and the same in any R^n."""

    j: jax.Array  # (N, T) int
    k: jax.Array
    a: jax.Array  # (N, T)
    h: jax.Array
    length: jax.Array
    valid: jax.Array  # (N, T) bool: the opposite edge has a length (the triangle update)
    real: jax.Array  # (N, T) bool: a ring triangle, not padding (the edge updates)


def _safe_sqrt(x, ok):
    """``sqrt(x)`` where ``ok`` and 0 elsewhere, with finite derivatives (double where)."""
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def _length(squared):
    """A length from its square, 0 with a zero derivative where it is 0: two coinciding
    points (the norm has no derivative there; an unguarded sqrt gave NaN gradients)."""
    return _safe_sqrt(squared, squared > 0)


def _edges(points: jax.Array, rings: Rings) -> _Edges:
    tri = rings.triangles
    xi, xj, xk = (points[tri[..., c]] for c in range(3))
    v, e = xi - xj, xk - xj
    ee = jnp.sum(e * e, axis=-1)
    valid = rings.triangle_mask & (ee > 0)
    length = _safe_sqrt(ee, valid)
    a = jnp.sum(v * e, axis=-1) / jnp.where(valid, length, 1.0)
    h2 = jnp.sum(v * v, axis=-1) - a * a
    # Heights below rounding (eps times the edge) are zero. The threshold was (eps * ee)^2,
    # of length^4 against h2's length^2: from coordinates of 1e16 on every height counted as
    # zero and the distances came out wrong by up to 90% (scale covariance broke).
    h = _safe_sqrt(h2, h2 > jnp.finfo(points.dtype).eps ** 2 * ee)
    return _Edges(tri[..., 1], tri[..., 2], a, h, length, valid, rings.triangle_mask)


def _planar(dj, dk, a, h, length):
    """Kimmel-Sethian / Qian-Zhang-Zhao: a plane wave through ``(x_j, d_j)``, ``(x_k, d_k)``,
    in Hopf-Lax form ``min_t (1 - t) d_j + t d_k + |x_i - x_t|`` (a convex function of ``t``,
    minimised in closed form and clipped to the edge)."""
    c = (dk - dj) / length
    inner = jnp.abs(c) < 1
    root = _safe_sqrt(1 - c * c, inner)
    t = jnp.clip((a - c * h / jnp.where(inner, root, 1.0)) / length, 0.0, 1.0)
    t = jnp.where(inner, t, jnp.where(c > 0, 0.0, 1.0))
    return dj + t * (dk - dj) + _length((a - t * length) ** 2 + h * h)


def _circular(dj, dk, a, h, length):
    """A circular wave: the virtual point source ``s`` at distances ``d_j, d_k`` from ``x_j, x_k``
    beyond the edge, and ``d_i = |x_i - s|`` if the ray from ``s`` to ``x_i`` crosses the edge
    (upwind), else ``inf`` (the edge updates apply). Exact for a point source in a flat
    triangle, where the plane wave's linear interpolation along the edge overestimates."""
    sx = (dj * dj - dk * dk + length * length) / (2 * length)
    sy2 = dj * dj - sx * sx
    meet = sy2 > (jnp.finfo(dj.dtype).eps * length) ** 2
    sy = _safe_sqrt(sy2, meet)
    cross = sx + (a - sx) * sy / jnp.where(meet, sy + h, 1.0)
    upwind = meet & (cross >= 0) & (cross <= length)
    return jnp.where(
        upwind, _length(jnp.where(upwind, (a - sx) ** 2 + (h + sy) ** 2, 1.0)), jnp.inf
    )


_SCHEMES = {"circular": _circular, "planar": _planar}


def _updates(g: _Edges, values: jax.Array, rows, scheme: str, known=None, upwind=False):
    """Triangle updates of the points ``rows`` from ``values`` (``inf`` = unknown, as are values
    where the optional mask ``known`` is false), one per ring triangle, ``rows.shape + (T,)``;
    with ``upwind``, also the largest of the values each update comes from."""
    j, k = g.j[rows], g.k[rows]
    dj, dk = values[j], values[k]
    if known is not None:  # gathered, so fast marching costs O(ring) per point, not O(N)
        dj, dk = jnp.where(known[j], dj, jnp.inf), jnp.where(known[k], dk, jnp.inf)
    a, h, length = g.a[rows], g.h[rows], g.length[rows]
    fj, fk = jnp.isfinite(dj), jnp.isfinite(dk)
    both = fj & fk
    length_safe = jnp.where(g.valid[rows], length, 1.0)
    tri = _SCHEMES[scheme](jnp.where(both, dj, 0.0), jnp.where(both, dk, 1.0), a, h, length_safe)
    # The edge updates: the front passes a vertex (and the only update when one is unknown).
    edge_j = jnp.where(fj, dj, 0.0) + _length(a * a + h * h)
    edge_k = jnp.where(fk, dk, 0.0) + _length((a - length) ** 2 + h * h)
    # Causality: a triangle update is never below the values it comes from (it can be at an
    # obtuse angle at i). Clamping keeps the scheme monotone and makes it causal, so the
    # solution is unique and fast marching is exact; on i.i.d. random spheres it also halves
    # the circular update's error, whose non-causal updates undershoot.
    upper = jnp.maximum(jnp.where(both, dj, 0.0), jnp.where(both, dk, 0.0))
    edges = jnp.minimum(edge_j, edge_k)
    tri = jnp.where(g.valid[rows], jnp.minimum(jnp.maximum(tri, upper), edges), edges)
    one = jnp.where(fj, edge_j, edge_k)
    # A triangle whose opposite edge has collapsed (j and k coincide) still has its edge
    # updates: a point whose whole ring was moved onto one place stayed at inf without them.
    out = jnp.where(g.real[rows] & (fj | fk), jnp.where(both, tri, one), jnp.inf)
    if not upwind:
        return out
    by_j = fj & ~(fk & (edge_k < edge_j))
    source = jnp.where(both & (tri < edges), upper, jnp.where(by_j, dj, dk))
    return out, jnp.where(jnp.isfinite(out), source, jnp.inf)


def _relax(g: _Edges, d: jax.Array, fixed: jax.Array, rows, scheme: str) -> jax.Array:
    """The new values of ``rows``: the minimum of the current value and all ring updates."""
    new = jnp.min(_updates(g, d, rows, scheme), axis=-1)
    return jnp.where(fixed[rows], d[rows], jnp.minimum(d[rows], new))


def _tolerance(g: _Edges) -> jax.Array:
    # Changes below this are rounding: the solution is accurate to O(h), so stopping at a
    # relative 1e-13 of the mean edge (float64) changes nothing measurable.
    eps = jnp.finfo(g.a.dtype).eps
    mean_edge = jnp.sum(jnp.where(g.valid, g.length, 0.0)) / jnp.maximum(jnp.sum(g.valid), 1)
    return 1e3 * eps * mean_edge


def _parallel(g: _Edges, rings: Rings, d, fixed, scheme: str, active) -> jax.Array:
    """The fast iterative method (Jeong and Whitaker): each iteration updates every active
    point from the values of the previous chunks (Jacobi within a chunk of ``cap`` points), and
    a point whose value fell activates the points whose rings contain it (its row of the union
    pattern). Only the band near the front is touched, with fixed shapes, so it jits and suits
    accelerators. It stops when no point is active: no update lowers a value beyond rounding."""
    n = d.shape[0]
    cap = min(n, max(1024, 8 * int(np.sqrt(n))))  # a front on a surface holds ~ sqrt(N) points
    tol = _tolerance(g)
    slot = jnp.arange(cap)

    def body(state):
        d, active, it = state
        count = jnp.sum(active)
        order = jnp.flatnonzero(active, size=n + cap, fill_value=0)

        def chunk(c, carry):
            d, woken = carry
            rows = jax.lax.dynamic_slice(order, (c * cap,), (cap,))
            real = c * cap + slot < count
            write = jnp.where(real, rows, n)  # out of range: dropped by the scatters
            new = _relax(g, d, fixed, rows, scheme)
            fell = real & (new < d[rows] - tol)
            wake = jnp.where(fell[:, None] & rings.neighbor_mask[rows], rings.neighbors[rows], n)
            return d.at[write].set(new, mode="drop"), woken.at[wake].set(True, mode="drop")

        init = (d, jnp.zeros(n, bool))
        d, woken = jax.lax.fori_loop(0, (count + cap - 1) // cap, chunk, init)
        return d, woken & ~fixed, it + 1

    def cond(state):
        return jnp.any(state[1]) & (state[2] < 4 * n)

    d, _, _ = jax.lax.while_loop(cond, body, (d, active, 0))
    return d


def _climb(_, state):
    """One level of a tournament-tree repair: the parents of ``node`` take their children's min."""
    val, idx, node = state
    node = node // 2
    left, right = val[2 * node], val[2 * node + 1]
    take_right = right < left
    val = val.at[node].set(jnp.where(take_right, right, left))
    return val, idx.at[node].set(jnp.where(take_right, idx[2 * node + 1], idx[2 * node])), node


def _fmm(g: _Edges, rings: Rings, d: jax.Array, fixed: jax.Array, scheme: str) -> jax.Array:
    """Fast marching: accept the smallest tentative value, update its neighbours from accepted
    values only. The priority queue is a tournament tree over all points (fixed shape, so it
    jits): a decrease-key rewrites a leaf and the ``log2 N`` nodes above it."""
    n = d.shape[0]
    levels = max(1, int(np.ceil(np.log2(n))))
    size = 1 << levels
    leaf_val = jnp.full(size, jnp.inf, d.dtype).at[:n].set(d)
    # Tree arrays: node m has children 2m, 2m + 1; leaves at size + i; the root is 1.
    val = jnp.zeros(2 * size, d.dtype).at[size:].set(leaf_val)
    idx = jnp.zeros(2 * size, jnp.int32).at[size:].set(jnp.arange(size, dtype=jnp.int32))
    for level in range(levels - 1, -1, -1):  # static unroll over tree levels, not points
        lo, hi = 1 << level, 2 << level
        left, right = val[2 * lo : 2 * hi : 2], val[2 * lo + 1 : 2 * hi : 2]
        take_right = right < left
        val = val.at[lo:hi].set(jnp.where(take_right, right, left))
        idx = idx.at[lo:hi].set(
            jnp.where(take_right, idx[2 * lo + 1 : 2 * hi : 2], idx[2 * lo : 2 * hi : 2])
        )
    accepted = jnp.zeros(n, bool)

    def body(state):
        d, accepted, val, idx, count = state
        a = idx[1]
        accepted = accepted.at[a].set(True)
        nbrs = rings.neighbors[a]
        open_ = rings.neighbor_mask[a] & ~accepted[nbrs]
        new = jnp.min(_updates(g, d, nbrs, scheme, known=accepted), axis=-1)
        new = jnp.where(open_ & ~fixed[nbrs], jnp.minimum(d[nbrs], new), d[nbrs])
        d = d.at[nbrs].set(new)
        touched = jnp.concatenate([a[None], nbrs])
        leaf = jnp.concatenate([jnp.full(1, jnp.inf, d.dtype), jnp.where(open_, new, jnp.inf)])
        val = val.at[touched + size].set(leaf)
        val, idx, _ = jax.lax.fori_loop(0, levels, _climb, (val, idx, touched + size))
        return d, accepted, val, idx, count + 1

    def cond(state):
        return jnp.isfinite(state[2][1]) & (state[4] < n)

    d, *_ = jax.lax.while_loop(cond, body, (d, accepted, val, idx, 0))
    return d


def _sweep(g: _Edges, points, d, fixed, scheme: str, max_rounds: int):
    """Gauss-Seidel sweeps, each in ascending order of the current estimate (the first in order
    of Euclidean distance to the nearest source), until a sweep changes nothing. An ordered
    sweep carries a correction all the way downstream, so few sweeps are needed."""
    tol = _tolerance(g)
    seeded = jnp.isfinite(d)
    src = jnp.flatnonzero(seeded, size=seeded.shape[0], fill_value=0)

    def nearest(m, key):
        return jnp.minimum(key, d[src[m]] + jnp.linalg.norm(points - points[src[m]], axis=1))

    key = jax.lax.fori_loop(0, jnp.sum(seeded), nearest, jnp.full_like(d, jnp.inf))

    def body(state):
        d, key, _, it = state
        order = jnp.argsort(key)

        def step(m, d):
            i = order[m]
            return d.at[i].set(_relax(g, d, fixed, i, scheme))

        new = jax.lax.fori_loop(0, order.shape[0], step, d)
        return new, new, jnp.any(new < d - tol), it + 1

    state = (d, key, True, 0)
    d, *_ = jax.lax.while_loop(lambda s: s[2] & (s[3] < max_rounds), body, state)
    return d


def _seeds(points, rings: Rings, marked, targets):
    """The fixed points, the sources ``marked`` (N,) at 0, and every point's seed: its
    Euclidean distance to a source whose ring lists it (the smallest, if several do), ``inf``
    elsewhere (a differentiable function of ``points``). For source points ``targets``
    (m, n) off the cloud, nothing is fixed and the seeds are of the nearest cloud point of
    each and its ring vertices.

    A seed is one more candidate of the point's equation, beside its triangle updates, not a
    fixed value: fixed, a ring vertex of one source kept that distance when another source
    was nearer (twice the distance to the nearer one on a sphere with two sources). At a
    marked source it is what the triangle updates give its ring vertices (an edge of its ring
    is an edge of theirs), and it also reaches a source that is in no other ring: without
    the seeds nothing left such a point (on a noisy sphere, 3999 of 4000 distances were inf).
    Marked sources are taken by mask, over every row, so that the shapes do not depend on how
    many there are (one compilation per cloud)."""
    n = points.shape[0]
    if targets.shape[0]:
        nearest = jnp.argmin(jnp.sum((points[None] - targets[:, None]) ** 2, axis=-1), axis=1)
        centre, anchors = nearest, targets
        live = jnp.ones((nearest.shape[0], rings.neighbors.shape[1] + 1), bool)
    else:
        centre, anchors = jnp.arange(n), points
        live = marked[:, None] & jnp.concatenate([jnp.ones((n, 1), bool), rings.in_ring], 1)
    ring = jnp.where(rings.in_ring[centre], rings.neighbors[centre], centre[:, None])
    pairs = jnp.concatenate([centre[:, None], ring], axis=1).reshape(-1)
    gap = points[pairs].reshape(live.shape + (-1,)) - anchors[:, None]
    length = jnp.where(live, _length(jnp.sum(gap * gap, axis=-1)), jnp.inf).reshape(-1)
    return marked, jnp.full(n, jnp.inf, points.dtype).at[pairs].min(length)


def _solve(points, rings: Rings, fixed, seed, method: str, scheme: str) -> jax.Array:
    g = _edges(points, rings)
    d = seed.astype(points.dtype)  # 0 at the fixed sources
    if method == "fmm":
        d = _fmm(g, rings, d, fixed, scheme)
        # Exact up to ties and rounding; one pass over all points confirms it.
        return _parallel(g, rings, d, fixed, scheme, ~fixed & jnp.isfinite(d))
    if method == "sweep":
        return _sweep(g, points, d, fixed, scheme, points.shape[0])
    known = jnp.isfinite(d)
    near_seeds = known | jnp.any(known[rings.neighbors] & rings.neighbor_mask, axis=1)
    return _parallel(g, rings, d, fixed, scheme, near_seeds & ~fixed)


@functools.partial(jax.jit, static_argnames=("method", "scheme"))
def _guarded_solve(points, rings: Rings, marked, targets, method: str, scheme: str):
    rings = unfolded(rings)

    # Under jit a non-finite coordinate cannot raise; it must not reach the solver either.
    def solve(p):
        return _solve(p, rings, *_seeds(p, rings, marked, targets), method, scheme)

    finite = jnp.all(jnp.isfinite(points))
    return jax.lax.cond(finite, solve, lambda p: jnp.full(p.shape[0], jnp.nan, p.dtype), points)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _distance(method, scheme, points, rings, marked, targets):
    return _guarded_solve(jax.lax.stop_gradient(points), rings, marked, targets, method, scheme)


def _distance_fwd(method, scheme, points, rings, marked, targets):
    d = _distance(method, scheme, points, rings, marked, targets)
    return d, (points, rings, marked, targets, d)


def _distance_bwd(method, scheme, res, g_d):
    return _adjoint(scheme, *res, g_d), None, None, None


@functools.partial(jax.jit, static_argnames=("scheme",))
def _adjoint(scheme, points, rings, marked, targets, d, g_d):
    rings = unfolded(rings)
    n = d.shape[0]
    rows = jnp.arange(n)
    fixed, seed = _seeds(points, rings, marked, targets)
    # The active branch of every point at the solution: its seed, a function of the points
    # alone (0 at the fixed sources), or its best triangle; unreachable points are constants.
    geo = _edges(points, rings)
    updates, upwind = _updates(geo, d, rows, scheme, upwind=True)
    # Of the updates that give d (to the solver's tolerance), the one from the smallest
    # values. A clamped update equals the value it comes from, so where two neighbours share
    # a value each one's update from the other ties with its own; picked for both, it made a
    # cycle of the upwind graph, which the Neumann series below never left (50 sources on
    # 4000 sphere points: n iterations, and gradients of the wrong sign at 21 coordinates).
    low = jnp.min(updates, axis=-1, keepdims=True)
    best = jnp.argmin(jnp.where(updates <= low + _tolerance(geo), upwind, jnp.inf), axis=-1)
    by_seed = fixed | (seed <= low[:, 0])
    reached = jnp.isfinite(d)
    live = ~by_seed & reached
    d0 = jnp.where(reached, d, 0.0)

    def active(values, p):
        g = _edges(p, rings)
        g = jax.tree.map(lambda x: jnp.take_along_axis(x, best[:, None], axis=1), g)
        values = jnp.where(reached, values, jnp.inf)
        update = jnp.where(live, _updates(g, values, rows, scheme)[:, 0], 0.0)
        return jnp.where(by_seed, _seeds(p, rings, marked, targets)[1], update)

    _, pullback = jax.vjp(active, d0, points)
    rhs = jnp.where(reached, g_d, 0.0)
    tol = 1e3 * jnp.finfo(d.dtype).eps

    # (I - A)^T lam = rhs by its Neumann series, exact once it has run down every upwind chain.
    def body(state):
        lam, _, it = state
        new = rhs + pullback(lam)[0]
        scale = jnp.maximum(jnp.max(jnp.abs(new)), jnp.finfo(d.dtype).tiny)
        return new, jnp.max(jnp.abs(new - lam)) > tol * scale, it + 1

    lam, going, _ = jax.lax.while_loop(lambda s: s[1] & (s[2] < n + 1), body, (rhs, True, 0))
    # More than n steps: a cycle in the upwind graph (a bug), so say so rather than return a
    # gradient that is silently wrong. (The flag goes along: under vmap both branches run.)
    jax.lax.cond(going, lambda: jax.debug.callback(_warn_unconverged, going, n), lambda: None)
    # NaN in (under jit, where the solve was skipped), NaN out, not the seeds' gradient alone.
    return jnp.where(jnp.any(jnp.isnan(d)), jnp.nan, pullback(lam)[1])


def _warn_unconverged(going, n) -> None:
    if np.any(going):
        warnings.warn(
            f"the gradient of distance did not converge in {int(n) + 1} steps (a cycle in the "
            "upwind graph); it is unreliable, please report this cloud",
            RuntimeWarning,
            stacklevel=2,
        )


_distance.defvjp(_distance_fwd, _distance_bwd)


def _sources(sources, points, rings: Rings) -> tuple[np.ndarray, jax.Array]:
    """``(marked, targets)``: a mask of source indices, or source points ``(m, n)``."""
    n_points = rings.n_points
    if isinstance(sources, jax.core.Tracer):
        raise TypeError(
            "sources must be concrete point indices or points (they fix the shape of the "
            "problem); pass them as Python ints or NumPy arrays, not a traced value"
        )
    arr = np.asarray(sources)
    if arr.size == 0:
        raise ValueError("sources is empty; give at least one point index")
    none = jnp.zeros((0, rings.dim), points.dtype)
    if np.issubdtype(arr.dtype, np.floating) and arr.shape[-1:] == (rings.dim,) and arr.ndim <= 2:
        targets = arr.reshape(-1, rings.dim)
        if not np.isfinite(targets).all():
            raise ValueError("source points must be finite")
        value = _validate.concrete(points)  # also under grad (not one of a vmapped batch)
        if value is not None and np.ndim(value) == 2:
            _check_on_surface(np.asarray(value), rings, targets)
        return np.zeros(n_points, bool), jnp.asarray(targets, points.dtype)
    if arr.dtype == np.bool_ and arr.shape == (n_points,):
        raise TypeError(
            "sources must be point indices, not a mask over the points: pass np.flatnonzero(mask)"
        )
    if arr.dtype == np.bool_ or not (
        np.issubdtype(arr.dtype, np.integer) or isinstance(sources, numbers.Integral)
    ):
        raise TypeError(
            f"sources must be integer point indices (an int or a sequence of ints) or source "
            f"points of shape (m, {rings.dim}), got {sources!r} with dtype {arr.dtype}"
        )
    if arr.ndim > 1:  # not read as indices: [[0, 0, 1]] is a point in integers
        raise TypeError(
            f"sources must be point indices (an int or a 1-D sequence of ints) or source "
            f"points of floats, shape (m, {rings.dim}); got an integer array of shape "
            f"{arr.shape}: for points, pass floats (np.asarray(sources, float))"
        )
    bad = (arr < 0) | (arr >= n_points)
    if bad.any():
        raise ValueError(
            f"sources must be point indices in [0, {n_points - 1}], got {arr[bad][:5].tolist()} "
            "(negative indices are not wrapped around)"
        )
    mask = np.zeros(n_points, bool)
    mask[arr] = True
    return mask, none


def _check_on_surface(points: np.ndarray, rings: Rings, targets: np.ndarray) -> None:
    """A source point must lie within the first ring of its nearest cloud point."""
    gap = np.linalg.norm(points[None] - targets[:, None], axis=-1)
    nearest = np.argmin(gap, axis=1)
    tri = np.asarray(rings.triangles)[nearest]
    reach = np.linalg.norm(points[tri[..., 1]] - points[tri[..., 0]], axis=-1)
    reach = np.where(np.asarray(rings.triangle_mask)[nearest], reach, 0).max(axis=1)
    far = gap[np.arange(len(targets)), nearest] > reach
    if far.any():
        m = int(np.flatnonzero(far)[0])
        raise ValueError(
            f"source point {m} is {gap[m, nearest[m]]:.3g} from the nearest cloud point, farther "
            f"than its ring reaches ({reach[m]:.3g}); source points must lie on the sampled surface"
        )


def distance(
    points: jax.Array,
    rings: Rings,
    sources,
    *,
    method: str = "parallel",
    scheme: str = "circular",
) -> jax.Array:
    """Geodesic distance from a set of source points: the Eikonal equation (eq. 27) solved on the
    first rings by the monotone upwind triangle update (see the module docstring).

    Args:
        points: ``(N, n)`` float32 or float64 coordinates (the ones the rings were built for, or
            a moved copy).
        rings: connectivity from :func:`build_rings`.
        sources: point indices where ``d = 0``: an int, or a non-empty sequence or integer array
            (duplicates are fine); negative or out-of-range indices are an error (not wrapped
            around); their ring vertices start at their Euclidean distance to them (what the
            triangle updates give them, and the front's start where a source is in no other
            point's ring). Or source points on the surface, a float array ``(n,)`` or
            ``(m, n)``: the nearest cloud point and its ring vertices start at their Euclidean
            distance to the source point (differentiable in ``points``; the source points are
            not differentiated). Concrete host values, validated here; that a source point
            lies on the surface is checked only against concrete ``points`` (not under
            ``jit``, where one off the surface gives distances from its nearest cloud point).
        method: ``"parallel"`` (the default: the fast iterative method, parallel updates of the
            active band near the front; fastest as measured in ``benchmarks/eikonal.py`` and the
            variant for accelerators), ``"fmm"`` (fast marching with a tournament-tree queue) or
            ``"sweep"`` (Gauss-Seidel sweeps, each in order of the current estimate). On a CPU
            the last two are sequential loops of small steps, which XLA runs slowly. All three
            solve the same discrete equations and agree to rounding.
        scheme: the triangle update: ``"circular"`` (default, a point-source wave) or
            ``"planar"`` (the paper's plane wave); see the module docstring.

    Returns:
        ``(N,)`` distances in the points' dtype; ``0`` at the sources and ``inf`` at points with
        no ring path to any source (another component of the cloud). The error is first order
        in the spacing (the upwind scheme). If ``points`` holds NaN or inf, eagerly a
        ``ValueError``; under ``jit`` (where values cannot raise) the result is all NaN and the
        solver is not run.

    Differentiable with respect to ``points`` in reverse mode (``jax.grad``, ``jax.vjp``; a
    custom VJP, so not ``jax.jvp``) by implicit differentiation of the converged equations, with
    finite gradients everywhere, the sources included; ``sources`` and ``rings`` are not
    differentiated. Where two branches tie exactly (symmetric points of a regular grid, a
    sphere's antipode) the map has a kink and the gradient is that of one branch, a
    generalized gradient between the one-sided derivatives, not the central difference (on
    ``planar_grid(20)`` with 20 sources, -24.8 between -47.7 and -14.3); a jitter of 2% of the
    spacing removes the ties (agreement to 4e-6). Works under ``jax.jit`` and compiles once
    per cloud size and ring widths; each solve is a ``lax.while_loop`` with fixed shapes.
    """
    if method not in DISTANCE_METHODS:
        raise ValueError(f"method must be one of {DISTANCE_METHODS}, got {method!r}")
    if not isinstance(scheme, str) or scheme not in _SCHEMES:  # a list is unhashable
        raise ValueError(f"scheme must be one of {tuple(_SCHEMES)}, got {scheme!r}")
    points = _validate.kernel_points(points, rings)
    marked, targets = _sources(sources, points, rings)
    return _distance(method, scheme, points, rings, jnp.asarray(marked), targets)
