"""Bad input gets a clear TypeError or ValueError naming the problem."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

import lmm_jax as lmm


@pytest.fixture(scope="module")
def cloud():
    return lmm.random_sphere(300, seed=9)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_points(cloud, bad):
    points = cloud.copy()
    points[17, 1] = bad
    with pytest.raises(ValueError, match="NaN or infinite.*17"):
        lmm.build_rings(points)


def test_non_finite_points_in_kernels(cloud):
    rings = lmm.build_rings(cloud)
    points = cloud.copy()
    points[3, 0] = np.nan
    for fun in (lmm.area, lmm.volume, lmm.mass_matrix):
        with pytest.raises(ValueError, match="NaN or infinite"):
            fun(points, rings)


def test_extreme_scales(cloud):
    """Squared distances leave float64 beyond about 1e+-150: at 1e200 build_rings raised an
    IndexError from the k-d tree, at 1e-200 it called distinct points "all identical", and at
    1e+-150 the rings covered the sphere several times. It now builds the unit cloud's rings
    at any scale; the float64 kernels, which do not rescale, refuse what they cannot hold
    (their areas came out inf or exactly 0) and say how to rescale. Its products of up to
    eight lengths went wrong long before that: at 1e40-1e99 the rings gave 30% more area, at
    1e-50-1e-99 rings opened, with NumPy's overflow warnings the only sign."""
    rings = lmm.build_rings(cloud)
    for scale in (1e200, 1e150, 1e99, 1e60, 1e40, 1e-40, 1e-60, 1e-90, 1e-150, 1e-200, 2.0**-1000):
        scaled = lmm.build_rings(cloud * scale)
        for field in ("triangles", "neighbors", "twin", "opposite", "repairs", "boundary"):
            assert np.array_equal(getattr(scaled, field), getattr(rings, field)), (scale, field)
        if 1e-70 < scale < 1e76:
            continue
        with pytest.raises(ValueError, match="magnitude up to .* rescale the cloud"):
            lmm.area(cloud * scale, scaled)
    for scale in (1e-60, 1e70):  # inside the range: the unit cloud's area, scaled
        area = float(lmm.area(cloud * scale, rings)) / scale**2
        assert area == pytest.approx(float(lmm.area(cloud, rings)), rel=1e-12)
    # float32 rescales its geometry, but areas and distances leave its range: at 1e19 the
    # distances were 7% off and at 1e20 inf; at 1e-18 rings lost their area.
    for scale in (1e-18, 1e19):
        with pytest.raises(ValueError, match="float32 kernels' range .* rescale the cloud"):
            lmm.distance((cloud * scale).astype(np.float32), rings, 0)
    for scale in (1e-14, 1e17):
        area = float(lmm.area((cloud * scale).astype(np.float32), rings)) / scale**2
        assert area == pytest.approx(float(lmm.area(cloud, rings)), rel=1e-6)


@pytest.mark.parametrize(
    "points, match",
    [
        (np.zeros(10), "shape \\(N, n\\)"),
        (np.zeros((4, 5, 3)), "shape \\(N, n\\)"),
        (np.zeros((10, 1)), "n >= 2"),
        (np.random.default_rng(0).standard_normal((3, 3)), "at least 4 points"),
        (np.ones((20, 3)), "identical"),
        (np.outer(np.arange(20.0), [1.0, 2.0, 3.0]), "collinear"),
    ],
)
def test_bad_shapes_and_values(points, match):
    with pytest.raises(ValueError, match=match):
        lmm.build_rings(points)


@pytest.mark.parametrize(
    "points",
    [
        np.ones((10, 3), dtype=complex),
        np.ones((10, 3), dtype=bool),
        np.array([["a", "b", "c"]] * 10),
    ],
)
def test_bad_dtypes(points):
    with pytest.raises(TypeError, match="points"):
        lmm.build_rings(points)


def test_integer_points_are_accepted_by_the_host_step():
    points = lmm.planar_grid(8) * 7
    rings = lmm.build_rings(np.round(points).astype(int))
    with pytest.raises(TypeError, match="floating"):
        lmm.area(np.round(points).astype(np.int32), rings)


@pytest.mark.parametrize(
    "k, error",
    [
        (2, ValueError),
        (300, ValueError),
        (0, ValueError),
        (-5, ValueError),
        (12.0, TypeError),
        ("12", TypeError),
        (True, TypeError),
    ],
)
def test_k_out_of_range_or_not_integer(cloud, k, error):
    with pytest.raises(error, match="k must"):
        lmm.build_rings(cloud, k=k)


