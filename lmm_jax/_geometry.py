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
from ._rings import Rings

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


def _geometry(points: jax.Array, rings: Rings) -> TriangleGeometry:
    p = points[rings.triangles]  # (N, T, 3, n)
    e1 = p[:, :, 1] - p[:, :, 0]
    e2 = p[:, :, 2] - p[:, :, 0]
    g11 = jnp.sum(e1 * e1, axis=-1)
    g12 = jnp.sum(e1 * e2, axis=-1)
    g22 = jnp.sum(e2 * e2, axis=-1)
    det = g11 * g22 - g12 * g12  # Gram determinant: |e1 x e2|^2 in any R^n
    eps = jnp.finfo(points.dtype).eps
    valid = rings.triangle_mask & (det > (100 * eps) ** 2 * g11 * g22)
    det_safe = jnp.where(valid, det, 1.0)
    root = jnp.where(valid, jnp.sqrt(det_safe), 0.0)
    inv_det = jnp.where(valid, 1.0 / det_safe, 0.0)
    inv_root = jnp.where(valid, 1.0 / jnp.sqrt(det_safe), 0.0)
    ginv = jnp.stack([g22 * inv_det, -g12 * inv_det, g11 * inv_det], axis=-1)
    # cot = (a . b) / |a x b| with |a x b| = sqrt(det) for every corner of the triangle.
    cot = jnp.stack([g12, g11 - g12, g22 - g12], axis=-1) * inv_root[..., None]
    grad_j = ginv[..., 0, None] * e1 + ginv[..., 1, None] * e2
    grad_k = ginv[..., 1, None] * e1 + ginv[..., 2, None] * e2
    hat = jnp.stack([-(grad_j + grad_k), grad_j, grad_k], axis=2)
    return TriangleGeometry(
        edges=jnp.stack([e1, e2], axis=2),
        metric=jnp.stack([g11, g12, g22], axis=-1),
        inverse_metric=ginv,
        area=0.5 * root,
        cot=cot,
        hat_gradients=hat,
        valid=valid,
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


def ring_sum(values: jax.Array, geo: TriangleGeometry) -> jax.Array:
    """Sum ``(N, T, ...)`` per-triangle values over each ring, masked."""
    mask = geo.valid.reshape(geo.valid.shape + (1,) * (values.ndim - 2))
    return jnp.sum(jnp.where(mask, values, 0.0), axis=1)


def safe_divide(num: jax.Array, den: jax.Array) -> jax.Array:
    """``num / den`` with exact zeros (and finite gradients) where ``den == 0``."""
    den = den.reshape(den.shape + (1,) * (num.ndim - den.ndim))
    ok = den != 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)
