"""Laplace-Beltrami eigenpairs: the paper's Fig. 4, Neumann, R^4, gradients, invariance, errors."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse.linalg as spla

import lmm_jax as lmm

# Paper, Fig. 4 (uniform sphere): E_max for lambda = 20 and 72. "lmm" is the local mesh row
# (consistent mass matrix), "fem" the mesh finite-element row, which the lumped mass reaches.
FIG4 = {
    "lmm": {
        20: [0.0206, 0.0105, 0.0051, 0.0026, 0.0013],
        72: [0.0721, 0.0363, 0.0176, 0.0090, 0.0044],
    },
    "fem": {
        20: [0.0165, 0.0085, 0.0042, 0.0021, 0.0010],
        72: [0.0660, 0.0342, 0.0169, 0.0087, 0.0043],
    },
}


def e_max(values, n):
    """Worst relative error over the 2n+1 eigenvalues that approximate n(n+1)."""
    cluster = np.asarray(values)[n * n : (n + 1) ** 2]
    return np.abs(cluster / (n * (n + 1)) - 1).max()


@pytest.mark.parametrize("row, nu", [(r, nu) for r, nu in enumerate([10, 14, 20, 28, 40])])
def test_fig4_uniform_sphere(row, nu):
    points = lmm.icosphere(nu)
    rings = lmm.build_rings(points)
    consistent, _ = lmm.eigs(points, rings, 81, lumped=False, method="sparse")
    lumped, _ = lmm.eigs(points, rings, 81, lumped=True, method="sparse")
    for lam, n in ((20, 4), (72, 8)):
        assert round(e_max(consistent, n), 4) == FIG4["lmm"][lam][row]
        assert e_max(lumped, n) <= FIG4["fem"][lam][row] + 5e-5  # the printed digits
    # The symmetrizations agree on a consistent mesh (the paper: to 1e-10).
    average, _ = lmm.eigs(points, rings, 25, lumped=False, symmetrize="average", method="sparse")
    np.testing.assert_allclose(np.asarray(average), np.asarray(consistent)[:25], atol=1e-8)


def test_random_sphere_converges():
    errors = []
    for n in (2000, 4000, 8000, 16000):
        points = lmm.random_sphere(n, seed=7)
        values, _ = lmm.eigs(points, lmm.build_rings(points), 25)
        errors.append(e_max(values, 4))
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors
    assert errors[-1] <= 0.015  # the bound
    assert errors[-1] <= 0.004, errors  # measured 0.025, 0.0105, 0.0046, 0.0022


def test_hemisphere_neumann():
    points = lmm.random_hemisphere(8000, seed=3)
    rings = lmm.build_rings(points)
    assert rings.n_boundary > 0
    values, _ = lmm.eigs(points, rings, 15)
    exact = np.repeat([0, 2, 6, 12, 20], [1, 2, 3, 4, 5])  # l(l+1) with multiplicity l+1
    assert abs(float(values[0])) < 1e-8
    np.testing.assert_allclose(np.asarray(values)[1:], exact[1:], rtol=0.02)  # the issue's
    np.testing.assert_allclose(np.asarray(values)[1:], exact[1:], rtol=0.005)  # measured 0.23%


def test_flat_torus_r4():
    points = lmm.flat_torus(64)
    values, _ = lmm.eigs(points, lmm.build_rings(points), 25)
    exact = np.sort([a * a + b * b for a in range(-3, 4) for b in range(-3, 4)])[:25]
    assert abs(float(values[0])) < 1e-8
    np.testing.assert_allclose(np.asarray(values)[1:], exact[1:], rtol=0.01)  # the issue's
    np.testing.assert_allclose(np.asarray(values)[1:], exact[1:], rtol=0.005)  # measured 0.24%


def test_eigenvectors_m_orthonormal_and_dense_matches_sparse(ellipsoid):
    points, rings = ellipsoid
    vals_d, vecs_d = lmm.eigs(points, rings, 10, method="dense")
    vals_s, vecs_s = lmm.eigs(points, rings, 10, method="sparse")
    np.testing.assert_allclose(np.asarray(vals_s), np.asarray(vals_d), rtol=1e-9, atol=1e-9)
    m = np.asarray(lmm.mass_matrix(points, rings, lumped=True).todense())  # the default
    v = np.asarray(vecs_d)
    np.testing.assert_allclose(v.T @ m @ v, np.eye(10), atol=1e-10)
    s = np.asarray(lmm.stiffness_matrix(points, rings, symmetrize="elements").todense())
    np.testing.assert_allclose(s @ v, m @ v * np.asarray(vals_d), atol=1e-8)
    # Same eigenvectors up to the documented sign rule (largest entry positive).
    np.testing.assert_allclose(
        np.abs(np.asarray(vecs_s)[:, 1:4].T @ m @ v[:, 1:4]), np.eye(3), atol=1e-6
    )


@pytest.mark.parametrize("method", ["dense", "sparse"])
def test_float32_points_solved_in_float64_on_the_host(method):
    """From float32 points the host solvers give float32 eigenpairs as accurate as the float32
    matrices allow. (In float32 arithmetic ``"dense"`` was 4.3e-4 off here: its absolute
    error is eps32 times the largest eigenvalue, about 1e5 on random points.)"""
    points = lmm.random_sphere(500, seed=5)
    rings = lmm.build_rings(points)
    ref, _ = lmm.eigs(points, rings, 16, method="dense")
    vals, vecs = lmm.eigs(points.astype(np.float32), rings, 16, method=method)
    assert vals.dtype == vecs.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(vals)[1:], np.asarray(ref)[1:], rtol=3e-6)


def test_stiffness_matrix_properties(ellipsoid):
    points, rings = ellipsoid
    for sym in ("select", "average", "elements"):
        s = np.asarray(lmm.stiffness_matrix(points, rings, symmetrize=sym).todense())
        np.testing.assert_allclose(s, s.T, atol=1e-14)
        np.testing.assert_allclose(s.sum(axis=1), 0.0, atol=1e-12)  # constants in the kernel
        assert np.linalg.eigvalsh(s).min() > -1e-10
        # Dirichlet energy of a linear function ~ |grad|^2 * area.
    x = points[:, 0]
    s = lmm.stiffness_matrix(points, rings)
    energy = float(x @ np.asarray(s @ x))
    assert 0 < energy < float(lmm.area(points, rings))
    with pytest.raises(ValueError, match="symmetrize"):
        lmm.stiffness_matrix(points, rings, symmetrize="max")


@pytest.mark.parametrize("symmetrize", ["select", "average", "elements"])
def test_matrices_on_a_mesh_are_the_linear_fem_ones(symmetrize):
    """On the geodesic sphere every ring is the mesh's first ring, so eq. 23-25 are the
    cotangent stiffness matrix and eq. 13-15 the P1 mass matrix, built here from the faces."""
    points, faces = lmm.icosphere(6, return_faces=True)
    rings = lmm.build_rings(points)
    n = len(points)
    stiff, mass = np.zeros((n, n)), np.zeros((n, n))
    for t in faces:
        x = points[t]
        area = 0.5 * np.linalg.norm(np.cross(x[1] - x[0], x[2] - x[0]))
        for c in range(3):  # the angle at corner c weighs the opposite edge (a, b)
            a, b = t[(c + 1) % 3], t[(c + 2) % 3]
            u, v = points[a] - points[t[c]], points[b] - points[t[c]]
            cot = np.dot(u, v) / np.linalg.norm(np.cross(u, v))
            stiff[a, b] -= cot / 2
            stiff[b, a] -= cot / 2
            mass[a, b] += area / 12
            mass[b, a] += area / 12
            mass[t[c], t[c]] += area / 6
    stiff -= np.diag(stiff.sum(axis=1))
    got = np.asarray(lmm.stiffness_matrix(points, rings, symmetrize).todense())
    np.testing.assert_allclose(got, stiff, rtol=0, atol=1e-13)
    np.testing.assert_allclose(
        np.asarray(lmm.mass_matrix(points, rings).todense()), mass, rtol=0, atol=1e-15
    )


def _fd(fun, points, direction, h=1e-3):
    """Central difference with one Richardson step: O(h^4) truncation, so that h can stay large
    against the ~1e-11 rounding of the eigensolver."""

    def central(h):
        return (fun(points + h * direction) - fun(points - h * direction)) / (2 * h)

    return (4 * central(h / 2) - central(h)) / 3


@pytest.mark.parametrize("lumped", [False, True])
def test_eigenvalue_gradients(ellipsoid, rng, lumped):
    points, rings = ellipsoid
    direction = rng.standard_normal(points.shape)
    direction /= np.linalg.norm(direction)
    values = np.asarray(lmm.eigs(points, rings, 9, lumped=lumped)[0])
    simple = [
        j
        for j in range(1, 9)
        if min(abs(values[j] - values[j - 1]), abs(values[j + 1] - values[j]) if j < 8 else 1)
        > 1e-2 * values[j]
    ]
    assert simple
    for j in simple:
        fun = lambda p, j=j: float(lmm.eigs(p, rings, 9, lumped=lumped)[0][j])  # noqa: E731
        grad = jax.grad(lambda p, j=j: lmm.eigs(p, rings, 9, lumped=lumped)[0][j])(
            jnp.asarray(points)
        )
        # Relative to the directional derivative itself (measured: 3e-10 to 6e-9); it was
        # relative to the gradient's norm, up to 670 times larger, which let through 7e-3.
        along = float(jnp.sum(grad * direction))
        assert abs(along - _fd(fun, points, direction)) <= 1e-5 * abs(along), j

    # The same under jit (the host solver runs through pure_callback).
    def loss(p):
        return jnp.sum(lmm.eigs(p, rings, 9, lumped=lumped)[0][1:5])

    eager = jax.grad(loss)(jnp.asarray(points))
    np.testing.assert_allclose(jax.jit(jax.grad(loss))(jnp.asarray(points)), eager, atol=1e-9)


@pytest.mark.parametrize(
    ("method", "lumped"),
    [("sparse", True), ("dense", False), ("jax-dense", True), ("jax-lobpcg", True)],
)
def test_eigenvector_gradients(ellipsoid, rng, method, lumped):
    points, rings = ellipsoid
    weights = rng.standard_normal((len(points), 8))
    direction = rng.standard_normal(points.shape)
    direction /= np.linalg.norm(direction)

    def loss(p):
        # Eigenvectors 1, 3, 4 (simple eigenvalues: 2.5, 3.8, 7.9), the constant eigenvector 0
        # and an eigenvalue, so every term of the VJP is exercised.
        vals, vecs = lmm.eigs(p, rings, 8, lumped=lumped, method=method)
        used = jnp.array([1.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0])
        return jnp.sum(used * jnp.sum(weights * vecs, axis=0) ** 2) + 0.3 * vals[2]

    grad = jax.grad(loss)(jnp.asarray(points))
    along = float(jnp.sum(grad * direction))
    assert abs(along - _fd(lambda p: float(loss(p)), points, direction)) <= 1e-5 * abs(along)
    np.testing.assert_allclose(jax.jit(jax.grad(loss))(jnp.asarray(points)), grad, atol=1e-9)


def test_reverse_mode_only_and_dense_hessian_vector_products(rng):
    """A custom VJP has no forward mode: ``jax.jvp`` says so. With ``method="jax-dense"`` the
    backward pass is plain JAX, so ``jvp`` of ``grad`` (a Hessian-vector product) works and
    agrees with central differences of the gradient."""
    points = jnp.asarray(lmm.random_ellipsoid(300, axes=(1.0, 0.8, 0.6), seed=12))
    rings = lmm.build_rings(points)
    direction = rng.standard_normal(points.shape)
    direction = jnp.asarray(direction / np.linalg.norm(direction))
    with pytest.raises(TypeError, match="forward-mode"):
        jax.jvp(lambda p: lmm.eigs(p, rings, 4)[0], (points,), (direction,))
    with pytest.raises(ValueError, match="callbacks do not support JVP"):  # as documented
        jax.hessian(lambda p: lmm.eigs(p, rings, 4)[0][1])(points)
    grad = jax.jit(jax.grad(lambda p: lmm.eigs(p, rings, 6, method="jax-dense")[0][1]))
    hvp = np.asarray(jax.jit(lambda p: jax.jvp(grad, (p,), (direction,))[1])(points))
    fd = np.asarray(_fd(lambda p: np.asarray(grad(p)), points, direction))
    assert np.linalg.norm(hvp - fd) <= 1e-5 * np.linalg.norm(fd)


def test_eigenvector_of_a_repeated_eigenvalue_has_no_gradient(ico10):
    points, rings = ico10  # lambda_1 = lambda_2 = lambda_3 on the icosphere, to rounding
    # The message shows the eigenvalue itself (2, not the solver's 2 / 16 in the mass
    # matrix's units).
    lam = float(lmm.eigs(points, rings, 5)[0][2])
    match = rf"eigenvector 2 belongs to a repeated eigenvalue \({lam:.6g}\)"
    with pytest.raises(ValueError, match=match):
        jax.grad(lambda p: jnp.sum(lmm.eigs(p, rings, 5)[1][:, 2]))(jnp.asarray(points))
    # The dense JAX path cannot raise under jit: it says so with NaN.
    grad = jax.grad(lambda p: jnp.sum(lmm.eigs(p, rings, 5, method="jax-dense")[1][:, 2]))
    assert np.isnan(np.asarray(grad(jnp.asarray(points)))).all()


def test_float32_repeated_eigenvalue_is_detected():
    """float32 rounding splits the icosphere's l = 1 triple by about 2e-7: a fixed 1e-10 gap
    let its eigenvectors' gradients through as finite numbers, different for every method."""
    points = lmm.icosphere(6)
    rings = lmm.build_rings(points)
    p32 = jnp.asarray(points, jnp.float32)
    for method in ("auto", "jax-lobpcg"):
        with pytest.raises(ValueError, match="eigenvector 2 belongs to a repeated eigenvalue"):
            jax.grad(lambda p, m=method: jnp.sum(lmm.eigs(p, rings, 10, method=m)[1][:, 2]))(p32)
    grad = jax.grad(lambda p: jnp.sum(lmm.eigs(p, rings, 10, method="jax-dense")[1][:, 2]))
    assert np.isnan(np.asarray(grad(p32))).all()