def test_k_max_and_k_pca_checked(cloud):
    with pytest.raises(ValueError, match="k_max"):
        lmm.build_rings(cloud, k_max=1000)
    with pytest.raises(ValueError, match="k_pca"):
        lmm.build_rings(cloud, k_pca=1)
    for k_max in (-5, "x", 20):  # ignored beside a fixed k, and not even checked
        with pytest.raises(ValueError, match="k_max caps the adaptive K"):
            lmm.build_rings(cloud, k=12, k_max=k_max)


@pytest.mark.filterwarnings(r"ignore:k=\d+ leaves \d+ of \d+ rings uncertain")
def test_integer_options_accept_0d_integer_arrays(cloud):
    # A concrete 0-d JAX or NumPy integer is an integer (np.int64 was accepted, Array(12)
    # refused); floats and booleans in any form are not.
    expected = np.asarray(lmm.build_rings(cloud, k=12).triangles)
    for k in (np.int64(12), np.array(12), jnp.asarray(12)):
        assert np.array_equal(np.asarray(lmm.build_rings(cloud, k=k).triangles), expected)
    for k in (12.0, jnp.asarray(12.0), np.array([12]), True, jnp.asarray(True)):
        with pytest.raises(TypeError, match="k must be an integer"):
            lmm.build_rings(cloud, k=k)
    # A traced count is named as such: it must be known before tracing.
    rings = lmm.build_rings(cloud)
    with pytest.raises(TypeError, match="k must be an integer known before tracing"):
        jax.jit(lambda k: lmm.eigs(cloud, rings, k))(3)


def test_normals_of_any_length(cloud):
    # Their length is ignored; at 1e-300 and 1e300 it underflowed or overflowed, and every
    # normal was called "zero, NaN or infinite".
    expected = np.asarray(lmm.build_rings(cloud, normals=cloud).triangles)
    for scale in (1e-300, 1e300):
        rings = lmm.build_rings(cloud, normals=cloud * scale)
        assert np.array_equal(np.asarray(rings.triangles), expected)


def test_duplicate_points_rejected(cloud):
    points = np.concatenate([cloud, cloud[[5, 40]]])
    with pytest.raises(ValueError, match="duplicate.*np.unique"):
        lmm.build_rings(points)
    # Near-duplicates, relative to the spacing around them (0.2 here), and the distance in
    # the caller's units (it was given in those of the internal rescaling).
    for scale in (1.0, 1e100):
        twin = np.concatenate([cloud, cloud[:1] + 2e-12]) * scale
        shown = re.escape(f"row 0 has one at {3.46e-12 * scale:.3g})")
        with pytest.raises(ValueError, match=shown):
            lmm.build_rings(twin)
    lmm.build_rings(np.concatenate([cloud, cloud[:1] + 1e-9]))  # 5e-9 of the spacing


def test_volumes_are_not_surfaces():
    """A solid cube gave closed rings, an area of 14.7 and a volume of 0.66 (and took 15 s and
    1 GB at 12k points); noise as large as the spacing is refused the same way."""
    rng = np.random.default_rng(0)
    sphere = lmm.random_sphere(3000, seed=0)
    spacing = float(cKDTree(sphere).query(sphere, 7)[0][:, 1:].mean())
    for cloud in (
        rng.random((3000, 3)),
        rng.standard_normal((3000, 3)),
        sphere + spacing * rng.standard_normal(sphere.shape),
    ):
        with pytest.raises(ValueError, match="points do not sample a surface"):
            lmm.build_rings(cloud)
    # Half that noise passes (its area is 65% too large: a known shortfall), and so do
    # small clouds, whose neighbourhoods are large parts of the whole.
    lmm.build_rings(sphere + 0.5 * spacing * rng.standard_normal(sphere.shape))
    lmm.build_rings(lmm.icosphere(1))


