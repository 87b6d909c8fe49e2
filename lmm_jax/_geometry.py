"""Per-triangle geometry of the ring triangles, computed in R^n (paper eq. 3-8).

All quantities are pure JAX functions of ``points`` (differentiable, jit- and vmap-able).
Padded slots and degenerate triangles (zero area to within rounding) are masked with the
"double where": their area, inverse metric, cotangents and hat gradients are exact zeros and
their gradients are finite.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _validate
from ._rings import Rings, unfolded

__all__ = ["RingQuality", "TriangleGeometry", "ring_quality", "triangle_geometry"]


class TriangleGeometry(NamedTuple):
    """Geometry of every ring triangle ``(i, j, k)``; shapes ``(N, T, ...)``.

    Attributes:
        edges: ``(N, T, 2, n)`` the tangent vectors ``d/du^1 = p_j - p_i`` and
            ``d/du^2 = p_k - p_i`` of eq. 3.
        metric: ``(N, T, 3)`` ``(g_11, g_12, g_22)`` of eq. 4.
        inverse_metric: ``(N, T, 3)`` ``(g^11, g^12, g^22)``.
        area: ``(N, T)`` ``sqrt(det g) / 2``.
        cot: ``(N, T, 3)`` cotangents of the angles at ``i``, ``j`` and ``k``.
        hat_gradients: ``(N, T, 3, n)`` gradients of the hat functions of ``i``, ``j``, ``k``
            on the triangle (eq. 5 applied to the nodal basis of eq. 12).
        valid: ``(N, T)`` bool, real and non-degenerate triangles.
    """

    edges: jax.Array
    metric: jax.Array
    inverse_metric: jax.Array
    area: jax.Array
    cot: jax.Array
    hat_gradients: jax.Array
    valid: jax.Array


class _Parts(NamedTuple):
    """The geometry of the ring triangles coordinate by coordinate, all ``(N, T)``: what the
    kernels use. ``e1`` and ``e2`` hold one array per ambient coordinate. Building every
    quantity from these flat arrays, and stacking only where a caller wants the
    :class:`TriangleGeometry` layout, is what keeps the kernels fast: gathering whole rows,
    ``points[rings.triangles]`` of shape ``(N, T, 3, n)``, and reducing over the short last
    axis was 8 times slower (area at 100k points on the CPU: 108 ms against 13 ms), and XLA
    did not undo the stack-then-slice of ``cot``."""

    e1: tuple
    e2: tuple
    # In float32, a power of two near the edge length of the first ring's first triangle, a
    # constant of the derivatives (1 in float64). The metric below is that of e / scale
    # (exactly the metric over scale^2), so that neither its products (length^4) nor the
    # derivatives of their inverses (length^-6) leave float32's range: coordinates of 1e-6
    # gave infinite gradients and of 1e20 NaN values (in float64 that happens from 1e-40
    # and 1e155 only).
    scale: jax.Array | float
    g11: jax.Array
    g12: jax.Array
    g22: jax.Array
    root: jax.Array  # sqrt(det g) = twice the area / scale^2; 0 where not valid
    inv_det: jax.Array
    inv_root: jax.Array
    valid: jax.Array

    @property
    def area(self) -> jax.Array:
        return self.scaled_area * self.scale * self.scale

    @property
    def scaled_area(self) -> jax.Array:
        return 0.5 * self.root  # the area / scale^2

    def per_area(self, x: jax.Array, parts: float = 1.0) -> jax.Array:
        """``x`` over each ring's area divided by ``parts`` (exact zeros where it is 0).

        Divided by the area over ``scale^2``, then by ``scale`` twice: the same bits, since
        ``scale`` is a power of two, but the adjoint of ``x / a``, ``x / a^2``, stays in
        float32's range (with the area itself it overflowed at edges of 1e-10, where the
        result does not)."""
        inv = 1.0 / self.scale
        return safe_divide(x, jnp.sum(self.scaled_area, axis=1) / parts) * inv * inv

    def area_inverse_metric(self) -> tuple[jax.Array, jax.Array, jax.Array]:
        """The area times ``(g^11, g^12, g^22)`` (eq. 4): ``(g22, -g12, g11) / (2 sqrt(det))``,
        the weights of the area-averaged gradient and divergence (eq. 9, 10)."""
        return tuple(0.5 * g * self.inv_root for g in (self.g22, -self.g12, self.g11))

    def cot(self, corner: int) -> jax.Array:
        """Cotangent of the angle at corner 0 (``i``), 1 (``j``) or 2 (``k``)."""
        # cot = (a . b) / |a x b| with |a x b| = sqrt(det) for every corner of the triangle.
        dot = (self.g12, self.g11 - self.g12, self.g22 - self.g12)[corner]
        return dot * self.inv_root


def along_rings(x: jax.Array, fan: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``x_j - x_i`` and ``x_k - x_i`` over the ring triangles ``(i, j, k)``, ``(N, T, ...)``
    for ``x`` ``(N, ...)`` and ``fan`` (``Rings.fan``).

    One gather along the fan serves both, and the transpose of a gather is a scatter, slow on
    the CPU. Against one gather for ``j`` and one for ``k``, alternated in one process at 100k
    points: ``jax.grad(area)`` 113 against 192 ms, the gradients of sums over the mass and
    stiffness matrices' entries 148 and 191 against 209 and 262 ms, ``laplacian`` 135 against
    172 ms, ``volume`` 14 against 58 ms, and the mass and stiffness matrices and the area the
    same (50, 49 and 12 ms). The fan is a field of :class:`Rings`: computed inside each kernel
    from the triangles, it cost the forward kernels 4-30 ms. Padded slots are not all zero: the
    first after a row's real triangles holds its last edge, so every kernel masks them
    (``_Parts.valid``).
    """
    along = x[fan] - x[:, None]
    return along[:, :-1], along[:, 1:]