@pytest.mark.parametrize("method", ["auto", "jax-dense"])
def test_float32_eigenvalue_gradients_at_any_scale(method):
    """Points scaled by c give eigenvalue gradients scaled by c^-3. In float32 the cotangents
    of the mass matrix's entries, lambda v v ~ c^-4, had left the range: 3% off at c = 1e9,
    138% at 1e10, NaN at 3e-10. Up to 1e10 the gradient itself, ~ c^-3, is a normal float32."""
    points = lmm.random_ellipsoid(400, seed=9)
    rings = lmm.build_rings(points)

    def grad(p):
        return jax.grad(lambda q: lmm.eigs(q, rings, 6, method=method)[0][4])(p)

    base = np.asarray(grad(jnp.asarray(points)))
    for c in (1e-12, 3e-10, 1e9, 1e10):
        scaled = np.asarray(grad(jnp.asarray(points * c, jnp.float32)), np.float64) * c**3
        err = np.linalg.norm(scaled - base) / np.linalg.norm(base)
        assert err < 3e-3, (c, err)


def test_repeated_eigenvalue_cluster_sum_is_differentiable(ico10, rng):
    """On the sphere lambda_1..3 coincide; their sum has a gradient, checked by differences."""
    points, rings = ico10
    direction = rng.standard_normal(points.shape)
    direction /= np.linalg.norm(direction)

    def cluster(p):
        return jnp.sum(lmm.eigs(p, rings, 4)[0][1:4])

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a whole cluster: no warning
        grad = jax.grad(cluster)(jnp.asarray(points))
    assert float(jnp.sum(grad * direction)) == pytest.approx(
        _fd(lambda p: float(cluster(p)), points, direction), rel=1e-5
    )
    # One member has no derivative: the value returned depends on the solver's basis (it was
    # returned without a word), eagerly and under jit.
    member = jax.grad(lambda p, r: lmm.eigs(p, r, 4)[0][2])
    for grad in (member, jax.jit(member)):
        with pytest.warns(RuntimeWarning, match=r"weighs the members of a repeated eigenvalue"):
            grad(jnp.asarray(points), rings)
            jax.effects_barrier()


