"""Linear PDEs on the cloud: Poisson and heat flow, differentiable (paper section 3.1).

Both are Galerkin problems with the stiffness and mass matrices of the rings, solved by
conjugate gradients in JAX (the iteration of ``jax.scipy.sparse.linalg.cg``, which also says
when it stopped at ``maxiter``) through ``jax.lax.custom_linear_solve``, so derivatives with
respect to ``points`` and the data are implicit (one more solve with the same operator),
never an unrolled iteration.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import _validate
from ._geometry import power_of_two
from ._matrices import (
    RingMatrix,
    check_symmetrize,
    coupled_components,
    mass_matrix,
    stiffness_matrix,
)
from ._rings import Rings

__all__ = ["poisson", "heat"]


def _gauge(s, m, like):
    """The ``M``-mean ``u -> (1^T M u) / (1^T M 1)`` and the term ``P`` that both solvers add
    to ``S`` to make it definite: ``P x = sigma (w (w . x) / (w . w) + [isolated] x)``, where
    ``w = M 1``, ``sigma`` is the mean diagonal of ``S``, and the isolated points have zero
    rows in ``S`` and ``M`` (every triangle at them degenerate: a ring collapsed onto its
    centre), which left the system singular and its adjoint solve (the gradient) NaN. The
    solutions have zero ``M``-mean and are zero at isolated points, so ``P`` vanishes on them
    and changes nothing else. Of the scale of ``S`` whatever the coordinates' (the mass
    scales with their square): ``w w^T / (1^T M 1)`` made Poisson ill-conditioned from
    coordinates of 1e17 on (|u| 45 times too large at 1e17, NaN from 1e20)."""
    w = m @ jnp.ones_like(like)
    total, ww = jnp.sum(w), jnp.dot(w, w)
    sigma = jnp.mean(s.diagonal)
    sigma = jnp.where(sigma > 0, sigma, 1.0)  # all points identical: S = 0
    isolated = (m.diagonal == 0) & ~jnp.any(s.offdiag != 0, axis=1)

    def mean(u):
        return jnp.dot(w, u) / jnp.where(total > 0, total, 1.0)

    def gauge(x):
        return sigma * (w * (jnp.dot(w, x) / jnp.where(ww > 0, ww, 1.0)) + isolated * x)

    return w, mean, gauge


def _in_mass_units(m: RingMatrix) -> tuple[RingMatrix, jax.Array]:
    """``M / unit`` and ``unit``, a power of two near M's largest diagonal entry.

    Conjugate gradients in M's own units overflowed at large coordinates: the residual
    scales with M (length^2), so the quadratic forms do as length^4 in Poisson and length^6
    in heat, and float32 gave Poisson all zeros and heat all NaN from edges of about 1e9 and
    1e7 (float64 heat from 1e59). Dividing by a power of two is exact: Poisson gives the
    same bits wherever the old form did not overflow."""
    unit = power_of_two(jnp.max(m.diagonal))
    return (1.0 / unit) * m, unit


def _field_scale(f: jax.Array) -> jax.Array:
    """A power of two in ``(m / 2, m]`` for ``m = max |f|`` (1 where ``m`` is 0, NaN or inf),
    a constant of the derivatives. Both solutions are linear in the data, and CG in the data's
    own units overflowed or underflowed in its squared residual norm from fields of about
    1e155 / 1e-155 in float64 and 1e19 / 1e-19 in float32: it stopped at once and returned
    its start (Poisson all zeros, heat 33% off). Dividing by a power of two is exact, so fields
    of ordinary scale give the same bits. Not ``power_of_two``: it is inf from 2^1023 on."""
    big = jnp.max(jnp.abs(f))
    exponent = jnp.frexp(jnp.where(jnp.isfinite(big) & (big > 0), big, 1.0))[1] - 1
    # A normal number: the CPU flushes subnormals to zero, and f / 0 would be inf.
    exponent = jnp.maximum(exponent, jnp.finfo(f.dtype).minexp)
    return jax.lax.stop_gradient(jnp.ldexp(jnp.ones((), f.dtype), exponent))


def _cg(operator, b, x0, tol, maxiter):
    """``x`` with ``operator(x) = b`` by conjugate gradients from ``x0`` (zeros if None), and
    the relative residual ``|r| / |b|`` where they stopped at ``maxiter`` before reaching
    ``tol`` (0 where they reached it, and where it is NaN: NaN data come out NaN anyway).

    The iteration of ``jax.scipy.sparse.linalg.cg`` (the same bits), which says nothing when
    it stops at ``maxiter``: its own stopping test is returned here, at no cost. Derivatives
    are implicit through ``custom_linear_solve`` as there, but the adjoint solve (reverse
    mode) starts from zero, not from ``x0``: ``x0`` is of the primal's scale and the adjoint's
    right-hand side of the cotangent's, and from that start heat's float32 gradients came out
    up to 2% off for fields of 1e3, off by 10-25 times their size at 1e6 (float64: 3e-8 off
    at 1e6); from zero they are 1e-5 off (float64 1e-10) at any scale.

    The adjoint solve iterates in units of a power of two near ``max |b|`` (exact), as the
    forward ones do by their callers' scaling of the data: its right-hand side is the
    cotangent, of the loss's scale times the solution's, whose squared norm had overflowed
    (a float32 loss of 1e20, or float32 points of 1e10, where the mass matrix is 1e20), and
    CG returned its zero start: a zero gradient, or heat's 3.3 times too large and of the
    wrong sign."""
    if maxiter is None:
        maxiter = 10 * b.size  # jax's (and SciPy's) default
    vdot = functools.partial(jnp.vdot, precision=jax.lax.Precision.HIGHEST)

    def iterate(matvec, b, x0):
        bs = vdot(b, b)
        atol2 = jnp.square(tol) * bs

        def cond(state):
            _, _, gamma, _, k = state
            return (gamma > atol2) & (k < maxiter)

        def body(state):
            x, r, gamma, p, k = state
            ap = matvec(p)
            alpha = gamma / vdot(p, ap)
            x, r = x + alpha * p, r - alpha * ap
            gamma_ = vdot(r, r)
            return x, r, gamma_, r + (gamma_ / gamma) * p, k + 1

        r0 = b - matvec(x0)
        x, _, rs, _, _ = jax.lax.while_loop(cond, body, (x0, r0, vdot(r0, r0), r0, 0))
        relative = jnp.sqrt(rs / jnp.where(bs > 0, bs, 1.0))
        return x, jnp.where(rs > atol2, jnp.where(bs > 0, relative, jnp.inf), 0.0)

    def from_zero(matvec, b):
        return iterate(matvec, b, jnp.zeros_like(b))

    def adjoint(matvec, b):
        unit = _field_scale(b)
        x, residual = from_zero(matvec, b / unit)
        return x * unit, residual

    solve = from_zero if x0 is None else lambda matvec, b: iterate(matvec, b, x0)
    return jax.lax.custom_linear_solve(
        operator, b, solve, transpose_solve=adjoint, symmetric=True, has_aux=True
    )


def _report(name: str, tol: float, maxiter: int, residual) -> None:
    """Warn if a solve stopped at ``maxiter`` before ``tol`` (``residual`` > 0 from
    :func:`_cg`; one per step; under ``vmap`` each batch element reports on its own). The
    result is still an approximation (CG's error decreases in every step, in the operator's
    norm), so a warning rather than the RuntimeError of eigs' solvers;
    ``warnings.simplefilter("error")`` makes it one."""
    residual = np.asarray(residual).reshape(-1)
    stopped = np.count_nonzero(residual > 0)
    if stopped:
        where = f" in {stopped} of {residual.size} solves" if residual.size > 1 else ""
        warnings.warn(
            f"{name}: conjugate gradients stopped at maxiter={maxiter} before reaching "
            f"tol={tol:.3g}{where} (relative residual {np.max(residual):.3g}); the result is "
            "not converged: raise maxiter (or tol)",
            RuntimeWarning,
            stacklevel=4,  # the caller of poisson or heat (via _check_converged)
        )


def _check_converged(name, tol, maxiter, n_points, residual) -> None:
    """:func:`_report` now (eager calls: the result is concrete), or under tracing through a
    host callback when the computation runs (``jax.effects_barrier()`` waits for it)."""
    maxiter = 10 * n_points if maxiter is None else maxiter
    if isinstance(residual, jax.core.Tracer):
        # Called only when a solve stopped: a callback on every call added 0.5 ms to a jitted
        # Poisson solve of 0.9 ms (300 points, CPU), behind the cond 0.13 ms. Under vmap the
        # callback runs per batch element: one warning for each that stopped.
        report = functools.partial(_report, name, tol, maxiter)
        jax.lax.cond(
            jnp.any(residual > 0),
            lambda r: jax.debug.callback(report, r),
            lambda r: None,
            residual,
        )
    else:
        _report(name, tol, maxiter, residual)


def _check_solver(tol: float | None, maxiter: int | None, dtype) -> tuple[float, int | None]:
    """Validate the CG settings, returned as the plain Python numbers that the jitted solves
    take as static arguments; ``tol=None`` is 1e-10 in float64 and 1e-5 in float32."""
    if tol is None:
        tol = 1e-10 if jnp.dtype(dtype) == jnp.float64 else 1e-5
    if isinstance(tol, jax.core.Tracer):
        raise TypeError(
            "tol must be a concrete number (it is a static setting of the solve), not a traced "
            "value: pass it as a Python float, outside jax.jit's arguments"
        )
    tol = _validate.real("tol", tol)
    if not 0 < tol < 1:
        raise ValueError(f"tol must be in (0, 1), got {tol}")
    if maxiter is not None:  # a 0-d array would reach jit unhashable
        maxiter = _validate.integer("maxiter", maxiter, 1, 10**9)
    return float(tol), maxiter


def poisson(
    points: jax.Array,
    rings: Rings,
    f: jax.Array,
    *,
    lumped: bool = False,
    symmetrize: str = "elements",
    tol: float | None = None,
    maxiter: int | None = None,
) -> jax.Array:
    """Solve ``-Delta u = f`` weakly: ``S u = M f`` with zero-mean ``u``.

    The compatibility condition of the closed (or Neumann) problem is imposed by removing the
    mean of ``f`` (``f - (1^T M f) / (1^T M 1)``); the solution is the one with
    ``1^T M u = 0``. The system ``(S + sigma M 1 1^T M / |M 1|^2) u = M f`` is solved
    (``sigma`` the mean diagonal of ``S``), which is positive definite for a connected cloud
    and has the same solution. A point whose ring has no area (all its triangles degenerate)
    is decoupled, and gets ``u = 0``. The solution is linear in ``f``, which the solver sees
    divided by a power of two near ``max |f|``, so it scales with ``f`` at any finite scale
    (bit for bit by a power of two).

    Args:
        points: ``(N, n)`` float.
        rings: from :func:`lmm_jax.build_rings`; one connected component.
        f: ``(N,)`` right-hand side at the points.
        lumped, symmetrize: the mass and stiffness matrices used (by default the consistent
            mass matrix, eq. 15, and the positive semi-definite ``"elements"`` stiffness; see
            :func:`lmm_jax.stiffness_matrix`).
        tol, maxiter: conjugate-gradient tolerance (relative residual; default 1e-10 in
            float64, 1e-5 in float32) and iteration cap (default ``10 N``).

    Returns:
        ``(N,)`` solution; differentiable in ``points`` and ``f`` (implicitly).

    Warns:
        RuntimeWarning: conjugate gradients stopped at ``maxiter`` before reaching ``tol``
            (the result is returned, not converged). Under ``jit`` the warning comes from a
            host callback when the computation runs; the adjoint solves of a gradient are
            not checked.
    """
    points = _validate.kernel_points(points, rings)
    f = _validate.point_field("f", f, rings.n_points, points.dtype)
    if f.ndim != 1:
        raise ValueError(f"f must have shape ({rings.n_points},), got {f.shape}")
    tol, maxiter = _check_solver(tol, maxiter, points.dtype)
    lumped = _validate.flag("lumped", lumped)
    symmetrize = check_symmetrize(symmetrize)
    if rings.n_components > 1:
        raise ValueError(
            f"poisson needs a connected cloud, but the rings form {rings.n_components} "
            "components (the solution would be defined only up to one constant each)"
        )
    if (parts := coupled_components(points, rings, symmetrize)) > 1:
        raise ValueError(
            f"poisson needs a connected stiffness matrix, but with symmetrize='select' it "
            f"couples the points into {parts} components (eq. 25 drops every edge that only "
            "one end point has in its ring); use symmetrize='elements' (the default)"
        )
    u, residual = _poisson(points, rings, f, lumped, symmetrize, tol, maxiter)
    _check_converged("poisson", tol, maxiter, rings.n_points, residual)
    return u


@functools.partial(jax.jit, static_argnums=(3, 4, 5, 6))
def _poisson(points, rings, f, lumped, symmetrize, tol, maxiter):
    s = stiffness_matrix(points, rings, symmetrize)
    m, unit = _in_mass_units(mass_matrix(points, rings, lumped=lumped))
    scale = _field_scale(f)
    f = f / scale
    w, mean, gauge = _gauge(s, m, f)
    rhs = m @ f - w * mean(f)

    def operator(u):
        return s @ u + gauge(u)

    u, residual = _cg(operator, rhs, None, tol, maxiter)
    return _validate.nan_unless_finite(u * unit * scale, s, m, f), residual


def heat(
    points: jax.Array,
    rings: Rings,
    u0: jax.Array,
    t: float,
    *,
    steps: int = 1,
    lumped: bool = False,
    symmetrize: str = "elements",
    tol: float | None = None,
    maxiter: int | None = None,
) -> jax.Array:
    """Heat flow ``du/dt = Delta u`` by implicit Euler: ``(M + dt S) u_{n+1} = M u_n``.

    The flow keeps the mean ``c = (1^T M u0) / (1^T M 1)`` and takes the rest, ``v = u - c``
    (of zero ``M``-mean), to zero. Each step solves for ``v`` with ``(M + dt S)`` in ``M``'s
    units (over a power of two near its largest diagonal entry, ``unit``), scaled by
    ``1 / (1 + dt / unit)``, and with the term of :func:`poisson` added to ``S``, which
    vanishes on the solution: the operator then stays positive definite and of order one
    whatever ``dt`` and the coordinates' scale, so a long time gives the mean (``M + dt S``
    alone lost ``M`` in rounding from ``dt`` ~ 1e16 on and gave constants off the mean, then
    NaN; in ``M``'s own units CG overflowed at large coordinates). Same solution otherwise;
    a point whose ring has no area is decoupled and takes the mean. As in :func:`poisson`
    the solver sees ``u0`` divided by a power of two near ``max |u0|``, so the solution
    scales with ``u0`` at any finite scale.

    Args:
        points: ``(N, n)`` float.
        rings: from :func:`lmm_jax.build_rings`.
        u0: ``(N,)`` initial values.
        t: final time (``> 0``); ``steps`` equal steps of ``dt = t / steps``. Eager calls
            refuse a ``t`` that is not a positive, finite, normal number of the points' dtype
            (``ValueError``); a traced one
            (under ``jit``) gives NaN everywhere, as traced NaN data do.
        steps: number of implicit steps (first-order accurate in ``dt``).
        lumped, symmetrize, tol, maxiter: as in :func:`poisson`.

    Returns:
        ``(N,)`` the solution at time ``t``; differentiable in ``points``, ``u0`` and ``t``.
        On open surfaces the boundary condition is the natural (Neumann) one.

    Warns:
        RuntimeWarning: as in :func:`poisson`, if a step's solve stopped at ``maxiter``.
    """
    points = _validate.kernel_points(points, rings)
    u0 = _validate.point_field("u0", u0, rings.n_points, points.dtype)
    if u0.ndim != 1:
        raise ValueError(f"u0 must have shape ({rings.n_points},), got {u0.shape}")
    steps = _validate.integer("steps", steps, 1, 10**6)
    tol, maxiter = _check_solver(tol, maxiter, points.dtype)
    lumped = _validate.flag("lumped", lumped)
    t = _validate.real("t", t)
    info = jnp.finfo(points.dtype)
    # In the points' dtype, as the kernel sees it: a subnormal t compares as zero there
    # (XLA's CPU flushes them) and gave NaN everywhere, a float32 t past 3.4e38 inf.
    value = _validate.concrete(t)  # also under grad and vmap (a batch of t)
    value = None if value is None else np.asarray(value, np.float64)
    if value is not None and not np.all((value >= float(info.tiny)) & (value <= float(info.max))):
        raise ValueError(
            f"t must be positive and finite in the points' dtype {info.dtype} (from "
            f"{info.tiny:.3g} to {info.max:.3g}), got {value.tolist()} (as t grows the flow "
            "tends to the M-weighted mean of u0)"
        )
    symmetrize = check_symmetrize(symmetrize)
    u, residual = _heat(
        points, rings, u0, jnp.asarray(t, points.dtype), steps, lumped, symmetrize, tol, maxiter
    )
    _check_converged("heat", tol, maxiter, rings.n_points, residual)
    return u


@functools.partial(jax.jit, static_argnums=(4, 5, 6, 7, 8))
def _heat(points, rings, u0, t, steps, lumped, symmetrize, tol, maxiter):
    # A traced t <= 0 (refused when concrete) anti-diffused or gave u0 back: NaN instead,
    # through the check of the data below. CG then stops at once (its residual is NaN).
    t = t + jnp.where(t > 0, 0.0, jnp.nan)  # (not a where on t: its gradient would be 0)
    s = stiffness_matrix(points, rings, symmetrize)
    m, unit = _in_mass_units(mass_matrix(points, rings, lumped=lumped))
    _, mean, gauge = _gauge(s, m, u0)
    # (M + dt S) / unit / (1 + tau) = a M / unit + b S with tau = dt / unit, the step in M's
    # units: both terms of the operator are then of order one, whatever the coordinates' scale.
    # Scaled by 1 / (1 + dt) instead, a cloud of side 100 in float32 was 8e-4 off at t = 0.05
    # (CG started far from the solution, v / a), now 7e-5; at side 1e4, 1e-7.
    tau = t / steps / unit
    # b as 1 / (1 + 1 / tau): tau / (1 + tau) was inf / inf, NaN, where tau overflows (t of
    # 1e38 in float32); then a = 0 and b = 1, and the step gives the mean, as it tends to.
    a, b = 1.0 / (1.0 + tau), 1.0 / (1.0 + 1.0 / tau)

    def operator(x):
        return a * (m @ x) + b * (s @ x + gauge(x))

    def step(v, _):  # v_{n+1} = (M + dt S)^(-1) M v_n = a (a M + b S')^(-1) M v_n
        y, residual = _cg(operator, m @ v, v, tol, maxiter)
        return a * y, residual

    scale = _field_scale(u0)
    u0 = u0 / scale
    c = mean(u0)
    v, residual = jax.lax.scan(step, u0 - c, None, length=steps)
    return _validate.nan_unless_finite((c + v) * scale, s, m, u0, t), residual
