"""Accuracy against known answers: the paper's Table 1, flat torus, random spheres, planes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lmm_jax as lmm

SPHERE_AREA, SPHERE_VOLUME = 4 * np.pi, 4 * np.pi / 3

# Paper, Table 1, uniform sphere rows: nu, area, volume error of eq. 20.
TABLE1_SPHERE = [
    (10, 12.5278, 0.00675),
    (14, 12.5466, 0.00345),
    (20, 12.5567, 0.00169),
    (28, 12.5614, 0.00086),
    (40, 12.5640, 0.00042),
]
# Paper, Table 1, flat torus rows: m, area, area error (printed to 0.001%).
TABLE1_TORUS = [
    (32, 39.3517, 0.00321),
    (45, 39.4143, 0.00162),
    (64, 39.4467, 0.00080),
    (90, 39.4624, 0.00041),
    (127, 39.4704, 0.00020),
]


@pytest.mark.parametrize("nu, paper_area, paper_volume_error", TABLE1_SPHERE)
def test_table1_uniform_sphere(nu, paper_area, paper_volume_error):
    points = lmm.icosphere(nu)
    assert points.shape == (10 * nu**2 + 2, 3)
    rings = lmm.build_rings(points)
    assert rings.closed
    assert round(float(lmm.area(points, rings)), 4) == paper_area
    for method in ("tetra", "pca"):
        err = abs(float(lmm.volume(points, rings, method=method)) / SPHERE_VOLUME - 1)
        # eq. 20 (pca) reproduces the paper to within rounding of its K; tetra beats it.
        assert err <= paper_volume_error * (1.01 if method == "pca" else 0.85), method


@pytest.mark.parametrize("m, paper_area, paper_error", TABLE1_TORUS)
def test_table1_flat_torus_r4(m, paper_area, paper_error):
    points = lmm.flat_torus(m)
    rings = lmm.build_rings(points)
    stats = rings.stats()
    assert stats["boundary"] == 0 and stats["one_sided_edges"] == 0.0
    area = float(lmm.area(points, rings))
    assert round(area, 4) == paper_area
    assert abs(area / (4 * np.pi**2) - 1) <= paper_error + 5e-6  # the printed digits' rounding
    # The cocircular grid is tiled once: the area is the polyhedral area of the grid mesh.
    exact_mesh = m**2 * (2 * np.sin(np.pi / m)) ** 2
    assert area == pytest.approx(exact_mesh, rel=1e-12)


@pytest.mark.parametrize("shape", ["cube", "icosahedron"])
def test_tiny_polyhedra_exact(shape):
    """A cloud of a polyhedron's vertices is its own mesh: the rings are its faces (the cube's
    split in two), so area and volume come out exact. With a PCA neighbourhood of all the
    other points, nearly every ring opened and 41% (icosahedron) or 67% (cube) of the area
    was missing."""
    if shape == "cube":
        points = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        area, volume = 24.0, 8.0
    else:
        points = lmm.icosphere(1)  # the 12 vertices, on the unit sphere
        edge = 4 / np.sqrt(10 + 2 * np.sqrt(5))
        area, volume = 5 * np.sqrt(3) * edge**2, 5 / 12 * (3 + np.sqrt(5)) * edge**3
    rings = lmm.build_rings(points)
    assert rings.n_boundary == 0
    assert float(lmm.area(points, rings)) == pytest.approx(area, rel=1e-12)
    assert float(lmm.volume(points, rings)) == pytest.approx(volume, rel=1e-12)


def test_random_sphere_area_16k():
    points = lmm.random_sphere(16000, seed=5)
    rings = lmm.build_rings(points)
    area_error = abs(float(lmm.area(points, rings)) / SPHERE_AREA - 1)
    volume_error = abs(float(lmm.volume(points, rings)) / SPHERE_VOLUME - 1)
    assert area_error <= 0.005 and volume_error <= 0.005  # the bound
    assert area_error <= 0.001 and volume_error <= 0.002  # measured 0.037% and 0.075%


def test_adaptive_k_closes_rings_fixed_k_does_not():
    points = lmm.random_sphere(4000, seed=2)
    adaptive = lmm.build_rings(points)
    with pytest.warns(UserWarning, match=r"k=12 leaves \d+ of 4000 rings uncertain"):
        fixed = lmm.build_rings(points, k=12)
    assert adaptive.closed and adaptive.stats()["uncertified"] == 0
    assert fixed.stats()["uncertified"] > 0
    err_adaptive = abs(float(lmm.area(points, adaptive)) / SPHERE_AREA - 1)
    err_fixed = abs(float(lmm.area(points, fixed)) / SPHERE_AREA - 1)
    assert err_adaptive < 0.003 < 0.05 < err_fixed


@pytest.mark.parametrize("dim", [2, 3])
def test_planar_grid_area(dim):
    points = lmm.planar_grid(30, dim=dim)
    rings = lmm.build_rings(points)
    assert rings.n_boundary == 4 * 29
    assert np.asarray(rings.boundary).sum() == 116
    # Cocircular cells are decided once for the whole cloud: the rings tile the square exactly.
    assert float(lmm.area(points, rings)) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("aspect", [4, 5])
def test_grid_of_long_cells_tiles_exactly(aspect):
    """Cells of 1 x 4: the 12 nearest points give rings whose widest triangle circle has the
    13th point on it (diameter sqrt(17) = its distance), a tie; certified, those rings missed a
    triangle and the area came out 16% low (31% with 1 x 5 cells), with nothing flagged."""
    x, y = np.meshgrid(np.arange(100.0), aspect * np.arange(40.0), indexing="ij")
    points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    rings = lmm.build_rings(points)
    assert rings.n_boundary == 2 * (100 + 40) - 4
    assert float(lmm.area(points, rings)) == pytest.approx(99 * 39 * aspect, rel=1e-12)


def test_height_map_grid_area():
    """z = 0.05 sin(2 pi x) sin(2 pi y) on a 40 x 40 grid: its cells are nearly cocircular, and
    neighbouring rings split some of them by different diagonals in their own planes: the
    area came out 1.25% low (0.60% on 100 x 100), with nothing flagged."""
    t = np.linspace(0.0, 1.0, 40)
    x, y = (a.ravel() for a in np.meshgrid(t, t, indexing="ij"))
    points = np.c_[x, y, 0.05 * np.sin(2 * np.pi * x) * np.sin(2 * np.pi * y)]
    s = np.linspace(0.0, 1.0, 801)
    gx, gy = np.meshgrid(s, s, indexing="ij")
    slope2 = (np.cos(2 * np.pi * gx) * np.sin(2 * np.pi * gy)) ** 2
    slope2 += (np.sin(2 * np.pi * gx) * np.cos(2 * np.pi * gy)) ** 2
    exact = np.trapezoid(np.trapezoid(np.sqrt(1 + (0.1 * np.pi) ** 2 * slope2), s), s)
    rings = lmm.build_rings(points)
    assert rings.n_boundary == 4 * 39
    assert float(lmm.area(points, rings)) == pytest.approx(exact, rel=2e-4)


def test_twisted_grids_area():
    """Regular (u, v) grids on a Mobius strip (200 x 21, R^3) and a Klein bottle (120 x 40,
    R^4): nearly cocircular cells split differently by neighbouring rings lost 24% and 26% of
    the area. The Klein bottle is not orientable: its rings are flagged."""
    w = 0.3
    u, v = (
        a.ravel()
        for a in np.meshgrid(
            np.arange(200) / 200 * 2 * np.pi, np.linspace(-w, w, 21), indexing="ij"
        )
    )
    strip = np.stack(
        [
            (1 + v * np.cos(u / 2)) * np.cos(u),
            (1 + v * np.cos(u / 2)) * np.sin(u),
            v * np.sin(u / 2),
        ],
        1,
    )
    gu, gv = np.meshgrid(np.linspace(0, 2 * np.pi, 2001), np.linspace(-w, w, 401), indexing="ij")
    jac = np.sqrt((1 + gv * np.cos(gu / 2)) ** 2 + gv**2 / 4)  # |X_u x X_v|
    exact = np.trapezoid(np.trapezoid(jac, gv[0], axis=1), gu[:, 0])
    assert float(lmm.area(strip, lmm.build_rings(strip))) == pytest.approx(exact, rel=0.02)
    big, small = 2.0, 0.5
    u, v = (
        a.ravel()
        for a in np.meshgrid(
            np.arange(120) / 120 * 2 * np.pi, np.arange(40) / 40 * 2 * np.pi, indexing="ij"
        )
    )
    klein = np.stack(
        [
            (big + small * np.cos(v)) * np.cos(u),
            (big + small * np.cos(v)) * np.sin(u),
            small * np.sin(v) * np.cos(u / 2),
            small * np.sin(v) * np.sin(u / 2),
        ],
        1,
    )
    g = np.linspace(0, 2 * np.pi, 4001)
    exact = (
        2
        * np.pi
        * np.trapezoid(
            small * np.sqrt((big + small * np.cos(g)) ** 2 + small**2 * np.sin(g) ** 2 / 4), g
        )
    )
    rings = lmm.build_rings(klein)
    assert float(lmm.area(klein, rings)) == pytest.approx(exact, rel=0.005)
    assert rings.stats()["orientation_conflicts"] > 0


def test_sphere_in_r10_equals_r3(ico10):
    points, rings = ico10
    high = lmm.embed(points, 10, seed=3)
    rings10 = lmm.build_rings(high)
    assert float(lmm.area(high, rings10)) == pytest.approx(float(lmm.area(points, rings)), rel=1e-9)


def test_integrate_polynomials_on_sphere(ico10):
    points, rings = ico10
    z = points[:, 2]
    assert float(lmm.integrate(points, rings, z)) == pytest.approx(0.0, abs=1e-12)
    exact = 4 * np.pi / 3  # integral of z^2 over the unit sphere
    for lumped in (False, True):
        value = float(lmm.integrate(points, rings, z, z, lumped=lumped))
        assert abs(value / exact - 1) < 0.01
    both = lmm.integrate(points, rings, np.stack([z, z**2], 1))
    singles = [float(lmm.integrate(points, rings, g)) for g in (z, z**2)]
    np.testing.assert_allclose(np.asarray(both), singles, rtol=1e-13, atol=1e-15)


def test_mass_matrix_properties(ico10):
    points, rings = ico10
    m = lmm.mass_matrix(points, rings)
    dense = np.asarray(m.todense())
    np.testing.assert_allclose(dense, dense.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(dense) > 0)
    area = float(lmm.area(points, rings))
    assert dense.sum() == pytest.approx(area, rel=1e-13)
    lumped = lmm.mass_matrix(points, rings, lumped=True)
    assert lumped.offdiag is None
    np.testing.assert_allclose(np.asarray(lumped.diagonal), dense.sum(axis=1), rtol=1e-13)
    x = np.random.default_rng(0).standard_normal(points.shape[0])
    np.testing.assert_allclose(np.asarray(m @ x), dense @ x, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(m.to_scipy() @ x, dense @ x, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(m.to_bcoo() @ x), dense @ x, rtol=1e-12, atol=1e-15)
    assert m.to_scipy("coo").format == "coo"


def test_ring_matrix_algebra(ico10):
    # x @ A, A.T, c * A and A + B on the same rings (they raised TypeError), as dense arrays do.
    points, rings = ico10
    s, m = lmm.stiffness_matrix(points, rings), lmm.mass_matrix(points, rings)
    lumped = lmm.mass_matrix(points, rings, lumped=True)
    sd, md, ld = (np.asarray(a.todense()) for a in (s, m, lumped))
    x = np.random.default_rng(0).standard_normal(points.shape[0])
    np.testing.assert_allclose(np.asarray(x @ s), x @ sd, atol=1e-12)
    np.testing.assert_allclose(np.asarray(jnp.asarray(x) @ m), x @ md, atol=1e-15)
    # Rows of a block multiply from the left (a square block came out as A @ X, not X @ A).
    block = np.random.default_rng(1).standard_normal((2, len(x), len(x)))
    np.testing.assert_allclose(np.asarray(block @ m), block @ md, atol=1e-14)
    with pytest.raises(ValueError, match=r"x @ A needs x of shape \(\.\.\., 1002\)"):
        np.ones((len(x), 3)) @ m  # (N, 3) @ (N, N): NumPy refuses it too
    assert s.T is s
    for combined, dense in (
        (s + 0.1 * m, sd + 0.1 * md),
        (s - lumped, sd - ld),
        (lumped + lumped, 2 * ld),
        (np.float64(3.0) * m, 3 * md),
    ):
        np.testing.assert_allclose(np.asarray(combined.todense()), dense, atol=1e-14)
    # Under jit with the rings an argument, too (the matrices share the caller's pattern).
    shifted = jax.jit(lambda p, r, t: lmm.stiffness_matrix(p, r) + t * lmm.mass_matrix(p, r))
    np.testing.assert_allclose(
        np.asarray(shifted(points, rings, 0.1).todense()), sd + 0.1 * md, atol=1e-14
    )
    # And with the matrices themselves the arguments (their patterns traced, not compared).
    summed = jax.jit(lambda a, b: (a + 0.1 * b) @ x)(s, m)
    np.testing.assert_allclose(np.asarray(summed), (sd + 0.1 * md) @ x, atol=1e-12)
    other = lmm.random_sphere(len(points), seed=3)
    with pytest.raises(ValueError, match="different rings"):
        s + lmm.mass_matrix(other, lmm.build_rings(other))
    with pytest.raises(TypeError, match="scalars only"):
        s * s
    for c in (True, 1j, "2", None):
        with pytest.raises(TypeError, match="c must be a real number"):
            c * s
    assert (2.0 * s - s).zero_row_sums and not (s + m).zero_row_sums
    np.testing.assert_allclose(np.asarray(sum([s, m]).todense()), sd + md, atol=1e-14)
    # Sparse operands were read entry by entry (minutes for a BCOO of 120 points).
    for other in (s.to_bcoo(), s.to_scipy()):
        with pytest.raises(TypeError, match="dense arrays only"):
            s @ other
    with pytest.raises(TypeError, match="dense arrays only"):
        s.to_scipy() @ s  # SciPy defers to x @ A (it had failed inside jnp.asarray)
    # A float64 x beyond a float32 matrix's range became inf, and the product NaN.
    s32 = lmm.stiffness_matrix(points.astype(np.float32), rings)
    with pytest.raises(ValueError, match="beyond the points' dtype float32"):
        s32 @ np.full(len(x), 1e39)


def test_operators_exact_on_linear_fields(plane):
    points, rings = plane
    f = 2.0 * points[:, 0] - 3.0 * points[:, 1] + 0.5
    grad = np.asarray(lmm.gradient(points, rings, f))
    np.testing.assert_allclose(grad, np.broadcast_to([2.0, -3.0, 0.0], grad.shape), atol=1e-11)
    field = np.stack([points[:, 0], 2.0 * points[:, 1], np.zeros(len(points))], 1)
    np.testing.assert_allclose(np.asarray(lmm.divergence(points, rings, field)), 3.0, atol=1e-11)
    interior = ~np.asarray(rings.boundary)
    lap = np.asarray(lmm.laplacian(points, rings, f))
    np.testing.assert_allclose(lap[interior], 0.0, atol=1e-9)
    # x^2 + y^2 has Laplacian 4; the regular grid reproduces it exactly in the interior.
    q = points[:, 0] ** 2 + points[:, 1] ** 2
    np.testing.assert_allclose(
        np.asarray(lmm.laplacian(points, rings, q))[interior], 4.0, rtol=1e-8
    )
    multi = np.asarray(lmm.gradient(points, rings, np.stack([f, 2 * f], 1)))
    np.testing.assert_allclose(multi[:, 1], 2 * grad, atol=1e-10)


def test_operators_on_sphere_harmonics():
    points = lmm.icosphere(20)
    rings = lmm.build_rings(points)
    z = points[:, 2]
    # Tangential gradient of z: e_z - z p.
    exact_grad = np.array([0.0, 0.0, 1.0]) - z[:, None] * points
    grad = np.asarray(lmm.gradient(points, rings, z))
    assert np.abs(grad - exact_grad).max() < 0.004  # measured 0.0019
    # Delta Y_1 = -2 Y_1 and Delta Y_2 = -6 Y_2: small in the mean square and in the weak form.
    # (Pointwise, the cotangent formula is off by ~10% at the 12 five-valent grid points: a
    # known property of the cotangent Laplacian on irregular vertices, not of the rings.)
    for f, ev in ((z, 2.0), (3 * z**2 - 1, 6.0)):
        lap = np.asarray(lmm.laplacian(points, rings, f))
        rms = np.sqrt(np.mean((lap + ev * f) ** 2) / np.mean((ev * f) ** 2))
        assert rms < 0.01
        weak = float(lmm.integrate(points, rings, f, lap, lumped=True))
        # measured 0.09% and 0.19%
        assert weak == pytest.approx(-ev * float(lmm.integrate(points, rings, f, f)), rel=0.004)
    raw = np.asarray(lmm.laplacian(points, rings, z, normalized=False))
    mass = np.asarray(lmm.mass_matrix(points, rings, lumped=True).diagonal)
    np.testing.assert_allclose(raw / mass, np.asarray(lmm.laplacian(points, rings, z)), rtol=1e-12)
    # div of the tangential gradient is the Laplacian (to discretisation error).
    div = np.asarray(lmm.divergence(points, rings, exact_grad))
    assert np.sqrt(np.mean((div + 2 * z) ** 2)) < 0.004  # measured 0.0019


def test_triangle_geometry(ico10):
    points, rings = ico10
    geo = lmm.triangle_geometry(points, rings)
    valid = np.asarray(geo.valid)
    assert valid.sum() == np.asarray(rings.triangle_mask).sum()
    angles = np.arctan2(1.0, np.asarray(geo.cot))[valid]  # cot -> angle in (0, pi)
    np.testing.assert_allclose(angles.sum(axis=-1), np.pi, atol=1e-12)
    # Hat gradients of a triangle sum to zero and reproduce the edges: grad e_j . e1 = 1.
    hat = np.asarray(geo.hat_gradients)[valid]
    np.testing.assert_allclose(hat.sum(axis=1), 0.0, atol=1e-10)
    e = np.asarray(geo.edges)[valid]
    np.testing.assert_allclose(np.einsum("td,td->t", hat[:, 1], e[:, 0]), 1.0, atol=1e-10)
    np.testing.assert_allclose(np.einsum("td,td->t", hat[:, 1], e[:, 1]), 0.0, atol=1e-10)


@pytest.mark.parametrize(
    "cloud",
    [
        lambda: lmm.icosphere(10),
        lambda: lmm.random_sphere(2000, seed=3),
        lambda: lmm.random_hemisphere(1500, seed=2),
        lambda: lmm.planar_grid(20),
        lambda: lmm.flat_torus(24),
        lambda: lmm.embed(lmm.icosphere(8), 10),
        # Nearly cocircular: ties that build_rings decides by its rule (20% had been counted).
        lambda: np.round(lmm.embed(lmm.planar_grid(20), 3, seed=1), 12),
        lambda: lmm.embed(lmm.planar_grid(20), 3, seed=1, shift=100.0),
    ],
)
def test_fresh_rings_are_delaunay_and_unfolded(cloud):
    points = cloud()
    rings = lmm.build_rings(points)
    quality = lmm.ring_quality(points, rings)
    assert int(quality.non_delaunay.sum()) == 0
    assert int(quality.folded.sum()) == 0
    # Every ring triangle but the first of an open ring starts at an interior edge.
    n_tri = np.asarray(rings.triangle_mask).sum(axis=1)
    expected = np.where(np.asarray(rings.boundary), np.maximum(n_tri - 1, 0), n_tri)
    np.testing.assert_array_equal(np.asarray(quality.edges), expected)


def test_ring_quality_against_angles_and_normals(ellipsoid, twist):
    """Counts of a twisted ellipsoid against angles (arccos) and the normals of the ring
    triangles (cross products), ring by ring; the twist shows in both."""
    points, rings = ellipsoid
    moved = twist(points, 3.0)
    quality = lmm.ring_quality(moved, rings)
    fan, mask = np.asarray(rings.fan), np.asarray(rings.triangle_mask)
    closed = ~np.asarray(rings.boundary)

    def angle(at, p, q):
        u, v = p - at, q - at
        return np.arccos(
            np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
        )

    for i in range(len(points)):
        m = int(mask[i].sum())
        ring = moved[fan[i, : m + 1]]
        centre = moved[i]
        # Triangle t is (i, ring[t], ring[t + 1]); the edge (i, ring[t]) is shared by t - 1 and t.
        opposite_k = angle(ring[1:], centre, ring[:-1])  # at ring[t + 1], opposite (i, ring[t])
        opposite_j = angle(ring[:-1], centre, ring[1:])  # at ring[t], opposite (i, ring[t + 1])
        sums = opposite_k[1:] + opposite_j[:-1]  # edges ring[1] .. ring[m - 1]
        if closed[i]:
            sums = np.append(sums, opposite_k[0] + opposite_j[-1])
        assert int(quality.edges[i]) == sums.size
        assert int(quality.non_delaunay[i]) == int((sums > np.pi).sum()), i
        normals = np.cross(ring[:-1] - centre, ring[1:] - centre)
        folded = normals @ normals.sum(axis=0) < 0
        assert int(quality.folded[i]) == int(folded.sum()), i
    total = quality.non_delaunay.sum() / quality.edges.sum()
    assert 0.1 < float(total) < 0.4  # measured 0.22
    assert int(quality.folded.sum()) > 0  # measured 7


@pytest.mark.parametrize("dim", [3, 5])
def test_sliver_cotangents(ellipsoid, dim):
    """Thin triangles (cotangents up to 93 here) in float32, against float64 from the same
    edges: within 200 eps (1 + |cot|), in R^3 (the 2 x 2 minors) and R^5 (the projection). The
    textbook Gram determinant g11 g22 - g12^2 was 1818 eps (1 + |cot|) off, in both."""
    points, _ = ellipsoid
    x = points @ np.linalg.qr(np.random.default_rng(5).normal(size=(dim, 3)))[0].T
    rings = lmm.build_rings(x)
    geo = lmm.triangle_geometry(x.astype(np.float32), rings)
    valid = np.asarray(geo.valid)
    e = np.asarray(lmm.triangle_geometry(x.astype(np.float32).astype(np.float64), rings).edges)
    a, b = e[valid, 0], e[valid, 1]
    dot = lambda u, v: np.einsum("td,td->t", u, v)  # noqa: E731
    root = np.sqrt(dot(a, a) * dot(b, b) - dot(a, b) ** 2)
    cot = np.stack([dot(a, b), dot(a, a - b), dot(b, b - a)], -1) / root[:, None]
    assert np.abs(cot).max() > 50, "the cloud should have slivers"
    err = np.abs(np.asarray(geo.cot)[valid] - cot) / (1 + np.abs(cot))
    assert err.max() < 200 * np.finfo(np.float32).eps


def test_corner_on_the_opposite_edge_is_masked(ellipsoid):
    """A ring triangle's corner moved onto the middle of its opposite edge (sine 6e-16) is
    degenerate: masked, not given cotangents of 1e8 from the determinant's rounding."""
    points, rings = ellipsoid
    i, j, k = np.asarray(rings.triangles[0, 0])
    moved = points.copy()
    moved[k] = 0.5 * (moved[i] + moved[j])
    assert not bool(lmm.triangle_geometry(moved, rings).valid[0, 0])
    before = np.abs(np.asarray(lmm.stiffness_matrix(points, rings, "elements").offdiag)).max()
    after = np.abs(np.asarray(lmm.stiffness_matrix(moved, rings, "elements").offdiag)).max()
    assert after < 10 * before