def test_invariance(ellipsoid, rng):
    points, rings = ellipsoid
    base = np.asarray(lmm.eigs(points, rings, 8)[0])[1:]
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    for moved, factor in ((points + 5.0, 1.0), (points @ q.T, 1.0), (3.0 * points, 1 / 9.0)):
        vals = np.asarray(lmm.eigs(moved, lmm.build_rings(moved), 8)[0])[1:]
        np.testing.assert_allclose(vals, base * factor, rtol=1e-8)


@pytest.mark.parametrize(
    ("method", "lumped"),
    [
        ("sparse", True),
        ("sparse", False),
        ("dense", True),
        ("jax-dense", True),
        ("jax-lobpcg", True),
    ],
)
def test_eigenpairs_scale_as_one_over_c_squared(method, lumped):
    """Scaled points give ``lambda / c^2`` and M-orthonormal eigenvectors at every scale. The
    shift-invert path skipped members of the icosphere's repeated eigenvalues at 1e-9, 1e-6
    and 2^-20 (ARPACK's convergence test is absolute for Ritz values below eps^(2/3), and
    those of ``(S - sigma M)^-1 M`` are ~ c^2)."""
    points = lmm.icosphere(4)
    rings = lmm.build_rings(points)
    base = np.asarray(lmm.eigs(points, rings, 10, lumped=lumped, method=method)[0])
    for c in (1e-9, 1e-6, 2.0**-20, 1e6):
        scaled = c * points
        vals, vecs = lmm.eigs(scaled, rings, 10, lumped=lumped, method=method)
        vals = np.asarray(vals) * c**2
        np.testing.assert_allclose(vals[1:], base[1:], rtol=1e-9, err_msg=f"c={c:g}")
        assert abs(vals[0]) <= 1e-9 * base[1], c
        mass = lmm.mass_matrix(scaled, rings, lumped=lumped)
        gram = np.asarray(vecs.T @ (mass @ vecs))
        np.testing.assert_allclose(gram, np.eye(10), atol=1e-9, err_msg=f"c={c:g}")