def _parts(points: jax.Array, rings: Rings) -> _Parts:
    # Corner 0 of every triangle, padding included, is the row's own point: no gather.
    pairs = (along_rings(points[:, d], rings.fan) for d in range(points.shape[1]))
    e1, e2 = zip(*pairs, strict=True)
    if points.dtype == jnp.float64:
        # Its range holds any realistic cloud (edges within 1e-75 .. 1e75); the scaling
        # cost the mass matrix's first call at 100k points 0.1-0.3 s of compilation.
        scale, u1, u2 = 1.0, e1, e2
    else:
        first = rings.triangles[0, 0]  # a reduction over all edges kept XLA from fusing
        big = jnp.max(jnp.abs(points[first[1:]] - points[first[0]]))
        scale = power_of_two(big)
        inv = 1.0 / scale
        u1, u2 = (tuple(a * inv for a in e) for e in (e1, e2))  # exact: a power of two
    g11 = sum(a * a for a in u1)
    g12 = sum(a * b for a, b in zip(u1, u2, strict=True))
    g22 = sum(b * b for b in u2)
    det = _gram_determinant(u1, u2, g11, g12)
    eps = jnp.finfo(points.dtype).eps
    # Written as "not degenerate", so that a NaN coordinate (traced, so not caught on entry)
    # makes its triangles NaN, not zero: NaN in, NaN out, never a finite wrong sum.
    valid = rings.triangle_mask & ~(det <= (100 * eps) ** 2 * g11 * g22)
    det_safe = jnp.where(valid, det, 1.0)
    return _Parts(
        e1=e1,
        e2=e2,
        scale=scale,
        g11=g11,
        g12=g12,
        g22=g22,
        root=jnp.where(valid, jnp.sqrt(det_safe), 0.0),
        inv_det=jnp.where(valid, 1.0 / det_safe, 0.0),
        inv_root=jnp.where(valid, 1.0 / jnp.sqrt(det_safe), 0.0),
        valid=valid,
    )


def _gram_determinant(u1: tuple, u2: tuple, g11: jax.Array, g12: jax.Array) -> jax.Array:
    """``|e1 x e2|^2`` in any R^n, with the sine of the angle between them good to a few eps.

    The textbook ``g11 g22 - g12^2`` cancels to an error of ``eps g11 g22``, so a sliver's
    sine came out near ``sqrt(eps)`` instead of 0: a corner moved onto the middle of the
    opposite edge (sine 6e-16) was not masked and got cotangents of 1e8, and the cotangents
    of real slivers (cot 50) were off by 1e-11 in float64 and 7e-3 in float32 (now 1e-14 and
    2e-5). Up to R^4 it is the sum of the squared 2 x 2 minors (Lagrange's identity), as
    fast as the textbook form; beyond, where the minors grow as n^2, ``g11`` times the
    squared part of ``e2`` orthogonal to ``e1``, which costs a division (in R^3 it made
    ``area`` 7 times slower at 100k points)."""
    n = len(u1)
    if n <= 4:
        return sum(m * m for m in _minors(u1, u2))
    along = g12 / jnp.where(g11 > 0, g11, 1.0)  # guarded: a padded slot has e1 = 0
    return g11 * sum((b - along * a) ** 2 for a, b in zip(u1, u2, strict=True))


