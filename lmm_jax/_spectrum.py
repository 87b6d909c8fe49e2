"""Laplace-Beltrami eigenpairs of the cloud, differentiable in the points (paper eq. 21-26).

The generalized problem ``S v = lambda M v`` is solved on the host (SciPy: dense ``eigh`` for
small clouds, ``eigsh`` in shift-invert mode otherwise), through ``jax.pure_callback`` when
traced so that it composes with ``jax.jit``; or in JAX itself (dense ``eigh``, or block LOBPCG
for large clouds on accelerators). Gradients come from a custom VJP, never by
unrolling the solver: ``d lambda = v^T (dS - lambda dM) v`` for M-normalised ``v``, and for
eigenvectors one bordered sparse solve each (see :func:`eigs`).
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import _validate
from ._matrices import (
    RingMatrix,
    check_symmetrize,
    coupled_components,
    mass_matrix,
    stiffness_matrix,
)
from ._rings import Rings

__all__ = ["eigs"]

_DENSE_MAX = 500  # "auto" solves clouds up to this size densely (sparse wins above, measured)


def _host_matrices(s_diag, s_off, m_diag, m_off, cols):
    """``S`` and ``M`` as float64 SciPy CSC arrays from their :class:`RingMatrix` parts
    (``m_off`` is a 0-d placeholder for the lumped mass matrix).

    Float64 whatever the points' dtype: a dense solve in float32 has an absolute eigenvalue
    error of about eps32 times the largest eigenvalue, which the stiffest ring sets (on 500
    random sphere points ``"dense"`` in float32 was 4.3e-4 off float64, relative; in float64
    from the same float32 matrices 9e-7, their own rounding).
    """
    f64 = functools.partial(np.asarray, dtype=np.float64)
    s = RingMatrix(f64(s_diag), f64(s_off), np.asarray(cols)).to_scipy("csc")
    m_off = None if m_off is None or np.ndim(m_off) == 0 else f64(m_off)
    return s, RingMatrix(f64(m_diag), m_off, np.asarray(cols)).to_scipy("csc")


def _finite(*arrays) -> bool:
    # Only traced points reach the host callbacks unchecked: for NaN or infinite ones they
    # return NaN, as the other kernels do under jit, not a SciPy error inside the callback.
    return all(np.isfinite(a).all() for a in arrays)


def _check_mass(m_diag) -> None:
    """Refuse a mass matrix with a zero row: SciPy would fail on it ("B is not positive
    definite", a singular LU) and the JAX solvers return NaN."""
    dead = np.asarray(m_diag) <= 0
    if dead.any():
        raise ValueError(
            f"eigs: the mass matrix is singular: {np.count_nonzero(dead)} points have no ring "
            f"area (first: {_validate._first_bad(dead)}): their rings have no triangles (built "
            "with too small a fixed k) or only degenerate ones (points moved onto each "
            "other); rebuild the rings (k=None adapts) or move the points apart"
        )


def _host_eigs(s_diag, s_off, m_diag, m_off, cols, *, k, method, traced=False):
    """The k smallest eigenpairs of ``S v = lambda M v`` on the host (NumPy in, NumPy out).

    ``traced``: called through ``pure_callback``, where a singular mass matrix gives NaN, as in
    the JAX methods under ``jit``: an exception raised in a callback reaches the caller as an
    internal runtime error, with a logged traceback, instead of the ``ValueError``.
    """
    dtype = np.asarray(s_diag).dtype
    n = np.shape(s_diag)[0]
    if not _finite(s_diag, s_off, m_diag, m_off) or (traced and np.any(np.asarray(m_diag) <= 0)):
        return np.full(k, np.nan, dtype), np.full((n, k), np.nan, dtype)
    _check_mass(m_diag)
    s, m = _host_matrices(s_diag, s_off, m_diag, m_off, cols)
    if method == "dense":
        vals, vecs = scipy.linalg.eigh(s.toarray(), m.toarray(), subset_by_index=[0, k - 1])
    else:
        # Shift slightly below zero: S - sigma M is then positive definite even though S is
        # singular (constants), and the eigenvalues nearest sigma are the smallest ones. The
        # shift is relative to the mean of diag(M^-1 S), so it scales with the eigenvalues.
        sigma = -1e-6 * float(s.diagonal().sum() / m.diagonal().sum())
        v0 = np.random.default_rng(0).standard_normal(n)
        try:
            # SciPy factorizes with a column ordering for unsymmetric matrices (COLAMD). This
            # one is symmetric positive definite: a minimum-degree ordering of A + A^T with
            # diagonal pivots gives 2.4x fewer nonzeros in L + U on a 100k random sphere, and
            # the solve (one per Lanczos step) is correspondingly cheaper.
            lu = spla.splu(
                (s - sigma * m).tocsc(),
                permc_spec="MMD_AT_PLUS_A",
                options=dict(SymmetricMode=True),
            )
            inverse = spla.LinearOperator((n, n), matvec=lu.solve, dtype=lu.L.dtype)
            vals, vecs = spla.eigsh(s, k=k, M=m, sigma=sigma, which="LM", v0=v0, OPinv=inverse)
        except spla.ArpackNoConvergence as err:
            raise RuntimeError(
                f"eigs: ARPACK did not converge for k={k} ({len(err.eigenvalues)} of {k} "
                "eigenvalues found); try a smaller k or method='dense'"
            ) from err
        except RuntimeError as err:  # the shift-invert factorization failed
            raise RuntimeError(
                f"eigs: the shift-invert factorization of S - sigma M failed ({err}); the "
                "matrices may be singular (check rings.stats() for degenerate rings)"
            ) from err
        order = np.argsort(vals)
        vals, vecs = vals[order], vecs[:, order]
    # A deterministic sign: the largest entry of each eigenvector is positive.
    big = np.argmax(np.abs(vecs), axis=0)
    vecs = vecs * np.sign(vecs[big, np.arange(vecs.shape[1])])
    return vals.astype(dtype), vecs.astype(dtype)


def _jax_dense(s: RingMatrix, m: RingMatrix, k: int):
    """The k smallest eigenpairs by a dense generalized ``eigh`` in JAX (no host round trip)."""
    a = s.todense()
    if m.offdiag is None:  # lumped: M^(-1/2) S M^(-1/2)
        scale = 1.0 / jnp.sqrt(m.diagonal)
        vals, w = jnp.linalg.eigh(scale[:, None] * a * scale[None, :])
        vecs = scale[:, None] * w[:, :k]
    else:  # consistent: L^-1 S L^-T with M = L L^T
        chol = jnp.linalg.cholesky(m.todense())
        half = jax.scipy.linalg.solve_triangular(chol, a, lower=True)
        c = jax.scipy.linalg.solve_triangular(chol, half.T, lower=True)
        vals, w = jnp.linalg.eigh(0.5 * (c + c.T))
        vecs = jax.scipy.linalg.solve_triangular(chol.T, w[:, :k], lower=False)
    return _validate.nan_unless_finite((vals[:k], _fix_signs(vecs)), s, m)


# LOBPCG: iteration cap, the degree of its Chebyshev preconditioner, and the residual target
# relative to lambda_k (dtype-dependent, see _jax_lobpcg).
_LOBPCG_MAX_ITER = 2000
_LOBPCG_DEGREE = 24
_LOBPCG_TOL = {np.dtype(np.float64): 1e-10, np.dtype(np.float32): 1e-4}


def _lobpcg_failed(converged, iterations, finite):
    if bool(finite) and not bool(np.all(converged)):
        raise RuntimeError(
            f"eigs: LOBPCG did not converge in {int(np.max(iterations))} iterations; try "
            "method='sparse' or a smaller k"
        )


@functools.partial(jax.jit, static_argnames=("k", "block", "max_iter", "degree"))
def _lobpcg(s, m, k, block, max_iter, degree):
    """The k smallest eigenpairs of ``S v = lambda D v`` (``D`` diagonal) by block LOBPCG.

    It runs on ``A = D^(-1/2) S D^(-1/2)`` with orthonormal blocks and a Rayleigh-Ritz step on
    ``[X, W, P]`` (Householder QR each iteration, so a nearly dependent basis is harmless).
    The preconditioner ``W = T R`` is ``degree`` steps of Chebyshev iteration on ``A + sigma``,
    Jacobi-scaled: the Jacobi scaling takes care of the few huge, local eigenvalues that close
    pairs of i.i.d. points give (they make ``lambda_max / lambda_k`` ~ 1e5 at 16k points, so an
    unpreconditioned or plain Chebyshev-filtered iteration would need thousands of steps), and
    the polynomial cuts the iterations on the smooth part (459 -> 27 on a 16k random sphere,
    k = 20). ``sigma`` is Weyl's estimate of ``lambda_block`` for a surface, ``4 pi block /
    area``. The Chebyshev polynomial is positive on the whole spectrum, so ``T`` is positive
    definite whatever its assumed interval; the interval only affects the speed.

    Returns the eigenvalues, the eigenvectors (``D``-orthonormal), a convergence flag and the
    iteration count. Converged: every residual ``|A z_j - theta_j z_j|`` of the ``k`` wanted
    pairs is below ``tol * theta_k`` plus the rounding floor of a product with ``A``.
    """
    dtype = s.diagonal.dtype
    n = s.shape[0]
    scale = 1.0 / jnp.sqrt(m.diagonal)

    def a_times(z):
        return scale[:, None] * (s @ (scale[:, None] * z))

    a_diag = s.diagonal / m.diagonal
    a_off = jnp.abs(s.offdiag) * scale[:, None] * scale[s.columns]
    sigma = 4.0 * jnp.pi * block / jnp.sum(m.diagonal)
    jacobi = 1.0 / jnp.sqrt(a_diag + sigma)
    # K = J (A + sigma) J with J = diag(jacobi) has a unit diagonal; its spectrum lies in
    # (0, beta] (Gershgorin), and we aim the polynomial at [alpha, beta].
    beta = 1.0 + jnp.max(jnp.sum(a_off * jacobi[:, None] * jacobi[s.columns], axis=1))
    alpha = sigma / jnp.median(a_diag + sigma)
    # The rounding floor of |A z| for a unit vector z spread over the cloud: eps times the RMS
    # absolute row sum of A (the largest row sum would make every start vector converged in
    # float32, where a few close pairs give row sums 1e5 times the typical one).
    row = jnp.abs(a_diag) + jnp.sum(a_off, axis=1)
    floor = 10 * jnp.finfo(dtype).eps * jnp.sqrt(jnp.mean(row**2))
    tol = _LOBPCG_TOL[np.dtype(dtype)]

    def precondition(r):  # Chebyshev iteration for K y = J r from y = 0 (Saad, Alg. 12.1)
        def k_times(y):
            return jacobi[:, None] * (a_times(jacobi[:, None] * y) + sigma * jacobi[:, None] * y)

        centre, half = (beta + alpha) / 2, (beta - alpha) / 2
        b = jacobi[:, None] * r
        step = b / centre
        y, res, rho = step, b - k_times(step), half / centre

        def body(_, carry):
            y, res, step, rho = carry
            rho_next = 1.0 / (2.0 * centre / half - rho)
            step = rho_next * rho * step + (2.0 * rho_next / half) * res
            return y + step, res - k_times(step), step, rho_next

        y = jax.lax.fori_loop(1, degree, body, (y, res, step, rho))[0]
        return jacobi[:, None] * y

    def rayleigh_ritz(basis):
        q = jnp.linalg.qr(basis)[0]
        aq = a_times(q)
        theta, w = jnp.linalg.eigh(q.T @ aq)
        w = w[:, :block]
        return theta[:block], q @ w, aq @ w

    def residuals(theta, x, ax):
        r = ax - x * theta
        return r, jnp.linalg.norm(r[:, :k], axis=0) <= tol * theta[k - 1] + floor

    def cond(state):
        i, theta, _, _, _, _, done = state
        return (i < max_iter) & ~jnp.all(done) & jnp.all(jnp.isfinite(theta))

    def body(state):
        i, theta, x, ax, p, r, _ = state
        theta, x_new, ax = rayleigh_ritz(jnp.concatenate([x, precondition(r), p], axis=1))
        p = x_new - x @ (x.T @ x_new)  # the step, less its part in the old block
        r, done = residuals(theta, x_new, ax)
        return i + 1, theta, x_new, ax, p, r, done

    theta, x, ax = rayleigh_ritz(jax.random.normal(jax.random.key(0), (n, block), dtype))
    r, done = residuals(theta, x, ax)
    state = (0, theta, x, ax, jnp.zeros_like(x), r, done)
    i, theta, x, _, _, _, done = jax.lax.while_loop(cond, body, state)
    return theta[:k], scale[:, None] * x[:, :k], jnp.all(done), i


def _jax_lobpcg(s: RingMatrix, m: RingMatrix, k: int):
    """:func:`_lobpcg` with the sign rule, raising if it did not converge (in eager mode
    directly, under tracing through a host callback that fails the computation)."""
    block = min(k + max(10, k // 2), s.shape[0] // 3)  # >= k + 10, checked by eigs
    vals, vecs, converged, iterations = _lobpcg(
        s, m, k, block, max_iter=_LOBPCG_MAX_ITER, degree=_LOBPCG_DEGREE
    )
    finite = jnp.all(jnp.isfinite(vals))  # NaN points (traced): NaN out, no error
    if isinstance(converged, jax.core.Tracer):
        jax.debug.callback(_lobpcg_failed, converged, iterations, finite)
    else:
        _lobpcg_failed(converged, iterations, finite)
    return vals, _fix_signs(vecs)


def _fix_signs(vecs):
    """The sign rule of every path: the largest entry of each eigenvector is positive."""
    big = jnp.take_along_axis(vecs, jnp.argmax(jnp.abs(vecs), axis=0)[None], axis=0)
    return vecs * jnp.where(big < 0, -1.0, 1.0)


def _repeated_tol(dtype) -> float:
    """The relative gap below which two eigenvalues count as one repeated eigenvalue: 1e-10
    in float64, 1.2e-4 in float32, where rounding splits a repeated eigenvalue by about 1e-7
    (the l = 1 triple of an icosphere came out 2e-7 apart, and its eigenvectors' gradients
    were returned as finite numbers, different for every method)."""
    return max(1e-10, 1e3 * float(np.finfo(dtype).eps))


def _repeated_pairs(vals) -> jax.Array:
    """``(k, k)`` the pairs of distinct eigenvalues that are numerically one."""
    gaps = jnp.abs(vals[:, None] - vals[None, :]) + jnp.diag(jnp.full(vals.shape, jnp.inf))
    return gaps <= _repeated_tol(vals.dtype) * jnp.max(jnp.abs(vals))


def _split_clusters(vals, g_vals):
    """Whether the cotangents ``g_vals`` weigh the members of a numerically repeated eigenvalue
    differently (each such eigenvalue, NaN elsewhere), where the loss has no derivative."""
    split = jnp.any(_repeated_pairs(vals) & (g_vals[:, None] != g_vals[None, :]), axis=1)
    return jnp.any(split), jnp.where(split, vals, jnp.nan)


def _warn_split(shown) -> None:
    shown = np.asarray(shown).reshape(-1)
    shown = np.unique(shown[np.isfinite(shown)])
    if shown.size:  # (under vmap every batch element calls; those with no split say nothing)
        warnings.warn(
            "eigs: the loss weighs the members of a repeated eigenvalue differently "
            f"({', '.join(f'{v:.6g}' for v in shown)}), where it has no derivative: the "
            "gradient returned depends on the basis the solver chose; use the sum (or any "
            "symmetric function) over each repeated eigenvalue's members, and ask for k past "
            "the last of them",
            RuntimeWarning,
            stacklevel=2,
        )


def _host_adjoint(s_diag, s_off, m_diag, m_off, cols, vals, vecs, g_vecs, shown):
    """The adjoint vectors of the eigenvector VJP on the host; zero where ``g_vecs`` is.
    ``shown``: the eigenvalues in the caller's units, for the error message (``vals`` are in
    the normalised mass matrix's).

    For M-normalised ``v`` of a simple eigenvalue ``lambda``, ``dv`` is the solution ``x`` of
    ``[[S - lambda M, M v], [v^T M, 0]] [x; mu] = [-(dS - lambda dM) v; 0]`` plus
    ``-(v^T dM v) / 2 v``, and the bordered matrix is symmetric, so ``g^T dv`` needs one solve
    per eigenvector with the right-hand side ``[g; 0]``, whatever ``dS`` and ``dM`` are.
    """
    vals, vecs, g_vecs, shown = (np.asarray(a) for a in (vals, vecs, g_vecs, shown))
    if not _finite(s_diag, s_off, m_diag, m_off, vals, vecs, g_vecs):
        return np.full_like(vecs, np.nan)
    out = np.zeros_like(vecs)
    wanted = np.flatnonzero(np.any(g_vecs != 0, axis=0))
    if wanted.size == 0:
        return out
    scale = max(float(np.abs(vals).max()), np.finfo(vals.dtype).tiny)
    for j in wanted:  # a loop over the differentiated eigenvectors, not over points
        gap = np.abs(np.delete(vals, j) - vals[j]).min(initial=np.inf)
        if gap <= _repeated_tol(vals.dtype) * scale:
            raise ValueError(
                f"eigs: eigenvector {j} belongs to a repeated eigenvalue ({shown[j]:.6g}), where "
                "a single eigenvector has no derivative (and a loss written with eigenvectors "
                "is differentiated through each of them, even if it depends on their span "
                "only); differentiate the eigenvalues instead (the sum over the repeated ones "
                "is differentiable), or only eigenvectors of simple eigenvalues"
            )
    s, m = _host_matrices(s_diag, s_off, m_diag, m_off, cols)
    n = s.shape[0]
    mv = m @ vecs.astype(np.float64)
    for j in wanted:
        border = mv[:, j : j + 1]
        bordered = sp.bmat([[s - vals[j] * m, border], [border.T, None]], format="csc")
        rhs = np.append(g_vecs[:, j].astype(np.float64), 0.0)
        out[:, j] = spla.splu(bordered, permc_spec="MMD_AT_PLUS_A").solve(rhs)[:n]
    return out


def _jax_adjoint(s: RingMatrix, m: RingMatrix, vals, vecs, g_vecs):
    """:func:`_host_adjoint` by dense solves in JAX (for ``method="jax-dense"``): no host round
    trip, a loop that skips eigenvectors with a zero cotangent, and NaN for an eigenvector of
    a numerically repeated eigenvalue (no derivative exists; the host path raises instead)."""
    a, mass = s.todense(), m.todense()
    n = a.shape[0]
    mv = mass @ vecs
    repeated = jnp.any(_repeated_pairs(vals), axis=1)

    def one(args):
        lam, border, g, bad = args
        top = jnp.concatenate([a - lam * mass, border[:, None]], axis=1)
        bordered = jnp.concatenate([top, jnp.append(border, 0.0)[None]], axis=0)
        w = jnp.linalg.solve(bordered, jnp.append(g, 0.0))[:n]
        return jnp.where(bad, jnp.nan, w)

    def maybe(args):
        return jax.lax.cond(jnp.any(args[2] != 0), one, lambda _: jnp.zeros(n, vecs.dtype), args)

    return jax.lax.map(maybe, (vals, mv.T, g_vecs.T, repeated)).T


def _matrix_parts(s: RingMatrix, m: RingMatrix) -> tuple:
    """What the host callbacks need of ``S`` and ``M`` (a placeholder for a lumped ``M``)."""
    m_off = jnp.zeros((), s.diagonal.dtype) if m.offdiag is None else m.offdiag
    return s.diagonal, s.offdiag, m.diagonal, m_off, s.columns


def _on_host(fn, shapes, *args):
    """``fn`` on the host: called directly on concrete arrays, by ``pure_callback`` if traced."""
    if not any(isinstance(a, jax.core.Tracer) for a in args):
        out = fn(*(np.asarray(a) for a in args))
        return jax.tree_util.tree_map(jnp.asarray, out)
    return jax.pure_callback(fn, shapes, *args, vmap_method="sequential")


def _mass_exponent(m: RingMatrix) -> jax.Array:
    """The integer ``a`` with ``4^a`` within a factor 4 of the mean of ``M``'s diagonal (0 when
    that mean is zero or not finite: NaN, or a singular ``M``, is dealt with later)."""
    top = jnp.max(m.diagonal)
    mean = jnp.mean(m.diagonal / top) * top  # no float32 overflow in the sum at large scales
    mean = jnp.where(jnp.isfinite(mean) & (mean > 0), mean, 1.0)
    return jnp.frexp(mean)[1] // 2  # mean = f 2^e with 1/2 <= f < 1, and 2a is e or e - 1


def _pow2(exponent, dtype):
    """``2^exponent``, exactly (``ldexp`` sets the binary exponent)."""
    return jnp.ldexp(jnp.ones((), dtype), exponent)


def _normalised(m: RingMatrix, a) -> RingMatrix:
    """``M / 4^a``: exact, a power of two."""
    return _pow2(-2 * a, m.diagonal.dtype) * m


def _solve(s: RingMatrix, m: RingMatrix, k: int, method: str):
    """The k smallest eigenpairs, solved as ``S v' = lambda' M' v'`` with ``M' = M / 4^a``.

    The mass matrix scales as c^2 with the points (the stiffness matrix not at all), and the
    solvers are not scale-invariant: ARPACK's convergence test is absolute for Ritz values
    below eps^(2/3) (those of ``(S - sigma M)^-1 M`` are ~ c^2, so it skipped members of
    clusters from 1e-6 down and failed at 1e-55), and LOBPCG's convergence test squares
    residuals and row sums of ``M^-1 S``, ~ 1/c^2, which in float32 overflowed at 1e-10 and
    underflowed at 1e10 (either way a random start passed as converged). With ``M'`` of mean
    diagonal ~ 1 they see the same problem at every scale; ``lambda = lambda' / 4^a`` and
    ``v = v' / 2^a`` (so ``v^T M v = v'^T M' v'``) are exact, powers of two.
    """
    if method.startswith("jax") and not isinstance(m.diagonal, jax.core.Tracer):
        _check_mass(m.diagonal)  # traced, a zero row gives NaN (its values cannot be seen)
    a = _mass_exponent(m)
    m = _normalised(m, a)
    if method == "jax-dense":
        vals, vecs = _jax_dense(s, m, k)
    elif method == "jax-lobpcg":
        vals, vecs = _jax_lobpcg(s, m, k)
    else:
        n, dtype = s.diagonal.shape[0], s.diagonal.dtype
        shapes = (jax.ShapeDtypeStruct((k,), dtype), jax.ShapeDtypeStruct((n, k), dtype))
        parts = _matrix_parts(s, m)
        traced = any(isinstance(p, jax.core.Tracer) for p in parts)
        host = functools.partial(_host_eigs, k=k, method=method, traced=traced)
        vals, vecs = _on_host(host, shapes, *parts)
    # A zero row of M is refused above when its values can be seen; traced, NaN (the host
    # callback returns NaN then, but the JAX solvers can give inf or finite values).
    ok = jnp.all(m.diagonal > 0)
    dtype = vals.dtype
    vals = jnp.where(ok, vals * _pow2(-2 * a, dtype), jnp.nan)
    return vals, jnp.where(ok, vecs * _pow2(-a, dtype), jnp.nan)


def _matrices(points, rings, lumped, symmetrize):
    return stiffness_matrix(points, rings, symmetrize), mass_matrix(points, rings, lumped=lumped)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1, 2, 3))
def _eigs(k, lumped, symmetrize, method, points, rings):
    return _solve(*_matrices(points, rings, lumped, symmetrize), k, method)


def _eigs_fwd(k, lumped, symmetrize, method, points, rings):
    s, m = _matrices(points, rings, lumped, symmetrize)
    vals, vecs = _solve(s, m, k, method)
    return (vals, vecs), (points, rings, vals, vecs, s, m)


def _eigs_bwd(k, lumped, symmetrize, method, res, cotangents):
    points, rings, vals, vecs, s, m = res
    g_vals, g_vecs = cotangents
    split, shown = _split_clusters(vals, g_vals)
    jax.lax.cond(split, lambda v: jax.debug.callback(_warn_split, v), lambda v: None, shown)
    # The adjoint vectors of the problem normalised as in _solve are those of the original
    # (its bordered matrix is diag(I, 2^e) times the normalised one times diag(I, 2^e)), and
    # the normalised bordered solve is as well scaled at every scale.
    e = _mass_exponent(m)
    m_n = _normalised(m, e)
    vals_n, vecs_n = vals * _pow2(2 * e, vals.dtype), vecs * _pow2(e, vecs.dtype)
    if method == "jax-dense":
        w = _jax_adjoint(s, m_n, vals_n, vecs_n, g_vecs)
    else:
        shape = jax.ShapeDtypeStruct(vecs.shape, vecs.dtype)
        parts = _matrix_parts(s, m_n)
        w = _on_host(_host_adjoint, shape, *parts, vals_n, vecs_n, g_vecs, vals)
    # g^T dv = -w^T (dS - lambda dM) v - (g^T v) (v^T dM v) / 2, and d lambda =
    # v^T (dS - lambda dM) v: all bilinear in dS and dM with fixed vectors.
    # Evaluated on the points over 2^e, where M is m_n: with lambda ~ c^-2 and v ~ 1/c the
    # cotangents of M's entries, lambda v v ~ c^-4, left float32's range (eigenvalue
    # gradients off by 3% at c = 1e9, NaN at 3e-10); in these units every factor is of order
    # one. The form is the same number: S v - lambda M v is 2^-e (S v_n - lambda_n M_n v_n).
    shrink = _pow2(-e, points.dtype)
    a = (g_vals * vecs - w) * shrink
    c = jnp.sum(g_vecs * vecs, axis=0)

    def bilinear(p):
        s, m = _matrices(p * shrink, rings, lumped, symmetrize)
        mv = m @ vecs_n
        form = jnp.sum(a * (s @ vecs_n - vals_n * mv))
        return form - 0.5 * jnp.sum(c * jnp.sum(vecs_n * mv, axis=0))

    (g_points,) = jax.vjp(bilinear, points)[1](jnp.ones((), points.dtype))
    return g_points, None


_eigs.defvjp(_eigs_fwd, _eigs_bwd)


def eigs(
    points: jax.Array,
    rings: Rings,
    k: int,
    *,
    lumped: bool = True,
    symmetrize: str = "elements",
    method: str = "auto",
) -> tuple[jax.Array, jax.Array]:
    """The ``k`` smallest Laplace-Beltrami eigenpairs, ``S v = lambda M v`` (eq. 26).

    Closed surfaces and surfaces with boundary alike: the weak form (eq. 21-22) imposes the
    natural (Neumann) boundary condition on open rings.

    Scale-invariant in every method and dtype: points scaled by ``c`` give eigenvalues
    ``lambda / c^2`` and eigenvectors ``v / c`` to rounding (every method solves with the mass
    matrix divided by a power of four near its mean diagonal and maps back exactly), over the
    whole coordinate range the kernels accept.

    Args:
        points: ``(N, n)`` float32 or float64.
        rings: from :func:`lmm_jax.build_rings`.
        k: number of eigenpairs, ``1 <= k < N``.
        lumped: use the lumped (diagonal) mass matrix; default ``True``, chosen by
            measurement (``benchmarks/spectrum.py``). ``False`` (the consistent matrix of
            eq. 15) reproduces the paper's local-mesh row of Fig. 4; the lumped one reaches the
            paper's mesh-FEM row there, and is also the more accurate on i.i.d. random spheres
            (E_max 0.0023 against 0.0031 at 16k points), the Neumann hemisphere (0.23% against
            0.39%) and the 64 x 64 flat torus (0.24% against 1.7%).
        symmetrize: ``"elements"`` (default: the ring triangles as linear elements counted a third,
            positive semi-definite by construction), ``"average"``, ``"average-raw"`` (eq. 24: it
            can make ``S`` indefinite, and then ``"sparse"``, which shifts just below zero, skips
            the negative eigenvalues that ``"dense"`` returns) or ``"select"`` (eq. 25); see
            :func:`lmm_jax.stiffness_matrix`. Chosen by measurement: all four agree on the paper's
            grids and on spheres; where rings disagree, ``"elements"`` is the most accurate.
            Eigenvalues 1..30 on cheburashka against linear FEM on its mesh: 2.37% (points only;
            3.69% ``"average"``, 3.57% ``"average-raw"``, 11.3% ``"select"``, which drops the
            coupling of every edge that only one end point has in its ring) and 1.91% with the
            mesh's normals given (3.01% ``"average"``); spot 0.14-0.15% with all but ``"select"``
            (0.18%).
        method: ``"dense"`` (SciPy ``eigh``), ``"sparse"`` (SciPy ``eigsh``, shift-invert just
            below zero), ``"jax-dense"`` (a dense generalized ``eigh`` in JAX: no host round
            trip, so it batches under ``jax.vmap`` and runs on accelerators; O(N^3), for small
            clouds), ``"jax-lobpcg"`` (block LOBPCG in JAX with a Jacobi-scaled Chebyshev
            preconditioner: only sparse products, QR and small ``eigh``, so no host round trip
            and it batches under ``jax.vmap`` and runs on accelerators; lumped mass matrix only,
            ``k <= N / 3 - 10``; in float32 the eigenvalues come within about 1e-4 of
            float64's) or ``"auto"``: SciPy dense up to 500 points, sparse above (under
            ``jax.vmap`` the SciPy methods solve one cloud at a time). The SciPy
            methods solve in float64 whatever the points' dtype (the result is rounded to
            it); the JAX ones in the points' dtype, and ``"jax-dense"`` in float32 has an
            absolute eigenvalue error of about eps32 times the largest eigenvalue, which the
            stiffest ring sets: relative errors of 7e-5, 4.5e-3 and 9% on 200, 500 and 4000
            random sphere points (lumped; 40% consistent at 4000). Use it in float64.
            ``auto`` never picks the JAX paths: on the CPU both are slower than SciPy (LOBPCG
            took 16 s against 0.6 s for a 16k random sphere, k = 20), and no accelerator has
            been measured yet (``benchmarks/device_eigs.py`` is the check to run on one).

    Returns:
        ``(values, vectors)``: ``(k,)`` ascending eigenvalues (the first is ~0 per connected
        component) and ``(N, k)`` eigenvectors, M-orthonormal (``V^T M V = I``), each with its
        largest entry positive.

    Differentiation:
        ``jax.grad`` (reverse mode, ``jit`` too) of any function of the eigenvalues and
        eigenvectors with respect to ``points``, through a custom VJP: ``d lambda = v^T (dS -
        lambda dM) v``, and for each eigenvector with a nonzero cotangent one sparse solve of
        the bordered system ``[[S - lambda M, M v], [v^T M, 0]]`` on the host (one
        factorization per differentiated eigenvector: far costlier than the eigenvalues'
        gradient on large clouds). At a repeated eigenvalue only the sum over the whole
        cluster is differentiable (for the eigenvalues the formula then gives the trace over
        the eigenspace, whatever basis the solver returned; the derivative of one member is
        not defined and the value returned for it depends on that basis: a ``RuntimeWarning``
        says so when the loss weighs a numerically repeated eigenvalue's members differently,
        also under ``jit``, from a host callback). An eigenvector of
        a numerically repeated eigenvalue (relative gap below 1e-10 to another of the ``k``
        in float64, 1.2e-4 in float32)
        raises ``ValueError`` (with ``method="jax-dense"``, which solves densely in JAX, its
        gradient is NaN instead); ``eigs`` cannot see eigenvalue ``k + 1``, so ask for one
        more pair than you differentiate. The sign of each eigenvector (largest entry positive)
        is held fixed, so its derivative is that of a smooth branch. Reverse mode only:
        ``jax.jvp`` and ``jax.jacfwd`` raise ``TypeError`` (a custom VJP has no forward
        mode), and ``jax.hessian`` or ``jax.jvp`` of ``jax.grad`` JAX's ``ValueError`` (the
        host solvers' callbacks have none either); with ``method="jax-dense"`` a
        Hessian-vector product as ``jax.jvp`` of ``jax.grad`` works.

    Raises:
        TypeError / ValueError: bad ``k``, ``method``, ``symmetrize`` or points; a mass
            matrix with a zero row (points moved onto each other: every triangle at a point
            degenerate; under ``jit``, where the values cannot be checked first, every method
            gives NaN there); in the backward pass,
            ``ValueError`` for an eigenvector of a repeated eigenvalue (under ``jit`` it
            arrives wrapped by the runtime, as ``jax.errors.JaxRuntimeError``, with the same
            message).
        RuntimeError: the shift-invert factorization failed, or ARPACK or LOBPCG did not
            converge (in eager mode; under ``jit`` the same message arrives wrapped by the
            runtime).

    A cloud with several connected components has one zero eigenvalue per component; ``eigs``
    warns when that is so.
    """
    points = _validate.kernel_points(points, rings)
    k = _validate.integer("k", k, 1, rings.n_points - 1)
    lumped = _validate.flag("lumped", lumped)
    symmetrize = check_symmetrize(symmetrize)
    methods = ("auto", "dense", "sparse", "jax-dense", "jax-lobpcg")
    if method not in methods:
        raise ValueError(f"method must be one of {', '.join(map(repr, methods))}, got {method!r}")
    if method == "auto":
        method = "dense" if rings.n_points <= _DENSE_MAX else "sparse"
    if method == "sparse" and k >= rings.n_points - 1:
        raise ValueError(f"k must be below N - 1 = {rings.n_points - 1} with method='sparse'")
    if method == "jax-lobpcg":
        if not lumped:
            raise ValueError(
                "method='jax-lobpcg' needs the lumped mass matrix (lumped=True, the default): "
                "the consistent one would need a solve with M in every step; use 'sparse'"
            )
        most = rings.n_points // 3 - 10
        if k > most:
            what = (
                f"k must be at most N / 3 - 10 = {most} with method='jax-lobpcg', got {k}"
                if most > 0
                else f"method='jax-lobpcg' needs 33 points or more, got {rings.n_points}"
            )
            raise ValueError(
                f"{what} (its search space holds three blocks of k + 10 vectors); use 'dense' "
                "or 'jax-dense'"
            )
    if rings.n_components > 1:
        warnings.warn(
            f"the cloud's rings form {rings.n_components} connected components, so the first "
            f"{rings.n_components} eigenvalues are zero (one constant per component)",
            stacklevel=2,
        )
    elif (parts := coupled_components(points, rings, symmetrize)) > 1:
        warnings.warn(
            f"with symmetrize='select' the stiffness matrix couples the points into {parts} "
            f"components, so the first {parts} eigenvalues are zero (eq. 25 drops every edge "
            "that only one end point has in its ring); symmetrize='elements' (the default) "
            "keeps them coupled",
            stacklevel=2,
        )
    return _eigs(k, lumped, symmetrize, method, points, rings)