def test_shift_invert_at_tiny_scales():
    """At 1e-55 (inside the float64 kernels' range) ARPACK stopped with "starting vector is
    zero", reported as a singular factorization; on random points at 1e-12 and 1e-14 an
    eigenvalue was skipped (0.19% off)."""
    points = lmm.icosphere(4)
    rings = lmm.build_rings(points)
    base = np.asarray(lmm.eigs(points, rings, 10, method="sparse")[0])
    vals = np.asarray(lmm.eigs(1e-55 * points, rings, 10, method="sparse")[0]) * 1e-110
    np.testing.assert_allclose(vals[1:], base[1:], rtol=1e-9)
    points = lmm.random_sphere(300, seed=0)
    rings = lmm.build_rings(points)
    base = np.asarray(lmm.eigs(points, rings, 6, method="sparse")[0])
    for c in (1e-12, 1e-14):
        vals = np.asarray(lmm.eigs(c * points, rings, 6, method="sparse")[0]) * c**2
        np.testing.assert_allclose(vals[1:], base[1:], rtol=1e-9, err_msg=f"c={c:g}")


@pytest.mark.parametrize("c", [1e15, 1e10, 1e-10, 1e-14])
def test_float32_jax_lobpcg_at_large_and_small_scales(c):
    """float32 LOBPCG was 86x off at 1e15, 1e-10 and 1e-14 and 0.94 at 1e10 (its convergence
    test squares residuals and row sums of M^-1 S, ~ 1/c^2, which over- or underflowed float32);
    against float32 ``"dense"`` (solved in float64 from the same float32 matrices)."""
    points = (c * lmm.random_sphere(300, seed=0)).astype(np.float32)
    rings = lmm.build_rings(points)
    ref = np.asarray(lmm.eigs(points, rings, 5, method="dense")[0], np.float64) * c**2
    vals, _ = lmm.eigs(points, rings, 5, method="jax-lobpcg")
    assert vals.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(vals, np.float64)[1:] * c**2, ref[1:], rtol=1e-3)