def test_far_outliers_and_components_are_told_apart():
    """The global checks were scaled by the whole cloud's spread: one point 1e5-1e10 off a
    unit sphere was called a degenerate neighbourhood, at 1e11 ten sphere points duplicates,
    at 1e12 the cloud collinear; a second component 1e10 away gave "duplicate points"."""
    sphere = lmm.random_sphere(3000, seed=1)
    for far in (1e5, 1e11, 1e12, 1e20):
        with pytest.raises(ValueError, match=r"1 isolated point\(s\) \(rows 3000\)"):
            lmm.build_rings(np.vstack([sphere, [[far, 0.0, 0.0]]]))
    patch = np.c_[np.random.default_rng(0).random((500, 2)), np.zeros(500)]
    apart = sum(float(lmm.area(p, lmm.build_rings(p))) for p in (sphere, patch))
    for far in (1e10, 1e11):
        points = np.vstack([sphere, patch + [far, 0.0, 0.0]])
        rings = lmm.build_rings(points)
        assert rings.n_components == 2
        assert float(lmm.area(points, rings)) == pytest.approx(apart, rel=1e-6)
    # Points on a line are refused with given normals too, which need no PCA plane.
    line = np.outer(np.arange(20.0), [1.0, 2.0, 3.0])
    for normals in (None, np.tile([0.0, 0.0, 1.0], (20, 1))):
        with pytest.raises(ValueError, match="points are collinear: they sample a curve"):
            lmm.build_rings(line, normals=normals)


def _scattered(n, radius, seed):
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return radius * d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize(
    "outliers",
    [
        [[0.0, 0.0, 1.3]],
        [[0.0, 0.0, 0.5]],
        [[0.0, 0.0, 10.0], [0.2, 0.1, 0.0]],
        [[0.0, 0.0, 1.3], [0.03, 0.0, 1.3]],  # a pair: each the other's nearest point
        np.array([0.0, 0.0, 1.5]) + 0.02 * np.random.default_rng(5).normal(size=(5, 3)),
        _scattered(15, 1.5, seed=1),  # a few of them list one another
    ],
    ids=["outside", "inside", "far", "pair", "cluster", "scattered"],
)
def test_isolated_points_refused(outliers):
    """Outliers off a closed surface, outside, inside and far off, a pair, a cluster of 5 and
    15 scattered 0.5 off: their rings of long triangles, which no ring of the surface shares,
    had added 1.0%, 1.5%, 23%, 1.1%, 1.5% and 26% to the sphere's area with nothing flagged.
    They are now refused, all at once, and the error lists them. (At first only points whose
    nearest point was far were refused: the pair, the cluster and 7 of the 15, which list one
    another, were kept.)"""
    sphere = lmm.random_sphere(3000, seed=10)
    points = np.insert(sphere, [1500], outliers, axis=0)
    rows = np.arange(1500, 1500 + len(outliers))
    with pytest.raises(ValueError, match="isolated point.*outliers.*allow_isolated") as err:
        lmm.build_rings(points)
    assert np.array_equal(err.value.rows, rows)
    # Kept on request, and then as before: their triangles add area.
    kept = lmm.build_rings(points, allow_isolated=True)
    assert float(lmm.area(points, kept)) > 1.009 * float(lmm.area(sphere, lmm.build_rings(sphere)))
    # Not looked for where so few neighbours leave ordinary points unlisted too.
    assert lmm.build_rings(points, k_max=8).n_points == len(points)
    cleaned = np.delete(points, err.value.rows, axis=0)
    assert np.array_equal(cleaned, sphere)


@pytest.mark.parametrize("height", [1.05, 1.1])
def test_points_near_the_surface_are_not_isolated(height):
    """Off a unit sphere of 3000 points (nearest-neighbour spacing about 0.03), a point 0.05
    off is in two other rings, and one 0.1 off in none but within 1.5 times its neighbour's
    spacing: both are kept (they add 0.05% and 0.17% to the area)."""
    sphere = lmm.random_sphere(3000, seed=10)
    points = np.concatenate([sphere, [[0.0, 0.0, height]]])
    rings = lmm.build_rings(points)
    assert float(lmm.area(points, rings)) < 1.003 * float(lmm.area(sphere, lmm.build_rings(sphere)))


def test_float32_volume_at_extreme_sizes(cloud):
    """A volume grows as the cube of the size: in float32 it came out 2.7% low at 1e-12 (its
    tetrahedra below float32's normal range), inf at 1e13 and NaN from 1e14, inside the
    kernels' range. It is now computed in units of the size, and refused beyond 1e+-12."""
    rings = lmm.build_rings(cloud)
    for method in ("tetra", "pca"):
        exact = float(lmm.volume(cloud, rings, method=method))
        for c in (2e-12, 5e11):
            value = float(lmm.volume((cloud * c).astype(np.float32), rings, method=method))
            assert value / c**3 == pytest.approx(exact, rel=1e-5)
        for c in (1e-13, 1e13, 1e14):
            with pytest.raises(ValueError, match="outside float32 volume's range"):
                lmm.volume((cloud * c).astype(np.float32), rings, method=method)


