"""Integrals on the cloud: integrate, area and volume (paper eq. 16-20)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from . import _validate
from ._geometry import _parts, power_of_two
from ._matrices import mass_matrix
from ._rings import Rings, unfolded

__all__ = ["integrate", "area", "volume"]


def integrate(
    points: jax.Array,
    rings: Rings,
    f: jax.Array,
    g: jax.Array | None = None,
    *,
    lumped: bool = False,
) -> jax.Array:
    """Integral of ``f`` (or of ``f g``) over the sampled surface (eq. 16).

    ``f^T M 1`` (or ``f^T M g``) with the mass matrix of eq. 15.

    Args:
        points: ``(N, n)`` float.
        rings: from :func:`lmm_jax.build_rings`.
        f: ``(N,)`` or ``(N, m)`` values at the points.
        g: optional second factor, same leading dimension as ``f``; ``(N,)`` or ``(N, m)``.
        lumped: use the lumped (diagonal) mass matrix.

    Returns:
        A scalar, or ``(m,)`` per channel (for ``f`` and ``g`` both ``(N, m)``: per channel
        ``sum_i f_i (M g)_i``). Differentiable in ``points``, ``f`` and ``g``.

    Raises:
        ValueError: an eager result overflowed (inf or NaN from finite values, e.g. ``f g``
            beyond the dtype's range): rescale ``f`` or ``g``. Under ``jit`` it is returned.
    """
    points = _validate.kernel_points(points, rings)
    f = _validate.point_field("f", f, rings.n_points, points.dtype)
    m = mass_matrix(points, rings, lumped=_validate.flag("lumped", lumped))
    if g is None:
        w = m @ jnp.ones(rings.n_points, points.dtype)
        return _validate.finite_result("integrate", jnp.tensordot(w, f, axes=(0, 0)))
    g = _validate.point_field("g", g, rings.n_points, points.dtype)
    mg = m @ g
    # Both with channels: the same ones ((N, 3) against (N, 3, 2) gave an outer product).
    if f.ndim > 1 and mg.ndim > 1 and f.shape != mg.shape:
        raise ValueError(
            f"f and g must have the same channels when both have them, got {f.shape} and "
            f"{g.shape}; or give one of them the shape (N,)"
        )
    if f.ndim == mg.ndim:
        return _validate.finite_result("integrate", jnp.sum(f * mg, axis=0))
    return _validate.finite_result("integrate", jnp.tensordot(f, mg, axes=(0, 0)))


def area(points: jax.Array, rings: Rings) -> jax.Array:
    """Area of the sampled surface, ``1^T M 1`` (eq. 17): a third of the summed ring areas.

    Args:
        points: ``(N, n)`` float, any ambient dimension.
        rings: from :func:`lmm_jax.build_rings`.

    Returns:
        A scalar in the dtype of ``points``; differentiable in ``points``.
    """
    return _area(_validate.kernel_points(points, rings), rings)


@jax.jit
def _area(points: jax.Array, rings: Rings) -> jax.Array:
    rings = unfolded(rings)
    return jnp.sum(_parts(points, rings).area) / 3.0


def pca_normals(points: jax.Array, rings: Rings) -> jax.Array:
    """Unit PCA normals (eq. 1) in R^3, oriented like the ring triangles.

    The normal at each point is the eigenvector of the smallest eigenvalue of its PCA
    neighbourhood's covariance (``rings.knn``), with the sign of its ring normal: outward on a
    closed surface.

    Args:
        points: ``(N, 3)`` float.
        rings: from :func:`lmm_jax.build_rings`.

    Returns:
        ``(N, 3)`` unit vectors in the dtype of ``points``. Differentiable in ``points`` where
        the smallest covariance eigenvalue is simple (the sign is held fixed); where it is
        repeated, the derivative's part along the repeated pair is zero.

    Raises:
        ValueError: the cloud is not in R^3.
    """
    points = _validate.kernel_points(points, rings)
    if rings.dim != 3:
        raise ValueError(f"pca_normals needs a surface in R^3, but points live in R^{rings.dim}")
    return _pca_normals(points, rings)


@jax.custom_jvp
def _smallest_eigenvector(cov: jax.Array) -> jax.Array:
    """The unit eigenvector of the smallest eigenvalue of symmetric ``(..., 3, 3)`` ``cov``."""
    return jnp.linalg.eigh(cov)[1][..., 0]


@_smallest_eigenvector.defjvp
def _smallest_eigenvector_jvp(primals, tangents):
    # First-order perturbation, dv_0 = sum_{j > 0} v_j (v_j^T dC v_0) / (lambda_0 - lambda_j):
    # only the gaps to the smallest eigenvalue appear. eigh's own derivative divides by every
    # gap, so a neighbourhood whose two larger eigenvalues coincide (any symmetric one: 54 of
    # the 92 points of icosphere(3)) gave a NaN gradient although its normal is well defined.
    # Where the smallest eigenvalue itself is repeated the normal has no derivative; the gap's
    # term is then zero (finite, like the other degenerate cases).
    (cov,), (dcov,) = primals, tangents
    vals, vecs = jnp.linalg.eigh(cov)
    v0, rest = vecs[..., 0], vecs[..., 1:]
    dcov = 0.5 * (dcov + jnp.swapaxes(dcov, -1, -2))
    proj = jnp.einsum("...ij,...ik,...k->...j", rest, dcov, v0)  # v_j^T dC v_0, j = 1, 2
    gap = vals[..., :1] - vals[..., 1:]
    coef = jnp.where(gap != 0, proj / jnp.where(gap != 0, gap, 1.0), 0.0)
    return v0, jnp.einsum("...ij,...j->...i", rest, coef)


@jax.jit
def _pca_normals(points: jax.Array, rings: Rings) -> jax.Array:
    rings = unfolded(rings)
    nb = points[rings.knn]
    centred = nb - jnp.mean(nb, axis=1, keepdims=True)
    cov = jnp.einsum("nki,nkj->nij", centred, centred)
    normal = _smallest_eigenvector(cov)
    q = _parts(jax.lax.stop_gradient(points), rings)
    ring_normal = jnp.stack(
        [jnp.sum(jnp.where(q.valid, c, 0.0), axis=1) for c in _cross(q.e1, q.e2)], -1
    )
    sign = jnp.where(jnp.sum(normal * ring_normal, axis=-1) < 0, -1.0, 1.0)
    return normal * sign[:, None]


def volume(
    points: jax.Array, rings: Rings, *, method: str = "tetra", allow_open: bool = False
) -> jax.Array:
    """Volume enclosed by a closed surface in R^3 (eq. 19-20, or signed tetrahedra).

    Args:
        points: ``(N, 3)`` float.
        rings: from :func:`lmm_jax.build_rings`; every ring must be closed.
        method: ``"tetra"`` (default): each ring triangle, oriented outward, spans a signed
            tetrahedron with the centroid of the points; each is counted once per ring and
            weighted 1/3, like the area. ``"pca"``: the paper's eq. 20,
            ``1/3 sum_a (x^a)^T M nu^a`` with the outward PCA normals ``nu``. Both are taken
            about the centroid, which leaves the exact value unchanged and keeps rounding
            independent of where the cloud sits. The default was chosen by measurement: on
            the geodesic spheres of Table 1 it is 1.2-1.7x more accurate than eq. 20, and
            on real shapes several times more (see ``benchmarks/``).

        allow_open: compute even when some rings are open. For a cloud sampled from a closed
            surface where a few rings could not be closed (thin or sharp parts, see
            ``rings.boundary``), the result is then an approximation that misses their
            share; for a surface with a real boundary it is meaningless.

    Returns:
        A scalar, positive for the outward orientation ``build_rings`` gives; differentiable
        in ``points``. The orientation is in the rings: points reflected (or turned inside
        out) under rings built before give minus the volume; rebuild the rings for them.

    Raises:
        ValueError: the cloud is not in R^3, or some rings are open (not a closed surface), or
            an unknown method; in float32, coordinates beyond ``1e-12 .. 1e12`` (a volume
            grows as the cube of the size: it came out inf, NaN or 0 there).
    """
    # A volume grows as the cube of the size: in float32 it came out inf, NaN or 0 inside the
    # kernels' range.
    ranges = _validate._KERNEL_RANGE | {"float32": (1e-12, 1e12)}
    points = _validate.kernel_points(points, rings, ranges, "{dtype} volume's")
    if method not in ("tetra", "pca"):
        raise ValueError(f"method must be 'tetra' or 'pca', got {method!r}")
    allow_open = _validate.flag("allow_open", allow_open)
    if rings.dim != 3:
        raise ValueError(f"volume needs a closed surface in R^3, but points live in R^{rings.dim}")
    if rings.n_boundary and not allow_open:
        raise ValueError(
            f"volume needs a closed surface, but {rings.n_boundary} rings are open (boundary "
            "points, see rings.boundary); a surface with boundary encloses no volume "
            "(pass allow_open=True if the surface is closed and only a few rings failed)"
        )
    return _volume(points, rings, method)


@functools.partial(jax.jit, static_argnames="method")
def _volume(points: jax.Array, rings: Rings, method: str) -> jax.Array:
    rings = unfolded(rings)
    x = points - jnp.mean(points, axis=0)
    # In float32, in units of a power of two near the size (exact): the tetrahedra of a cloud
    # of size 1e-12 are 1e-40, below float32's normal range, and the volume came out 2.7% low.
    scale = power_of_two(jnp.max(jnp.abs(x))) if x.dtype == jnp.float32 else 1.0
    x = x / scale
    if method == "pca":
        m = mass_matrix(points, rings)
        return jnp.sum(x * (m @ _pca_normals(points, rings))) / 3.0 * scale
    # Coordinate by coordinate, like the kernels of _geometry; the triangle (i, j, k) spans
    # the tetrahedron x_i . (x_j x x_k) / 6 with the centroid, weighted 1/3. (Written as
    # x_i . (e1 x e2) from the shared edges it is 6x faster, but rounds differently, and
    # notebook 03's optimisation, whose closest-pair check sits near its bound, then fails.)
    cols = [x[:, d] for d in range(3)]
    along = [c[rings.fan] for c in cols]  # the corners j and k: slices of the fan
    cross = _cross([a[:, :-1] for a in along], [a[:, 1:] for a in along])
    det = sum(c[:, None] * w for c, w in zip(cols, cross, strict=True))
    return jnp.sum(jnp.where(_parts(points, rings).valid, det, 0.0)) / 18.0 * scale**3


def _cross(a, b):
    """``a x b`` for vectors given as three coordinate arrays each."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
