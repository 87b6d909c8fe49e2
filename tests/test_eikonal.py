"""Eikonal distances (eq. 27) and geodesic paths (eq. 28): accuracy against exact distances and
the paper's Table 2, gradients against central differences, invariances, bad input."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

import lmm_jax as lmm

# Paper Table 2, uniform sampling: relative error of the traced pole-to-pole path in R^10.
TABLE2 = {10: 0.0389e-2, 14: 0.0190e-2, 20: 0.0100e-2, 28: 0.0053e-2, 40: 0.0029e-2}


def _path_length(path):
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


@pytest.fixture(scope="module")
def sphere4k():
    points = lmm.random_sphere(4000, seed=1)
    source = int(np.argmax(points[:, 2]))
    exact = np.arccos(np.clip(points @ points[source], -1, 1))
    return points, lmm.build_rings(points), source, exact


@pytest.fixture(scope="module")
def two_spheres():
    a = lmm.random_sphere(300, seed=2)
    points = np.concatenate([a, lmm.random_sphere(300, seed=3) + [5.0, 0, 0]])
    return points, lmm.build_rings(points)


# --- accuracy -----------------------------------------------------------------------------


def test_line_source(plane):
    points, rings = plane
    left = np.flatnonzero(points[:, 0] == 0)
    # The plane wave is exact for a straight front.
    np.testing.assert_allclose(
        lmm.distance(points, rings, left, scheme="planar"), points[:, 0], atol=1e-14
    )
    # The circular wave takes neighbours that see different sources for one virtual source and
    # undershoots, by a first-order amount (measured 0.13 of the spacing at most).
    d = np.asarray(lmm.distance(points, rings, left))
    spacing = 1 / 29
    assert np.all(d <= points[:, 0] + 1e-14)
    assert np.max(points[:, 0] - d) < 0.2 * spacing


def test_circular_update_is_exact_for_a_point_source_on_a_grid(plane):
    points, rings = plane
    centre = int(np.argmin(np.sum((points[:, :2] - 0.5) ** 2, axis=1)))
    exact = np.linalg.norm(points - points[centre], axis=1)
    np.testing.assert_allclose(lmm.distance(points, rings, centre), exact, atol=1e-13)
    # The paper's plane wave overestimates near a point source (first order).
    planar = np.asarray(lmm.distance(points, rings, centre, scheme="planar"))
    assert 0.005 < np.mean(planar - exact) < 0.02


def test_random_sphere_against_arccos(sphere4k):
    points, rings, source, exact = sphere4k
    circular = np.asarray(lmm.distance(points, rings, source))
    planar = np.asarray(lmm.distance(points, rings, source, scheme="planar"))
    # Measured 0.0039 and 0.0212 mean absolute error (spacing ~0.06).
    assert np.mean(np.abs(circular - exact)) < 0.005
    assert 0.015 < np.mean(np.abs(planar - exact)) < 0.025
    assert circular[source] == 0 and np.all(np.isfinite(circular))


def test_error_falls_with_resolution():
    errors = []
    for nu in (8, 16):
        points = lmm.icosphere(nu)
        source = int(np.argmax(points[:, 2]))
        d = np.asarray(lmm.distance(points, lmm.build_rings(points), source))
        errors.append(np.mean(np.abs(d - np.arccos(np.clip(points[:, 2], -1, 1)))))
    assert errors[1] < 0.6 * errors[0], errors


@pytest.mark.parametrize("method", ["fmm", "sweep"])
def test_methods_agree(ellipsoid, method):
    points, rings = ellipsoid
    reference = lmm.distance(points, rings, [0, 7])
    np.testing.assert_allclose(
        lmm.distance(points, rings, [0, 7], method=method), reference, atol=1e-12
    )


def test_several_sources(ellipsoid):
    points, rings = ellipsoid
    one, two = (np.asarray(lmm.distance(points, rings, s)) for s in (0, 300))
    both = np.asarray(lmm.distance(points, rings, [0, 300, 300]))
    assert both[0] == 0 and both[300] == 0
    assert np.all(both <= np.minimum(one, two) + 1e-12)
    # Fronts mix near the bisector, where the circular wave undershoots (measured 0.0014).
    assert np.mean(np.minimum(one, two) - both) < 3e-3
    # Index sources are a mask: their number does not change the shapes, so one compilation.
    from lmm_jax._eikonal import _guarded_solve

    compiled = _guarded_solve._cache_size()
    lmm.distance(points, rings, list(range(7)))
    assert _guarded_solve._cache_size() == compiled


def test_many_sources_give_the_nearest_one(sphere4k):
    """A ring vertex of one source was fixed at its distance to that source although another
    source was nearer: with 50 random sources on 4000 sphere points values came out above
    the nearest source's own map (on 2000 points, twice the exact distance at a point).
    The planar scheme is monotone, so its map is at most the minimum of the single maps;
    the circular wave can rise a little where fronts meet."""
    points, rings, _, _ = sphere4k
    sources = np.random.default_rng(0).choice(len(points), 50, replace=False)
    exact = np.min(np.arccos(np.clip(points @ points[sources].T, -1.0, 1.0)), axis=1)
    for scheme, above in (("planar", 1e-12), ("circular", 0.02)):
        alone = [np.asarray(lmm.distance(points, rings, int(s), scheme=scheme)) for s in sources]
        many = np.asarray(lmm.distance(points, rings, sources, scheme=scheme))
        assert np.max(many - np.min(alone, axis=0)) <= above, scheme
        assert np.max(np.abs(many - exact)) < 0.06, scheme


def test_source_points_on_the_surface(sphere4k, rng):
    points, rings, source, _ = sphere4k
    y = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    d = np.asarray(lmm.distance(points, rings, y))
    exact = np.arccos(np.clip(points @ y, -1, 1))
    assert np.mean(np.abs(d - exact)) < 0.005  # measured 0.0038, as for a source index
    # A source point at a cloud point is that point as a source index.
    np.testing.assert_allclose(
        lmm.distance(points, rings, points[source]), lmm.distance(points, rings, source), atol=1e-13
    )
    # Two source points: no farther than either alone.
    both = np.asarray(lmm.distance(points, rings, np.stack([y, -y])))
    assert np.all(both <= d + 1e-12) and np.all(both <= np.pi / 2 + 0.01)

    x = jnp.asarray(points)
    targets = jnp.array([10, 500, 2000])

    def fun(p):
        return jnp.sum(jax.jit(lambda q: lmm.distance(q, rings, y))(p)[targets])

    grad = jax.grad(fun)(x)
    direction = rng.standard_normal(points.shape)
    fd = (fun(x + 1e-5 * direction) - fun(x - 1e-5 * direction)) / 2e-5
    assert abs(float(jnp.sum(grad * direction)) - float(fd)) <= 1e-4 * abs(float(fd))


def test_source_in_no_other_ring_reaches_the_whole_cloud():
    """On a noisy sphere a few points are in no ring but their own: nothing propagated from
    such a source, and every other distance was inf. Its ring vertices are now seeded."""
    rng = np.random.default_rng(0)
    points = lmm.random_sphere(2000, seed=0) * (1 + 0.02 * rng.standard_normal((2000, 1)))
    rings = lmm.build_rings(points)
    tris = np.asarray(rings.triangles)[np.asarray(rings.triangle_mask)]
    alone = np.setdiff1d(np.arange(2000), tris[:, 1:])
    assert rings.n_components == 1 and alone.size > 0  # the case this test is about
    source = int(alone[0])
    d = np.asarray(lmm.distance(points, rings, source))
    assert np.isfinite(d).all()
    for other in (0, 1, 2):  # symmetric to first order: the distance back to the source
        back = float(lmm.distance(points, rings, other)[source])
        assert d[other] == pytest.approx(back, rel=0.02)


def test_other_component_is_at_infinity(two_spheres):
    points, rings = two_spheres
    assert rings.n_components == 2
    d = np.asarray(lmm.distance(points, rings, 0))
    assert np.all(np.isfinite(d[:300])) and np.all(np.isinf(d[300:]))
    g = jax.grad(lambda p: jnp.sum(jnp.where(jnp.isfinite(d), lmm.distance(p, rings, 0), 0.0)))(
        jnp.asarray(points)
    )
    assert np.all(np.isfinite(g)) and np.all(np.asarray(g)[300:] == 0)


@pytest.mark.parametrize("nu", sorted(TABLE2))
def test_paper_table2_uniform_path_in_r10(nu):
    sphere = lmm.icosphere(nu)
    north, south = int(np.argmax(sphere[:, 2])), int(np.argmin(sphere[:, 2]))
    points = lmm.embed(sphere, 10, seed=nu)
    rings = lmm.build_rings(points)
    path = lmm.geodesic_path(points, rings, lmm.distance(points, rings, north), south)
    np.testing.assert_allclose(path[0], points[south])
    np.testing.assert_allclose(path[-1], points[north])
    # On the sphere: every path point within 1e-4 of the unit sphere around its centre.
    centre = points.mean(axis=0)
    assert np.abs(np.linalg.norm(path - centre, axis=1) - 1).max() < 1e-4
    assert abs(_path_length(path) / np.pi - 1) < TABLE2[nu]  # measured 0.001% ... 0.0023%


def test_random_sphere_path_in_r10_within_a_tenth_of_a_percent():
    sphere = np.vstack([lmm.random_sphere(16002, seed=0), [[0, 0, 1], [0, 0, -1]]])
    points = lmm.embed(sphere, 10, seed=0)
    rings = lmm.build_rings(points)
    d = lmm.distance(points, rings, 16002)
    length = _path_length(lmm.geodesic_path(points, rings, d, 16003))
    assert abs(length / np.pi - 1) < 1e-3  # measured 0.0069%, 0.0138%, 0.0327% (seeds 0, 1, 2)


def test_path_from_the_cut_locus_of_a_real_shape():
    # Spot's tail tip and the bottom of a hoof: the start lies on the shape's symmetry plane,
    # a ridge of the distance map that a path following the fitted gradient would ride.
    points = lmm.spot()
    rings = lmm.build_rings(points)
    source, start = int(np.argmin(points[:, 2])), int(np.argmax(points[:, 2]))
    d = lmm.distance(points, rings, source)
    path = lmm.geodesic_path(points, rings, d, start)
    # The exact polyhedral geodesic on spot's mesh is 2.0116 (libigl's exact_geodesic); the
    # path measured 0.12% longer.
    assert abs(_path_length(path) / 2.0116 - 1) < 0.005
    # Steps of the given length, the last (to the source) at most the mean ring edge h.
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps[:-1].max() < 1.2 * np.median(steps) and steps[-1] <= 2.0 * np.median(steps)


def test_path_converges_with_the_step_near_a_thin_part():
    # Spot's head top (2878), whose far face lies 0.03-0.05 away, within the fits: heading
    # straight for the source in tilted charts made the path from 2874 5.4% long at the
    # default step, 22-25% at a quarter to a tenth of it, and at a twentieth it never arrived.
    points = lmm.spot()
    rings = lmm.build_rings(points)
    d = lmm.distance(points, rings, 2878)
    h = 0.04758  # the mean ring edge
    exact = 0.21310  # the polyhedral geodesic on spot's mesh (libigl's exact_geodesic)
    for step in (0.5 * h, 0.25 * h, 0.1 * h, 0.05 * h):
        length = _path_length(lmm.geodesic_path(points, rings, d, 2874, step=step))
        assert abs(length / exact - 1) < 0.035, step  # measured 3.0%, 2.5%, 1.1%, 1.3%


def test_path_leaves_a_ridge_it_runs_into():
    # From 98 back to 1624 on spot the path ran along a ridge of the distance map (its fit's
    # gradient below 0.9 for 50 steps) and came out 10.3% long; the distance map there is
    # 0.4% long.
    points = lmm.spot()
    rings = lmm.build_rings(points)
    path = lmm.geodesic_path(points, rings, lmm.distance(points, rings, 1624), 98)
    exact = 1.674868  # the polyhedral geodesic on spot's mesh (libigl's exact_geodesic)
    assert abs(_path_length(path) / exact - 1) < 0.02  # measured 1.0%


def test_path_does_not_follow_a_wild_surface_fit():
    # From 339 back to 858 on spot a quadratic surface fit threw one step 0.11 off the
    # surface (the spacing is 0.048), and the path came out 22% long.
    points = lmm.spot()
    rings = lmm.build_rings(points)
    path = lmm.geodesic_path(points, rings, lmm.distance(points, rings, 858), 339)
    exact = 0.846101  # the polyhedral geodesic on spot's mesh (libigl's exact_geodesic)
    assert abs(_path_length(path) / exact - 1) < 0.01  # measured 0.33%
    off = cKDTree(points).query(path)[0]
    assert off.max() < 0.048


def test_path_near_a_touching_sphere_stays_on_its_own():
    """Two unit spheres 0.04 apart (3000 points each, spacing 0.065): near the contact the
    fits took in points of the other sphere, and from near the contact towards sources on the
    first sphere the paths came out 9.8% and 15.2% long (the distance map itself is within
    0.9%). Taking back the steps that climbed the distance map onto the other sphere brought
    them to 3.2% and 9.0%; leaving the other sphere's points, which face the path's across
    the gap, out of the fits to 0.0% and 0.8%."""
    a = lmm.random_sphere(3000, seed=1)
    points = np.concatenate([a, lmm.random_sphere(3000, seed=2) + [2.04, 0, 0]])
    rings = lmm.build_rings(points)
    cases = (((0, 1, 0), (1, -0.1, 0.1), 0.005), ((0, 0, -1), (1, 0.05, 0.2), 0.015))
    for source, start, tol in cases:  # measured 0.00% and 0.76%
        s, t = (int(np.argmax(a @ (np.array(v) / np.linalg.norm(v)))) for v in (source, start))
        path = lmm.geodesic_path(points, rings, lmm.distance(points, rings, s), t)
        exact = np.arccos(a[s] @ a[t])
        assert abs(_path_length(path) / exact - 1) < tol
        # On the first sphere throughout: within a spacing of it.
        assert np.abs(np.linalg.norm(path, axis=1) - 1).max() < 0.065


def test_way_down_the_rings(ico10):
    # Where the fits lead nowhere the path goes down the rings: each step to a ring neighbour
    # of less distance, to the source if asked, and no further than a local minimum.
    from lmm_jax._geodesics import _down_the_rings

    points, rings = ico10
    d = np.asarray(lmm.distance(points, rings, 0))
    nbrs, nmask = np.asarray(rings.neighbors), np.asarray(rings.neighbor_mask)
    start = int(np.argmax(d))
    down = _down_the_rings(d, nbrs, nmask, start, np.inf)
    assert down[-1] == 0 and np.all(np.diff(d[[start, *down]]) < 0)
    assert all(j in nbrs[i][nmask[i]] for i, j in zip([start, *down[:-1]], down, strict=True))
    assert d[_down_the_rings(d, nbrs, nmask, start, 0.5)[-1]] <= d[start] - 0.5
    flat = np.maximum(d, d[down[3]])  # no way down from there: it ends
    assert _down_the_rings(flat, nbrs, nmask, start, np.inf) == down[:4]


def test_path_scales_with_the_cloud(ico10):
    # The fits were made in the caller's units, where their quadratic terms left lstsq's
    # range: the pole-to-pole path was 46% long at a scale of 1e8 and 0.3% short at 1e-8
    # (0.015% at 1).
    points, rings = ico10
    north, south = int(np.argmax(points[:, 2])), int(np.argmin(points[:, 2]))
    d = lmm.distance(points, rings, north)
    expected = lmm.geodesic_path(points, rings, d, south)
    for c in (1e-8, 2.0**30, 1e8, 1e-60):
        path = lmm.geodesic_path(points * c, rings, d * c, south)
        np.testing.assert_allclose(path / c, expected, rtol=1e-12, atol=1e-12)


def test_path_from_a_point_off_the_cloud(ico10):
    points, rings = ico10
    d = lmm.distance(points, rings, int(np.argmax(points[:, 2])))
    start = np.array([1.0, 0.0, 0.0])
    path = lmm.geodesic_path(points, rings, d, start)
    assert abs(_path_length(path) - np.pi / 2) < 2e-3 * np.pi / 2


def test_path_to_a_source_point_between_cloud_points(sphere4k):
    """A map from a source point off the cloud has no zeros: ``sources=`` says where the path
    ends (it had been refused as having no source)."""
    points, rings, _, _ = sphere4k
    source = points[0] + points[int(rings.neighbors[0, 0])]
    source /= np.linalg.norm(source)
    d = lmm.distance(points, rings, source)
    assert np.count_nonzero(np.asarray(d) == 0) == 0
    with pytest.raises(ValueError, match="no zeros.*pass them as sources="):
        lmm.geodesic_path(points, rings, d, 200)
    path = lmm.geodesic_path(points, rings, d, 200, sources=source)
    exact = np.arccos(np.clip(source @ points[200], -1, 1))
    assert np.array_equal(path[-1], source)
    assert abs(_path_length(path) - exact) < 2e-3 * exact
    # Point indices as source: the same path as from the map's zeros.
    d0 = lmm.distance(points, rings, 7)
    assert np.array_equal(
        lmm.geodesic_path(points, rings, d0, 200, sources=7),
        lmm.geodesic_path(points, rings, d0, 200),
    )


def test_path_where_points_were_moved_onto_each_other(ellipsoid):
    """Ring neighbours moved onto each other (as an optimisation can): their edge has no
    length, and the check of the map's units had got 0 / 0 and refused it."""
    points, rings = ellipsoid
    moved = points.copy()
    moved[5] = moved[int(rings.neighbors[5, 0])]
    d = np.asarray(lmm.distance(moved, rings, 0))
    path = lmm.geodesic_path(moved, rings, d, 100)
    assert np.isfinite(path).all() and abs(_path_length(path) - d[100]) < 0.05 * d[100]