def test_batched_matrix_and_host_only_methods(cloud):
    """A vmapped RingMatrix reported the shape of one and summed the whole batch; its other
    methods failed with unrelated IndexError / ValueError / TypeError. Host-only methods under
    jit gave JAX's TracerArrayConversionError, and to_scipy(3) a str + int TypeError."""
    rings = lmm.build_rings(cloud)
    batch = jax.vmap(lambda p: lmm.mass_matrix(p, rings))(np.stack([cloud, 1.1 * cloud]))
    for method in (
        lambda m: m.shape,
        lambda m: m.sum(),
        lambda m: m.todense(),
        lambda m: m.to_scipy(),
        lambda m: m.to_bcoo(),
        lambda m: m @ cloud[:, 0],
    ):
        with pytest.raises(ValueError, match="holds a batch of \\(2,\\) matrices"):
            method(batch)
    sums = jax.vmap(lambda p: lmm.mass_matrix(p, rings).sum())(np.stack([cloud, 2 * cloud]))
    np.testing.assert_allclose(sums[1], 4 * sums[0], rtol=1e-12)  # inside vmap: per matrix
    mass = lmm.mass_matrix(cloud, rings)
    with pytest.raises(TypeError, match="format must be a SciPy sparse format name"):
        mass.to_scipy(3)
    with pytest.raises(ValueError, match="format must be a SciPy sparse format name"):
        mass.to_scipy("bogus")
    with pytest.raises(TypeError, match="to_scipy runs on the host"):
        jax.jit(lambda p: lmm.mass_matrix(p, rings).to_scipy())(cloud)
    with pytest.raises(TypeError, match="Rings.pad runs on the host"):
        jax.jit(lambda r: r.pad(20, 30))(rings)
    for not_rings in (None, {}):  # AttributeError: 'NoneType' object has no attribute 'dim'
        with pytest.raises(TypeError, match="rings must be the Rings"):
            lmm.pca_normals(cloud, not_rings)


def test_integrate_overflow_is_an_error(cloud):
    # f g of 1e400 gave NaN (no input was non-finite).
    rings = lmm.build_rings(cloud)
    f = cloud[:, 2] * 1e200
    with pytest.raises(ValueError, match="integrate overflowed"):
        lmm.integrate(cloud, rings, f, f)
    with pytest.raises(ValueError, match="integrate overflowed"):
        lmm.integrate(cloud.astype(np.float32), rings, (f * 1e-180).astype(np.float32), f * 1e-180)


@pytest.mark.parametrize(
    ("normals", "error", "match"),
    [
        (np.ones((300, 2)), ValueError, "shape"),
        (np.ones((299, 3)), ValueError, "shape"),
        (np.zeros((300, 3)), ValueError, "zero, NaN or infinite"),
        (np.full((300, 3), np.nan), ValueError, "zero, NaN or infinite"),
        (np.ones((300, 3), complex), TypeError, "real"),
    ],
)
def test_bad_normals(cloud, normals, error, match):
    with pytest.raises(error, match=match):
        lmm.build_rings(cloud, normals=normals)


def test_normals_only_in_r3():
    points = lmm.embed(lmm.random_sphere(200, seed=1), 4)
    with pytest.raises(ValueError, match="only in R\\^3"):
        lmm.build_rings(points, normals=points)


def test_rings_used_with_a_different_cloud(cloud):
    rings = lmm.build_rings(cloud)
    other = lmm.random_sphere(301, seed=9)
    for fun in (lmm.area, lmm.mass_matrix, lmm.triangle_geometry, lmm.ring_quality):
        with pytest.raises(ValueError, match="rings were built for a cloud of shape"):
            fun(other, rings)
    with pytest.raises(ValueError, match="rings were built"):
        lmm.area(np.concatenate([cloud, np.zeros((300, 1))], axis=1), rings)