def test_bad_k(ellipsoid):
    points, rings = ellipsoid
    for k, err in ((0, ValueError), (-1, ValueError), (600, ValueError), (2.5, TypeError)):
        with pytest.raises(err, match="k must"):
            lmm.eigs(points, rings, k)
    with pytest.raises(ValueError, match="below N - 1"):
        lmm.eigs(points, rings, 599, method="sparse")
    with pytest.raises(ValueError, match="method"):
        lmm.eigs(points, rings, 3, method="lobpcg")


@pytest.mark.filterwarnings(r"ignore:k=\d+ leaves \d+ of \d+ rings uncertain")
def test_collapsed_ring_is_named(ellipsoid):
    """A ring moved onto its centre leaves a zero row in M: SciPy raised LinAlgError ("B is
    not positive definite") or a singular factorization, and the JAX solvers NaN."""
    points, rings = ellipsoid
    ring = np.asarray(rings.neighbors)[5][np.asarray(rings.neighbor_mask)[5]]
    collapsed = np.array(points)
    collapsed[ring] = points[5]
    for method in ("dense", "sparse", "jax-dense", "jax-lobpcg"):
        for lumped in (True, False) if method != "jax-lobpcg" else (True,):
            with pytest.raises(ValueError, match=r"mass matrix is singular: \d+ points .*first: 5"):
                lmm.eigs(collapsed, rings, 4, method=method, lumped=lumped)
    # Rings with no triangles at all (a fixed k too small): not said to be points that moved.
    tiny = lmm.icosphere(3)
    with pytest.raises(ValueError, match="no triangles .* too small a fixed k"):
        with pytest.warns(UserWarning, match="connected components"):
            lmm.eigs(tiny, lmm.build_rings(tiny, 3), 5)


