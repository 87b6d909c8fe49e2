"""Shared fixtures. Every test runs in float64."""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import lmm_jax as lmm  # noqa: E402


@pytest.fixture(scope="session")
def ico10():
    points = lmm.icosphere(10)
    return points, lmm.build_rings(points)


@pytest.fixture(scope="session")
def ellipsoid():
    """A random ellipsoid cloud, closed, with generic (non-symmetric) geometry."""
    points = lmm.random_ellipsoid(600, axes=(1.0, 0.8, 0.6), seed=11)
    return points, lmm.build_rings(points)


@pytest.fixture(scope="session")
def plane():
    """A 30 x 30 grid on the unit square in R^3 (open: 116 boundary points)."""
    points = lmm.planar_grid(30, dim=3)
    return points, lmm.build_rings(points)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def twist():
    """``twist(points, turns)``: ``points`` twisted about the z axis by ``turns`` radians per
    unit height (a motion that keeps a sphere on itself, for reused rings)."""

    def twisted(points, turns):
        c, s = np.cos(turns * points[:, 2]), np.sin(turns * points[:, 2])
        x, y = points[:, 0], points[:, 1]
        return np.stack([c * x - s * y, s * x + c * y, points[:, 2]], axis=1)

    return twisted