# --- gradients ----------------------------------------------------------------------------


@pytest.mark.parametrize("scheme", ["circular", "planar"])
def test_gradient_matches_central_differences(ellipsoid, rng, scheme):
    points, rings = ellipsoid
    x = jnp.asarray(points)
    targets = jnp.array([5, 150, 420, 599])

    def fun(p):
        return jnp.sum(lmm.distance(p, rings, [0, 300], scheme=scheme)[targets])

    grad = jax.jit(jax.grad(fun))(x)
    assert np.all(np.isfinite(grad))
    direction = rng.standard_normal(points.shape)
    h = 1e-5
    fd = (fun(x + h * direction) - fun(x - h * direction)) / (2 * h)
    assert abs(float(jnp.sum(grad * direction)) - float(fd)) <= 1e-4 * abs(float(fd))


def test_gradient_with_many_sources_matches_central_differences():
    """Where fronts meet, neighbours share values and each one's clamped update from the other
    ties with its own. The adjoint picked those for both: a cycle of the upwind graph that its
    Neumann series never left (4000 iterations here, 100k and 3 minutes at 100k points), and
    the gradient came out of the wrong sign at 21 coordinates (at point 544: 3.97 against
    -3.29 by central differences)."""
    points = np.asarray(lmm.random_sphere(4000, seed=3))
    rings = lmm.build_rings(points)
    weights = np.random.default_rng(0).uniform(0.5, 1.5, len(points))

    def fun(p):
        return jnp.sum(weights * lmm.distance(p, rings, list(range(0, 4000, 80))))

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the adjoint's warning that it did not converge
        grad = np.asarray(jax.grad(fun)(jnp.asarray(points)))
    h = 1e-6
    for i in (544, 2160, 960):  # the worst of the old gradient, and the two largest
        for c in range(3):
            step = np.zeros_like(points)
            step[i, c] = h
            fd = (fun(points + step) - fun(points - step)) / (2 * h)
            assert grad[i, c] == pytest.approx(float(fd), rel=1e-6, abs=1e-6), (i, c)