def test_rings_used_with_reordered_points(cloud):
    # Same shape, so the shape check passed, and every result was silently garbage (the
    # rings joined random points).
    rings = lmm.build_rings(cloud)
    d = lmm.distance(cloud, rings, 0)
    reordered = cloud[np.random.default_rng(1).permutation(len(cloud))]
    another = lmm.random_sphere(len(cloud), seed=4)
    calls = (
        lmm.area,
        lmm.mass_matrix,
        lmm.triangle_geometry,
        lmm.ring_quality,
        lambda p, r: lmm.eigs(p, r, 3),
        lambda p, r: lmm.distance(p, r, 0),
        lambda p, r: lmm.geodesic_path(p, r, d, 5),
    )
    for points in (reordered, another, jnp.asarray(reordered)):
        for fun in calls:
            with pytest.raises(ValueError, match="points do not match rings.*reordered"):
                fun(points, rings)
    # Moved, not reordered: shape optimisation, and the invariances, keep the rings.
    moved = 1e3 * cloud @ np.linalg.qr(np.random.default_rng(2).normal(size=(3, 3)))[0]
    moved += 0.05 * np.random.default_rng(3).normal(size=cloud.shape) * 1e3
    assert float(lmm.area(moved, rings)) > 0
    # Under jax.grad and jax.vmap the values are there to check: they were not, and the
    # gradient came out 30 times too large, and a vmapped area 447 for 7.9.
    for transformed in (
        jax.grad(lmm.area),
        lambda p, r: jax.vmap(lmm.area, in_axes=(0, None))(jnp.stack([cloud, p]), r),
        lambda p, r: jax.grad(lambda q: lmm.distance(q, r, 0)[5])(p),
    ):
        with pytest.raises(ValueError, match="points do not match rings"):
            transformed(jnp.asarray(reordered), rings)
    bad = cloud.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        jax.grad(lmm.area)(jnp.asarray(bad), rings)
    grads = jax.vmap(jax.grad(lmm.area), in_axes=(0, None))(jnp.stack([cloud, moved]), rings)
    assert bool(jnp.isfinite(grads).all())
    # Under jit the values are not inspected (the README says why): nothing to assert there.


def test_value_checks_of_the_solvers_run_under_grad(cloud):
    # heat's t and distance's source points were checked only when not a tracer at all.
    rings = lmm.build_rings(cloud)
    with pytest.raises(ValueError, match="t must be positive and finite"):
        jax.grad(lambda t: lmm.heat(cloud, rings, cloud[:, 0], t)[3])(1e-320)
    with pytest.raises(ValueError, match="on the sampled surface"):
        jax.grad(lambda q: lmm.distance(q, rings, np.array([0.0, 0.0, 3.0]))[3])(jnp.asarray(cloud))
    batch = jax.vmap(lambda t: lmm.heat(cloud, rings, cloud[:, 0], t)[3])(jnp.array([0.1, 0.2]))
    assert np.isfinite(np.asarray(batch)).all()


def test_float64_points_are_checked_as_float32_when_x64_is_off(cloud):
    # JAX computes float64 NumPy points in float32 then; checked against float64's range they
    # passed, and the results were inf (area at 1e20), 0 (at 1e-20) or NaN, silently.
    rings = lmm.build_rings(cloud)
    with jax.enable_x64(False):
        for scale in (1e20, 1e-20):
            with pytest.raises(ValueError, match="float32 kernels' range"):
                lmm.area(cloud * scale, rings)
        assert lmm.area(cloud, rings).dtype == jnp.float32


def test_rings_of_the_wrong_type(cloud):
    for rings in (None, {}, cloud):
        for fun in (lmm.area, lmm.volume, lmm.mass_matrix, lmm.triangle_geometry, lmm.ring_quality):
            with pytest.raises(TypeError, match="rings must be the Rings of lmm_jax.build_rings"):
                fun(cloud, rings)


def test_options_must_be_booleans(cloud):
    """A truthy string such as "False" silently chose the lumped matrix (or the other branch
    of each flag)."""
    rings = lmm.build_rings(cloud)
    z = cloud[:, 2]
    calls = {
        "lumped": [
            lambda v: lmm.mass_matrix(cloud, rings, lumped=v),
            lambda v: lmm.integrate(cloud, rings, z, lumped=v),
            lambda v: lmm.eigs(cloud, rings, 3, lumped=v),
        ],
        "normalized": [lambda v: lmm.laplacian(cloud, rings, z, normalized=v)],
        "allow_open": [lambda v: lmm.volume(cloud, rings, allow_open=v)],
        "separate_gaps": [lambda v: lmm.build_rings(cloud, separate_gaps=v)],
        "verbose": [lambda v: lmm.build_rings(cloud, verbose=v)],
    }
    for name, funs in calls.items():
        for fun in funs:
            for value in ("False", "no", 2, None):
                with pytest.raises(TypeError, match=f"{name} must be True or False"):
                    fun(value)
            fun(np.True_)  # NumPy's booleans are booleans