def _minors(u1: tuple, u2: tuple) -> list:
    """The 2 x 2 minors ``u1_a u2_b - u1_b u2_a``, ``a < b``: the bivector ``u1 ^ u2``, the
    oriented plane of a triangle in any R^n."""
    n = len(u1)
    return [u1[a] * u2[b] - u1[b] * u2[a] for a in range(n) for b in range(a + 1, n)]


@jax.jit
def _geometry(points: jax.Array, rings: Rings) -> TriangleGeometry:
    rings = unfolded(rings)
    q = _parts(points, rings)
    inv = 1.0 / q.scale
    ginv = (q.g22 * q.inv_det, -q.g12 * q.inv_det, q.g11 * q.inv_det)  # times scale^2
    # Scaled edges (e / scale), so that no intermediate leaves the range: ginv e / scale^2.
    u = [(a * inv, b * inv) for a, b in zip(q.e1, q.e2, strict=True)]
    grad_j = [(ginv[0] * a + ginv[1] * b) * inv for a, b in u]
    grad_k = [(ginv[1] * a + ginv[2] * b) * inv for a, b in u]
    grad_i = [-(a + b) for a, b in zip(grad_j, grad_k, strict=True)]
    padded = ~rings.triangle_mask[..., None]  # zero, as for a triangle (i, i, i)
    return TriangleGeometry(
        edges=jnp.where(
            padded[..., None], 0.0, jnp.stack([jnp.stack(q.e1, -1), jnp.stack(q.e2, -1)], axis=2)
        ),
        metric=jnp.where(padded, 0.0, jnp.stack([q.g11, q.g12, q.g22], axis=-1)) * q.scale**2,
        inverse_metric=jnp.stack(ginv, axis=-1) * (inv * inv),
        area=q.area,
        cot=jnp.stack([q.cot(c) for c in range(3)], axis=-1),
        hat_gradients=jnp.stack([jnp.stack(g, -1) for g in (grad_i, grad_j, grad_k)], axis=2),
        valid=q.valid,
    )


def triangle_geometry(points: jax.Array, rings: Rings) -> TriangleGeometry:
    """Metric, area, cotangents and hat-function gradients of every ring triangle (eq. 3-8).

    Args:
        points: ``(N, n)`` float32 or float64, the cloud the rings were built for (or the same
            cloud moved: connectivity is held fixed).
        rings: from :func:`lmm_jax.build_rings`.

    Returns:
        :class:`TriangleGeometry`, in the dtype of ``points``. Differentiable with respect to
        ``points``; padded and degenerate triangles give exact zeros.
    """
    return _geometry(_validate.kernel_points(points, rings), rings)


def power_of_two(x: jax.Array) -> jax.Array:
    """A power of two within a factor 2 of ``x > 0``, a constant of the derivatives (1 where
    ``x`` is 0, NaN or inf: NaN and inf then stay). Scaling by it is exact."""
    exponent = jnp.frexp(jnp.where(x > 0, x, 1.0))[1]
    return jax.lax.stop_gradient(jnp.ldexp(jnp.ones((), x.dtype), exponent))


def safe_divide(num: jax.Array, den: jax.Array) -> jax.Array:
    """``num / den`` with exact zeros (and finite gradients) where ``den == 0``."""
    den = den.reshape(den.shape + (1,) * (num.ndim - den.ndim))
    ok = den != 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


class RingQuality(NamedTuple):
    """How well the rings still fit the points; counts per ring, all ``(N,)`` int32.

    Attributes:
        non_delaunay: interior ring edges ``(i, j)`` (between two real, non-degenerate
            triangles of the ring of ``i``) whose two angles opposite the edge sum to more
            than pi (by more than 1e-7 of ``1 + |cot a| + |cot b|``, beyond the ties that
            :func:`lmm_jax.build_rings` decides): ``cot a + cot b < 0``, the weight of eq. 23
            turned positive. A Delaunay triangulation of the moved points would flip them.
        folded: ring triangles turned more than 90 degrees against their ring, whose
            oriented plane has a negative inner product with the sum of the ring's (the
            ring has folded over itself and counts some area twice).
        edges: the interior ring edges tested for ``non_delaunay``.
    """

    non_delaunay: jax.Array
    folded: jax.Array
    edges: jax.Array


