"""Sparse matrices on the ring pattern: the mass matrix (paper eq. 13-15).

A :class:`RingMatrix` stores a symmetric-pattern sparse matrix as its diagonal plus one value
per entry of ``Rings.neighbors``; products are gathers over the rings, so they stay in JAX and
are differentiable. ``to_scipy`` and ``to_bcoo`` convert to the usual formats.
"""

from __future__ import annotations

import dataclasses
import functools
import numbers

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jax.experimental import sparse as jsparse
from scipy.sparse import csgraph

from . import _validate
from ._geometry import _parts
from ._rings import Rings, fields_repr, unfolded

__all__ = ["RingMatrix", "mass_matrix", "stiffness_matrix"]

SYMMETRIZE = ("select", "average", "average-raw", "elements")


@dataclasses.dataclass(frozen=True)
class RingMatrix:
    """An ``N x N`` sparse matrix on the ring neighbour pattern (a JAX pytree), symmetric (the
    library builds no other). ``A @ x``, ``x @ A``, ``A.T``, ``c * A`` for a scalar ``c`` and
    ``A + B`` or ``A - B`` of matrices of the same rings are differentiable and jit-able (a sum
    refuses two patterns that differ; traced ones, of matrices passed into ``jit``, are not
    compared).

    Attributes:
        diagonal: ``(N,)`` the diagonal.
        offdiag: ``(N, J)`` the entry ``(i, neighbors[i, s])`` at ``[i, s]``, zero on padding;
            ``None`` for a diagonal matrix (the lumped mass matrix).
        columns: ``(N, J)`` int32, ``Rings.neighbors``.
        zero_row_sums: static; true where the diagonal is minus the off-diagonal row sums (the
            stiffness matrix, and sums and multiples of such). Products then take differences,
            ``(A x)_i = sum_j a_ij (x_j - x_i)``, which keeps float32 gradients right where
            points nearly coincide. Through ``a_ii x_i + sum_j a_ij x_j``, the derivative by an
            entry, ``x_j - x_i`` times the product's cotangent, came out as the difference of
            two products of the size of ``x``, against entries whose own derivatives grow as
            the inverse square of the short edge: on 1500 i.i.d. ellipsoid points (the closest
            pair 0.3% of the spacing apart) the gradient of ``x^T S x`` was 7.6% off float64's
            in norm and that of lambda_1 23% (4.4 times too large at the worst point); now
            3e-5 and 4e-5. Products then do not read ``diagonal``. Being static, it is part of
            the pytree's structure: ``S`` and ``S + M`` are of different structures for
            ``lax.cond`` or a ``lax.scan`` carry (use ``S + 0.0 * M`` for the one).
    """

    diagonal: jax.Array
    offdiag: jax.Array | None
    columns: jax.Array
    zero_row_sums: bool = dataclasses.field(default=False, metadata=dict(static=True))

    __repr__ = fields_repr
    __array_ufunc__ = None  # NumPy defers to the operators below (x @ A, c * A)

    @property
    def shape(self) -> tuple[int, int]:
        """``(N, N)``. A batch of matrices (from ``jax.vmap``) has none: its methods are
        those of one matrix, so use them inside the vmapped function."""
        self._one()
        n = self.diagonal.shape[-1]
        return (n, n)

    def _one(self) -> None:
        """Refuse a batch of matrices, which every method would treat as one."""
        if self.diagonal.ndim != 1:
            raise ValueError(
                f"this RingMatrix holds a batch of {self.diagonal.shape[:-1]} matrices (from "
                "jax.vmap): use its methods inside the vmapped function, or index one first, "
                "e.g. jax.tree_util.tree_map(lambda a: a[0], matrix)"
            )

    def matvec(self, x: jax.Array) -> jax.Array:
        """``A @ x`` for real ``x`` of shape ``(N,)`` or ``(N, ...)``, in the matrix's dtype;
        differentiable, jit-able."""
        # Checked: another leading size would broadcast against the diagonal, and the gathers
        # of the off-diagonal clamp their indices (a wrong result, not an error).
        # A product passes NaN on, so device arrays' values are not inspected (a host sync per
        # product); host arrays' range is (see point_field).
        _dense_only(x)
        x = _validate.point_field("x", x, self.shape[0], self.diagonal.dtype, finite=False)
        d = self.diagonal.reshape(self.diagonal.shape + (1,) * (x.ndim - 1))
        if self.offdiag is None:
            return d * x
        w = self.offdiag.reshape(self.offdiag.shape + (1,) * (x.ndim - 1))
        if self.zero_row_sums:  # see the attribute (padding: x_i - x_i = 0)
            return jnp.sum(w * (x[self.columns] - x[:, None]), axis=1)
        return d * x + jnp.sum(w * x[self.columns], axis=1)

    __matmul__ = matvec

    def __rmatmul__(self, x: jax.Array) -> jax.Array:
        """``x @ A`` for ``x`` of shape ``(N,)`` or ``(..., m, N)``: ``A @ x`` along ``x``'s
        last axis, since the library's matrices are symmetric (eq. 14-15, 24-25)."""
        _dense_only(x)  # (SciPy's sparse @ A comes here)
        if not hasattr(x, "shape"):
            x = np.asarray(x)
        if x.ndim < 2:
            return self.matvec(x)
        # A product over the last axis (it was the first, so a square x got A x for x A).
        n = self.shape[0]
        if x.shape[-1] != n:
            raise ValueError(f"x @ A needs x of shape (..., {n}), got {x.shape}")
        return jnp.moveaxis(self.matvec(jnp.moveaxis(jnp.asarray(x), -1, 0)), 0, -1)

    @property
    def T(self) -> RingMatrix:  # noqa: N802 - NumPy's name
        """The transpose: the matrix itself (symmetric, see ``__rmatmul__``)."""
        return self

    def __mul__(self, c) -> RingMatrix:
        """``c * A`` for a scalar ``c`` (a traced one too); differentiable."""
        if isinstance(c, (RingMatrix, list, tuple)) or getattr(c, "ndim", 0) != 0:
            raise TypeError(
                "a RingMatrix is multiplied by scalars only; for a product with a vector use "
                "A @ x, for an entrywise product convert both, e.g. to_bcoo()"
            )
        c = _validate.real("c", c)  # not a bool, a string or a complex number
        off = None if self.offdiag is None else c * self.offdiag
        return RingMatrix(c * self.diagonal, off, self.columns, self.zero_row_sums)

    __rmul__ = __mul__

    def __add__(self, other: RingMatrix) -> RingMatrix:
        """``A + B`` on the same rings (``S + t M``, say); differentiable."""
        if not isinstance(other, RingMatrix):
            return NotImplemented
        # Traced patterns (matrices passed into a jitted function) cannot be compared: of
        # the same shape they are taken to be the same rings.
        a, b = self.columns, other.columns
        traced = isinstance(a, jax.core.Tracer) or isinstance(b, jax.core.Tracer)
        same = a.shape == b.shape and (a is b or traced or bool(np.array_equal(a, b)))
        if not same:
            raise ValueError(
                "RingMatrix sum of matrices on different rings (their neighbour patterns "
                "differ); build both from the same Rings, or convert them, e.g. to_scipy()"
            )
        if self.offdiag is None or other.offdiag is None:
            off = self.offdiag if other.offdiag is None else other.offdiag
        else:
            off = self.offdiag + other.offdiag
        zero = self.zero_row_sums and other.zero_row_sums
        return RingMatrix(self.diagonal + other.diagonal, off, self.columns, zero)

    def __radd__(self, other) -> RingMatrix:
        """``0 + A``, so that ``sum([S, M])`` works."""
        if isinstance(other, numbers.Number) and other == 0:
            return self
        return NotImplemented

    def __sub__(self, other: RingMatrix) -> RingMatrix:
        """``A - B`` on the same rings."""
        if not isinstance(other, RingMatrix):
            return NotImplemented
        return self + (-1.0) * other

    def sum(self) -> jax.Array:
        """Sum of all entries (``1^T A 1``)."""
        self._one()  # it would add up the whole batch
        total = jnp.sum(self.diagonal)
        return total if self.offdiag is None else total + jnp.sum(self.offdiag)

    def _coo(self):
        n = self.shape[0]
        if isinstance(self.diagonal, jax.core.Tracer):
            raise TypeError(
                "to_scipy runs on the host and cannot be traced: call it outside jax.jit, "
                "or use to_bcoo() inside"
            )
        diag = np.asarray(self.diagonal)
        rows, cols, vals = [np.arange(n)], [np.arange(n)], [diag]
        if self.offdiag is not None:
            off = np.asarray(self.offdiag)
            cols_all = np.asarray(self.columns)
            keep = off != 0
            rows.append(np.nonzero(keep)[0])
            cols.append(cols_all[keep])
            vals.append(off[keep])
        return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)

    def to_scipy(self, format: str = "csr") -> sp.sparray:
        """Host copy as a SciPy sparse array (``"csr"`` default, any SciPy format name).

        Not traceable: call it outside ``jit`` on concrete values.
        """
        if not isinstance(format, str):
            raise TypeError(f"format must be a SciPy sparse format name, got {format!r}")
        if format not in ("csr", "csc", "coo", "bsr", "dia", "dok", "lil"):
            raise ValueError(
                "format must be a SciPy sparse format name ('csr', 'csc', 'coo', 'bsr', 'dia', "
                f"'dok' or 'lil'), got {format!r}"
            )
        r, c, v = self._coo()
        return sp.coo_array((v, (r, c)), shape=self.shape).asformat(format)

    def to_bcoo(self) -> jsparse.BCOO:
        """As ``jax.experimental.sparse.BCOO``; differentiable in the values, jit-able.

        Padded slots are kept as explicit zeros on the diagonal so the shape of the index
        array is fixed by the rings.
        """
        n = self.shape[0]
        ar = jnp.arange(n, dtype=self.columns.dtype)
        idx = [jnp.stack([ar, ar], axis=1)]
        data = [self.diagonal]
        if self.offdiag is not None:
            rows = jnp.broadcast_to(ar[:, None], self.columns.shape)
            idx.append(jnp.stack([rows.reshape(-1), self.columns.reshape(-1)], axis=1))
            data.append(self.offdiag.reshape(-1))
        return jsparse.BCOO((jnp.concatenate(data), jnp.concatenate(idx)), shape=self.shape)

    def todense(self) -> jax.Array:
        """Dense ``(N, N)`` array (for small clouds and tests); differentiable."""
        n = self.shape[0]
        dense = jnp.diag(self.diagonal)
        if self.offdiag is not None:
            rows = jnp.broadcast_to(jnp.arange(n)[:, None], self.columns.shape)
            dense = dense.at[rows, self.columns].add(self.offdiag)
        return dense


