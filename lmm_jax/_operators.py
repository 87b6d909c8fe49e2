"""Pointwise differential operators on the first rings (paper eq. 9-11).

Each operator is a pure JAX function of ``points`` and of the field it acts on, differentiable
with respect to both, and a vmap over points (no Python loop). Fields are per point with shape
``(N,)`` or ``(N, m)`` (``m`` channels, each treated independently).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import _validate
from ._geometry import _geometry, ring_sum, safe_divide
from ._rings import Rings

__all__ = ["gradient", "divergence", "laplacian"]


def _channels(name, f, rings, dtype):
    f = _validate.point_field(name, f, rings.n_points, dtype)
    return f.reshape(f.shape[0], -1), f.shape[1:]


def gradient(points: jax.Array, rings: Rings, f: jax.Array) -> jax.Array:
    """Gradient of a function on the cloud (eq. 5 on each triangle, ring average eq. 9).

    Args:
        points: ``(N, n)`` float.
        rings: from :func:`lmm_jax.build_rings`.
        f: ``(N,)`` or ``(N, m)`` values at the points.

    Returns:
        ``(N, n)`` or ``(N, m, n)``: at each point the area-weighted average over its ring of
        the piecewise-linear gradient, a vector in R^n (tangent to each triangle). Points with
        no non-degenerate triangle get zeros. Differentiable in ``points`` and ``f``.
    """
    points = _validate.kernel_points(points, rings)
    f, shape = _channels("f", f, rings, points.dtype)
    geo = _geometry(points, rings)
    t = rings.triangles
    d1 = f[t[:, :, 1]] - f[t[:, :, 0]]  # (N, T, m)
    d2 = f[t[:, :, 2]] - f[t[:, :, 0]]
    gi = geo.inverse_metric[:, :, None, :]
    c1 = d1 * gi[..., 0] + d2 * gi[..., 1]
    c2 = d1 * gi[..., 1] + d2 * gi[..., 2]
    grad_t = c1[..., None] * geo.edges[:, :, None, 0] + c2[..., None] * geo.edges[:, :, None, 1]
    total = ring_sum(geo.area[:, :, None, None] * grad_t, geo)
    out = safe_divide(total, ring_sum(geo.area, geo))
    return out.reshape((rings.n_points,) + shape + (rings.dim,))


def divergence(points: jax.Array, rings: Rings, vector_field: jax.Array) -> jax.Array:
    """Divergence of a vector field on the cloud (eq. 6-8 on each triangle, ring average eq. 10).

    Args:
        points: ``(N, n)`` float.
        rings: from :func:`lmm_jax.build_rings`.
        vector_field: ``(N, n)`` or ``(N, m, n)`` vectors in R^n at the points; only their
            components along each triangle count (eq. 6 projects them).

    Returns:
        ``(N,)`` or ``(N, m)``. Differentiable in ``points`` and ``vector_field``.
    """
    points = _validate.kernel_points(points, rings)
    v = _validate.point_field("vector_field", vector_field, rings.n_points, points.dtype)
    if v.shape[-1] != rings.dim or v.ndim not in (2, 3):
        raise ValueError(
            f"vector_field must have shape (N, {rings.dim}) or (N, m, {rings.dim}), got {v.shape}"
        )
    shape = v.shape[1:-1]
    v = v.reshape(v.shape[0], -1, rings.dim)
    geo = _geometry(points, rings)
    t = rings.triangles
    dv1 = v[t[:, :, 1]] - v[t[:, :, 0]]  # (N, T, m, n)
    dv2 = v[t[:, :, 2]] - v[t[:, :, 0]]
    e1 = geo.edges[:, :, None, 0]
    e2 = geo.edges[:, :, None, 1]
    gi = geo.inverse_metric[:, :, None, :]
    dot = lambda a, b: jnp.sum(a * b, axis=-1)  # noqa: E731
    div_t = (
        gi[..., 0] * dot(dv1, e1)
        + gi[..., 1] * dot(dv1, e2)
        + gi[..., 1] * dot(dv2, e1)
        + gi[..., 2] * dot(dv2, e2)
    )
    out = safe_divide(ring_sum(geo.area[:, :, None] * div_t, geo), ring_sum(geo.area, geo))
    return out.reshape((rings.n_points,) + shape)


def laplacian(
    points: jax.Array, rings: Rings, f: jax.Array, *, normalized: bool = True
) -> jax.Array:
    """Laplace-Beltrami operator with the cotangent weights of the ring (eq. 11).

    ``sum_j w_ij (f_j - f_i)`` with ``w_ij = (cot a_ij + cot b_ij) / 2`` over the edges of the
    ring of ``i``. Eq. 11 as printed carries no area factor, so it approximates the Laplacian
    times the area around ``p_i``; with ``normalized=True`` (default) the sum is divided by the
    point's lumped mass, a third of its ring area, so the result approximates ``Delta f``
    itself. Sign: ``Delta = div grad`` (negative semi-definite; ``Delta Y_lm = -l(l+1) Y_lm``
    on the unit sphere).

    Args:
        points: ``(N, n)`` float.
        rings: from :func:`lmm_jax.build_rings`.
        f: ``(N,)`` or ``(N, m)``.
        normalized: divide by the lumped mass (see above); ``False`` gives eq. 11 verbatim.

    Returns:
        Same shape as ``f``. Linear in ``f``, differentiable in ``points`` and ``f``.
    """
    points = _validate.kernel_points(points, rings)
    f, shape = _channels("f", f, rings, points.dtype)
    geo = _geometry(points, rings)
    t = rings.triangles
    fi = f[t[:, :, 0]]
    # The angle at k is opposite the edge (i, j), the angle at j opposite (i, k).
    w_j = 0.5 * geo.cot[..., 2:3]
    w_k = 0.5 * geo.cot[..., 1:2]
    out = ring_sum(w_j * (f[t[:, :, 1]] - fi) + w_k * (f[t[:, :, 2]] - fi), geo)
    if normalized:
        out = safe_divide(out, ring_sum(geo.area, geo) / 3.0)
    return out.reshape((rings.n_points,) + shape)