def test_pad_widths_bounded(cloud):
    rings = lmm.build_rings(cloud)
    t, j = rings.triangles.shape[1], rings.neighbors.shape[1]
    with pytest.raises(ValueError, match=r"triangles must be in \[\d+, 299\]"):
        rings.pad(10**12, j)  # asked for petabytes
    with pytest.raises(ValueError, match=r"neighbors must be in"):
        rings.pad(t, 300)
    assert rings.pad(299, 299).triangles.shape == (300, 299, 3)


def test_geodesic_path_argument_types(cloud):
    rings = lmm.build_rings(cloud)
    d = lmm.distance(cloud, rings, 0)
    for start in ("x", [1j, 0, 0]):
        with pytest.raises(TypeError, match=r"start must be a point index \(an int\) or a point"):
            lmm.geodesic_path(cloud, rings, d, start)
    with pytest.raises(TypeError, match="distance must be real"):
        lmm.geodesic_path(cloud, rings, d.astype(complex), 5)
    with pytest.raises(TypeError, match="rings must be the Rings"):
        lmm.geodesic_path(cloud, None, d, 5)  # was an AttributeError
    with pytest.raises(TypeError, match="step must be a real number"):
        lmm.geodesic_path(cloud, rings, d, 5, step=True)  # was taken as 1.0
    # 0-d arrays are lengths (they were refused as "not a positive length").
    path = lmm.geodesic_path(cloud, rings, d, 5, step=np.array(0.05), radius=jnp.array(0.5))
    same = lmm.geodesic_path(cloud, rings, d, 5, step=0.05, radius=0.5)
    np.testing.assert_array_equal(path, same)


def test_kernels_take_float32_or_float64(cloud):
    """Byte order is only storage (big-endian arrays come from files): same area. Other
    float types are refused by name, not computed in float16 or passed to JAX as long double."""
    rings = lmm.build_rings(cloud)
    assert float(lmm.area(cloud.astype(">f8"), rings)) == float(lmm.area(cloud, rings))
    wide = [np.longdouble] if np.dtype(np.longdouble).itemsize > 8 else []
    for dtype in [np.float16, *wide]:
        with pytest.raises(
            TypeError, match=f"float32 or float64 in the kernels, got {np.dtype(dtype)}"
        ):
            lmm.area(cloud.astype(dtype), rings)


def test_matrix_products_check_their_vector(cloud):
    """``M @ x`` with the wrong leading size broadcast and clamped its gathers: a (300, 300)
    array from x of shape (1, 300). Byte order is only storage."""
    mass = lmm.mass_matrix(cloud, lmm.build_rings(cloud))
    for bad in (np.ones((1, 300)), np.ones(299), 1.0):
        with pytest.raises(ValueError, match="x must have one value per point"):
            mass @ bad
    with pytest.raises(TypeError, match="x must be real"):
        mass @ np.ones(300, complex)
    np.testing.assert_array_equal(mass @ np.ones(300, ">f8"), mass @ np.ones(300))
    with pytest.raises(TypeError, match="multiplies dense arrays only, not sparse matrices"):
        mass @ mass  # was "x must be a real floating array, got dtype object"


def test_field_shapes_checked(cloud):
    rings = lmm.build_rings(cloud)
    with pytest.raises(ValueError, match="f must have one value per point"):
        lmm.integrate(cloud, rings, np.ones(299))
    with pytest.raises(ValueError, match="f must have one value per point"):
        lmm.gradient(cloud, rings, 1.0)
    with pytest.raises(ValueError, match="vector_field must have shape"):
        lmm.divergence(cloud, rings, np.ones((300, 2)))
    with pytest.raises(TypeError, match="g must be real"):
        lmm.integrate(cloud, rings, np.ones(300), np.ones(300, complex))
    for f, g in (((300, 2), (300, 3)), ((300, 3), (300, 3, 2)), ((300, 2, 3), (300, 3))):
        with pytest.raises(ValueError, match="f and g must have the same channels"):
            lmm.integrate(cloud, rings, np.ones(f), np.ones(g))  # were outer products
    with pytest.raises(
        TypeError, match=r"real numeric array \(float32 or float64\), got dtype bfloat16"
    ):
        lmm.integrate(cloud, rings, jnp.ones(300, jnp.bfloat16))  # said "a real floating array"