jax.tree_util.register_dataclass(RingMatrix)


def _dense_only(x) -> None:
    """Refuse a sparse operand of a product with a :class:`RingMatrix`."""
    if isinstance(x, (RingMatrix, jsparse.JAXSparse)) or sp.issparse(x):
        raise TypeError(
            "a RingMatrix multiplies dense arrays only, not sparse matrices (the product leaves "
            "the ring pattern; a BCOO was read entry by entry, for minutes): convert both, e.g. "
            "a.to_scipy() @ b.to_scipy(), or apply them in turn, a @ (b @ x)"
        )


def scatter_to_slots(values: jax.Array, rings: Rings) -> jax.Array:
    """Add per-triangle values ``(N, T, 2)``, for the edges ``(i, j)`` and ``(i, k)``, into
    the neighbour slots of row ``i``: returns ``(N, J)``."""
    n, width = rings.neighbors.shape
    flat = jnp.arange(n, dtype=jnp.int32)[:, None, None] * width + rings.triangle_slots
    out = jnp.zeros(n * width, values.dtype).at[flat.reshape(-1)].add(values.reshape(-1))
    return out.reshape(n, width)


def symmetrize_pattern(a: jax.Array, rings: Rings) -> jax.Array:
    """``(a_ij + a_ji) / 2`` on the neighbour pattern (eq. 14-15, 24)."""
    return 0.5 * (a + a.reshape(-1)[rings.twin])