def test_cylinder_grid_tiles_exactly():
    """A grid on a curved surface with boundary: its cells are planar and cyclic, every ring of a
    cell must decide it alike, and the boundary rows must come out open."""
    m, rows, height = 120, 13, 0.6
    u, v = np.meshgrid(np.arange(m) * 2 * np.pi / m, np.linspace(-height / 2, height / 2, rows))
    points = np.stack([np.cos(u.ravel()), np.sin(u.ravel()), v.ravel()], axis=1)
    rings = lmm.build_rings(points)
    assert rings.n_boundary == 2 * m and rings.stats()["one_sided_edges"] == 0.0
    cells = m * (rows - 1) * (2 * np.sin(np.pi / m)) * (height / (rows - 1))
    assert float(lmm.area(points, rings)) == pytest.approx(cells, rel=1e-9)


def _ellipsoid_area(a, b, c):
    """Surface area of the ellipsoid with semi-axes a >= b >= c (Legendre's formula)."""
    from scipy.special import ellipeinc, ellipkinc

    phi = np.arccos(c / a)
    m = a * a * (b * b - c * c) / (b * b * (a * a - c * c))
    e, f = ellipeinc(phi, m), ellipkinc(phi, m)
    return 2 * np.pi * c * c + 2 * np.pi * a * b / np.sin(phi) * (
        e * np.sin(phi) ** 2 + f * np.cos(phi) ** 2
    )


