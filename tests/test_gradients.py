"""Gradients with respect to the points: JAX derivatives against central differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

import lmm_jax as lmm


def _check_directional(fun, points, rng, rel=1e-6, h=1e-6):
    """jvp of ``fun`` at ``points`` along a random direction against a central difference."""
    direction = rng.standard_normal(points.shape)
    direction /= np.linalg.norm(direction)
    x = jnp.asarray(points)
    _, tangent = jax.jvp(fun, (x,), (jnp.asarray(direction),))
    fd = (fun(x + h * direction) - fun(x - h * direction)) / (2 * h)
    err = np.linalg.norm(np.asarray(tangent) - np.asarray(fd)) / np.linalg.norm(np.asarray(fd))
    assert err <= rel, err
    # Reverse mode too: the vector-Jacobian product with a random cotangent, against the jvp.
    out, pullback = jax.vjp(fun, x)
    cotangent = jnp.asarray(rng.standard_normal(np.shape(out)))
    (grad,) = pullback(cotangent)
    lhs, rhs = float(jnp.sum(grad * direction)), float(jnp.sum(cotangent * tangent))
    assert lhs == pytest.approx(rhs, rel=1e-12)
    return tangent


@pytest.mark.parametrize(
    "name",
    [
        "area",
        "volume_tetra",
        "volume_pca",
        "integrate",
        "integrate_fg",
        "laplacian",
        "gradient",
        "divergence",
        "mass",
        "mass_lumped",
        "stiffness",
        "stiffness_elements",
    ],
)
def test_jvp_matches_central_differences(ellipsoid, rng, name):
    points, rings = ellipsoid
    f = np.sin(3 * points[:, 0]) + points[:, 1] * points[:, 2]
    funs = {
        "area": lambda p: lmm.area(p, rings),
        "volume_tetra": lambda p: lmm.volume(p, rings),
        "volume_pca": lambda p: lmm.volume(p, rings, method="pca"),
        "integrate": lambda p: lmm.integrate(p, rings, f),
        "integrate_fg": lambda p: lmm.integrate(p, rings, f, f),
        "laplacian": lambda p: lmm.laplacian(p, rings, f),
        "gradient": lambda p: lmm.gradient(p, rings, f),
        "divergence": lambda p: lmm.divergence(p, rings, p * f[:, None]),
        # The matrices' entries as functions of the points, through their products.
        "mass": lambda p: lmm.mass_matrix(p, rings) @ f,
        "mass_lumped": lambda p: lmm.mass_matrix(p, rings, lumped=True) @ f,
        "stiffness": lambda p: lmm.stiffness_matrix(p, rings) @ f,
        "stiffness_elements": lambda p: lmm.stiffness_matrix(p, rings, "elements") @ f,
    }
    _check_directional(funs[name], points, rng)


def test_pca_gradients_on_symmetric_neighbourhoods(rng):
    """On a geodesic sphere most PCA neighbourhoods are symmetric: their covariance's two
    larger eigenvalues coincide. eigh's derivative divides by that zero gap: the gradient of
    volume(method="pca") was NaN at 54 of the 92 points of icosphere(3), though each normal
    (the smallest eigenvalue's vector) is well defined."""
    points = lmm.icosphere(3)
    rings = lmm.build_rings(points)
    g = jax.grad(lambda p: lmm.volume(p, rings, method="pca"))(jnp.asarray(points))
    assert np.isfinite(np.asarray(g)).all()
    _check_directional(lambda p: lmm.volume(p, rings, method="pca"), points, rng)
    w = jnp.asarray(rng.standard_normal(points.shape))
    _check_directional(lambda p: jnp.sum(lmm.pca_normals(p, rings) * w), points, rng)


def test_float32_far_from_unit_scale(ellipsoid):
    """float32 holds 1e-38 .. 3e38: the metric's products (length^4) and the derivatives of
    their inverses (length^-6) left it for a unit cloud measured in micrometres (infinite
    gradients) or scaled by 1e20 (NaN). The geometry is now formed in units of a power of
    two near the edge length, exactly."""
    points, rings = ellipsoid
    f = jnp.asarray(np.sin(3 * points[:, 0]), jnp.float32)
    unit = float(lmm.area(points, rings))
    for scale in (1e-6, 1e11, 1e15):
        p = jnp.asarray(points * scale, jnp.float32)
        assert float(lmm.area(p, rings)) / scale**2 == pytest.approx(unit, rel=1e-5), scale
        # Each loss with its degree in the scale: the float32 gradient, scaled back, is the
        # float64 one of the unit cloud (it was infinite or NaN; finite was all this checked)
        # where its size is a normal float32. Beyond, it is finite: at 1e15 the Laplacian
        # energy's, of degree -3, is near 1e-41 and comes out subnormal or zero.
        for loss, degree in (
            (lambda q: jnp.sum(lmm.laplacian(q, rings, f) * f), -3),
            (lambda q: lmm.triangle_geometry(q, rings).inverse_metric.sum(), -3),
            (lambda q: jnp.sum(f * (lmm.stiffness_matrix(q, rings) @ f)), -1),
        ):
            g64 = np.asarray(jax.grad(loss)(jnp.asarray(points)))
            g32 = np.asarray(jax.grad(loss)(p), np.float64)
            assert np.isfinite(g32).all(), scale
            if 1e-30 < np.abs(g64).max() * scale**degree < 1e30:
                error = np.linalg.norm(g32 / scale**degree - g64) / np.linalg.norm(g64)
                assert error <= 1e-4, (scale, degree, error)
    # Edges of 1e-11: the operators' gradients are near 1e33 there, in range, but the adjoint
    # of their division by the ring area (x / area^2) was not (all infinite).
    scale, w = 1e-10, jnp.asarray(np.cos(points), jnp.float32)
    for loss in (
        lambda q: jnp.sum(lmm.laplacian(q, rings, f) * f),
        lambda q: jnp.sum(lmm.gradient(q, rings, f) * w),
        lambda q: jnp.sum(lmm.divergence(q, rings, w) * f),
    ):
        g32 = np.asarray(jax.grad(loss)(jnp.asarray(points * scale, jnp.float32)), np.float64)
        g64 = np.asarray(jax.grad(loss)(jnp.asarray(points * scale)))
        assert np.linalg.norm(g32 - g64) <= 1e-4 * np.linalg.norm(g64)


def test_float32_gradients_at_a_near_duplicate_point():
    """A point 0.3% of the way to its nearest neighbour, as i.i.d. samples have. Through
    ``a_ii x_i + sum_j a_ij x_j`` the stiffness products' derivatives came out of differences
    of products of the size of x: float32 gradients were 15-31% off float64's here (23 times
    too large at the worst point of a 1500-point cloud); from ``a_ij (x_j - x_i)`` they are
    within 5e-4."""
    points = lmm.random_ellipsoid(400, seed=9)
    nearest = cKDTree(points).query(points[0], k=2)[1][1]
    points = np.vstack([points, points[0] + 0.003 * (points[nearest] - points[0])])
    rings = lmm.build_rings(points)
    f = np.sin(3 * points[:, 0])
    losses = {
        "energy": lambda q, f: jnp.sum(f * (lmm.stiffness_matrix(q, rings, "elements") @ f)),
        "eigenvalue": lambda q, f: lmm.eigs(q, rings, 3)[0][1],
        "poisson": lambda q, f: jnp.sum(lmm.poisson(q, rings, f) ** 2),
        "heat": lambda q, f: jnp.sum(lmm.heat(q, rings, f, 0.05) ** 2),
    }
    for name, loss in losses.items():
        g64, g32 = (
            np.asarray(
                jax.grad(loss)(jnp.asarray(points, dtype), jnp.asarray(f, dtype)), np.float64
            )
            for dtype in (jnp.float64, jnp.float32)
        )
        error = np.linalg.norm(g32 - g64) / np.linalg.norm(g64)
        assert error < 2e-3, (name, error)  # measured 1.3e-5 .. 5e-4


def test_float64_gradients_over_the_documented_range():
    """float64 is not rescaled: the gradients hold over the ranges the README gives (the
    eigenvalues' had been claimed up to 1e75, and were 105% off from 1e52)."""
    points = lmm.random_ellipsoid(400, seed=3)
    rings = lmm.build_rings(points)
    f = jnp.asarray(np.sin(3 * points[:, 0]))
    # Each loss, its degree in the scale, and the scales at the ends of its range (1.5e-70:
    # the cloud's largest coordinate, 0.999, times 1e-70 is below the kernels' range, which
    # is checked under jax.grad as well).
    losses = [
        (lambda q: lmm.area(q, rings), 1, (1.5e-70, 1e75)),
        (lambda q: jnp.sum(f * (lmm.stiffness_matrix(q, rings) @ f)), -1, (1.5e-70, 1e75)),
        (lambda q: jnp.sum(lmm.laplacian(q, rings, f) * f), -3, (1e-50, 1e50)),
        (lambda q: lmm.eigs(q, rings, 5)[0][4], -3, (1e-50, 1e50)),
        (lambda q: lmm.triangle_geometry(q, rings).inverse_metric.sum(), -3, (1e-35, 1e38)),
    ]
    for loss, degree, scales in losses:
        unit = np.asarray(jax.grad(loss)(jnp.asarray(points)))
        for c in scales:
            g = np.asarray(jax.grad(loss)(jnp.asarray(points * c))) / c**degree
            assert np.abs(g - unit).max() <= 1e-9 * np.abs(unit).max(), (degree, c)


def test_grad_agrees_with_jvp_and_is_jittable(ellipsoid, rng):
    points, rings = ellipsoid
    x = jnp.asarray(points)
    g = jax.jit(jax.grad(lmm.area))(x, rings)
    v = jnp.asarray(rng.standard_normal(points.shape))
    _, t = jax.jvp(lambda p: lmm.area(p, rings), (x,), (v,))
    assert float(jnp.sum(g * v)) == pytest.approx(float(t), rel=1e-12)
    # The area gradient of a closed surface is (twice) the mean-curvature normal: it points
    # outward, and translating the cloud does not change the area (the gradients sum to 0).
    assert np.abs(np.asarray(g).sum(axis=0)).max() < 1e-12
    assert np.all(np.einsum("ij,ij->i", np.asarray(g), points) > 0)


def test_grad_with_respect_to_field(ellipsoid):
    points, rings = ellipsoid
    f = jnp.asarray(points[:, 0])
    g = jax.grad(lambda f: lmm.integrate(points, rings, f))(f)
    m = lmm.mass_matrix(points, rings)
    np.testing.assert_allclose(np.asarray(g), np.asarray(m @ jnp.ones_like(f)), rtol=1e-13)


def test_vmap_over_point_batches(ellipsoid):
    points, rings = ellipsoid
    scales = jnp.array([0.5, 1.0, 2.0])
    batch = scales[:, None, None] * jnp.asarray(points)[None]
    areas = jax.vmap(lmm.area, in_axes=(0, None))(batch, rings)
    np.testing.assert_allclose(
        np.asarray(areas), float(lmm.area(points, rings)) * scales**2, rtol=1e-12
    )
    vols = jax.vmap(lambda p: lmm.volume(p, rings))(batch)
    np.testing.assert_allclose(
        np.asarray(vols), float(lmm.volume(points, rings)) * scales**3, rtol=1e-12
    )
    grads = jax.vmap(jax.grad(lmm.area), in_axes=(0, None))(batch, rings)
    unit = np.asarray(jax.grad(lmm.area)(jnp.asarray(points), rings))  # area ~ c^2: grad ~ c
    np.testing.assert_allclose(np.asarray(grads), scales[:, None, None] * unit, rtol=1e-12)


def test_degenerate_geometry_gives_zeros_and_finite_gradients(ellipsoid):
    """Collapse a ring triangle to a segment and a point onto its neighbour: exact zeros in the
    collapsed triangles, finite gradients everywhere (the double where)."""
    points, rings = ellipsoid
    tri = np.asarray(rings.triangles[0, 0])
    moved = points.copy()
    moved[tri[2]] = 0.5 * (moved[tri[0]] + moved[tri[1]])  # collinear triangle
    moved[tri[1]] = moved[tri[0]]  # coincident vertices
    x = jnp.asarray(moved)
    geo = lmm.triangle_geometry(x, rings)
    assert float(geo.area[0, 0]) == 0.0 and not bool(geo.valid[0, 0])
    for fun in (
        lambda p: lmm.area(p, rings),
        lambda p: lmm.volume(p, rings),
        lambda p: jnp.sum(lmm.laplacian(p, rings, p[:, 0])),
        lambda p: jnp.sum(lmm.gradient(p, rings, p[:, 1]) ** 2),
        lambda p: lmm.mass_matrix(p, rings).sum(),
    ):
        value, grad = jax.value_and_grad(fun)(x)
        assert bool(jnp.isfinite(value)) and bool(jnp.isfinite(grad).all())


def test_padding_slots_have_zero_gradient(ellipsoid):
    points, rings = ellipsoid
    geo_grad = jax.grad(lambda p: jnp.sum(lmm.triangle_geometry(p, rings).area))(
        jnp.asarray(points)
    )
    assert bool(jnp.isfinite(geo_grad).all())
    mask = np.asarray(rings.triangle_mask)
    assert (~mask).any(), "the fixture should have padded ring slots"
    area = np.asarray(lmm.triangle_geometry(points, rings).area)
    assert np.all(area[~mask] == 0.0)


def test_fields_differentiated_under_jit_with_the_points_closed_over(ellipsoid):
    """An inverse problem in the data: the points are constants of the traced function. The
    finiteness check of the points (a device reduction of a concrete array) was staged into
    the trace and its bool() raised TracerBoolConversionError."""
    points, rings = ellipsoid
    p = jnp.asarray(points)
    losses = {
        "integrate": lambda f: lmm.integrate(p, rings, f, f),
        "laplacian": lambda f: jnp.sum(lmm.laplacian(p, rings, f) ** 2),
        "gradient": lambda f: jnp.sum(lmm.gradient(p, rings, f) ** 2),
        "poisson": lambda f: jnp.sum(lmm.poisson(p, rings, f) ** 2),
        "heat": lambda f: jnp.sum(lmm.heat(p, rings, f, 0.1) ** 2),
        "mass @ f": lambda f: f @ (lmm.mass_matrix(p, rings) @ f),
    }
    f = p[:, 0] + p[:, 1] ** 2
    for name, loss in losses.items():
        eager = np.asarray(jax.grad(loss)(f))
        traced = jax.jit(jax.grad(loss))(f)
        # Within the CG tolerance (1e-10) where a solve is involved, to rounding otherwise.
        np.testing.assert_allclose(traced, eager, atol=1e-8 * np.abs(eager).max(), err_msg=name)


@pytest.mark.parametrize(
    "name",
    [
        "area",
        "volume",
        "pca_normals",
        "mass_matrix",
        "stiffness_matrix",
        "geometry",
        "gradient",
        "divergence",
        "laplacian",
        "distance",
    ],
)
def test_rings_closed_over_by_jit_stay_opaque(ellipsoid, name):
    """A loss that closes over the rings makes them constants of the caller's program; every
    kernel puts them behind an optimization barrier, so that XLA does not fold the gradient's
    scatters through the constant indices at compile time (seconds at 100k points; see
    "Rings under jit" in the README)."""
    points, rings = ellipsoid
    f = jnp.asarray(points[:, 0])
    kernels = {
        "area": lambda p: lmm.area(p, rings),
        "volume": lambda p: lmm.volume(p, rings),
        "pca_normals": lambda p: lmm.pca_normals(p, rings).sum(),
        "mass_matrix": lambda p: lmm.mass_matrix(p, rings).sum(),
        "stiffness_matrix": lambda p: f @ (lmm.stiffness_matrix(p, rings) @ f),
        "geometry": lambda p: lmm.triangle_geometry(p, rings).area.sum(),
        "gradient": lambda p: lmm.gradient(p, rings, f).sum(),
        "divergence": lambda p: lmm.divergence(p, rings, p).sum(),
        "laplacian": lambda p: lmm.laplacian(p, rings, f).sum(),
        "distance": lambda p: lmm.distance(p, rings, 0).sum(),
    }
    program = str(jax.make_jaxpr(jax.grad(kernels[name]))(jnp.asarray(points)))
    # The distance's custom VJP has a kernel of its own.
    assert program.count("optimization_barrier") >= (2 if name == "distance" else 1)
