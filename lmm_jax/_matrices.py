"""Sparse matrices on the ring pattern: the mass matrix (paper eq. 13-15).

A :class:`RingMatrix` stores a symmetric-pattern sparse matrix as its diagonal plus one value
per entry of ``Rings.neighbors``; products are gathers over the rings, so they stay in JAX and
are differentiable. ``to_scipy`` and ``to_bcoo`` convert to the usual formats.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jax.experimental import sparse as jsparse

from . import _validate
from ._geometry import _geometry, ring_sum
from ._rings import Rings

__all__ = ["RingMatrix", "mass_matrix"]


@dataclasses.dataclass(frozen=True)
class RingMatrix:
    """An ``N x N`` sparse matrix on the ring neighbour pattern (a JAX pytree).

    Attributes:
        diagonal: ``(N,)`` the diagonal.
        offdiag: ``(N, J)`` the entry ``(i, neighbors[i, s])`` at ``[i, s]``, zero on padding;
            ``None`` for a diagonal matrix (the lumped mass matrix).
        columns: ``(N, J)`` int32, ``Rings.neighbors``.
    """

    diagonal: jax.Array
    offdiag: jax.Array | None
    columns: jax.Array

    @property
    def shape(self) -> tuple[int, int]:
        n = self.diagonal.shape[-1]
        return (n, n)

    def matvec(self, x: jax.Array) -> jax.Array:
        """``A @ x`` for ``x`` of shape ``(N,)`` or ``(N, m)``; differentiable, jit-able."""
        x = jnp.asarray(x)
        d = self.diagonal.reshape(self.diagonal.shape + (1,) * (x.ndim - 1))
        out = d * x
        if self.offdiag is not None:
            w = self.offdiag.reshape(self.offdiag.shape + (1,) * (x.ndim - 1))
            out = out + jnp.sum(w * x[self.columns], axis=1)
        return out

    __matmul__ = matvec

    def sum(self) -> jax.Array:
        """Sum of all entries (``1^T A 1``)."""
        total = jnp.sum(self.diagonal)
        return total if self.offdiag is None else total + jnp.sum(self.offdiag)

    def _coo(self):
        n = self.shape[0]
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


def scatter_to_slots(values: jax.Array, rings: Rings) -> jax.Array:
    """Add per-triangle values ``(N, T, 2)``, for the edges ``(i, j)`` and ``(i, k)``, into
    the neighbour slots of row ``i``: returns ``(N, J)``."""
    n, width = rings.neighbors.shape
    flat = jnp.arange(n, dtype=jnp.int32)[:, None, None] * width + rings.triangle_slots
    out = jnp.zeros(n * width, values.dtype).at[flat.reshape(-1)].add(values.reshape(-1))
    return out.reshape(n, width)


def symmetrize(a: jax.Array, rings: Rings) -> jax.Array:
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
    return _mass(_validate.kernel_points(points, rings), rings, lumped)


@functools.partial(jax.jit, static_argnames="lumped")
def _mass(points: jax.Array, rings: Rings, lumped: bool) -> RingMatrix:
    geo = _geometry(points, rings)
    a = jnp.where(geo.valid, geo.area / 12.0, 0.0)
    off = symmetrize(scatter_to_slots(jnp.stack([a, a], axis=-1), rings), rings)
    diag = ring_sum(geo.area, geo) / 6.0
    if lumped:
        return RingMatrix(diag + jnp.sum(off, axis=1), None, rings.neighbors)
    return RingMatrix(diag, off, rings.neighbors)