def test_open_cylinder_rims_stay_open():
    """Random points on an open unit cylinder, none on its rims: rim rings whose neighbours'
    rings had closed were taken for tips and closed across the mouth, and the area came out
    0.86% above the exact 4 pi; the points stop short of the rims, so a faithful
    triangulation is below it (a Delaunay one in (angle, height), 1.6% below)."""
    rng = np.random.default_rng(0)
    theta, height = 2 * np.pi * rng.random(3000), 2 * rng.random(3000) - 1
    points = np.c_[np.cos(theta), np.sin(theta), height]
    rings = lmm.build_rings(points)
    assert rings.n_boundary >= 20
    assert -0.02 < float(lmm.area(points, rings)) / (4 * np.pi) - 1 < 0.003


def test_given_normals_resolve_a_thin_shape():
    # A pancake 0.1 thick sampled at a spacing of about 0.02: near the rim both faces fall in
    # each neighbourhood, PCA planes tilt and rings open or cross to the far face. From the
    # points alone, the planes of the neighbours' rings close all but a few of those rings
    # (115 stayed open before them) and give the area; the exact normals close them all.
    axes = (1.0, 0.7, 0.05)
    points = lmm.random_ellipsoid(8000, axes=axes, seed=3)
    normals = points / np.square(axes)
    area, volume = _ellipsoid_area(*axes), 4 / 3 * np.pi * np.prod(axes)
    alone = lmm.build_rings(points)
    assert 0 < alone.n_boundary <= 10
    assert abs(float(lmm.area(points, alone)) / area - 1) < 2e-3
    rings = lmm.build_rings(points, normals=normals)
    assert rings.closed
    assert abs(float(lmm.area(points, rings)) / area - 1) < 0.01
    assert abs(float(lmm.volume(points, rings)) / volume - 1) < 0.02
    # Oriented normals also keep the far face out of the rings that reached it.
    facing = (np.asarray(rings.repairs) & lmm.REPAIR_FACING) != 0
    assert facing.sum() > 20
    unit = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    tris, mask = np.asarray(rings.triangles), np.asarray(rings.triangle_mask)
    cos = np.einsum("nd,ntd->nt", unit, unit[tris[:, :, 1]])
    assert (cos[facing][mask[facing]] >= -0.6).all()
    # With arbitrary signs the normals give only the planes: no facing test, same area.
    signs = np.where(np.arange(len(points)) % 3, 2.0, -0.5)[:, None]
    planes_only = lmm.build_rings(points, normals=normals * signs)
    assert planes_only.stats()["facing"] == 0
    assert abs(float(lmm.area(points, planes_only)) / area - 1) < 0.01
    assert abs(float(lmm.volume(points, planes_only)) / volume - 1) < 0.02


