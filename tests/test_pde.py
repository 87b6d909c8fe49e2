"""Poisson and heat flow against spherical harmonics; implicit gradients against differences."""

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
    assert np.linalg.norm(u - y2 / 6) / np.linalg.norm(y2 / 6) < 0.01
    assert abs(float(lmm.integrate(points, rings, u))) < 1e-9  # zero mean


def test_heat_spherical_harmonic(sphere):
    points, rings = sphere
    y1 = points[:, 0]
    u = np.asarray(lmm.heat(points, rings, y1, 0.2, steps=40))
    exact = np.exp(-2 * 0.2) * y1
    assert np.linalg.norm(u - exact) / np.linalg.norm(exact) < 0.01
    # Heat flow conserves the integral (Neumann / closed).
    assert float(lmm.integrate(points, rings, u)) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("which", ["poisson_points", "poisson_f", "heat_points", "heat_t"])
def test_gradients(ellipsoid, rng, which):
    points, rings = ellipsoid
    f = points[:, 0] ** 2 + 0.3 * points[:, 1]
    funs = {
        "poisson_points": (lambda p: lmm.poisson(p, rings, f, tol=1e-13)[7], points),
        "poisson_f": (lambda g: lmm.poisson(points, rings, g, tol=1e-13)[7], f),
        "heat_points": (lambda p: lmm.heat(p, rings, f, 0.1, steps=3, tol=1e-13)[7], points),
        "heat_t": (lambda t: lmm.heat(points, rings, f, t, steps=3, tol=1e-13)[7], 0.1),
    }
    fun, x = funs[which]
    x = jnp.asarray(x)
    direction = jnp.asarray(rng.standard_normal(x.shape))
    direction = direction / jnp.linalg.norm(direction)
    grad = jax.grad(fun)(x)
    h = 1e-4
    fd = (float(fun(x + h * direction)) - float(fun(x - h * direction))) / (2 * h)
    assert float(jnp.sum(grad * direction)) == pytest.approx(fd, rel=1e-5)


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