def test_gradient_under_vmap_is_the_loops_without_warnings(ellipsoid):
    # Under vmap both branches of the adjoint's convergence check run: its warning must still
    # look at the flag (it warned on every batch).
    points, rings = ellipsoid
    x = jnp.asarray(points)
    batch = jnp.stack([x, 1.1 * x, x + 0.01 * jnp.asarray(np.sin(points * 7.0))])

    def grad(p):
        return jax.grad(lambda q: jnp.sum(lmm.distance(q, rings, [0, 300])[::50]))(p)

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        batched = np.asarray(jax.vmap(grad)(batch))
        jax.effects_barrier()
    loop = np.stack([np.asarray(grad(p)) for p in batch])
    np.testing.assert_allclose(batched, loop, rtol=1e-12, atol=1e-12)


def test_gradient_is_finite_everywhere_including_sources(ellipsoid):
    points, rings = ellipsoid
    grad = jax.grad(lambda p: jnp.sum(lmm.distance(p, rings, [0, 1])))(jnp.asarray(points))
    assert np.all(np.isfinite(grad))
    assert np.linalg.norm(grad[0]) > 0  # moving a source moves every distance to it
    # The distance of a source to itself is a constant.
    at_source = jax.grad(lambda p: lmm.distance(p, rings, 0)[0])(jnp.asarray(points))
    assert np.all(np.asarray(at_source) == 0)