def mass_matrix(points: jax.Array, rings: Rings, lumped: bool = False) -> RingMatrix:
    """Mass matrix of the point cloud (eq. 13-15).

    ``<e_i, e_j>`` from the ring of ``i`` is a sixth of the ring area on the diagonal and a
    twelfth of the area of the ring triangles on the edge ``(i, j)`` off it (eq. 13); the matrix
    is its symmetric part (eq. 14-15), so ``1^T M 1`` is a third of the summed ring areas.

    Args:
        points: ``(N, n)`` float32 or float64.
        rings: from :func:`lmm_jax.build_rings`.
        lumped: return the diagonal matrix of row sums instead (``offdiag`` is ``None``); it
            integrates constants and linear functions the same way.

    Returns:
        :class:`RingMatrix`, symmetric, positive on the diagonal, in the dtype of ``points``.
        Differentiable with respect to ``points``; jit- and vmap-able.
    """
    points = _validate.kernel_points(points, rings)
    # The caller's neighbour array, not the kernel's copy: matrices of the same rings then
    # share it, and a sum need not compare their patterns.
    return dataclasses.replace(
        _mass(points, rings, _validate.flag("lumped", lumped)), columns=rings.neighbors
    )


@functools.partial(jax.jit, static_argnames="lumped")
def _mass(points: jax.Array, rings: Rings, lumped: bool) -> RingMatrix:
    rings = unfolded(rings)
    q = _parts(points, rings)
    # The area is already zero where not valid; masking it again is what makes XLA's CPU
    # fusion compute the geometry once for both the diagonal and the off-diagonal (measured
    # at 100k points: 32 ms against 89 ms, and 190 ms against 340 ms to compile).
    a = jnp.where(q.valid, q.area, 0.0)
    off = symmetrize_pattern(scatter_to_slots(jnp.stack([a, a], axis=-1) / 12.0, rings), rings)
    diag = jnp.sum(a, axis=1) / 6.0
    if lumped:
        return RingMatrix(diag + jnp.sum(off, axis=1), None, rings.neighbors)
    return RingMatrix(diag, off, rings.neighbors)


