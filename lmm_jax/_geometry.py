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

__all__ = ["TriangleGeometry", "triangle_geometry"]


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
        return sum((u1[a] * u2[b] - u1[b] * u2[a]) ** 2 for a in range(n) for b in range(a + 1, n))
    along = g12 / jnp.where(g11 > 0, g11, 1.0)  # guarded: a padded slot has e1 = 0
    return g11 * sum((b - along * a) ** 2 for a, b in zip(u1, u2, strict=True))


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