def test_gradient_is_finite_where_points_coincide(ellipsoid):
    """A point moved onto a ring neighbour (zero-length edges), and a source point placed on
    a cloud point: the norm of a zero vector has no derivative, and an unguarded square root
    gave NaN gradients at the points involved (all three methods)."""
    points, rings = ellipsoid
    i, j = np.asarray(rings.triangles)[5, 0, :2]
    moved = jnp.asarray(points).at[i].set(points[j])
    for method in lmm.DISTANCE_METHODS:
        d = lmm.distance(moved, rings, 0, method=method)
        g = jax.grad(lambda p, m=method: jnp.sum(lmm.distance(p, rings, 0, method=m)))(moved)
        assert np.isfinite(np.asarray(d)).all() and np.isfinite(np.asarray(g)).all(), method
    on_point = jax.grad(lambda p: jnp.sum(lmm.distance(p, rings, points[3])))(jnp.asarray(points))
    assert np.isfinite(np.asarray(on_point)).all()


def test_point_whose_ring_collapsed_takes_its_neighbours_distance(ellipsoid):
    """Every ring neighbour of a point moved onto it: all its ring triangles have a zero
    opposite edge, and with no update left the point stayed at inf."""
    points, rings = ellipsoid
    ring = np.asarray(rings.neighbors)[5][np.asarray(rings.neighbor_mask)[5]]
    collapsed = np.array(points)
    collapsed[ring] = points[5]
    for method in lmm.DISTANCE_METHODS:
        d = np.asarray(lmm.distance(collapsed, rings, 0, method=method))
        assert np.isfinite(d).all(), method
        np.testing.assert_allclose(d[ring], d[5], rtol=1e-12)
        g = jax.grad(lambda p, m=method: jnp.sum(lmm.distance(p, rings, 0, method=m)))(
            jnp.asarray(collapsed)
        )
        assert np.isfinite(np.asarray(g)).all(), method


