"""Invariance: translation, rotation, scale, point order, ambient dimension."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lmm_jax as lmm


def _area_volume(points, **kw):
    rings = lmm.build_rings(points, **kw)
    return float(lmm.area(points, rings)), float(lmm.volume(points, rings))


@pytest.fixture(scope="module")
def reference():
    points = lmm.random_ellipsoid(1500, axes=(1.0, 0.7, 0.5), seed=4)
    return points, _area_volume(points)


def _rotation(rng, dim=3):
    q, r = np.linalg.qr(rng.standard_normal((dim, dim)))
    return q * np.sign(np.diag(r))


@pytest.mark.parametrize("shift", [0.3, 1e3])
def test_translation(reference, rng, shift):
    points, (area, volume) = reference
    moved = points + shift * rng.standard_normal(3)
    a, v = _area_volume(moved)
    assert a == pytest.approx(area, rel=1e-12)
    assert v == pytest.approx(volume, rel=1e-12)


def test_rotation(reference, rng):
    points, (area, volume) = reference
    a, v = _area_volume(points @ _rotation(rng).T)
    assert a == pytest.approx(area, rel=1e-12)
    assert v == pytest.approx(volume, rel=1e-12)


@pytest.mark.parametrize("c", [1e-3, 2.5, 1e4])
def test_scaling(reference, c):
    points, (area, volume) = reference
    a, v = _area_volume(c * points)
    assert a == pytest.approx(c**2 * area, rel=1e-12)
    assert v == pytest.approx(c**3 * volume, rel=1e-12)


def test_point_order(reference, rng):
    points, (area, volume) = reference
    perm = rng.permutation(len(points))
    rings = lmm.build_rings(points[perm])
    assert float(lmm.area(points[perm], rings)) == pytest.approx(area, rel=1e-12)
    assert float(lmm.volume(points[perm], rings)) == pytest.approx(volume, rel=1e-12)
    # Pointwise results follow the permutation.
    base = lmm.build_rings(points)
    lap = np.asarray(lmm.laplacian(points, base, points[:, 0]))
    lap_p = np.asarray(lmm.laplacian(points[perm], rings, points[perm, 0]))
    np.testing.assert_allclose(lap_p, lap[perm], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("grid", ["icosphere", "planar", "flat_torus"])
def test_rigid_motions_keep_a_grids_rings(grid, rng):
    """Cocircular ties are decided by index, not by coordinates: a rotation, a translation
    by 1e3 and a scaling keep the triangles of a regular grid's rings, and so its area."""
    points = {
        "icosphere": lambda: lmm.icosphere(6),
        "planar": lambda: lmm.planar_grid(20),
        "flat_torus": lambda: lmm.flat_torus(20),
    }[grid]()
    rings = lmm.build_rings(points)
    area = float(lmm.area(points, rings))
    moved = 2.5 * points @ _rotation(rng, points.shape[1]).T + 1e3 * rng.standard_normal(
        points.shape[1]
    )
    moved_rings = lmm.build_rings(moved)

    def triangles(r):  # each ring's triangles, whichever it starts with
        tri, mask = np.asarray(r.triangles), np.asarray(r.triangle_mask)
        return {(i, *sorted(t[1:])) for i in range(len(tri)) for t in tri[i][mask[i]]}

    assert triangles(moved_rings) == triangles(rings)
    assert float(lmm.area(moved, moved_rings)) == pytest.approx(2.5**2 * area, rel=1e-12)


def test_point_order_on_cocircular_grid(rng):
    """Ties are decided by index, so the triangulation may change, but not the area."""
    points = lmm.flat_torus(32)
    perm = rng.permutation(len(points))
    a0 = float(lmm.area(points, lmm.build_rings(points)))
    a1 = float(lmm.area(points[perm], lmm.build_rings(points[perm])))
    assert a1 == pytest.approx(a0, rel=1e-12)