def test_symmetrize_checked_before_the_jitted_solvers(cloud):
    """A list reached poisson's and heat's jit as a static argument: JAX's hashing error."""
    rings = lmm.build_rings(cloud)
    z = cloud[:, 2]
    for call in (
        lambda s: lmm.stiffness_matrix(cloud, rings, s),
        lambda s: lmm.poisson(cloud, rings, z, symmetrize=s),
        lambda s: lmm.heat(cloud, rings, z, 0.1, symmetrize=s),
        lambda s: lmm.eigs(cloud, rings, 3, symmetrize=s),
    ):
        for bad in (["elements"], "mean"):
            with pytest.raises(ValueError, match="symmetrize must be"):
                call(bad)


def test_volume_and_normals_need_a_surface_in_r3():
    points = lmm.planar_grid(10)
    rings = lmm.build_rings(points)
    with pytest.raises(ValueError, match="rings are open"):
        lmm.volume(points, rings)
    sphere = lmm.icosphere(4)
    with pytest.raises(ValueError, match="method"):
        lmm.volume(sphere, lmm.build_rings(sphere), method="voronoi")
    flat = points[:, :2]
    with pytest.raises(ValueError, match="pca_normals needs a surface in R\\^3"):
        lmm.pca_normals(flat, lmm.build_rings(flat))


@pytest.mark.parametrize("direction", [(0, 0, 1), (1, 0, 0), (1, 2, 3)])
@pytest.mark.parametrize("spacing", [0.01, 1.0])
def test_degenerate_neighbourhoods(direction, spacing):
    """A surface plus a straight line of points: the line has no tangent plane. Its points
    are named in the caller's order, every one whose PCA neighbours all lie on the line.

    (Where the two smaller eigenvalues coincide, the closed-form 3x3 solution has them only
    to sqrt(eps) of the largest: a line along x with unit spacing passed as a surface.)
    """
    plane = lmm.planar_grid(12)
    line = 5.0 + np.outer(
        np.arange(40) * spacing, np.asarray(direction) / np.linalg.norm(direction)
    )
    points = np.concatenate([plane, line])
    _, near = cKDTree(points).query(points, k=13)
    on_line = np.flatnonzero((near >= len(plane)).all(axis=1))
    first = ", ".join(map(str, on_line[:5]))
    with pytest.raises(
        ValueError, match=f"of {on_line.size} points \\(first: {first}, ...\\) are collinear"
    ):
        lmm.build_rings(points)
    # Given normals make the planes: no PCA plane is needed.
    rings = lmm.build_rings(points, normals=np.tile([0.0, 0.0, 1.0], (len(points), 1)))
    assert rings.n_points == len(points)


def test_build_rings_cannot_be_traced(cloud):
    with pytest.raises(TypeError, match="cannot be traced"):
        jax.jit(lmm.build_rings)(jnp.asarray(cloud))
    # Nor the other host steps (they raised JAX's TracerArrayConversionError).
    rings = lmm.build_rings(cloud)
    d = lmm.distance(cloud, rings, 0)
    with pytest.raises(TypeError, match="geodesic_path runs on the host"):
        jax.jit(lambda q: lmm.geodesic_path(cloud, rings, q, 5))(d)
    with pytest.raises(TypeError, match="Rings.stats runs on the host"):
        jax.jit(lambda r: r.stats())(rings)


def test_inside_jit_shape_errors_still_raise(cloud):
    rings = lmm.build_rings(cloud)
    with pytest.raises(ValueError, match="rings were built"):
        jax.jit(lmm.area)(jnp.zeros((5, 3)), rings)