def check_symmetrize(symmetrize) -> str:
    """The ``symmetrize`` option of :func:`stiffness_matrix`, checked before it reaches a
    jitted function as a static argument (which must be hashable)."""
    if not isinstance(symmetrize, str) or symmetrize not in SYMMETRIZE:
        raise ValueError(
            "symmetrize must be 'select' (eq. 25), 'average', 'average-raw' (eq. 24) or "
            f"'elements' (ring triangles as linear elements), got {symmetrize!r}"
        )
    return symmetrize


def stiffness_matrix(points: jax.Array, rings: Rings, symmetrize: str = "select") -> RingMatrix:
    """Stiffness matrix of the point cloud (eq. 23-25), positive semi-definite convention.

    ``A_ij = -(cot a_ij + cot b_ij) / 2`` from the ring of ``i`` (eq. 23; ``0`` when ``j`` is
    not in that ring). Off the diagonal, ``"average"`` takes ``(A_ij + A_ji) / 2`` (eq. 24) and
    ``"select"`` (default) takes ``max(A_ij, A_ji)`` when both are ``<= 0`` and
    ``min(A_ij, A_ji)`` otherwise (eq. 25): no coupling unless each point is in the other's
    ring, and the better-shaped triangles where both are. The diagonal is minus the row sum, so
    constants are in the kernel; ``S`` approximates ``-Delta`` weakly (``u^T S u`` is the
    Dirichlet energy).

    Departure from eq. 24: ``"average"`` drops a positive coupling (an obtuse-angle weight)
    of an edge that only one of its two end points has in its ring. In a consistent mesh the
    same triangle's other edges, from the other rings, balance such a weight; an edge that
    only one ring has lacks that balance, and eq. 24 as printed then made ``S`` indefinite
    (an eigenvalue of -2335 against lambda_1 = 11.1 on 2000 i.i.d. points in the unit square,
    -3217 on cheburashka). ``"average-raw"`` is eq. 24 verbatim. It can be indefinite where
    rings disagree, which breaks the conjugate gradients of :func:`lmm_jax.poisson` and
    :func:`lmm_jax.heat`, and shift-invert ``eigs`` then silently skips the negative
    eigenvalues.

    Not in the paper: ``"elements"`` treats every ring triangle as a linear finite element
    counted a third, as eq. 17 counts its area: ``S = sum_i sum_(t in ring(i)) K_t / 3`` with
    ``K_t`` the cotangent element matrix of ``t`` in R^n, which also couples the edge
    ``(j, k)`` opposite the centre (``Rings.opposite``). A sum of positive semi-definite
    element matrices with positive weights, it is positive semi-definite by construction,
    not by measurement. On a consistent mesh, where every triangle is in the rings of its
    three vertices, it equals eq. 24 and the mesh's FEM matrix; where rings disagree it keeps
    the balance of every triangle that eq. 24 loses: on 2000 i.i.d. points in the unit square
    (no points on its edges) the first Neumann eigenvalues come within 1.3-4.2% against
    10-45% with ``"average"``, and cheburashka's eigenvalues 1..30 within 2.37% (points only)
    and 1.91% (mesh normals given) of linear FEM on its mesh, against 3.69% and 3.01%
    (``benchmarks/spectrum.py``).

    Args:
        points: ``(N, n)`` float32 or float64.
        rings: from :func:`lmm_jax.build_rings`.
        symmetrize: ``"select"`` (eq. 25), ``"average"`` (eq. 24 with the drop above),
            ``"average-raw"`` (eq. 24 as printed) or ``"elements"`` (see above).

    Returns:
        :class:`RingMatrix`, symmetric, in the dtype of ``points``. Differentiable with respect
        to ``points`` (at ties of eq. 25 the derivative is the average of both sides). With
        ``"select"`` a point can be left with no coupling at all where rings disagree (5 of
        1500 sphere points with 2% radial noise): ``eigs`` then warns of the extra zero
        eigenvalues and ``poisson`` refuses it, in eager calls.
    """
    points = _validate.kernel_points(points, rings)
    return dataclasses.replace(
        _stiffness(points, rings, check_symmetrize(symmetrize)), columns=rings.neighbors
    )


