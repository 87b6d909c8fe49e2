"""Laplace-Beltrami eigenpairs of the cloud, differentiable in the points (paper eq. 21-26).

The generalized problem ``S v = lambda M v`` is solved on the host (SciPy: dense ``eigh`` for
small clouds, ``eigsh`` in shift-invert mode otherwise), through ``jax.pure_callback`` when
traced so that it composes with ``jax.jit``. Gradients of the eigenvalues come from a custom
VJP, ``d lambda = v^T (dS - lambda dM) v`` for M-normalised ``v``; the solver is never unrolled.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.sparse.linalg as spla

from . import _validate
from ._matrices import RingMatrix, mass_matrix, stiffness_matrix
from ._rings import Rings

__all__ = ["eigs"]

_DENSE_MAX = 500  # "auto" solves clouds up to this size densely (sparse wins above, measured)


def _host_eigs(s_diag, s_off, m_diag, m_off, cols, *, k, method):
    """The k smallest eigenpairs of ``S v = lambda M v`` on the host (NumPy in, NumPy out)."""
    dtype = np.asarray(s_diag).dtype
    s = RingMatrix(np.asarray(s_diag), np.asarray(s_off), np.asarray(cols)).to_scipy("csc")
    m_off = None if m_off is None or np.ndim(m_off) == 0 else np.asarray(m_off)
    m = RingMatrix(np.asarray(m_diag), m_off, np.asarray(cols)).to_scipy("csc")
    n = s.shape[0]
    if method == "dense":
        vals, vecs = scipy.linalg.eigh(s.toarray(), m.toarray(), subset_by_index=[0, k - 1])
    else:
        # Shift slightly below zero: S - sigma M is then positive definite even though S is
        # singular (constants), and the eigenvalues nearest sigma are the smallest ones.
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
    big = jnp.take_along_axis(vecs, jnp.argmax(jnp.abs(vecs), axis=0)[None], axis=0)
    return vals[:k], vecs * jnp.where(big < 0, -1.0, 1.0)


def _solve(s: RingMatrix, m: RingMatrix, k: int, method: str):
    if method == "jax-dense":
        return _jax_dense(s, m, k)
    args = (s.diagonal, s.offdiag, m.diagonal, m.offdiag, s.columns)
    if m.offdiag is None:
        args = args[:3] + (jnp.zeros((), s.diagonal.dtype),) + args[4:]
    host = functools.partial(_host_eigs, k=k, method=method)
    if not any(isinstance(a, jax.core.Tracer) for a in args):
        vals, vecs = host(*(np.asarray(a) for a in args))
        return jnp.asarray(vals), jnp.asarray(vecs)
    n, dtype = s.diagonal.shape[0], s.diagonal.dtype
    shapes = (jax.ShapeDtypeStruct((k,), dtype), jax.ShapeDtypeStruct((n, k), dtype))
    return jax.pure_callback(host, shapes, *args)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1, 2, 3))
def _eigs(k, lumped, symmetrize, method, points, rings):
    s = stiffness_matrix(points, rings, symmetrize)
    m = mass_matrix(points, rings, lumped=lumped)
    return _solve(s, m, k, method)


def _eigs_fwd(k, lumped, symmetrize, method, points, rings):
    vals, vecs = _eigs(k, lumped, symmetrize, method, points, rings)
    return (vals, vecs), (points, rings, vals, vecs)


def _eigs_bwd(k, lumped, symmetrize, method, res, cotangents):
    points, rings, vals, vecs = res
    g_vals, _ = cotangents  # eigenvectors are treated as constants (documented)

    def rayleigh(p):
        s = stiffness_matrix(p, rings, symmetrize)
        m = mass_matrix(p, rings, lumped=lumped)
        return jnp.sum(g_vals * jnp.sum(vecs * (s @ vecs - vals * (m @ vecs)), axis=0))

    (g_points,) = jax.vjp(rayleigh, points)[1](jnp.ones((), points.dtype))
    return g_points, None


_eigs.defvjp(_eigs_fwd, _eigs_bwd)


def eigs(
    points: jax.Array,
    rings: Rings,
    k: int,
    *,
    lumped: bool = True,
    symmetrize: str = "average",
    method: str = "auto",
) -> tuple[jax.Array, jax.Array]:
    """The ``k`` smallest Laplace-Beltrami eigenpairs, ``S v = lambda M v`` (eq. 26).

    Closed surfaces and surfaces with boundary alike: the weak form (eq. 21-22) imposes the
    natural (Neumann) boundary condition on open rings.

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
        symmetrize: ``"average"`` (eq. 24, default) or ``"select"`` (eq. 25). Chosen by
            measurement: the paper found eq. 25 better on its non-uniform samplings, but on
            these rings, which agree with their neighbours almost everywhere, eq. 24 is as good
            or better: equal on spheres, hemisphere and torus, and on real shapes eigenvalues
            1..30 within 0.16% (spot) and 7.0% (cheburashka) of linear FEM on their meshes
            against 0.21% and 11.3%, because eq. 25 drops the coupling of every edge that only
            one of its end points has in its ring.
        method: ``"dense"`` (SciPy ``eigh``), ``"sparse"`` (SciPy ``eigsh``, shift-invert just
            below zero), ``"jax-dense"`` (a dense generalized ``eigh`` in JAX: no host round
            trip, so it also runs under ``jax.vmap`` and on accelerators; O(N^3), for small
            clouds) or ``"auto"``: SciPy dense up to 500 points, sparse above. ``auto`` never
            picks ``jax-dense``: on the CPU it is slower than SciPy's subset solver, and no
            accelerator has been measured yet.

    Returns:
        ``(values, vectors)``: ``(k,)`` ascending eigenvalues (the first is ~0 per connected
        component) and ``(N, k)`` eigenvectors, M-orthonormal (``V^T M V = I``), each with its
        largest entry positive.

    Differentiation:
        ``jax.grad`` of any function of the eigenvalues with respect to ``points`` works
        (``jit`` too), through ``d lambda = v^T (dS - lambda dM) v``. Eigenvectors are treated
        as constants: their cotangents are ignored. At a repeated eigenvalue only the sum over
        the whole cluster is differentiable (the formula then gives the trace over the
        eigenspace, whatever basis the solver returned); the derivative of one member of the
        cluster is not defined and the value returned for it depends on that basis.

    Raises:
        TypeError / ValueError: bad ``k``, ``method``, ``symmetrize`` or points.
        RuntimeError: the shift-invert factorization failed or ARPACK did not converge (in
            eager mode; under ``jit`` the same message arrives wrapped by the runtime).

    A cloud with several connected components has one zero eigenvalue per component; ``eigs``
    warns when that is so.
    """
    points = _validate.kernel_points(points, rings)
    k = _validate.integer("k", k, 1, rings.n_points - 1)
    if method not in ("auto", "dense", "sparse", "jax-dense"):
        raise ValueError(f"method must be 'auto', 'dense', 'sparse' or 'jax-dense', got {method!r}")
    if method == "auto":
        method = "dense" if rings.n_points <= _DENSE_MAX else "sparse"
    if method == "sparse" and k >= rings.n_points - 1:
        raise ValueError(f"k must be below N - 1 = {rings.n_points - 1} with method='sparse'")
    if rings.n_components > 1:
        warnings.warn(
            f"the cloud's rings form {rings.n_components} connected components, so the first "
            f"{rings.n_components} eigenvalues are zero (one constant per component)",
            stacklevel=2,
        )
    return _eigs(k, bool(lumped), symmetrize, method, points, rings)