@pytest.mark.parametrize(
    ("make", "error", "match"),
    [
        (lambda: lmm.random_sphere(3), ValueError, "n must be in"),
        (lambda: lmm.random_sphere(2.5), TypeError, "n must be an integer"),
        (lambda: lmm.random_hemisphere(100, n_rim=-1), ValueError, "n_rim"),
        (lambda: lmm.random_ellipsoid(10, axes=(1, 2)), ValueError, "three positive"),
        (lambda: lmm.random_ellipsoid(10, axes=(1, 0, 2)), ValueError, "three positive"),
        (lambda: lmm.flat_torus(0), ValueError, "m must be in"),
        (lambda: lmm.planar_grid(1), ValueError, "m must be in"),
        (lambda: lmm.planar_grid(4, dim=1), ValueError, "dim must be in"),
        (lambda: lmm.icosphere(0), ValueError, "nu must be in"),
        (lambda: lmm.icosphere(10**5), ValueError, "nu must be in"),
        (lambda: lmm.icosphere(3, return_faces="no"), TypeError, "return_faces must be True"),
        (lambda: lmm.spot(return_faces=1), TypeError, "return_faces must be True"),
        (lambda: lmm.random_sphere(10, seed=-1), ValueError, "seed must be in"),
        (lambda: lmm.random_sphere(10, seed=True), TypeError, "seed must be an integer"),
        (lambda: lmm.random_sphere(10, seed=2.0), TypeError, "seed must be an integer"),
        (lambda: lmm.random_ellipsoid(10, axes="abc"), ValueError, "axes must be three"),
        (lambda: lmm.random_ellipsoid(10, axes=[1j, 1, 1]), ValueError, "axes must be three"),
        (lambda: lmm.random_ellipsoid(10, axes=(True,) * 3), ValueError, "axes must be three"),
        (lambda: lmm.planar_grid(10**5), ValueError, "m must be in"),
        (lambda: lmm.embed(lmm.icosphere(2), 3.0), TypeError, "dim must be an integer"),
        (lambda: lmm.embed(lmm.icosphere(2), 10**6), ValueError, "dim must be in"),
        (lambda: lmm.embed(lmm.icosphere(2), 5, shift=np.nan), ValueError, "shift must be"),
        (lambda: lmm.embed(np.zeros(5), 5), ValueError, "points must have shape"),
    ],
)
def test_example_clouds_refuse_bad_arguments(make, error, match):
    """They had returned clouds of 1-3 points, failed inside NumPy (IndexError, or errors
    that did not name the argument), asked for terabytes, or silently took a bool for an
    integer or a truthy string for a flag."""
    with pytest.raises(error, match=match):
        make()


def test_example_clouds_accept_numpy_integers():
    assert lmm.icosphere(np.int64(2)).shape == (42, 3)
    assert lmm.random_sphere(10, seed=np.array(3)).shape == (10, 3)


def test_solver_and_option_arguments(cloud):
    rings = lmm.build_rings(cloud)
    z = cloud[:, 2]
    # maxiter as a 0-d array reached jit unhashable (JAX's "Non-hashable static arguments").
    u = lmm.poisson(cloud, rings, z, maxiter=np.array(500))
    np.testing.assert_array_equal(
        np.asarray(u), np.asarray(lmm.poisson(cloud, rings, z, maxiter=500))
    )
    assert lmm.heat(cloud, rings, z, 0.1, maxiter=jnp.array(500)).shape == z.shape
    # A float32 cloud with a float64 field beyond float32's range: the cast made it inf, and
    # the results NaN (integrate blamed an overflow "from finite values").
    p32 = cloud.astype(np.float32)
    for call in (lmm.laplacian, lmm.integrate, lmm.poisson):
        with pytest.raises(ValueError, match="beyond the points' dtype float32"):
            call(p32, rings, z * 1e39)
    # A t so large that t / steps overflows in M's units: the mean, as the flow tends to (NaN).
    m = lmm.mass_matrix(cloud, rings)
    mean = float(jnp.sum(m @ z) / m.sum())
    np.testing.assert_allclose(np.asarray(lmm.heat(p32, rings, z, 1e38)), mean, atol=1e-6)
    np.testing.assert_allclose(np.asarray(lmm.heat(cloud, rings, z, 1e308)), mean, atol=1e-12)
    # A traced t's message shows the values, not the tracer.
    with pytest.raises(ValueError, match=r"got \[0.1, -1.0\]"):
        jax.vmap(lambda t: lmm.heat(cloud, rings, z, t))(jnp.array([0.1, -1.0]))
    # k is checked before it is quoted in the k_max message.
    with pytest.raises(TypeError, match="k must be an integer"):
        lmm.build_rings(cloud, "x", k_max=20)
    tiny = lmm.icosphere(1)
    with pytest.raises(ValueError, match="needs 33 points or more, got 12"):
        lmm.eigs(tiny, lmm.build_rings(tiny), 2, method="jax-lobpcg")


def test_swapped_arguments_masks_and_deferred_checks(cloud):
    rings = lmm.build_rings(cloud)
    with pytest.raises(TypeError, match="points come first"):
        lmm.area(rings, cloud)
    with pytest.raises(TypeError, match="np.flatnonzero"):
        lmm.distance(cloud, rings, np.arange(len(cloud)) < 3)
    assert lmm.mass_matrix(cloud, rings, lumped=np.array(True)).offdiag is None
    # Bad normals are refused before the neighbour search, not after it.
    calls = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(lmm._rings, "cKDTree", lambda *a, **k: calls.append(1))
        with pytest.raises(ValueError, match="normals must have the points' shape"):
            lmm.build_rings(cloud, normals=np.ones((3, 3)))
    assert not calls