def test_degenerate_geometry_under_jit_gives_nan():
    """Points collapsed onto a line or onto one point, with the rings of the good cloud: the
    mass matrix is zero. Eagerly every method names it; under jit, where its values cannot be
    seen before the solve, every method returns NaN (the host ones raised inside their
    callback, an internal runtime error), and so does the gradient."""
    points = lmm.random_sphere(300, seed=0)
    rings = lmm.build_rings(points)
    line = np.zeros_like(points)
    line[:, 0] = points[:, 0]
    methods = ("dense", "sparse", "jax-dense")  # jax-lobpcg gave NaN already (slow to compile)

    @jax.jit
    def solve(p):  # one compilation for all
        pairs = [lmm.eigs(p, rings, 4, method=method) for method in methods]
        return pairs, jax.grad(lambda q: jnp.sum(lmm.eigs(q, rings, 4)[0]))(p)

    for bad in (line, np.zeros_like(points)):
        for method in (*methods, "jax-lobpcg"):
            with pytest.raises(ValueError, match="mass matrix is singular"):
                lmm.eigs(bad, rings, 4, method=method)
        pairs, grad = solve(jnp.asarray(bad))
        for method, (vals, vecs) in zip(methods, pairs, strict=True):
            assert np.isnan(np.asarray(vals)).all() and np.isnan(np.asarray(vecs)).all(), method
        assert np.isnan(np.asarray(grad)).all()


def test_disconnected_cloud_warns_and_has_one_zero_per_component():
    a = lmm.icosphere(5)
    points = np.concatenate([a, a + 4.0])
    rings = lmm.build_rings(points)
    assert rings.n_components == 2
    with pytest.warns(UserWarning, match="2 connected components"):
        values, _ = lmm.eigs(points, rings, 3)
    np.testing.assert_allclose(np.asarray(values)[:2], 0.0, atol=1e-9)
    assert float(values[2]) > 1.0
    with pytest.raises(ValueError, match="connected"):
        lmm.poisson(points, rings, points[:, 0])