# --- invariance ---------------------------------------------------------------------------


def test_rigid_motion_scale_order_and_dimension(ellipsoid, rng):
    points, rings = ellipsoid
    d = np.asarray(lmm.distance(points, rings, 3))
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    moved = 2.5 * points @ q.T + [10.0, -3.0, 1.0]
    np.testing.assert_allclose(lmm.distance(moved, lmm.build_rings(moved), 3), 2.5 * d, rtol=1e-9)
    perm = rng.permutation(len(points))
    shuffled = points[perm]
    d_perm = lmm.distance(shuffled, lmm.build_rings(shuffled), int(np.flatnonzero(perm == 3)[0]))
    np.testing.assert_allclose(np.asarray(d_perm), d[perm], atol=1e-12)
    high = lmm.embed(points, 7, seed=5)
    np.testing.assert_allclose(lmm.distance(high, lmm.build_rings(high), 3), d, atol=1e-10)
    # Far from unit scale (a height threshold of the wrong dimension broke this from 1e16 on:
    # every height counted as zero, distances up to 90% off).
    for scale in (1e-30, 1e16, 1e30):
        scaled = np.asarray(lmm.distance(points * scale, rings, 3)) / scale
        np.testing.assert_allclose(scaled, d, rtol=1e-9, atol=1e-12, err_msg=str(scale))