def _previous(x: jax.Array, mask: jax.Array) -> jax.Array:
    """``x`` ``(N, T)`` of each ring's triangle before: slot ``t`` gets ``x[t - 1]``, slot 0
    the last real triangle's (the one before it in a closed ring)."""
    last = mask & ~jnp.concatenate([mask[:, 1:], jnp.zeros_like(mask[:, :1])], axis=1)
    wrap = jnp.sum(jnp.where(last, x, jnp.zeros_like(x)), axis=1, keepdims=True)
    return jnp.concatenate([wrap, x[:, :-1]], axis=1)


@jax.jit
def _quality(points: jax.Array, rings: Rings) -> RingQuality:
    rings = unfolded(rings)
    q = _parts(points, rings)
    n_tri = rings.triangle_mask.shape[1]
    first = jnp.arange(n_tri) == 0
    # The edge (i, fan[t]) lies between the triangles t - 1 and t; at slot 0 only in a closed
    # ring (its last triangle comes back to fan[0]).
    mask = rings.triangle_mask
    interior = q.valid & _previous(q.valid, mask) & (~first | ~rings.boundary[:, None])
    # Opposite (i, fan[t]): the angle at k of triangle t and at j of triangle t - 1.
    cot_t, cot_prev = q.cot(2), _previous(q.cot(1), mask)
    # Cocircular cells sum to zero up to rounding, and build_rings decides cells within its
    # tie tolerance (1e-9) by a shared rule, not by the sign: a grid rounded to 12 decimals had
    # 20% of its fresh ring edges counted with 64 eps here. Neither is counted. Written as "not
    # Delaunay" so that NaN coordinates under jit (not caught on entry) count, not pass.
    tie = max(1e-7, 64 * float(jnp.finfo(points.dtype).eps))
    tol = tie * (1 + jnp.abs(cot_t) + jnp.abs(cot_prev))
    non_delaunay = interior & ~(cot_t + cot_prev >= -tol)
    # Oriented planes as their 2 x 2 minors (the bivector e1 ^ e2), in the scaled units of
    # _parts so that the products of four lengths stay in float32's range (signs only).
    inv = 1.0 / q.scale
    u1, u2 = [a * inv for a in q.e1], [b * inv for b in q.e2]
    minors = [jnp.where(q.valid, m, 0.0) for m in _minors(u1, u2)]
    facing = sum(m * jnp.sum(m, axis=1, keepdims=True) for m in minors)
    folded = q.valid & ~(facing >= 0)

    def count(x):
        return jnp.sum(x, axis=1, dtype=jnp.int32)

    return RingQuality(count(non_delaunay), count(folded), count(interior))


def ring_quality(points: jax.Array, rings: Rings) -> RingQuality:
    """Whether rings built before still fit ``points``: when to rebuild them.

    Connectivity is held fixed while the points move (see :func:`lmm_jax.build_rings`). After
    large motions the rings no longer are the local Delaunay rings of the points, and then
    fold over, and results drift from those of rebuilt rings, silently. This counts per ring
    the interior edges that are no longer locally Delaunay (their opposite angles sum beyond
    pi) and the triangles folded against their ring. Not in the paper.

    Freshly built rings have none of either on spheres, hemispheres, grids, the flat torus
    in R^4 and a sphere in R^10, and few on other clouds (an ellipsoid of 4000 random points:
    2 non-Delaunay edges of 23986; spot: 26 of 17563 and 4 folded triangles; cheburashka: 116
    of 40055 and 41, near sharp features and thin parts), since they are Delaunay in their
    tangent planes, not on the surface: compare with the counts on the rings' own cloud.
    Measured on 4000 random sphere points (``benchmarks/run.py``, section 4b): eigenvalues
    1..15 with the old rings stayed within 0.08-0.12% of rebuilt rings' up to 10-13% of
    non-Delaunay edges under a twist or a stretch, within 0.3-0.5% up to 16-19%, and were
    4-50% off beyond 23%; folded triangles came with a tangential jitter, already at a tenth
    of the spacing (556 of 23986, area 0.33% and eigenvalues 0.39% off), and at a twist of 4
    radians (71, area 14% off). Rebuild when the fraction of non-Delaunay edges passes a few
    percent or triangles fold.

    Args:
        points: ``(N, n)`` float32 or float64, the rings' cloud moved (connectivity fixed).
        rings: from :func:`lmm_jax.build_rings`.

    Returns:
        :class:`RingQuality` of ``(N,)`` int32 counts; ``non_delaunay.sum() / edges.sum()``
        is the fraction of non-Delaunay ring edges (NaN where no edge is left to test, as in a
        cloud collapsed to a point). jit- and vmap-able; counts, so not
        differentiable. Padded and degenerate triangles are not counted.
    """
    return _quality(_validate.kernel_points(points, rings), rings)