def _spindle(a, n, seed):
    """``n`` area-uniform random points on the spindle ``r(z) = a (1 - z^2)``, ``|z| <= 1``,
    and its two sharp tips; with its exact area and volume."""
    from scipy.integrate import quad

    rng = np.random.default_rng(seed)
    z = rng.uniform(-1, 1, 40 * n)
    weight = a * (1 - z * z) * np.sqrt(1 + (2 * a * z) ** 2)  # dA / (dz dphi)
    z = z[rng.uniform(0, weight.max(), z.size) < weight][:n]
    phi, r = rng.uniform(0, 2 * np.pi, z.size), a * (1 - z * z)
    points = np.vstack([np.c_[r * np.cos(phi), r * np.sin(phi), z], [[0, 0, 1], [0, 0, -1]]])
    area = 2 * np.pi * quad(lambda t: a * (1 - t * t) * np.sqrt(1 + (2 * a * t) ** 2), -1, 1)[0]
    return points, area, np.pi * a * a * 16 / 15


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("given", [False, True], ids=["points", "normals"])
def test_sharp_tips_close(seed, given):
    # At a tip (a cone of half-angle 31 degrees) every neighbour lies on one side of the PCA
    # plane, and so does the tip's own projection: its ring opened (two or more per cloud,
    # the volume refused). So did it in the plane of the surface's normal formula, which at
    # a tip is one of its cone's normals. Between closed rings an open one is no boundary;
    # across its neighbours' mean direction they surround it.
    points, area, volume = _spindle(0.3, 2000, seed)
    phi, z = np.arctan2(points[:, 1], points[:, 0]), points[:, 2]
    normals = np.c_[np.cos(phi), np.sin(phi), 0.6 * z] if given else None  # (cos, sin, -r')
    rings = lmm.build_rings(points, normals=normals)
    assert rings.closed
    assert (np.asarray(rings.repairs)[-2:] & lmm.REPAIR_NEIGHBOR_FRAME).all()
    # Inscribed at this spacing, the area and volume come out 0.5-0.7% and 0.8-1.2% low.
    assert abs(float(lmm.area(points, rings)) / area - 1) < 0.01
    assert abs(float(lmm.volume(points, rings)) / volume - 1) < 0.015