def test_select_stiffness_that_leaves_points_uncoupled_is_reported():
    """With radial noise of 2% some rings disagree, and eq. 25 leaves points with no coupling:
    eigs gave six zero eigenvalues without a word and poisson a solution of 8e20."""
    noise = 1 + 0.02 * np.random.default_rng(3).standard_normal((1500, 1))
    points = lmm.random_sphere(1500, seed=2) * noise
    rings = lmm.build_rings(points)
    assert rings.n_components == 1
    with pytest.warns(UserWarning, match="couples the points into [2-9] components"):
        values, _ = lmm.eigs(points, rings, 6, symmetrize="select")
    assert np.abs(np.asarray(values)).max() < 1e-9
    with pytest.raises(ValueError, match="connected stiffness matrix"):
        lmm.poisson(points, rings, points[:, 2], symmetrize="select")
    # The default keeps them coupled: one zero eigenvalue, no warning.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        values, _ = lmm.eigs(points, rings, 6)
    assert float(values[1]) > 1.0


def test_solver_failures_are_clear(ellipsoid, monkeypatch):
    points, rings = ellipsoid

    def no_convergence(*args, **kwargs):
        raise spla.ArpackNoConvergence("no", np.zeros(2), np.zeros((600, 2)))

    monkeypatch.setattr(spla, "eigsh", no_convergence)
    with pytest.raises(RuntimeError, match="did not converge"):
        lmm.eigs(points, rings, 5, method="sparse")

    def singular(*args, **kwargs):
        raise RuntimeError("Factor is exactly singular")

    monkeypatch.setattr(spla, "eigsh", singular)
    with pytest.raises(RuntimeError, match="shift-invert factorization"):
        lmm.eigs(points, rings, 5, method="sparse")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lmm.eigs(points, rings, 5, method="dense")  # unaffected, and no warning


@pytest.mark.parametrize("lumped", [True, False])
def test_jax_dense_solver_matches_and_vmaps(ellipsoid, lumped):
    points, rings = ellipsoid
    ref, ref_vecs = lmm.eigs(points, rings, 8, lumped=lumped, method="dense")
    vals, vecs = lmm.eigs(points, rings, 8, lumped=lumped, method="jax-dense")
    np.testing.assert_allclose(np.asarray(vals), np.asarray(ref), rtol=1e-9, atol=1e-9)
    # Same sign rule, so simple eigenvectors agree entry by entry.
    np.testing.assert_allclose(np.asarray(vecs)[:, 5], np.asarray(ref_vecs)[:, 5], atol=1e-8)
    grad = jax.grad(lambda p: lmm.eigs(p, rings, 8, lumped=lumped, method="jax-dense")[0][5])
    grad_ref = jax.grad(lambda p: lmm.eigs(p, rings, 8, lumped=lumped, method="dense")[0][5])
    x = jnp.asarray(points)
    np.testing.assert_allclose(np.asarray(grad(x)), np.asarray(grad_ref(x)), atol=1e-9)
    # No host round trip: it batches under vmap (eigenvalues scale as 1/c^2).
    batch = jnp.stack([x, 2.0 * x])
    both = jax.vmap(lambda p: lmm.eigs(p, rings, 4, lumped=lumped, method="jax-dense")[0])(batch)
    np.testing.assert_allclose(np.asarray(both[1]), np.asarray(both[0]) / 4, rtol=1e-8, atol=1e-9)


def test_jax_lobpcg_matches_sparse_and_composes(ellipsoid):
    points, rings = ellipsoid
    ref, ref_vecs = lmm.eigs(points, rings, 8, method="sparse")
    vals, vecs = lmm.eigs(points, rings, 8, method="jax-lobpcg")
    np.testing.assert_allclose(np.asarray(vals), np.asarray(ref), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(vecs)[:, 5], np.asarray(ref_vecs)[:, 5], atol=1e-8)
    x = jnp.asarray(points)
    grad = jax.jit(jax.grad(lambda p: lmm.eigs(p, rings, 8, method="jax-lobpcg")[0][5]))
    grad_ref = jax.grad(lambda p: lmm.eigs(p, rings, 8, method="sparse")[0][5])
    np.testing.assert_allclose(np.asarray(grad(x)), np.asarray(grad_ref(x)), atol=1e-9)
    batch = jnp.stack([x, 2.0 * x])
    both = jax.vmap(lambda p: lmm.eigs(p, rings, 4, method="jax-lobpcg")[0])(batch)
    np.testing.assert_allclose(np.asarray(both[1]), np.asarray(both[0]) / 4, rtol=1e-8, atol=1e-9)