def test_float32(ellipsoid):
    points, rings = ellipsoid
    d32 = lmm.distance(points.astype(np.float32), rings, 0)
    assert d32.dtype == jnp.float32
    np.testing.assert_allclose(d32, lmm.distance(points, rings, 0), atol=1e-5)


# --- bad input ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "sources, error, match",
    [
        (600, ValueError, r"\[0, 599\]"),
        (-1, ValueError, "not wrapped"),
        ([], ValueError, "empty"),
        (1.0, TypeError, "integer"),
        (np.array([], dtype=int), ValueError, "empty"),
        ([0.5, 2], TypeError, "integer"),
        (True, TypeError, "integer"),
        (np.array([[0, 700]]), TypeError, "1-D sequence of ints"),  # [[0, 0, 1]] is a point
    ],
)
def test_bad_sources(ellipsoid, sources, error, match):
    points, rings = ellipsoid
    with pytest.raises(error, match=match):
        lmm.distance(points, rings, sources)


def test_bad_options_and_points(ellipsoid):
    points, rings = ellipsoid
    with pytest.raises(ValueError, match="method"):
        lmm.distance(points, rings, 0, method="dijkstra")
    for scheme in ("cubic", ["planar"]):  # a list was an unhashable TypeError
        with pytest.raises(ValueError, match="scheme"):
            lmm.distance(points, rings, 0, scheme=scheme)
    with pytest.raises(ValueError, match="on the sampled surface"):
        lmm.distance(points, rings, np.array([0.0, 0.0, 3.0]))
    with pytest.raises(ValueError, match="finite"):
        lmm.distance(points, rings, np.array([np.nan, 0.0, 0.6]))
    bad = points.copy()
    bad[4, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        lmm.distance(bad, rings, 0)
    with pytest.raises(ValueError, match="rebuild"):
        lmm.distance(points[:-1], rings, 0)
    with pytest.raises(TypeError, match="concrete"):
        jax.jit(lambda s: lmm.distance(points, rings, s))(0)
    # Under jit a NaN cannot raise: the result is NaN and the solver does not run.
    out = jax.jit(lambda p: lmm.distance(p, rings, 0))(jnp.asarray(bad))
    assert np.all(np.isnan(out))
    # And its gradient is NaN too (it was the seeds' gradient: zeros and a few NaN).
    grad = jax.jit(jax.grad(lambda p: lmm.distance(p, rings, 0)[100]))(jnp.asarray(bad))
    assert np.all(np.isnan(grad))


def test_bad_path_input(ellipsoid, two_spheres):
    points, rings = ellipsoid
    d = lmm.distance(points, rings, 0)
    with pytest.raises(ValueError, match="shape"):
        lmm.geodesic_path(points, rings, d[:-1], 5)
    with pytest.raises(ValueError, match="no zeros"):
        lmm.geodesic_path(points, rings, d + 1, 5)
    for source, error in (("x", TypeError), ([1.0, 2.0], TypeError), ([600], ValueError)):
        with pytest.raises(error, match="source"):
            lmm.geodesic_path(points, rings, d, 5, sources=source)
    with pytest.raises(ValueError, match="source points must be finite"):
        lmm.geodesic_path(points, rings, d, 5, sources=np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="start"):
        lmm.geodesic_path(points, rings, d, 600)
    with pytest.raises(ValueError, match="start"):
        lmm.geodesic_path(points, rings, d, np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="start is .* from the nearest point of the cloud"):
        lmm.geodesic_path(points, rings, d, np.array([10.0, 10.0, 10.0]))
    with pytest.raises(ValueError, match="more than the mean ring edge"):  # "raise radius"
        lmm.geodesic_path(points, rings, d, 1.5 * points[5])
    with pytest.raises(TypeError, match="start must be a point index"):
        lmm.geodesic_path(points, rings, d, 1.0)
    # A distance in other units: a 300-digit max_steps was refused, and d * 100 as integers
    # gave another path.
    for other in (d * 1e200, (np.asarray(d) * 100).astype(int), d * 1e-3):
        with pytest.raises(ValueError, match="distance changes by .* in the units of points"):
            lmm.geodesic_path(points, rings, other, 5)
    with pytest.raises(TypeError, match="geodesic_path runs on the host"):
        jax.jit(lambda p: lmm.geodesic_path(p, rings, d, 5))(points)
    with pytest.raises(ValueError, match="step"):
        lmm.geodesic_path(points, rings, d, 5, step=-1.0)
    with pytest.raises(ValueError, match=r"step=1e-09 is below 0.001 of the mean ring edge"):
        lmm.geodesic_path(points, rings, d, 5, step=1e-9)  # took hours: max_steps 8e9
    with pytest.raises(ValueError, match="k must be"):
        lmm.geodesic_path(points, rings, d, 5, k=3)
    with pytest.raises(ValueError, match="radius"):
        lmm.geodesic_path(points, rings, d, 5, radius=0.0)
    with pytest.raises(ValueError, match="raise radius"):
        lmm.geodesic_path(points, rings, d, 5, step=1e-3, radius=2e-3)
    # A step beyond the fits returned the chord (step=2 on a unit sphere).
    with pytest.raises(ValueError, match="step=0.5 is above radius=0.3"):
        lmm.geodesic_path(points, rings, d, 5, step=0.5, radius=0.3)
    # Integers are indices, as in distance: an integer array is not a point.
    with pytest.raises(TypeError, match="a point of shape \\(3,\\) of floats"):
        lmm.geodesic_path(points, rings, d, np.array([0, 0, -1]))
    # Not a distance map: negative values (max_steps was refused), or not zero at sources=
    # (it ran 305 steps into a RuntimeError, or returned a zero-length path).
    with pytest.raises(ValueError, match="distance has 1 negative values"):
        lmm.geodesic_path(points, rings, np.where(np.arange(600) == 7, -0.1, d), 5)
    with pytest.raises(ValueError, match="pass the sources the map was computed from"):
        lmm.geodesic_path(points, rings, d, 5, sources=int(np.argmax(d)))
    with pytest.raises(RuntimeError, match="max_steps"):
        lmm.geodesic_path(points, rings, d, 5, max_steps=1)
    with pytest.raises(ValueError, match="max_steps must be in"):
        lmm.geodesic_path(points, rings, d, 5, max_steps=0)
    with pytest.raises(TypeError, match="max_steps must be an integer"):
        lmm.geodesic_path(points, rings, d, 5, max_steps=2.5)
    far, far_rings = two_spheres
    far_d = lmm.distance(far, far_rings, 0)
    for start in (400, far[400]):  # a point start gave OverflowError: int(4 * inf / step)
        with pytest.raises(ValueError, match="not connected"):
            lmm.geodesic_path(far, far_rings, far_d, start)
    # A source region: the distance is 0 on many ring edges, which the units check must not
    # count (with 65% of the points sources it said the distance changed by 0).
    ico = lmm.icosphere(10)
    ico_rings = lmm.build_rings(ico)
    region = lmm.distance(ico, ico_rings, np.flatnonzero(ico[:, 2] < 0.3))
    path = lmm.geodesic_path(ico, ico_rings, region, int(np.argmax(ico[:, 2])))
    assert abs(_path_length(path) - np.arccos(0.3)) < 0.1  # its last segment: up to h = 0.12
    # On a cloud of fewer than 12 points the default fits take them all (it said "k must be
    # in [6, 8]", though k was not given); below 6 there is no quadratic fit.
    small = lmm.random_sphere(8, seed=0)
    small_rings = lmm.build_rings(small)
    assert len(lmm.geodesic_path(small, small_rings, lmm.distance(small, small_rings, 0), 5)) > 1
    tiny = lmm.random_sphere(5, seed=0)
    tiny_rings = lmm.build_rings(tiny)
    with pytest.raises(ValueError, match="at least 6 points; this cloud has 5"):
        lmm.geodesic_path(tiny, tiny_rings, lmm.distance(tiny, tiny_rings, 0), 3)
    # 0-d integer arrays are indices (as sources of distance take them).
    by_int = lmm.geodesic_path(points, rings, d, 5)
    for start in (np.array(5), jnp.asarray(5)):
        np.testing.assert_array_equal(lmm.geodesic_path(points, rings, d, start), by_int)


@pytest.mark.parametrize("scheme", ["circular", "planar"])
def test_triangle_update_is_monotone_and_causal_at_obtuse_angles(scheme, rng):
    from lmm_jax._eikonal import _Edges, _updates

    # Triangles (i, j, k) with the opposite edge from (0, 0) to (1, 0) and x_i = (a, h): the
    # angle at i is obtuse for small h.
    m = 4000
    a = jnp.asarray(rng.uniform(-0.5, 1.5, m))
    h = jnp.asarray(rng.uniform(0.01, 1.0, m))
    dj = rng.uniform(1.0, 2.0, m)
    dk = dj + rng.uniform(-1.0, 1.0, m)  # |d_k - d_j| <= |x_k - x_j| = 1
    values = jnp.asarray(np.concatenate([dj, dk]))
    idx = jnp.arange(m)
    geo = _Edges(
        idx[:, None],
        (idx + m)[:, None],
        a[:, None],
        h[:, None],
        jnp.ones((m, 1)),
        jnp.ones((m, 1), bool),
        jnp.ones((m, 1), bool),
    )
    u = np.asarray(_updates(geo, values, idx, scheme)[:, 0])
    up = np.asarray(_updates(geo, values.at[:m].add(1e-3), idx, scheme)[:, 0])
    edge_j, edge_k = dj + np.hypot(a, h), dk + np.hypot(a - 1, h)
    assert np.all(u <= np.minimum(edge_j, edge_k) + 1e-12)  # never worse than an edge update
    # Causal: not below the values it depends on (both, unless it is an edge update).
    by_edge = np.isclose(u, edge_j, rtol=0, atol=1e-12) | np.isclose(u, edge_k, rtol=0, atol=1e-12)
    assert np.all((u >= np.maximum(dj, dk) - 1e-12) | by_edge)
    assert np.any(~by_edge & (u < dj + np.hypot(a, h) - 1e-3))  # triangle updates happen
    assert np.all(up >= u - 1e-12)  # monotone in the known values