def _cube_with_edges(seed: int, n_face: int = 6000, n_edge: int = 30) -> np.ndarray:
    """i.i.d. points on the faces of the cube [-1, 1]^3, evenly spaced points on its edges
    and its corners."""
    rng = np.random.default_rng(seed)
    axis, side = rng.integers(0, 3, n_face), rng.choice([-1.0, 1.0], n_face)
    faces = rng.uniform(-1, 1, (n_face, 3))
    faces[np.arange(n_face), axis] = side
    t = np.linspace(-1, 1, n_edge + 2)[1:-1]
    edges = []
    for a in range(3):
        for s1 in (-1.0, 1.0):
            for s2 in (-1.0, 1.0):
                edge = np.empty((n_edge, 3))
                edge[:, a], edge[:, [b for b in range(3) if b != a]] = t, (s1, s2)
                edges.append(edge)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    return np.vstack([faces, *edges, corners])


@pytest.mark.parametrize("seed, row", [(2, 6232), (3, 6130)])
def test_sharp_edges_close(seed, row):
    # In 6 of 40 such clouds an edge point's 12 nearest neighbours all lay on one face: its
    # PCA plane was that face, the other face projected onto the edge line through the point,
    # and its ring stayed open at K = 96, unflagged, so the volume was refused. So it did in
    # the plane of those neighbours' ring normals and across their mean direction.
    points = _cube_with_edges(seed)
    rings = lmm.build_rings(points)
    assert rings.closed
    assert np.asarray(rings.repairs)[row] & lmm.REPAIR_NEIGHBOR_FRAME
    assert abs(float(lmm.area(points, rings)) / 24 - 1) < 0.003
    assert abs(float(lmm.volume(points, rings)) / 8 - 1) < 0.003


