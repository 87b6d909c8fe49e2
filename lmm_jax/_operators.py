"""Pointwise differential operators on the first rings (paper eq. 9-11).

Each operator is a pure JAX function of ``points`` and of the field it acts on, differentiable
with respect to both, and a vmap over points (no Python loop). Fields are per point with shape
``(N,)`` or ``(N, m)`` (``m`` channels, each treated independently).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from . import _validate
from ._geometry import _parts, along_rings
from ._rings import Rings, unfolded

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
        the piecewise-linear gradient, a vector in R^n (tangent to each triangle), in the
        dtype of ``points``. Padded slots and degenerate triangles add nothing; points with
        no non-degenerate triangle get zeros. Differentiable in ``points`` and ``f``.
    """
    points = _validate.kernel_points(points, rings)
    f, shape = _channels("f", f, rings, points.dtype)
    return _gradient(points, rings, f).reshape((rings.n_points,) + shape + (rings.dim,))


def _differences(f, rings):
    """``f_j - f_i`` and ``f_k - f_i`` over the ring triangles: ``(N, T, m)`` for ``(N, m)``."""
    return along_rings(f, rings.fan)


@jax.jit
def _gradient(points, rings, f):
    rings = unfolded(rings)
    q = _parts(points, rings)
    d1, d2 = _differences(f, rings)
    w = [g[..., None] for g in q.area_inverse_metric()]
    c1 = d1 * w[0] + d2 * w[1]
    c2 = d1 * w[1] + d2 * w[2]
    total = [
        jnp.sum(c1 * a[..., None] + c2 * b[..., None], axis=1)
        for a, b in zip(q.e1, q.e2, strict=True)
    ]
    return q.per_area(jnp.stack(total, axis=-1))


def divergence(points: jax.Array, rings: Rings, vector_field: jax.Array) -> jax.Array:
    """Divergence of a vector field on the cloud (eq. 6-8 on each triangle, ring average eq. 10).

    Args:
        points: ``(N, n)`` float.
        rings: from :func:`lmm_jax.build_rings`.
        vector_field: ``(N, n)`` or ``(N, m, n)`` vectors in R^n at the points. Eq. 6
            projects the field's differences along each triangle, not the field: a field
            with a normal component ``V . nu`` adds its curvature term ``(V . nu) div nu``
            (the unit sphere's outward normal has divergence 2), so project a field onto the
            tangent planes first for the intrinsic divergence of its tangent part.

    Returns:
        ``(N,)`` or ``(N, m)`` in the dtype of ``points``: at each point the area-weighted ring
        average of the piecewise-linear divergence, positive where the field spreads out.
        Padded slots and degenerate triangles add nothing; points with no non-degenerate
        triangle get zeros. Differentiable in ``points`` and ``vector_field``. Each ring
        average converges to first order on regular and random clouds, but their composition
        ``divergence(gradient(f))`` converges to ``Delta f`` only on regular grids (on the
        unit sphere within 3% of ``-2z`` on ``icosphere(20)``; on i.i.d. random points its
        mean error stays 0.25 from 500 to 8000 points): use :func:`laplacian` or the matrices.
    """
    points = _validate.kernel_points(points, rings)
    v = _validate.point_field("vector_field", vector_field, rings.n_points, points.dtype)
    if v.shape[-1] != rings.dim or v.ndim not in (2, 3):
        raise ValueError(
            f"vector_field must have shape (N, {rings.dim}) or (N, m, {rings.dim}), got {v.shape}"
        )
    shape = v.shape[1:-1]
    v = v.reshape(v.shape[0], -1, rings.dim)
    return _divergence(points, rings, v).reshape((rings.n_points,) + shape)


@jax.jit
def _divergence(points, rings, v):
    rings = unfolded(rings)
    q = _parts(points, rings)
    w = [g[..., None] for g in q.area_inverse_metric()]
    # sum_d of (v_j - v_i) . e1 and the like, coordinate by coordinate (v is (N, m, n)).
    dots = [0.0, 0.0, 0.0, 0.0]
    for d, (a, b) in enumerate(zip(q.e1, q.e2, strict=True)):
        dv1, dv2 = _differences(v[..., d], rings)
        a, b = a[..., None], b[..., None]
        dots = [dots[0] + dv1 * a, dots[1] + dv1 * b, dots[2] + dv2 * a, dots[3] + dv2 * b]
    div_t = w[0] * dots[0] + w[1] * (dots[1] + dots[2]) + w[2] * dots[3]
    return q.per_area(jnp.sum(div_t, axis=1))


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

    Accuracy: like any cotangent Laplacian over a lumped mass, it converges weakly (in
    ``integrate(points, rings, g, laplacian(points, rings, f), lumped=True)``, and in the
    eigenvalues of :func:`lmm_jax.eigs`), but pointwise only where the sampling is regular:
    on the icosphere the error falls with the spacing except at its 12 five-valent points
    (15% of ``Delta z`` there at every resolution), and on i.i.d. random points it does not
    fall (mean error 0.27-0.29 for ``Delta z = -2 z`` from 2000 to 8000 points, with the
    weak form within 0.3%). At a boundary point (an open ring, ``rings.boundary``) the row
    holds the natural boundary term, which grows like 1 / spacing (60 for ``f = x`` on a
    21 x 21 grid of the unit square, against 1e-14 inside): mask those rows.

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
    normalized = _validate.flag("normalized", normalized)
    return _laplacian(points, rings, f, normalized).reshape((rings.n_points,) + shape)


@functools.partial(jax.jit, static_argnames="normalized")
def _laplacian(points, rings, f, normalized):
    rings = unfolded(rings)
    q = _parts(points, rings)
    d1, d2 = _differences(f, rings)
    # The angle at k is opposite the edge (i, j), the angle at j opposite (i, k).
    out = jnp.sum(0.5 * (q.cot(2)[..., None] * d1 + q.cot(1)[..., None] * d2), axis=1)
    if normalized:
        out = q.per_area(out, 3.0)  # a third of the ring area: the lumped mass
    return out