def test_jax_lobpcg_on_a_random_sphere():
    """Near-repeated clusters (l = 1..4) and the huge local eigenvalue of a close point pair
    (here 2e-6 apart: 4e7 times the typical diagonal of M^-1 S)."""
    points = lmm.random_sphere(2000, seed=7)
    close = points[0] + np.array([1e-6, 2e-6, 0.0])
    points = np.concatenate([points, close[None] / np.linalg.norm(close)])
    rings = lmm.build_rings(points)
    ref, _ = lmm.eigs(points, rings, 25, method="sparse")
    vals, vecs = lmm.eigs(points, rings, 25, method="jax-lobpcg")
    np.testing.assert_allclose(np.asarray(vals), np.asarray(ref), rtol=1e-9, atol=1e-9)
    mass = lmm.mass_matrix(points, rings, lumped=True)
    gram = np.asarray(vecs.T @ (mass @ vecs))
    np.testing.assert_allclose(gram, np.eye(25), atol=1e-9)
    # float32 converges too (to its rounding floor; a floor set by the largest row of M^-1 S
    # would take the random start's Ritz values as converged).
    single, _ = lmm.eigs(jnp.asarray(points, jnp.float32), rings, 25, method="jax-lobpcg")
    assert single.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(single)[1:], np.asarray(ref)[1:], rtol=1e-3)


def test_jax_lobpcg_refuses_and_fails_clearly(ellipsoid, monkeypatch):
    points, rings = ellipsoid
    with pytest.raises(ValueError, match="lumped mass matrix"):
        lmm.eigs(points, rings, 5, lumped=False, method="jax-lobpcg")
    with pytest.raises(ValueError, match="k must be at most N / 3 - 10 = 190"):
        lmm.eigs(points, rings, 191, method="jax-lobpcg")
    monkeypatch.setattr(lmm._spectrum, "_LOBPCG_MAX_ITER", 2)
    with pytest.raises(RuntimeError, match="LOBPCG did not converge in 2 iterations"):
        lmm.eigs(points, rings, 5, method="jax-lobpcg")
    with pytest.raises(RuntimeError, match="LOBPCG did not converge"):
        jax.jit(lambda p: lmm.eigs(p, rings, 5, method="jax-lobpcg")[0])(jnp.asarray(points))


def test_stiffness_at_an_unsampled_boundary():
    """i.i.d. points in the unit square, none on its edges: slivers along the convex hull leave
    edges that only one of their end points has in its ring. Eq. 24 as printed gave an
    eigenvalue of -2335 here (shift-invert near zero never sees it; LOBPCG, which finds the
    smallest, does); "average" and "elements" stay semi-definite, and "elements" also keeps
    the first Neumann eigenvalues pi^2 (a^2 + b^2) within 5% where "average" is 10-45% off."""
    points = np.random.default_rng(0).random((2000, 2))
    rings = lmm.build_rings(points)
    m = np.diag(np.asarray(lmm.mass_matrix(points, rings, lumped=True).diagonal))

    def lowest(symmetrize, count):
        s = lmm.stiffness_matrix(points, rings, symmetrize).to_scipy().toarray()
        return scipy.linalg.eigh(s, m, eigvals_only=True, subset_by_index=[0, count - 1])

    exact = np.pi**2 * np.sort([a * a + b * b for a in range(4) for b in range(4)])[:10]
    low = {symmetrize: lowest(symmetrize, 10) for symmetrize in ("average", "elements")}
    for values in low.values():
        assert values[0] >= -1e-8 * values[1]
    assert np.abs(low["elements"][1:] / exact[1:] - 1).max() < 0.05
    assert np.abs(low["average"][1:] / exact[1:] - 1).max() > 0.1
    assert lowest("average-raw", 1)[0] < -1e3
    sparse, _ = lmm.eigs(points, rings, 4, method="sparse")
    lobpcg, _ = lmm.eigs(points, rings, 4, method="jax-lobpcg")
    np.testing.assert_allclose(np.asarray(lobpcg), np.asarray(sparse), rtol=1e-8, atol=1e-8)