def test_given_exact_normals_match_pca_on_a_sphere():
    points = lmm.random_sphere(4000, seed=2)
    pca = float(lmm.area(points, lmm.build_rings(points)))
    given = float(lmm.area(points, lmm.build_rings(points, normals=points)))
    assert abs(given / (4 * np.pi) - 1) < 0.003
    assert abs(given - pca) / pca < 1e-3


@pytest.mark.parametrize("seed", range(4))
def test_given_normals_on_random_ellipsoids(seed):
    # Random axes in [0.3, 1]: every ring closes, the area and volume have the inscribed
    # polyhedron's small deficit (measured 0.23-0.33% and 0.48-0.67% at 2500 points), the
    # normals' signs do not matter, and no ring is thin enough for the facing test.
    rng = np.random.default_rng(seed)
    axes = np.sort(rng.uniform(0.3, 1.0, 3))[::-1]
    points = lmm.random_ellipsoid(2500, axes=tuple(axes), seed=seed)
    normals = points / axes**2
    area, volume = _ellipsoid_area(*axes), 4 / 3 * np.pi * np.prod(axes)
    rings = lmm.build_rings(points, normals=normals)
    assert rings.closed and rings.stats()["facing"] == 0
    assert -0.005 < float(lmm.area(points, rings)) / area - 1 < 0
    assert -0.01 < float(lmm.volume(points, rings)) / volume - 1 < 0
    signs = np.where(rng.random((len(points), 1)) < 0.5, -1.0, 1.0)
    flipped = lmm.build_rings(points, normals=normals * signs)
    assert float(lmm.volume(points, flipped)) == pytest.approx(
        float(lmm.volume(points, rings)), rel=1e-12
    )