def coupled_components(points: jax.Array, rings: Rings, symmetrize: str) -> int:
    """The connected components of the coupling graph of ``S`` (its nonzero off-diagonal
    entries), for checks before a solve: ``rings.n_components`` unless ``symmetrize`` is
    ``"select"``, whose S can have more (eq. 25 drops every edge that only one end point has in
    its ring: on a sphere with radial noise of 2% of its radius, 5 of 1500 points had no
    coupling left), or when ``points`` are traced by ``jit`` (or batched by ``vmap``) and cannot be
    checked."""
    value = _validate.concrete(points) if symmetrize == "select" else None
    if value is None or np.ndim(value) != 2:  # (also under grad; not for a vmapped batch)
        return rings.n_components
    graph = stiffness_matrix(np.asarray(value), rings, symmetrize).to_scipy()
    graph.eliminate_zeros()  # csgraph counts stored zeros as edges
    return int(csgraph.connected_components(graph, directed=False)[0])


@functools.partial(jax.jit, static_argnames="symmetrize")
def _stiffness(points: jax.Array, rings: Rings, symmetrize: str) -> RingMatrix:
    rings = unfolded(rings)
    q = _parts(points, rings)
    # The angle at k is opposite the edge (i, j), the angle at j opposite (i, k); cot is zero
    # on padded and degenerate triangles.
    a = scatter_to_slots(-0.5 * jnp.stack([q.cot(2), q.cot(1)], axis=-1), rings)
    if symmetrize == "elements":
        # A third of each ring triangle's P1 element matrix: the edges at i as above, the
        # edge (j, k) opposite i with the angle at i. Each contribution is added in one
        # direction only, so the matrix is a third of that plus its transpose.
        n, width = rings.neighbors.shape
        flat = rings.opposite.reshape(-1)
        a = a.reshape(-1).at[flat].add(-0.5 * q.cot(0).reshape(-1)).reshape(n, width)
        off = symmetrize_pattern(a, rings) * (2.0 / 3.0)  # (a + a^T) / 3
    elif symmetrize.startswith("average"):
        off = symmetrize_pattern(a, rings)
        if symmetrize == "average":  # see the docstring
            one_sided = rings.in_ring != rings.in_ring.reshape(-1)[rings.twin]
            off = jnp.where(one_sided & (off > 0), 0.0, off)
    else:
        at = a.reshape(-1)[rings.twin]
        off = jnp.where((a <= 0) & (at <= 0), jnp.maximum(a, at), jnp.minimum(a, at))
    off = jnp.where(rings.neighbor_mask, off, 0.0)
    return RingMatrix(-jnp.sum(off, axis=1), off, rings.neighbors, zero_row_sums=True)
