"""Laplace-Beltrami eigenpairs of the cloud, differentiable in the points (paper eq. 21-26).

The generalized problem ``S v = lambda M v`` is solved on the host (SciPy: dense ``eigh`` for
small clouds, ``eigsh`` in shift-invert mode otherwise), through ``jax.pure_callback`` when
traced so that it composes with ``jax.jit``. Gradients come from a custom VJP, never by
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
from ._matrices import RingMatrix, mass_matrix, stiffness_matrix
from ._rings import Rings

__all__ = ["eigs"]

_DENSE_MAX = 500  # "auto" solves clouds up to this size densely (sparse wins above, measured)


def _host_matrices(s_diag, s_off, m_diag, m_off, cols):
    """``S`` and ``M`` as SciPy CSC arrays from their :class:`RingMatrix` parts (``m_off`` is
    a 0-d placeholder for the lumped mass matrix)."""
    s = RingMatrix(np.asarray(s_diag), np.asarray(s_off), np.asarray(cols)).to_scipy("csc")
    m_off = None if m_off is None or np.ndim(m_off) == 0 else np.asarray(m_off)
    return s, RingMatrix(np.asarray(m_diag), m_off, np.asarray(cols)).to_scipy("csc")


def _host_eigs(s_diag, s_off, m_diag, m_off, cols, *, k, method):
    """The k smallest eigenpairs of ``S v = lambda M v`` on the host (NumPy in, NumPy out)."""
    dtype = np.asarray(s_diag).dtype
    s, m = _host_matrices(s_diag, s_off, m_diag, m_off, cols)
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


def _host_adjoint(s_diag, s_off, m_diag, m_off, cols, vals, vecs, g_vecs):
    """The adjoint vectors of the eigenvector VJP on the host; zero where ``g_vecs`` is.

    For M-normalised ``v`` of a simple eigenvalue ``lambda``, ``dv`` is the solution ``x`` of
    ``[[S - lambda M, M v], [v^T M, 0]] [x; mu] = [-(dS - lambda dM) v; 0]`` plus
    ``-(v^T dM v) / 2 v``, and the bordered matrix is symmetric, so ``g^T dv`` needs one solve
    per eigenvector with the right-hand side ``[g; 0]``, whatever ``dS`` and ``dM`` are.
    """
    vals, vecs, g_vecs = (np.asarray(a) for a in (vals, vecs, g_vecs))
    out = np.zeros_like(vecs)
    wanted = np.flatnonzero(np.any(g_vecs != 0, axis=0))
    if wanted.size == 0:
        return out
    scale = max(float(np.abs(vals).max()), np.finfo(vals.dtype).tiny)
    for j in wanted:  # a loop over the differentiated eigenvectors, not over points
        gap = np.abs(np.delete(vals, j) - vals[j]).min(initial=np.inf)
        if gap <= 1e-10 * scale:
            raise ValueError(
                f"eigs: eigenvector {j} belongs to a repeated eigenvalue ({vals[j]:.6g}), where "
                "a single eigenvector has no derivative; differentiate a function of the whole "
                "eigenspace instead (e.g. of the eigenvalues)"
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
    gaps = jnp.abs(vals[:, None] - vals[None, :]) + jnp.diag(jnp.full(vals.shape, jnp.inf))
    repeated = gaps.min(axis=1) <= 1e-10 * jnp.max(jnp.abs(vals))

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


def _solve(s: RingMatrix, m: RingMatrix, k: int, method: str):
    if method == "jax-dense":
        return _jax_dense(s, m, k)
    n, dtype = s.diagonal.shape[0], s.diagonal.dtype
    shapes = (jax.ShapeDtypeStruct((k,), dtype), jax.ShapeDtypeStruct((n, k), dtype))
    host = functools.partial(_host_eigs, k=k, method=method)
    return _on_host(host, shapes, *_matrix_parts(s, m))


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
    if method == "jax-dense":
        w = _jax_adjoint(s, m, vals, vecs, g_vecs)
    else:
        shape = jax.ShapeDtypeStruct(vecs.shape, vecs.dtype)
        w = _on_host(_host_adjoint, shape, *_matrix_parts(s, m), vals, vecs, g_vecs)
    # g^T dv = -w^T (dS - lambda dM) v - (g^T v) (v^T dM v) / 2, and d lambda =
    # v^T (dS - lambda dM) v: all bilinear in dS and dM with fixed vectors.
    a = g_vals * vecs - w
    c = jnp.sum(g_vecs * vecs, axis=0)

    def bilinear(p):
        s, m = _matrices(p, rings, lumped, symmetrize)
        mv = m @ vecs
        return jnp.sum(a * (s @ vecs - vals * mv)) - 0.5 * jnp.sum(c * jnp.sum(vecs * mv, axis=0))

    (g_points,) = jax.vjp(bilinear, points)[1](jnp.ones((), points.dtype))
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
        ``jax.grad`` (reverse mode, ``jit`` too) of any function of the eigenvalues and
        eigenvectors with respect to ``points``, through a custom VJP: ``d lambda = v^T (dS -
        lambda dM) v``, and for each eigenvector with a nonzero cotangent one sparse solve of
        the bordered system ``[[S - lambda M, M v], [v^T M, 0]]`` on the host (one
        factorization per differentiated eigenvector: far costlier than the eigenvalues'
        gradient on large clouds). At a repeated eigenvalue only the sum over the whole
        cluster is differentiable (for the eigenvalues the formula then gives the trace over
        the eigenspace, whatever basis the solver returned; the derivative of one member is
        not defined and the value returned for it depends on that basis). An eigenvector of
        a numerically repeated eigenvalue (relative gap below 1e-10 to another of the ``k``)
        raises ``ValueError`` (with ``method="jax-dense"``, which solves densely in JAX, its
        gradient is NaN instead); ``eigs`` cannot see eigenvalue ``k + 1``, so ask for one
        more pair than you differentiate. The sign of each eigenvector (largest entry positive)
        is held fixed, so its derivative is that of a smooth branch.

    Raises:
        TypeError / ValueError: bad ``k``, ``method``, ``symmetrize`` or points; in the
            backward pass, ``ValueError`` for an eigenvector of a repeated eigenvalue.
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