@pytest.mark.parametrize("dim", [4, 7])
def test_ambient_dimension(reference, dim):
    points, (area, _) = reference
    high = lmm.embed(points, dim, seed=dim)
    rings = lmm.build_rings(high)
    assert float(lmm.area(high, rings)) == pytest.approx(area, rel=1e-12)
    low_rings = lmm.build_rings(points)
    f = points[:, 0] * points[:, 1]
    np.testing.assert_allclose(
        np.asarray(lmm.laplacian(high, rings, f)),
        np.asarray(lmm.laplacian(points, low_rings, f)),
        rtol=1e-9,
        atol=1e-9,
    )
    with pytest.raises(ValueError, match="R\\^3"):
        lmm.volume(high, rings)


def test_float32(reference):
    points, (area, volume) = reference
    p32 = points.astype(np.float32)
    rings = lmm.build_rings(p32)
    a = lmm.area(p32, rings)
    assert a.dtype == np.float32
    assert float(a) == pytest.approx(area, rel=1e-5)
    assert float(lmm.volume(p32, rings)) == pytest.approx(volume, rel=1e-5)
    values, vectors = lmm.eigs(p32, rings, 4)
    assert values.dtype == vectors.dtype == np.float32
    base = np.asarray(lmm.eigs(points, lmm.build_rings(points), 4)[0])
    np.testing.assert_allclose(np.asarray(values)[1:], base[1:], rtol=1e-4)
    u = lmm.poisson(p32, rings, p32[:, 0])  # float32 default tolerance converges
    assert u.dtype == np.float32
    u64 = np.asarray(lmm.poisson(points, lmm.build_rings(points), points[:, 0]))
    assert np.linalg.norm(np.asarray(u) - u64) <= 1e-4 * np.linalg.norm(u64)


def test_given_normals_move_with_the_points(reference, rng):
    # Rotating points and normals together, permuting both, or rescaling the normals changes
    # nothing. (On the 0.05-thin pancake of test_accuracy, rounding decides a few rim rings
    # differently after a rotation, with or without normals: 5e-5 of the area.)
    points = reference[0]
    normals = points / np.array([1.0, 0.7, 0.5]) ** 2
    area, volume = _area_volume(points, normals=normals)
    q = _rotation(rng)
    perm = rng.permutation(len(points))
    for moved, turned in (
        (points @ q.T, normals @ q.T),
        (points[perm], normals[perm]),
        (points, normals * rng.uniform(0.1, 10.0, (len(points), 1))),
    ):
        a, v = _area_volume(moved, normals=turned)
        assert a == pytest.approx(area, rel=1e-6)
        assert v == pytest.approx(volume, rel=1e-6)


def test_ring_quality_is_invariant_and_traceable(reference, rng, twist):
    """The counts of moved rings do not change under rigid motions, scaling, an embedding in
    R^7 or float32, and are the same under jit and vmap."""
    points = reference[0]
    rings = lmm.build_rings(points)
    twisted = twist(points, 2.0)
    base = lmm.ring_quality(twisted, rings)
    assert int(base.non_delaunay.sum()) > 0.1 * int(base.edges.sum())  # measured 18%
    moved = 3.7 * twisted @ _rotation(rng).T + 1e3 * rng.standard_normal(3)
    for q in (
        lmm.ring_quality(moved, rings),
        lmm.ring_quality(
            lmm.embed(twisted, 7, seed=2), lmm.build_rings(lmm.embed(points, 7, seed=2))
        ),
        jax.jit(lmm.ring_quality)(twisted, rings),
    ):
        for a, b in zip(q, base, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    batch = jax.vmap(lmm.ring_quality, in_axes=(0, None))(jnp.stack([points, twisted]), rings)
    for row, q in enumerate((lmm.ring_quality(points, rings), base)):
        np.testing.assert_array_equal(
            np.asarray(batch.non_delaunay[row]), np.asarray(q.non_delaunay)
        )
    # float32: a near-tie or two may fall the other way (none here).
    q32 = lmm.ring_quality(twisted.astype(np.float32), rings)
    assert abs(int(q32.non_delaunay.sum()) - int(base.non_delaunay.sum())) <= 2
    assert q32.folded.dtype == np.int32
    # NaN coordinates under jit (not inspected there) count against the rings, never for them.
    bad = twisted.copy()
    bad[0] = np.nan
    assert int(jax.jit(lmm.ring_quality)(bad, rings).folded[0]) > 0
