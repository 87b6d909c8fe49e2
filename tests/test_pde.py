"""Poisson and heat flow against spherical harmonics; implicit gradients against differences."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lmm_jax as lmm


@pytest.fixture(scope="module")
def sphere():
    points = lmm.icosphere(14)
    return points, lmm.build_rings(points)


def test_poisson_spherical_harmonic(sphere):
    points, rings = sphere
    y2 = 3 * points[:, 2] ** 2 - 1  # Delta Y_2 = -6 Y_2
    u = np.asarray(lmm.poisson(points, rings, y2 + 5.0))  # the mean is removed
    assert np.linalg.norm(u - y2 / 6) / np.linalg.norm(y2 / 6) < 0.006  # measured 0.38%
    assert abs(float(lmm.integrate(points, rings, u))) < 1e-9  # zero mean


def test_heat_spherical_harmonic(sphere):
    points, rings = sphere
    y1 = points[:, 0]
    u = np.asarray(lmm.heat(points, rings, y1, 0.2, steps=40))
    exact = np.exp(-2 * 0.2) * y1
    assert np.linalg.norm(u - exact) / np.linalg.norm(exact) < 0.003  # measured 0.12%
    # Heat flow conserves the integral (Neumann / closed).
    assert float(lmm.integrate(points, rings, u)) == pytest.approx(0.0, abs=1e-9)


def test_heat_tends_to_the_mean(ellipsoid):
    # A long time gives the M-weighted mean of u0 (which the flow keeps). Before the mean was
    # split off, (M + dt S) lost M in rounding: t = 1e16 gave a constant 0.41 for a mean of
    # 0, t = 1e100 -16.6 (outside the data's range) and t = 1e200 NaN.
    points, rings = ellipsoid
    u0 = points[:, 0] + 0.3 * points[:, 1] ** 2
    m = lmm.mass_matrix(points, rings)
    mean = float(jnp.dot(m @ jnp.ones(len(points)), u0) / m.sum())
    spread = float(np.ptp(u0))
    previous = np.inf
    for t in (1.0, 10.0, 1e3, 1e16, 1e100, 1e300):
        u = np.asarray(lmm.heat(points, rings, u0, t))
        assert np.isfinite(u).all(), t
        off = np.abs(u - mean).max()
        assert off <= previous * (1 + 1e-9) and off < 1.01 * spread, t
        previous = off
    assert previous < 1e-12 * spread
    # t = 10 with one step is (M + 10 S)^(-1) M u0: the mean plus a rest that S's smallest
    # nonzero eigenvalue (about 2 on this ellipsoid) shrinks by a factor of 20 or more.
    u10 = np.asarray(lmm.heat(points, rings, u0, 10.0))
    assert np.abs(u10 - mean).max() < 0.1 * np.abs(u0 - mean).max()


@pytest.mark.parametrize(
    "dtype, scale",
    [(np.float64, 1e-8), (np.float64, 1e17), (np.float64, 1e30), (np.float64, 1e60)]
    + [(np.float32, 1e-3), (np.float32, 1e8), (np.float32, 1e10)],
)
def test_scale_covariance(ellipsoid, dtype, scale):
    """Poisson scales as length^2 (S is scale-free, M scales as length^2), heat keeps its
    values when time scales as length^2. Poisson's rank-one term was of M's scale: |u| came
    out 45 times too large at coordinates of 1e17, NaN at 1e20. CG in M's units overflowed:
    in float32 Poisson gave zeros at 1e10 and heat NaN at 1e8, in float64 heat NaN at 1e60."""
    points, rings = ellipsoid
    f = np.cos(2 * points[:, 0]) + points[:, 2]
    p, g = (points * scale).astype(dtype), f.astype(dtype)
    rtol = 1e-8 if dtype == np.float64 else 1e-4
    for name, unit, scaled in [
        ("poisson", lmm.poisson(points, rings, f), lmm.poisson(p, rings, g) / scale**2),
        ("heat", lmm.heat(points, rings, f, 0.05), lmm.heat(p, rings, g, 0.05 * scale**2)),
        ("heat, t fixed", lmm.heat(points, rings, f, 0.05 / scale**2), lmm.heat(p, rings, g, 0.05)),
    ]:
        unit = np.asarray(unit)
        np.testing.assert_allclose(scaled, unit, atol=rtol * np.abs(unit).max(), err_msg=name)


@pytest.mark.parametrize(
    "dtype, scale",
    [(np.float64, 1e160), (np.float64, 1e-160), (np.float32, 1e20), (np.float32, 1e-20)],
)
def test_field_scale(ellipsoid, dtype, scale):
    """Both solutions are linear in the data. CG's squared residual norm overflowed or
    underflowed beyond fields of about 1e155 / 1e-155 in float64, 1e19 / 1e-19 in float32:
    it stopped at once and returned its start (Poisson all zeros, heat 33-38% off)."""
    points, rings = ellipsoid
    p = points.astype(dtype)
    f = np.cos(2 * points[:, 0]) + points[:, 2]
    # f * scale is rounded, so CG's path moves: within its own tolerance (1e-10 in float64,
    # measured 3.7e-11 at 1e160; 1e-5 in float32).
    tol = 1e-10 if dtype == np.float64 else 1e-5
    for name, solve in {
        "poisson": lambda g: lmm.poisson(p, rings, g),
        "heat": lambda g: lmm.heat(p, rings, g, 0.05, steps=2),
    }.items():
        unit = np.asarray(solve(f.astype(dtype)), np.float64)
        scaled = np.asarray(solve((f * scale).astype(dtype)), np.float64) / scale
        atol = tol * np.abs(unit).max()
        np.testing.assert_allclose(scaled, unit, rtol=0, atol=atol, err_msg=name)


def test_collapsed_rings(ellipsoid):
    """A ring collapsed onto its centre leaves zero rows in S and M: the values were finite
    but every gradient entry NaN (the adjoint solve of a singular system)."""
    points, rings = ellipsoid
    f = np.cos(2 * points[:, 0]) + points[:, 2]
    i = 5
    ring = np.asarray(rings.neighbors)[i][np.asarray(rings.neighbor_mask)[i]]
    collapsed = jnp.asarray(points).at[ring].set(points[i])
    for name, solve in {
        "poisson": lambda p: lmm.poisson(p, rings, f),
        "heat": lambda p: lmm.heat(p, rings, f, 0.01, steps=3),
    }.items():
        assert np.isfinite(np.asarray(solve(collapsed))).all(), name
        g = jax.grad(lambda p, solve=solve: jnp.sum(solve(p) * f))(collapsed)
        assert np.isfinite(np.asarray(g)).all(), name


def test_nan_data_give_nan_not_a_finite_answer(ellipsoid):
    # Concrete NaN are refused on entry; traced ones (inside jit) must come out NaN. CG
    # stops at once on a NaN residual and returned its start: zeros for Poisson.
    points, rings = ellipsoid
    f = np.array(points[:, 0])
    f[5] = np.nan
    for call in (
        lambda: lmm.poisson(points, rings, f),
        lambda: lmm.heat(points, rings, f, 0.1),
        lambda: lmm.integrate(points, rings, f),
        lambda: lmm.laplacian(points, rings, f),
        lambda: lmm.gradient(points, rings, f),
    ):
        with pytest.raises(ValueError, match=r"contains NaN or infinite values .*first: 5"):
            call()
    bad = np.array(points)
    bad[7, 1] = np.nan
    z = points[:, 2]
    traced = {
        "poisson": jax.jit(lambda p: lmm.poisson(p, rings, z)),
        "heat": jax.jit(lambda p: lmm.heat(p, rings, z, 0.1)),
        "area": jax.jit(lambda p: lmm.area(p, rings)),
        "mass": jax.jit(lambda p: lmm.mass_matrix(p, rings).sum()),
        "eigs": jax.jit(lambda p: lmm.eigs(p, rings, 4)[0]),
        "eigs jax-dense": jax.jit(lambda p: lmm.eigs(p, rings, 4, method="jax-dense")[0]),
        "eigs sparse": jax.jit(lambda p: lmm.eigs(p, rings, 4, method="sparse")[0]),
    }
    for name, fn in traced.items():
        assert np.isfinite(np.asarray(fn(points))).all(), name
        assert np.isnan(np.asarray(fn(bad))).all(), name  # jax-dense had finite ones
    poisson_f = jax.jit(lambda g: lmm.poisson(points, rings, g))
    assert np.isnan(np.asarray(poisson_f(f))).all()


def test_traced_time_not_positive_gives_nan(ellipsoid):
    # Eager calls refuse t <= 0; under jit t = -0.1 anti-diffused (finite values beyond u0's
    # range: max |u| 1.26 for max |u0| 1 on a 300-point sphere) and t = 0 gave u0 back.
    points, rings = ellipsoid
    z = points[:, 2]
    heat = jax.jit(lambda t: lmm.heat(points, rings, z, t))
    assert np.isfinite(np.asarray(heat(0.1))).all()
    for t in (-0.1, 0.0, -np.inf, np.inf, np.nan):
        assert np.isnan(np.asarray(heat(t))).all(), t


@pytest.mark.parametrize(
    "which", ["poisson_points", "poisson_f", "heat_points", "heat_t", "heat_u0"]
)
def test_gradients(ellipsoid, rng, which):
    points, rings = ellipsoid
    f = points[:, 0] ** 2 + 0.3 * points[:, 1]
    funs = {
        "poisson_points": (lambda p: lmm.poisson(p, rings, f, tol=1e-13)[7], points),
        "poisson_f": (lambda g: lmm.poisson(points, rings, g, tol=1e-13)[7], f),
        "heat_points": (lambda p: lmm.heat(p, rings, f, 0.1, steps=3, tol=1e-13)[7], points),
        "heat_t": (lambda t: lmm.heat(points, rings, f, t, steps=3, tol=1e-13)[7], 0.1),
        "heat_u0": (lambda u: lmm.heat(points, rings, u, 0.1, steps=3, tol=1e-13)[7], f),
    }
    fun, x = funs[which]
    x = jnp.asarray(x)
    direction = jnp.asarray(rng.standard_normal(x.shape))
    direction = direction / jnp.linalg.norm(direction)
    grad = jax.grad(fun)(x)
    h = 1e-4
    fd = (float(fun(x + h * direction)) - float(fun(x - h * direction))) / (2 * h)
    assert float(jnp.sum(grad * direction)) == pytest.approx(fd, rel=1e-5)


def test_heat_gradient_at_any_field_scale(ellipsoid):
    """Heat is linear in u0, so its gradient in u0 is the same at any u0. The adjoint solve
    started where the forward one did (at u0's scale, not the cotangent's): in float32 the
    gradient came out 1.2% off for fields of 1e3, and off by 29 times its size at 1e6."""
    points, rings = ellipsoid
    p = points.astype(np.float32)
    f = (np.cos(2 * points[:, 0]) + points[:, 2]).astype(np.float32)
    grad = jax.jit(jax.grad(lambda u: lmm.heat(p, rings, u, 0.1, steps=2)[7]))
    unit = np.asarray(grad(f))
    for scale in (1e-3, 1e3, 1e6):
        np.testing.assert_allclose(grad(f * scale), unit, rtol=0, atol=1e-6 * np.abs(unit).max())


def test_gradients_at_any_loss_and_coordinate_scale(ellipsoid):
    """The adjoint solves see the cotangent, of the loss's scale times the solution's. Their
    squared norm overflowed in float32 for a loss of 1e20, or for points of 1e10 (where the
    mass matrix is 1e20): CG returned its zero start, so Poisson's gradients were exactly
    zero and heat's 3.3 times too large, of the wrong sign. They now iterate in units of a
    power of two near the right-hand side."""
    points, rings = ellipsoid
    f = (np.cos(2 * points[:, 0]) + points[:, 2]).astype(np.float32)
    losses = {
        "poisson": lambda p, c: c * jnp.sum(lmm.poisson(p, rings, f) * f),
        "heat": lambda p, c: c * jnp.sum(lmm.heat(p, rings, f, 0.1) * f),
    }
    for name, loss in losses.items():
        unit = np.asarray(jax.grad(loss)(jnp.asarray(points, jnp.float32), 1.0), np.float64)
        for c in (1e20, 1e-25):
            g = np.asarray(jax.grad(loss)(jnp.asarray(points, jnp.float32), c), np.float64)
            assert np.linalg.norm(g / c - unit) <= 1e-3 * np.linalg.norm(unit), (name, c)
    # Poisson's solution scales as length^2, so its gradient as length.
    loss = losses["poisson"]
    unit = np.asarray(jax.grad(loss)(jnp.asarray(points, jnp.float32), 1.0), np.float64)
    for scale in (1e10, 1e-9):
        p = jnp.asarray(points * scale, jnp.float32)
        g = np.asarray(jax.grad(loss)(p, 1.0), np.float64) / scale
        assert np.linalg.norm(g - unit) <= 1e-3 * np.linalg.norm(unit), scale


def test_unconverged_solve_warns(ellipsoid):
    # maxiter=1 returned results 94% (Poisson) and 30% (heat) off on a 300-point sphere,
    # without a word.
    points, rings = ellipsoid
    f = np.cos(2 * points[:, 0]) + points[:, 2]
    stopped = r"conjugate gradients stopped at maxiter=1 before reaching tol=1e-10"
    with pytest.warns(RuntimeWarning, match=rf"poisson: {stopped} \(relative residual \d"):
        lmm.poisson(points, rings, f, maxiter=1)
    with pytest.warns(RuntimeWarning, match=rf"heat: {stopped} in 3 of 3 solves"):
        lmm.heat(points, rings, f, 0.05, steps=3, maxiter=1)
    with pytest.warns(RuntimeWarning, match=rf"poisson: {stopped}"):  # a callback under jit
        jax.block_until_ready(jax.jit(lambda g: lmm.poisson(points, rings, g, maxiter=1))(f))
        jax.effects_barrier()
    with warnings.catch_warnings():  # converged: silent (compiled in test_scale_covariance)
        warnings.simplefilter("error")
        lmm.poisson(points, rings, f)
        lmm.heat(points, rings, f, 0.05)


def test_bad_arguments(ellipsoid):
    points, rings = ellipsoid
    with pytest.raises(ValueError, match="f must have shape"):
        lmm.poisson(points, rings, np.ones((600, 2)))
    with pytest.raises(ValueError, match="t must be positive"):
        lmm.heat(points, rings, points[:, 0], 0.0)
    with pytest.raises(TypeError, match="steps must be an integer"):
        lmm.heat(points, rings, points[:, 0], 0.1, steps=2.0)
    with pytest.raises(ValueError, match="tol"):
        lmm.poisson(points, rings, points[:, 0], tol=0.0)
    for t, error in ((np.inf, ValueError), (-1.0, ValueError), ("0.1", TypeError)):
        with pytest.raises(error, match="t must be"):
            lmm.heat(points, rings, points[:, 0], t)
    # Positive and finite, but zero or inf in the points' dtype, or subnormal (which XLA's
    # CPU flushes to zero): these gave NaN everywhere.
    p32 = np.float32(points)
    for cloud, t in ((points, 1e-310), (points, 5e-324), (p32, 1e-39), (p32, 1e39)):
        with pytest.raises(ValueError, match="t must be positive and finite in the points'"):
            lmm.heat(cloud, rings, cloud[:, 0], t)
    for t in (True, None, 1j, [0.1]):
        with pytest.raises(TypeError, match="t must be a real number"):
            lmm.heat(points, rings, points[:, 0], t)
    # An integer time under jit, as it is eagerly (it was refused as "not a real scalar").
    traced = jax.jit(lambda t: lmm.heat(points, rings, points[:, 0], t))(1)
    np.testing.assert_allclose(traced, lmm.heat(points, rings, points[:, 0], 1.0), rtol=1e-12)
    with pytest.raises(TypeError, match="t must be a real scalar"):
        jax.jit(lambda t: lmm.heat(points, rings, points[:, 0], t))(True)
    with pytest.raises(TypeError, match="tol must be a real number"):
        lmm.poisson(points, rings, points[:, 0], tol="1e-6")
    for solve in (
        lambda tol: lmm.poisson(points, rings, points[:, 0], tol=tol),
        lambda tol: lmm.heat(points, rings, points[:, 0], 0.1, tol=tol),
    ):
        with pytest.raises(TypeError, match="tol must be a concrete number"):
            jax.jit(solve)(1e-8)
    # A truthy string would silently pick the lumped matrix.
    for call in (
        lambda: lmm.poisson(points, rings, points[:, 0], lumped="False"),
        lambda: lmm.heat(points, rings, points[:, 0], 0.1, lumped=1),
    ):
        with pytest.raises(TypeError, match="lumped must be True or False"):
            call()
