"""Local connectivity: K nearest neighbours, PCA frames and first rings (paper section 2.1).

This is the host step, run once per cloud with NumPy and SciPy and no Python loop over points.
Its result, :class:`Rings`, is a registered pytree of fixed-width padded integer arrays, so the
JAX kernels that consume it compile once per cloud size and ``jax.vmap`` over points.

How a first ring is found. In the tangent plane with the centre at the origin, a neighbour q is
a Delaunay neighbour of the centre iff some circle through the origin and q has no neighbour
inside. Inversion about the centre maps circles through it to lines, with the inside of the
circle mapped beyond the line, so the Delaunay neighbours are exactly the vertices of the convex
hull of the inverted neighbours together with the origin. We invert in R^n, ``x -> x / |x|^2``
about the centre, and then project onto the PCA plane (eq. 2); for a flat neighbourhood this
is the same, and on a curved one it makes the decision for four points on a common circle in
R^n (a cell of a grid on a cylinder or torus) the same in all four rings. The hull is found for
all points at once: sort each neighbourhood by angle and run a Graham scan from the farthest
image, a loop over the K angular slots vectorised over the rings, which pops a vertex that lies
inside the triangle spanned by the origin and its neighbours on the stack. A neighbour within
0.01 rad of the direction of a nearer one is left out, which also keeps slivers with a near-zero
angle at the centre out of the rings. Consecutive surviving neighbours span the ring triangles;
an angular gap within 0.01 rad of pi or more means the ring is open.

Ties. Cocircular neighbours (regular grids) make the Delaunay choice ambiguous and, decided by
rounding, make neighbouring rings disagree, which leaves holes and double cover. A tie within a
relative tolerance is decided by a symbolic perturbation shared by the whole cloud: the point of
highest global index among the four is lowered on the lifting paraboloid, so every ring that
contains the quadrilateral picks the diagonal through that point. Cells that are only nearly
cocircular (a grid on a surface that twists) can still be split differently by the planes of
their rings; those that are nearly flat are then split alike afterwards, by a rule measured in
R^n (see :func:`_agree_on_diagonals`).

Adaptive K. A ring computed from the K nearest neighbours is certain when no neighbour left out
can change it: those are at least ``r_out`` away, so their images lie within ``1 / r_out`` of the
origin, and they cannot cut the hull if every hull edge is farther from the origin than that (in
the plane: every circumdisk of a ring triangle lies inside the disk of radius ``r_out``). With
``k=None`` every point starts at 12 neighbours and only the points whose rings are open or not
yet certain are redone with twice as many, up to ``k_max``; a ring is recomputed only if a new
neighbour can change it (its image lies beyond the ring, or in the gap of an open ring), with the
earlier candidates along that neighbour's direction, so the result is the ring of all ``k_max``
neighbours at once. With the default ``k_max``, rings open although closed rings list them with
triangles reaching beyond their ``k_max`` nearest points (an open ring is a boundary only if its
gap is empty) get one more doubling, and keep it where it certifies them closed. Points that
stay open are the boundary.

Narrow gaps (R^3). Where two faces of the surface come closer than the sampling (touching
feet, an arm against the body), first rings join them. After the rings are oriented, the two
faces' ring normals face each other across the gap; a ring that reaches a point whose oriented
ring normal is more than 90 degrees from its own, and that faces it across the outside, is
rebuilt in the plane of its own ring normal and without such points, and the rings are
oriented again; this repeats until no ring changes.

Parts inside out (R^3). Rings across such a gap can also agree on a part turned inside out,
with no ring to show it. Where a PCA neighbourhood is thick (it reaches both faces), the first
orientation is checked against the ray votes of a sample of rings, and each later one against
the signs of the rings it kept; all rings vote where either check fails (see
:func:`_orient_rings`).

Sharp features (R^3). Where a feature is sharper than the sampling (an ear's rim, a fingertip),
the PCA plane can be far from the surface, and the ring opens or takes long triangles that no K
certifies. Once the rings are oriented, such rings are rebuilt in the plane of the mean ring
normal of their closed, certain neighbours, and a ring still open between two closed ones (a
tip, not a boundary) across the mean direction to its neighbours; each is kept if it closes
(and, if it was closed, keeps its nearest vertices).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import os
import sys
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from . import _validate

__all__ = [
    "Rings",
    "build_rings",
    "REPAIR_TIE",
    "REPAIR_UNCERTIFIED",
    "REPAIR_ORIENTATION",
    "REPAIR_ON_NORMAL",
    "REPAIR_PCA_FRAME",
    "REPAIR_FACING",
    "REPAIR_RAY_PARITY",
    "REPAIR_NEIGHBOR_FRAME",
]

# Bits of ``Rings.repairs``.
REPAIR_TIE = 1  # a cocircular tie, or a nearly cocircular cell, decided by a rule rings share
REPAIR_UNCERTIFIED = 2  # not certified at the largest K: a farther point could change the ring
REPAIR_ORIENTATION = 4  # lists a shared triangle against a neighbour (non-orientable or folded)
REPAIR_ON_NORMAL = 8  # a neighbour that projects onto the centre was left out of the ring
REPAIR_PCA_FRAME = 16  # open in the plane of the given normal, closed in the PCA plane
REPAIR_FACING = 32  # neighbours whose (given or ring) normals face the other way were left out
REPAIR_RAY_PARITY = 64  # its side was decided by ray parity against its neighbours' propagation
REPAIR_NEIGHBOR_FRAME = 128  # open or uncertain in its plane, closed in one from its neighbours

_K_START = 12  # adaptive start: enough for almost every ring of a uniform sampling
_K_MAX = 96
_TIP_REACH = 3.0  # the farthest vertex of a tip's ring, in spacings (see _close_tips)
_FOLD_K = 48  # the neighbours whose ring normals give the plane of :func:`_close_folds`
_TIE_TOL = 1e-9  # relative tolerance of the incircle test that counts as a tie
_REACH_TOL = 1e-6  # a point this close (relative) to a ring's reach can tie with it
# A cell that rings split differently is split alike where its two diagonals' opposite angle
# sums differ by less than _DIAGONAL_TOL and it folds by less than _FOLD about either (radians).
# Measured on the split cells: grids on twisting surfaces differ by at most 5e-4 and fold by
# 0.07; the vertices of spot and cheburashka and random clouds differ by 0.03-1.4 and fold
# by up to 3 (on cheburashka, deciding all within 0.2 and 0.5 put the eigenvalues 23% off).
_DIAGONAL_TOL = 0.02
_FOLD = 0.2
# Neighbours whose directions from the centre differ by less are treated as one ray (only the
# nearest can connect). Rounding alone would need 1e-9; 0.01 rad also keeps out of the rings the
# slivers with a near-zero angle at the centre, e.g. along the tilted boundary row of a cylinder
# grid, whose points invert onto a line and would otherwise all tie.
_RAY_TOL = 1e-2
_COS_RAY = np.cos(_RAY_TOL)
# An angular gap within this of pi is open. Not just rounding: on a curved surface the PCA
# plane of a boundary point tilts towards the interior, which turns the straight angle between
# its two boundary neighbours into a sliver of nearly pi (a cylinder grid gained 7% area).
_GAP_TOL = 1e-2
# The host step works on blocks of rows of at most this many: a block's temporaries stay in
# cache (30% faster on one core than whole arrays at 100k points) and NumPy releases the GIL in
# its loops, so blocks run in parallel threads. Not much smaller: the GIL is still held between
# NumPy calls, and with 8192 rows two threads ran the ring kernel only 1.3x as fast as one.
_BLOCK = 16384
# With oriented normals given, a neighbour whose normal makes more than this cosine's angle
# (127 degrees) with the centre's lies on the far face of a thin part, not next to it on the
# surface. Genuine neighbours turn that far only around a rim sampled more coarsely than its
# radius; the threshold was chosen on cheburashka with its mesh's normals (eigenvalues 1..30
# against FEM: 2.5% mean at -0.3, 1.7% at -0.6, 2.1% at -0.8; 2.7% with no filter).
_FACING = -0.6
# Without given normals, the oriented ring normals of a first pass stand in for them (R^3):
# a ring that reaches a point whose ring normal faces more than 90 degrees away, and that lies
# on the outer side of it as it lies on the outer side of that point (the two face each other
# across a gap, rather than back to back across a thin part), is rebuilt in the plane of its
# own ring normal without such points. The new ring is kept unless it grows beyond
# _FACING_GROWTH times the old one's area (it then lost genuine neighbours at a crease).
# Measured on cheburashka from points alone (eigenvalues 1..30 against FEM on its mesh, area,
# distance error from one source against exact geodesics): no pass 5.2%, +0.92%, 1.19%; this
# rule 3.4%, +0.73%, 1.40%. Without the side test: 2.25%, +0.20%, but 2.25% distance error
# and, on a 0.05-thin ellipsoid, genuine rim neighbours dropped (area -0.04% -> -1.11%).
# The pass is repeated with the new ring normals until no ring changes, at most
# _FACING_ROUNDS times: rings left bridging a gap after one round face each other once their
# neighbours are rebuilt. On cheburashka 156, 46, 4, 0 rings change, and the eigenvalues come
# to 2.8% (2.5-3.1% over 8 random rotations, against 3.3-3.9% after one round).
_FACING_RINGS = 0.0
_FACING_GROWTH = 1.5
_FACING_ROUNDS = 4
# Ray hits closer than this (in ring edges) along the ray are one crossing of the surface;
# measured on two spheres 0.15-0.6 spacings apart (rings left inward: 3-43 at 0.05 against 36-87
# counting a third of the hits, 3000 points each).
_SAME_HEIGHT = 0.05
_VOTE_ROUNDS = 50  # cap of the majority rounds that reconcile ray votes with shared triangles
# Rings whose ray votes check a consistent orientation, and the share of them that may disagree
# on a clean surface (see :func:`_orient_rings`). Of all rings' votes none disagreed on spot, a
# torus, an ellipsoid or 16k random sphere points, 0.3% on cheburashka and on a 0.05-thin
# pancake and 1.6% on a sphere with noise of a fifth of its spacing; 25% where a small sphere
# came out inside out.
_VOTE_SAMPLE = 1024
_VOTE_NOISE = 0.005
# A PCA neighbourhood is thick where its spread off the plane exceeds this (the square root of
# the ratio of the smallest to the largest eigenvalue in R^3). Measured at the 12 nearest
# points: at most 0.015 on 100k random unit-sphere points, 0.145 on 500, 0.11 on a torus and a
# random ellipsoid; 0.7-0.9 where a small sphere lies 0.01-0.1 from a large one.
_THICK = 0.25
# A cloud whose PCA neighbourhoods are this thick at the median (the same square root) is a
# volume, not a surface: 0.55 in a solid cube, 0.56 in a Gaussian blob, 0.50 on a unit
# sphere with Gaussian noise of its spacing (whose area then came out 2.6 times 4 pi), 0.34
# with half of it (1.65 times), 0.03 on a clean one and at most 0.13 on spot and cheburashka.
_VOLUME = 0.45
# Outliers (see _isolated): points beyond a gap wider than this many times the median spacing
# of their 6 nearest points, and listed by no other ring. On clean clouds with k=None no point
# is unlisted (a noisy hemisphere's few are within 0.5-0.9 of it), and the largest ratio of
# any point's nearest distance was 2.6 (100k i.i.d. sphere points); single points 0.1-1 off a
# unit sphere of 3000 points (1.75-17) added 0.2-3% to its area, a pair 0.3 off 1.1%, 15
# points 0.5 off 26%.
_ISOLATED = 2.0
# A point whose nearest neighbour is closer than this times its mean distance to its 6 nearest
# is a duplicate (see build_rings).
_DUPLICATE = 1e-10
_ISOLATED_GROUP = 8  # outliers are looked for in groups of up to this many points
_ONE_KEY = 2**21  # below this many points one integer key orders triples (n**3 < 2**63)


def _rotation(axis, degrees):
    """The 3x3 rotation about ``axis`` by ``degrees`` (Rodrigues)."""
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    a = np.radians(degrees)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


# The ray votes look along the axes of these frames: nine directions, at least 34 degrees apart,
# none more than 45 degrees from any direction. With the coordinate axes alone the votes, and
# so the rings left inward where rings disagree, depended on how the cloud was turned: over
# cheburashka as given and 8 random rotations of it, its volume came out 0.40-2.05% low; with
# these, 0.64-1.04% (eigenvalues 1..30: 2.24-2.84% and 2.32-2.59%).
_RAY_FRAMES = (np.eye(3), _rotation((1, 1, 1), 60), _rotation((1, -1, 0), 60))


def fields_repr(obj) -> str:
    """``Name(field=..., ...)`` of a dataclass of arrays, each array as its dtype and shape
    (``int32[4002,7,3]``), as equinox prints modules: the default repr printed every entry,
    pages of numbers in a notebook cell."""

    def one(value) -> str:
        if hasattr(value, "shape") and hasattr(value, "dtype"):  # also tracers
            return f"{value.dtype}[{','.join(map(str, value.shape))}]"
        return repr(value)

    fields = (f"{f.name}={one(getattr(obj, f.name))}" for f in dataclasses.fields(obj))
    return f"{type(obj).__name__}({', '.join(fields)})"


@dataclasses.dataclass(frozen=True)
class Rings:
    """First rings of a point cloud: fixed-width padded connectivity (a JAX pytree).

    ``N`` points in ``R^n``; ``T`` is the largest ring (triangles per point) and ``J`` the
    largest neighbour row. All index arrays are int32 and hold global point indices; padded
    slots hold the row's own index and are masked off.

    Attributes:
        triangles: ``(N, T, 3)`` ring triangles ``(i, j, k)`` of point ``i``, counter-clockwise
            in the oriented tangent frame, consistently across the cloud (outward on a closed
            surface in R^3; on an open one, positive signed volume about its centroid). A row's
            real triangles come first and form a fan: each one's ``k`` is the next one's ``j``
            (the ring's vertices in order: ``fan``). Padding is ``(i, i, i)``.
        triangle_mask: ``(N, T)`` bool, true for real triangles.
        fan: ``(N, T + 1)`` each ring's vertices in order, so that the ring triangle ``s`` of
            row ``i`` is ``(i, fan[i, s], fan[i, s + 1])`` wherever it is real; ``i`` beyond
            the last real one's ``k``. What the kernels gather: one gather serves the ``j``
            and the ``k`` of every triangle (see ``_geometry.along_rings``).
        triangle_slots: ``(N, T, 2)`` the slots of ``j`` and ``k`` in ``neighbors[i]``.
        neighbors: ``(N, J)`` the union pattern: ``j`` with ``j`` in ring(i) or ``i`` in
            ring(j), or ``i`` and ``j`` both vertices of a ring triangle of a third point (on
            a consistent mesh these are the same pairs), real entries first (in no
            particular order), padded with ``i``.
        neighbor_mask: ``(N, J)`` bool, true for real entries.
        twin: ``(N, J)`` flat index ``j * J + s`` of the entry ``(j, i)``; padding points to
            itself. ``x.reshape(-1)[twin]`` is the transposed pattern.
        opposite: ``(N, T)`` flat index ``j * J + s`` of the entry ``(j, k)`` for the ring
            triangle ``(i, j, k)``: the edge opposite ``i``. Padding points at ``i * J``.
        in_ring: ``(N, J)`` bool, true where ``j`` is in the ring of ``i`` (not only the
            reverse).
        boundary: ``(N,)`` bool, true where the ring is open (a boundary point).
        repairs: ``(N,)`` uint8 bitmask of what construction had to decide or repair:
            ``REPAIR_TIE``, ``REPAIR_UNCERTIFIED``, ``REPAIR_ORIENTATION``, ``REPAIR_ON_NORMAL``,
            ``REPAIR_PCA_FRAME``, ``REPAIR_FACING``, ``REPAIR_RAY_PARITY``,
            ``REPAIR_NEIGHBOR_FRAME``.
        k: ``(N,)`` int32 neighbours used per point.
        knn: ``(N, k_pca + 1)`` the PCA neighbourhood of each point, the point itself first
            (for PCA normals).
        n_points, dim: the cloud's shape ``(N, n)``; static under ``jit``.
        n_boundary: number of open rings; static.
        n_components: connected components of the ring graph; static.
    """

    triangles: jax.Array
    triangle_mask: jax.Array
    fan: jax.Array
    triangle_slots: jax.Array
    neighbors: jax.Array
    neighbor_mask: jax.Array
    twin: jax.Array
    opposite: jax.Array
    in_ring: jax.Array
    boundary: jax.Array
    repairs: jax.Array
    k: jax.Array
    knn: jax.Array
    n_points: int = dataclasses.field(metadata=dict(static=True))
    dim: int = dataclasses.field(metadata=dict(static=True))
    n_boundary: int = dataclasses.field(metadata=dict(static=True))
    n_components: int = dataclasses.field(metadata=dict(static=True))

    __repr__ = fields_repr

    @property
    def closed(self) -> bool:
        """True when no ring is open (the sampled surface has no boundary)."""
        return self.n_boundary == 0

    def pad(self, triangles: int, neighbors: int) -> Rings:
        """The same rings padded to ``triangles`` ring slots and ``neighbors`` pattern slots.

        Ring widths depend on the data, and every new width compiles the kernels again. When
        rings are rebuilt inside an optimisation loop, padding each build to fixed widths (at
        least the largest expected) lets the kernels compile once. Padded slots follow the
        usual convention (the row's own index, masked off), so results are the same, up to the
        rounding of sums over longer rows (1-2 ulp, e.g. a stiffness diagonal). Host only.
        """
        if isinstance(self.triangles, jax.core.Tracer):
            raise TypeError(
                "Rings.pad runs on the host and cannot be traced: pad the rings before they "
                "enter jax.jit (or close over them)"
            )
        n, t_old, _ = self.triangles.shape
        j_old = self.neighbors.shape[1]
        # No ring has more than N - 1 neighbours or triangles: a wider padding is a mistake
        # (10**12 slots asked for petabytes).
        for name, new, old in (("triangles", triangles, t_old), ("neighbors", neighbors, j_old)):
            _validate.integer(name, new, old, max(old, n - 1))
        rows = np.arange(n, dtype=np.int32)[:, None]

        def widen(a, width, fill):
            a = np.asarray(a)
            extra = np.broadcast_to(fill, (n, width - a.shape[1]) + a.shape[2:]).astype(a.dtype)
            return jax.device_put(np.concatenate([a, extra], axis=1))

        def rewiden(flat):  # flat indices row * J + slot into the wider pattern
            flat = np.asarray(flat).astype(np.int64)
            return (flat // j_old) * neighbors + flat % j_old

        own = rows * neighbors + np.arange(j_old, neighbors, dtype=np.int64)
        return dataclasses.replace(
            self,
            triangles=widen(self.triangles, triangles, rows[:, :, None]),
            triangle_mask=widen(self.triangle_mask, triangles, False),
            fan=widen(self.fan, triangles + 1, rows),
            triangle_slots=widen(self.triangle_slots, triangles, 0),
            neighbors=widen(self.neighbors, neighbors, rows),
            neighbor_mask=widen(self.neighbor_mask, neighbors, False),
            twin=jax.device_put(np.concatenate([rewiden(self.twin), own], 1).astype(np.int32)),
            opposite=widen(rewiden(self.opposite).astype(np.int32), triangles, rows * neighbors),
            in_ring=widen(self.in_ring, neighbors, False),
        )

    def stats(self) -> dict:
        """Ring statistics on the host: sizes, K used, boundary, repairs and symmetry."""
        if isinstance(self.triangle_mask, jax.core.Tracer):
            raise TypeError("Rings.stats runs on the host: call it outside jax.jit / jax.vmap")
        tri_count = np.asarray(self.triangle_mask).sum(axis=1)
        k = np.asarray(self.k)
        repairs = np.asarray(self.repairs)
        in_ring = np.asarray(self.in_ring)
        mask = np.asarray(self.neighbor_mask)
        twin_in_ring = in_ring.reshape(-1)[np.asarray(self.twin)].reshape(in_ring.shape)
        one_sided = mask & (in_ring != twin_in_ring)
        ring_edges = mask & (in_ring | twin_in_ring)  # not the opposite-edge-only entries
        return {
            "points": self.n_points,
            "dim": self.dim,
            "k_min": int(k.min()),
            "k_mean": float(k.mean()),
            "k_max": int(k.max()),
            "triangles_mean": float(tri_count.mean()),
            "triangles_max": int(tri_count.max()),
            "boundary": int(self.n_boundary),
            "components": int(self.n_components),
            "ties": int(np.count_nonzero(repairs & REPAIR_TIE)),
            "uncertified": int(np.count_nonzero(repairs & REPAIR_UNCERTIFIED)),
            "orientation_conflicts": int(np.count_nonzero(repairs & REPAIR_ORIENTATION)),
            "on_normal": int(np.count_nonzero(repairs & REPAIR_ON_NORMAL)),
            "pca_frame": int(np.count_nonzero(repairs & REPAIR_PCA_FRAME)),
            "facing": int(np.count_nonzero(repairs & REPAIR_FACING)),
            "ray_parity": int(np.count_nonzero(repairs & REPAIR_RAY_PARITY)),
            "neighbor_frame": int(np.count_nonzero(repairs & REPAIR_NEIGHBOR_FRAME)),
            "one_sided_edges": float(one_sided.sum() / max(ring_edges.sum(), 1)),
        }


jax.tree_util.register_dataclass(Rings)


def unfolded(rings: Rings) -> Rings:
    """``rings`` behind an optimization barrier: the first line of every jitted kernel that
    reads the ring arrays.

    A caller's ``jax.jit`` that closes over the rings (``jax.jit(jax.grad(lambda p:
    loss(p, rings)))``) makes their arrays constants of its program, and XLA then folds at
    compile time everything that depends on them alone, such as the gradient's scatters of a
    constant cotangent through the ring indices: seconds of compilation at 100k points (see
    "Rings under jit" in the README). With the rings passed as an argument the barrier
    changes nothing (warm kernel times the same within 3%).
    """
    return jax.lax.optimization_barrier(rings)


# --------------------------------------------------------------------------------------------
# Blocks


def _rows(a: np.ndarray, idx) -> np.ndarray:
    """``a[idx]`` for integer indices ``idx`` of any shape: NumPy's ``take`` along the first
    axis, 4-7x faster than fancy indexing when the rows are a few elements long (NumPy 2.4;
    e.g. the corners ``points[tris]`` of 100k rings, 0.04 s against 0.19 s)."""
    return np.take(a, idx, axis=0)


def _coords_at(coords: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``coords[:, idx]`` of coordinates ``(n, N)`` by point indices ``idx`` of any shape:
    ``(n,) + idx.shape``. By ``np.take``: indexing beside a slice takes NumPy's general path,
    5x slower (the ring normals of 100k points took 0.06 s instead of 0.03 s)."""
    return np.take(coords, np.ascontiguousarray(idx), axis=1)


def _in_blocks(fn, n_rows: int, *arrays, widths=None) -> list:
    """``fn`` on consecutive row blocks of ``arrays``, in threads; the list of its results.

    The blocks are of equal size and, from a quarter of ``_BLOCK`` rows on, as many as a
    multiple of the cores, so that no core waits for the last block. With ``widths``
    ``(n_rows,)`` ascending (the candidates per row of the ring kernel), blocks of that many
    rows are also cut where the width grows by half, so that a few wide rows do not widen a
    whole block. Fewer rows stay in one block: the kernel's cost is then its steps over the
    width, which cuts would repeat (cheburashka's build 10% faster, same rings).
    """
    many = 4 * n_rows >= _BLOCK
    workers = _cores() if many else 1
    n_blocks = max(math.ceil(math.ceil(n_rows / _BLOCK) / workers) * workers, 1)
    cuts = np.arange(0, n_rows, math.ceil(n_rows / n_blocks))
    if widths is not None and many:
        ladder = 8 * 1.5 ** np.arange(math.log(max(widths[-1], 8) / 8, 1.5) + 1)
        cuts = np.union1d(cuts, np.searchsorted(widths, ladder, side="right"))
    cuts = np.unique(np.r_[cuts, n_rows])
    blocks = [slice(a, b) for a, b in itertools.pairwise(cuts)]
    if len(blocks) <= 1:
        return [fn(*arrays)]
    return list(_pool("blocks", workers).map(lambda b: fn(*(a[b] for a in arrays)), blocks))


def _cores() -> int:
    """The cores this process may run on."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(cores or 1, 1)


_POOLS: dict = {}
_POOLS_LOCK = threading.Lock()


def _forget_pools() -> None:
    # A forked child has none of the parent's threads (its pools would never run a task),
    # and the lock may have been held by one of them.
    global _POOLS_LOCK
    _POOLS.clear()
    _POOLS_LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pools)


def _pool(name: str, workers: int) -> ThreadPoolExecutor:
    """A thread pool kept for the process. New threads for every call would each take a new
    malloc arena, and their freed memory would not be reused: at 100k points the peak RSS
    after three calls was 1040 MiB instead of 841. Tasks must not wait on tasks of the same
    pool (``fn`` of :func:`_in_blocks` does not call it)."""
    with _POOLS_LOCK:
        if (name, workers) not in _POOLS:
            prefix = f"lmm_jax_{name}"
            _POOLS[name, workers] = ThreadPoolExecutor(workers, thread_name_prefix=prefix)
        return _POOLS[name, workers]


# --------------------------------------------------------------------------------------------
# Frames


def _pca_frames(points: np.ndarray, knn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local PCA (eq. 1): ``(N, n, 2)`` orthonormal bases of the tangent planes, spanned by the
    eigenvectors of the two largest eigenvalues of each neighbourhood's covariance, ``(N,)``
    whether the neighbourhood is collinear (no tangent plane; its basis is arbitrary), and
    ``(N,)`` its thickness: the square root of its spread off the plane, the third largest
    eigenvalue, over the largest.
    """
    n_pts, dim = points.shape
    if dim == 2:  # a planar domain: its own tangent plane
        frames = np.broadcast_to(np.eye(2), (n_pts, 2, 2)).copy()
        return frames, np.zeros(n_pts, bool), np.zeros(n_pts)

    coords = np.ascontiguousarray(points.T)

    def eigen(rows):
        # Slot-major (n, kp+1, M), the point itself included: the sums over the neighbours
        # then run over contiguous rows (the centring took half the time across them).
        nb = _coords_at(coords, rows.T)
        centred = nb - nb.mean(axis=1, keepdims=True)
        if dim == 3:  # the six entries
            pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
            return _eigen_3x3(*(np.einsum("km,km->m", centred[a], centred[b]) for a, b in pairs))
        evals, evecs = np.linalg.eigh(np.einsum("akm,bkm->mab", centred, centred))  # ascending
        return evals, evecs[:, :, [-1, -2]]

    parts = _in_blocks(eigen, n_pts, knn)
    evals = np.concatenate([p[0] for p in parts])
    # Collinear: all the spread along the largest axis. The spread off it is tested, not the
    # second eigenvalue alone: where the two smaller coincide, the closed form gets them only
    # to sqrt(eps) of the largest (lines of points once passed with a ratio of 3e-9), but
    # their sum, the trace less the largest, to rounding.
    off_axis = evals[:, :-1].sum(axis=1)
    collinear = off_axis < 1e-10 * np.maximum(evals[:, -1], np.finfo(float).tiny)
    # (The closed form can give a flat neighbourhood's smallest a rounding below zero.)
    thickness = np.sqrt(np.maximum(evals[:, -3], 0.0) / np.maximum(evals[:, -1], 1e-300))
    return np.concatenate([p[1] for p in parts]), collinear, thickness


def _eigen_3x3(a00, a11, a22, a01, a02, a12) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues ``(M, 3)`` (ascending) of symmetric 3x3 matrices, given by their entries
    ``(M,)``, and a tangent basis ``(M, 3, 2)`` perpendicular to the eigenvector of the
    smallest, in closed form.

    Three times faster than ``np.linalg.eigh`` on 100k small matrices. The eigenvalues come
    from the trigonometric solution of the characteristic cubic (Smith 1961); where two of
    them are close they lose half their digits (the larger two in a round neighbourhood, the
    smaller two in a collinear one), except the one apart, which sits at an extremum of the
    cosine there (tested against LAPACK). The normal is the largest cross product of two rows
    of ``cov - l3 I``, accurate while ``l3`` is separated from ``l2`` (it is, wherever a
    tangent plane exists).
    """
    trace = a00 + a11 + a22
    q = trace / 3
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    off = a01 * a01 + a02 * a02 + a12 * a12
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2 * off) / 6)
    det_b = (
        b00 * (b11 * b22 - a12 * a12)
        - a01 * (a01 * b22 - a12 * a02)
        + a02 * (a01 * a12 - b11 * a02)
    )
    phi = np.arccos(np.clip(det_b / np.maximum(2 * p**3, np.finfo(float).tiny), -1.0, 1.0)) / 3
    largest = q + 2 * p * np.cos(phi)
    small = q + 2 * p * np.cos(phi + 2 * np.pi / 3)
    evals = np.stack([small, trace - largest - small, largest], axis=1)
    d00, d11, d22 = a00 - small, a11 - small, a22 - small
    pairs = (  # row0 x row1, row0 x row2, row1 x row2 of cov - small I
        (a01 * a12 - a02 * d11, a02 * a01 - d00 * a12, d00 * d11 - a01 * a01),
        (a01 * d22 - a02 * a12, a02 * a02 - d00 * d22, d00 * a12 - a01 * a02),
        (d11 * d22 - a12 * a12, a12 * a02 - a01 * d22, a01 * a12 - d11 * a02),
    )
    size = [x * x + y * y + z * z for x, y, z in pairs]
    best = np.argmax(np.stack(size), axis=0)
    normal = np.stack([np.choose(best, [c[i] for c in pairs]) for i in range(3)], axis=1)
    # An isotropic neighbourhood has no normal; any direction keeps the frame finite.
    normal[np.choose(best, size) == 0] = (0.0, 0.0, 1.0)
    return evals, _normal_frames(normal)


def _normal_frames(normals: np.ndarray) -> np.ndarray:
    """``(N, 3, 2)`` orthonormal tangent bases perpendicular to given normals (any sign)."""
    unit = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    # Cross with the coordinate axis least aligned with the normal: never near-parallel.
    axis = np.eye(3)[np.argmin(np.abs(unit), axis=1)]
    e1 = np.cross(unit, axis)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return np.stack([e1, np.cross(unit, e1)], axis=-1)


def _triangle_normals(points: np.ndarray, tris: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``(N, T, 3)`` cross products ``e1 x e2`` of the ring triangles in R^3, zero at padding;
    summed over a ring they give its (area-weighted, twice) normal."""
    p = points[tris]
    return np.cross(p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0]) * mask[..., None]


def _ring_normals(points: np.ndarray, tris: np.ndarray, rows=None) -> np.ndarray:
    """``(N, 3)`` sums over each ring of ``(p_j - p_i) x (p_k - p_i)`` (twice its area-weighted
    normal) in R^3, or ``(M, 3)`` those of the rings ``tris`` of the points ``rows``; padding
    ``(i, i, i)`` adds nothing. Per coordinate on contiguous rows, in row blocks: 2.5 times
    faster than summing :func:`_triangle_normals` at 100k points."""
    coords = np.ascontiguousarray(points.T)
    centres = points if rows is None else _rows(points, rows)

    def block(t, centre):
        u, v = (_coords_at(coords, t[:, :, c]) - centre.T[:, :, None] for c in (1, 2))
        pairs = ((1, 2), (2, 0), (0, 1))
        return np.stack(
            [
                np.einsum("nt,nt->n", u[a], v[b]) - np.einsum("nt,nt->n", u[b], v[a])
                for a, b in pairs
            ],
            axis=1,
        )

    return np.concatenate(_in_blocks(block, len(centres), tris, centres))


def _ring_flatness(points: np.ndarray, tris: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``|sum_t B_t| / sum_t |B_t|`` over each ring's triangle bivectors ``B_t = e1 ^ e2``.

    1 for a ring that lies flat like a disk, small for a ring folded over itself (a PCA plane
    that missed the surface). Independent of the ring's orientation; any dimension.
    """
    if points.shape[1] == 3:
        # Coordinate by coordinate on contiguous rows (3x faster than (N, T, 3, 3) corners).
        coords = np.ascontiguousarray(points.T)
        u, v = (_coords_at(coords, tris[:, :, c]) - coords[:, :, None] for c in (1, 2))
        b = [(u[i] * v[j] - u[j] * v[i]) * mask for i, j in ((1, 2), (2, 0), (0, 1))]
        total = np.sqrt(sum(x.sum(axis=1) ** 2 for x in b))
        return total / np.maximum(np.sqrt(sum(x * x for x in b)).sum(axis=1), 1e-300)
    p = points[tris]
    e1, e2 = p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0]
    e1, e2 = e1 * mask[..., None], e2 * mask[..., None]
    big = np.einsum("mti,mtj->mij", e1, e2)
    total = big - np.swapaxes(big, 1, 2)
    g11, g22 = np.einsum("mti,mti->mt", e1, e1), np.einsum("mti,mti->mt", e2, e2)
    g12 = np.einsum("mti,mti->mt", e1, e2)
    each = np.sqrt(2 * np.maximum(g11 * g22 - g12 * g12, 0)).sum(axis=1)
    return np.linalg.norm(total, axis=(1, 2)) / np.maximum(each, 1e-300)


def _orient_rings(
    points,
    tris,
    mask,
    frames_oriented: bool = False,
    votes=None,
    when: str = "disagree",
    prior=None,
    is_open=None,
):
    """Choose each ring's orientation so that rings sharing a triangle traverse it alike.

    Rings come out counter-clockwise in their own PCA frame, whose sign is arbitrary. Two rings
    that contain the same triangle agree when they list it in the same cyclic order, a purely
    combinatorial test that, unlike comparing PCA frames of nearest neighbours, does not couple
    the two sides of a thin part. The relative signs are propagated along a spanning tree of
    the "shares a triangle" graph, with path products by pointer jumping (no sequential
    traversal). Works in any ambient dimension. With ``frames_oriented`` (frames from
    given normals, which are usually oriented already) the rings are left as they are when
    that disagrees less than the propagated choice.

    Where rings disagree, relative signs alone can settle a whole part the wrong way: rings
    that cross a gap thinner than the sampling tie the two faces together, and on cheburashka
    a whole ear came out inward with only 78 disagreeing pairs to show for it. ``votes(t)``,
    if given, returns from the ring triangles listed once ``t`` (:func:`_unique_triangles`)
    an absolute opinion per ring (+1 keep, -1 reverse, 0 none; see :func:`_ray_votes`), and
    ``votes(t, rows)`` that of the rings ``rows`` alone (:meth:`_RayVotes.sample`). Where
    rings disagree the signs are also improved by majority rounds, each ring taking the sign
    its vote and its neighbours' shared triangles favour, and kept if that disagrees less,
    counting triangles and votes alike. ``when="always"`` does so also where all rings agree
    (rings rebuilt after a first pass that needed the votes can agree on a part turned inside
    out), and ``when="check"`` where the votes of a sample of rings disagree among themselves
    (see ``_VOTE_SAMPLE``) or, given the signs ``prior`` (+1 keep, -1 reverse, 0 rebuilt
    since) of a pass that passed that check, where a part of the rings kept since turns over
    against the rest; both only in the components with no open ring (``is_open``), where
    ray parity means something. Returns ``(flip, conflict, labels,
    voted, checked)``: rings to reverse, rings that still disagree with a neighbour
    (non-orientable surface or inconsistent rings), the connected component of each point,
    the rings whose side the
    votes decided against the propagated signs, and whether the sample called for the votes.
    """
    n_pts = points.shape[0]
    (t0, t1, t2), sets, order, first = _triangle_groups(tris, mask, n_pts)
    inversions = (t0 > t1).astype(int) + (t0 > t2) + (t1 > t2)
    parity = 1 - 2 * (inversions % 2)  # +1 when (i, j, k) is a rotation of the sorted triple
    owner, parity = t0[order], parity[order]
    head = np.maximum.accumulate(np.where(first, np.arange(first.size), 0))
    pair = ~first
    a, b = owner[head[pair]], owner[pair]
    rel = parity[head[pair]] * parity[pair]
    # Per pair of rings: the triangles they share and the sum of their relative signs, summed
    # by a CSR conversion (half the time of np.unique at 1M points): the entries 1024 + rel
    # add up to 1024 * shared + agree, with |agree| <= shared < 512.
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    pairs = sp.coo_matrix((rel + 1024.0, (lo, hi)), shape=(n_pts, n_pts)).tocsr()
    shared = np.rint(pairs.data / 1024.0)
    agree, shared = pairs.data - 1024.0 * shared, shared.astype(np.int64)
    pa = np.repeat(np.arange(n_pts), np.diff(pairs.indptr))
    pb = pairs.indices.astype(np.int64)
    pair_key = pa * n_pts + pb  # sorted
    n_comp, labels = csgraph.connected_components(pairs, directed=False)  # no entry is 0
    roots = np.empty(n_comp, np.int64)  # the first point of each component
    roots[labels[::-1]] = np.arange(n_pts - 1, -1, -1)  # of repeated indices the last is kept
    edge_rel = np.where(agree < 0, -1.0, 1.0)  # relative sign of each pair, by pair_key

    def signs(tree):
        # A super-root joined to one point per component makes the forest a single tree: a
        # last row of the CSR ``tree`` (N, N).
        indptr = np.concatenate([tree.indptr, [tree.indptr[-1] + n_comp]])
        full = sp.csr_matrix(
            (np.ones(indptr[-1]), np.concatenate([tree.indices, roots]), indptr),
            shape=(n_pts + 1, n_pts + 1),
        )
        _, pred = csgraph.breadth_first_order(full, n_pts, directed=False, return_predecessors=True)
        pred[n_pts] = n_pts
        sign = np.ones(n_pts + 1)
        inner = np.flatnonzero(pred[:n_pts] != n_pts)
        lo, hi = np.minimum(inner, pred[inner]), np.maximum(inner, pred[inner])
        sign[inner] = edge_rel[np.searchsorted(pair_key, lo * n_pts + hi)]
        while (pred != n_pts).any():  # pointer jumping: sign becomes the product up to the root
            sign = sign * sign[pred]
            pred = pred[pred]
        return sign[:n_pts], sign[a] * sign[b] * rel < 0

    # Where all rings agree, every spanning tree gives the same signs: try the breadth-first
    # tree of the whole graph first. Otherwise trust pairs by how well they agree: the minimum
    # spanning tree prefers pairs sharing two triangles listed alike over pairs sharing one,
    # those over pairs that disagree, and flat rings over folded ones.
    sign, bad = signs(pairs)
    if bad.any():
        flatness = _ring_flatness(points, tris, mask)
        weight = np.where(np.abs(agree) < shared, 3.0, np.where(shared >= 2, 1.0, 2.0))
        weight = weight + 4.0 * (2.0 - flatness[pa] - flatness[pb])
        graph = sp.csr_matrix((weight, pairs.indices, pairs.indptr), shape=(n_pts, n_pts))
        sign, bad = signs(csgraph.minimum_spanning_tree(graph))
    if frames_oriented and np.count_nonzero(rel < 0) <= np.count_nonzero(bad):
        sign, bad = np.ones(n_pts), rel < 0
    voted = np.zeros(n_pts, bool)
    if votes is not None and (bad.any() or when != "disagree"):
        t = _rows(np.stack(sets, axis=1), order[first])
    checked = False
    if votes is not None and when == "check" and not bad.any():
        # Rings can agree on a part turned inside out: one joined to the rest only by rings
        # across a gap below the spacing (a small sphere 0.05 from a large one), with nothing
        # to show for it. The votes of a sample of rings spread over the cloud (the k-d tree's
        # leaf order) look for such a part: where the sample of a component disagrees with
        # itself beyond the noise of clean surfaces, all rings vote. After a pass that passed
        # the check, its signs stand in for the votes of the rings not rebuilt since: a
        # combinatorial test, with no noise.
        if prior is None:
            rows = np.arange(0, n_pts, -(-n_pts // _VOTE_SAMPLE))
            said = votes(t, rows) * sign[rows]
        else:
            rows = np.flatnonzero(prior)
            said = prior[rows] * sign[rows]
        agree_n = np.bincount(labels[rows], said > 0, n_comp)
        disagree_n = np.bincount(labels[rows], said < 0, n_comp)
        noise = np.maximum(2, _VOTE_NOISE * (agree_n + disagree_n)) if prior is None else 1
        # On an open surface a ray's parity says nothing: the votes of a noisy hemisphere
        # whose rings all agreed turned patches of it over (35-55 of 2000 rings, of which
        # under 1% were open: no share of open rings tells it from a closed surface with a few
        # left open, which is then not checked).
        closed = np.bincount(labels, is_open, n_comp) == 0 if is_open is not None else True
        checked = bool((closed & (np.minimum(agree_n, disagree_n) >= noise)).any())
    if votes is not None and (bad.any() or checked or when == "always"):
        vote = votes(t)

        def cost(s):  # shared triangles and votes that disagree with the signs s
            return np.count_nonzero(s[a] * s[b] * rel < 0) + np.count_nonzero(vote * s < 0)

        trial = np.where(vote != 0, vote, sign)
        for _ in range(_VOTE_ROUNDS):
            field = vote + np.bincount(pa, agree * trial[pb], n_pts)
            field += np.bincount(pb, agree * trial[pa], n_pts)
            new = np.where(field > 0, 1.0, np.where(field < 0, -1.0, trial))
            if np.array_equal(new, trial):
                break
            trial = new
        if cost(trial) < cost(sign):
            # The sign of a whole component is free, so the votes changed the smaller part.
            changed = trial != sign
            voted = changed ^ (np.bincount(labels, changed) > np.bincount(labels) / 2)[labels]
            sign, bad = trial, trial[a] * trial[b] * rel < 0
    conflict = np.zeros(n_pts, bool)
    conflict[a[bad]] = True
    conflict[b[bad]] = True
    return sign < 0, conflict, labels, voted, checked


def _ray_votes(
    points: np.ndarray, tris: np.ndarray, mask: np.ndarray, normal: np.ndarray | None = None
) -> np.ndarray:
    """Whether each ring, as listed, faces out of a closed surface in R^3, by ray parity.

    From each point, rays run both ways along the axes of ``_RAY_FRAMES`` within 60 degrees
    of its ring's normal (steep enough to miss the ring's own neighbourhood). The number of times a
    ray crosses the surface (the ring triangles it passes through, those at one height counted
    once) is even from outside a closed surface and odd from inside, whatever the orientation
    of the triangles. Triangles of the point itself are left out, so the far face of a thin
    part still counts. Returns per ring +1 (the normal side is outside), -1 (inside) or 0 (no
    ray pair says, e.g. on an open surface). :class:`_RayVotes` does the same for a sequence
    of ring sets.
    """
    return _RayVotes(points)(tris, mask, normal)


class _RayVotes:
    """The votes of :func:`_ray_votes` for successive ring sets of one cloud.

    The passes of :func:`build_rings` rebuild a few rings at a time and vote again on the whole
    cloud. A ray's vote depends only on the triangles its line passes through (other than its
    point's own) and on its point's ring normal, so after the first call only the rays that
    pass through a triangle of a changed ring (old or new), or start at a changed ring's
    point, are cast again; the others keep their votes. Those rays are cast against the
    first call's columns, less the triangles gone since, and the columns of the triangles
    added since: no later call bins the whole cloud again. The column sizes and the hit
    tolerance (a twentieth of the median ring edge) are those of the first call. Measured,
    with the same votes: on two random spheres of 20k points 0.02 apart, six calls take 1.04 s
    against 3.79 s cast in full every time (the five later ones 0.38 s, against 0.74 s binning
    every triangle that meets a recast ray's column); on cheburashka, five calls take 0.26 s
    against 0.51 s (the later ones 0.17 s against 0.21 s).
    """

    def __init__(self, points: np.ndarray):
        self.points = points
        # The last call's triangles by ring and per axis (votes, lean columns of the triangles
        # they were first cast against); the cloud in each frame of _RAY_FRAMES.
        self.last = self.turned = None

    def __call__(self, tris, mask, normal=None, t=None) -> np.ndarray:
        """The votes for the rings ``tris`` (``mask``), their normals ``normal`` and their
        triangles listed once ``t``: computed when not given."""
        points, n_pts = self.points, len(self.points)
        if normal is None:
            normal = _ring_normals(points, tris)
        length = np.linalg.norm(normal, axis=1, keepdims=True)
        t = _unique_triangles(tris, mask, n_pts) if t is None else t
        listed = np.where(mask[..., None], tris, -1)  # the triangles of each ring, -1 padded
        if self.last is None:
            self.edge = float(np.median(np.linalg.norm(points[t[:, 1]] - points[t[:, 0]], axis=1)))
            self.turned = [points @ frame.T for frame in _RAY_FRAMES]
            state = [(None, None)] * (3 * len(_RAY_FRAMES))
        else:
            old, state = self.last
            width = max(listed.shape[1], old.shape[1])
            new, old = (
                np.pad(x, ((0, 0), (0, width - x.shape[1]), (0, 0)), constant_values=-1)
                for x in (listed, old)
            )
            changed = np.flatnonzero((new != old).any(axis=(1, 2)))
            # The triangles of the changed rings, before and after.
            touched = np.concatenate([new[changed], old[changed]]).reshape(-1, 3)
            # As sorted triples, like ``t``: their columns then hold the same data.
            touched = np.sort(touched[touched[:, 0] >= 0], axis=1)
        n_frames = len(_RAY_FRAMES)
        turned_normal = [normal @ frame.T for frame in _RAY_FRAMES]
        steep = [(np.abs(tn) >= 0.5 * length) & (length > 0) for tn in turned_normal]
        # The corners of ``t`` in the frames with an axis that casts its first votes, and per
        # set of triangles first cast against, which are still in ``t`` and those added.
        unvoted = [base is None for _, base in state]
        corners = {
            f: _rows(self.turned[f], t) for f in range(n_frames) if any(unvoted[3 * f : 3 * f + 3])
        }
        since = {}
        if self.last is not None and changed.size:
            for _, base in state:
                if base is not None and id(base.tris) not in since:
                    alive, added = _rows_in(base.tris, t, n_pts)
                    since[id(base.tris)] = alive, t[added]

        def axis(i):  # the raw votes along axis i (frame i // 3, axis i % 3) and its columns
            f, d = divmod(i, 3)
            turned, rays = self.turned[f], np.flatnonzero(steep[f][:, d])
            raw, base = state[i]
            if base is None:  # no votes yet along this axis: all rays, all triangles
                raw = np.zeros(n_pts, np.int64)
                if rays.size:
                    columns = _Columns.build(turned, t, self.edge, d, v=corners[f])
                    cast = columns.by_column(rays)
                    raw[cast] = np.concatenate(_in_blocks(columns.votes, cast.size, cast))
                    base = columns.lean()
            elif changed.size:
                # A ray through a changed triangle, or from a changed ring's point (whose
                # normal, and so which of its rays are steep, may have changed).
                cell = base.grid.cell
                changes = _Columns.build(turned, touched, self.edge, d, cell)
                cast = rays[changes.crossed(rays) | _isin_sorted(rays, changed)]
                if cast.size:
                    alive, added = since[id(base.tris)]
                    extra = _Columns.build(turned, added, self.edge, d, cell)

                    def cast_rays(rows):
                        hits = zip(base.hits(rows, alive), extra.hits(rows), strict=True)
                        return _parity(rows.size, *map(np.concatenate, hits), self.edge)

                    raw[cast] = np.concatenate(_in_blocks(cast_rays, cast.size, cast))
            return raw, base, rays

        # The axes are independent, so they run in threads: a first call on cheburashka took
        # 0.09 s against 0.14 s one axis after another, and 0.38 s against 0.54 s on two
        # random spheres of 20k points 0.02 apart (the later calls 10-13% less; the build of
        # cheburashka 4.5% less, with 13% more CPU time).
        new_state, votes = [], np.zeros(n_pts, np.int64)
        axes = _pool("axes", _cores()).map(axis, range(3 * n_frames))
        for i, (raw, base, rays) in enumerate(axes):
            new_state.append((raw, base))
            sign = turned_normal[i // 3][rays, i % 3] > 0
            votes[rays] += np.where(sign, raw[rays], -raw[rays])
        self.last = listed, new_state
        return np.sign(votes)

    def sample(self, normal, t, rows) -> np.ndarray:
        """The votes of the rings ``rows`` alone, by their rays along the one coordinate axis
        within 60 degrees of most of their normals ``normal`` ``(N, 3)``, cast against the
        triangles of ``t`` whose bounding boxes meet those rays' columns: a check (see
        :func:`_orient_rings`) that costs a few per cent of the full votes. The state of later
        calls is left as it is."""
        points, n = self.points, normal[rows]
        length = np.linalg.norm(n, axis=1, keepdims=True)
        steep = (np.abs(n) >= 0.5 * length) & (length > 0)
        d = int(np.argmax(steep.sum(axis=0)))
        rays, up = rows[steep[:, d]], n[steep[:, d], d] > 0
        edge = float(np.median(np.linalg.norm(points[t[::8, 1]] - points[t[::8, 0]], axis=1)))
        grid = _Grid(points, d, 2 * edge)
        while grid.span[0] * grid.span[1] > 4 * len(points):  # a dense map of the columns
            grid = _Grid(points, d, 2 * grid.cell)
        hit = np.zeros(grid.span[0] * grid.span[1], bool)
        hit[grid.key(_rows(points, rays))] = True
        v = _rows(points, t)
        lo_u, lo_w, hi_u, hi_w = (
            np.floor(x / grid.cell).astype(np.int64) - grid.base[i % 2]
            for i, x in enumerate(_boxes(v, grid.plane))
        )
        # A bounding box at most two columns wide meets a column of a ray at a corner.
        span = grid.span[1]
        near = (hi_u - lo_u > 1) | (hi_w - lo_w > 1)
        for a, b in itertools.product((lo_u, hi_u), (lo_w, hi_w)):
            near |= hit.take(a * span + b)
        cand = np.flatnonzero(near)
        raw = _Columns.build(points, t[cand], edge, d, v=v[cand]).votes(rays)
        votes = np.zeros(rows.size, np.int64)
        votes[steep[:, d]] = np.where(up, raw, -raw)
        return votes


def _triangle_groups(tris, mask, n_pts: int):
    """The ring triangles ``(E,)`` by columns ``(t0, t1, t2)`` (the owner first) and as sorted
    triples ``(small, mid, large)``, the stable order that sorts the triples
    lexicographically, and where each triple first occurs in that order.

    The masks of the columns are 2.5x faster than ``tris[mask]`` at 100k points, and the
    sorted triple by columns 3x faster than ``np.sort`` by rows. Below 2**21 points one
    integer key sorts them (``n_pts**3 < 2**63``); beyond, three keys do.
    """
    t0, t1, t2 = (tris[:, :, c][mask].astype(np.int64, copy=False) for c in range(3))
    small, large = np.minimum(np.minimum(t0, t1), t2), np.maximum(np.maximum(t0, t1), t2)
    mid = t0 + t1 + t2 - small - large
    if n_pts < _ONE_KEY:
        key = _triple_key(small, mid, large, n_pts)
        order = np.argsort(key, kind="stable")
        sorted_sets = key[order][None]
    else:
        order = np.lexsort((large, mid, small))
        sorted_sets = np.take(np.stack([small, mid, large]), order, axis=1)
    first = np.ones(order.size, bool)
    first[1:] = (sorted_sets[:, 1:] != sorted_sets[:, :-1]).any(axis=0)
    return (t0, t1, t2), (small, mid, large), order, first


def _triple_key(small, mid, large, n_pts: int) -> np.ndarray:
    """One integer per sorted triple of indices below ``n_pts < _ONE_KEY``, in the triples'
    lexicographic order."""
    return (small * n_pts + mid) * n_pts + large


def _unique_triangles(tris, mask, n_pts: int) -> np.ndarray:
    """The ring triangles ``(E, 3)`` once each, as sorted triples in lexicographic order: a
    place covered by several rings is one crossing anyway, and the orientation does not matter
    to the crossing test."""
    _, sets, order, first = _triangle_groups(tris, mask, n_pts)
    return _rows(np.stack(sets, axis=1), order[first])


def _isin_sorted(a: np.ndarray, sorted_b: np.ndarray) -> np.ndarray:
    """``np.isin(a, sorted_b)`` for a sorted ``sorted_b``."""
    if sorted_b.size == 0:
        return np.zeros(a.shape, bool)
    at = np.minimum(np.searchsorted(sorted_b, a), sorted_b.size - 1)
    return sorted_b[at] == a


def _rows_in(a: np.ndarray, b: np.ndarray, n_pts: int) -> tuple[np.ndarray, np.ndarray]:
    """For two sets of triangles, sorted triples in lexicographic order ``(M, 3)`` and
    ``(L, 3)`` of ``n_pts`` points: which of ``a`` are in ``b``, and which of ``b`` are not
    in ``a``."""
    if n_pts < _ONE_KEY:
        ka, kb = (_triple_key(*t.T, n_pts) for t in (a, b))
        return _isin_sorted(ka, kb), ~_isin_sorted(kb, ka)
    both = np.concatenate([a, b])
    order = np.lexsort(both.T[::-1])  # stable: of two equal triples, the one of ``a`` first
    rows = _rows(both, order)
    pair = np.flatnonzero((rows[1:] == rows[:-1]).all(axis=1))
    in_b, in_a = np.zeros(len(a), bool), np.zeros(len(b), bool)
    in_b[order[pair]], in_a[order[pair + 1] - len(a)] = True, True
    return in_b, ~in_a


def _runs(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For consecutive runs of ``counts`` items: the run of each item and its place in it."""
    run = np.repeat(np.arange(counts.size), counts)
    return run, np.arange(run.size) - np.repeat(np.cumsum(counts) - counts, counts)


class _Grid:
    """Square columns of side ``cell`` along axis ``d`` over the whole cloud ``points``."""

    def __init__(self, points, d: int, cell: float):
        self.plane = tuple(c for c in range(3) if c != d)
        self.cell = cell
        lo = [int(np.floor(points[:, c].min() / cell)) for c in self.plane]
        hi = [int(np.floor(points[:, c].max() / cell)) for c in self.plane]
        self.base, self.span = tuple(lo), (hi[0] - lo[0] + 1, hi[1] - lo[1] + 1)

    def key(self, q: np.ndarray) -> np.ndarray:
        """The column of each point ``q`` ``(M, 3)``."""
        (a, b), cell = self.plane, self.cell
        qu = np.floor(q[:, a] / cell).astype(np.int64) - self.base[0]
        qw = np.floor(q[:, b] / cell).astype(np.int64) - self.base[1]
        return qu * self.span[1] + qw

    def entries(self, box) -> tuple[np.ndarray, np.ndarray]:
        """``(triangle, column)`` pairs of the columns that bounding boxes (:func:`_boxes`)
        meet."""
        lo_u, lo_w, n_u, per = self.ranges(box)
        entry, k = _runs(per)
        k_w, k_u = np.divmod(k, n_u[entry])
        key = (lo_u[entry] + k_u - self.base[0]) * self.span[1] + (lo_w[entry] + k_w - self.base[1])
        return entry, key

    def ranges(self, box):
        """First columns, column counts along ``u`` and columns met of bounding boxes."""
        lo_u, lo_w, hi_u, hi_w = (np.floor(x / self.cell).astype(np.int64) for x in box)
        n_u = hi_u - lo_u + 1
        return lo_u, lo_w, n_u, n_u * (hi_w - lo_w + 1)


def _boxes(v: np.ndarray, plane) -> list:
    """Bounding boxes ``[min_u, min_w, max_u, max_w]`` of triangles ``v`` ``(E, 3, 3)`` in
    ``plane``, coordinate by coordinate (3x faster than reducing ``(E, 3, 2)`` boxes)."""
    u, w = v[:, :, plane[0]].T, v[:, :, plane[1]].T
    return [np.minimum(np.minimum(x[0], x[1]), x[2]) for x in (u, w)] + [
        np.maximum(np.maximum(x[0], x[1]), x[2]) for x in (u, w)
    ]


def _triangle_data(v: np.ndarray, d: int) -> np.ndarray:
    """``(10, E)`` what the hit test along axis ``d`` needs of triangles ``v`` ``(E, 3, 3)``:
    in the plane across the axis the origin ``ou, ov``, edges ``e1``, ``e2`` and inverse
    determinant (0 for a triangle seen edge-on), and the heights ``z0, z1 - z0, z2 - z0``."""
    a, b = (c for c in range(3) if c != d)
    (u0, u1, u2), (w0, w1, w2), (z0, z1, z2) = v[:, :, a].T, v[:, :, b].T, v[:, :, d].T
    e1u, e1v, e2u, e2v = u1 - u0, w1 - w0, u2 - u0, w2 - w0
    det = e1u * e2v - e1v * e2u
    inv_det = np.divide(1.0, det, out=np.zeros_like(det), where=det != 0)
    return np.stack([u0, w0, e1u, e1v, e2u, e2v, inv_det, z0, z1 - z0, z2 - z0])


def _parity(n_rays: int, ray: np.ndarray, height: np.ndarray, edge: float) -> np.ndarray:
    """+1 / -1 / 0 for ``n_rays`` rays with hits ``ray`` at ``height`` above their points:
    outside above and inside below / the reverse / neither."""
    # Hits at one height are one crossing (triangles of different rings over one place); the
    # two faces of a thin part are much farther apart than the tolerance.
    srt = np.lexsort((height, ray))
    ray, height = ray[srt], height[srt]
    above = height > 0
    crossing = np.ones(ray.size, bool)
    crossing[1:] = (
        (ray[1:] != ray[:-1]) | (above[1:] != above[:-1]) | (np.diff(height) > _SAME_HEIGHT * edge)
    )
    odd_up = np.bincount(ray[crossing & above], minlength=n_rays) % 2 == 1
    odd_down = np.bincount(ray[crossing & ~above], minlength=n_rays) % 2 == 1
    return (~odd_up & odd_down).astype(np.int64) - (odd_up & ~odd_down)


@dataclasses.dataclass
class _Columns:
    """Triangles binned by the columns of a :class:`_Grid`, for the rays of :func:`_ray_votes`.

    Each triangle of ``tris`` is in the columns its bounding box meets. The entries (column,
    triangle) are sorted by column, so that the candidates of a ray are one contiguous run of
    entries. The :func:`_triangle_data` of the triangles is kept by triangle, not copied by
    entry: with the rays taken column by column (:meth:`by_column`), the first votes on the
    touching spheres of :class:`_RayVotes` took 6-16% less time and those on cheburashka
    12-15% more (0.01 s), with less memory and no copy to keep in step. A lean copy
    (:meth:`lean`) drops it and computes the data of the few candidates of later calls from
    their corners, to the same bits.
    """

    points: np.ndarray  # the cloud in the frame of the axis
    d: int
    grid: _Grid
    edge: float
    tris: np.ndarray  # (E, 3) the triangles binned
    key: np.ndarray  # the sorted column of each entry
    tri: np.ndarray  # the triangle of each entry, a row of ``tris``
    data: np.ndarray | None  # (10, E) the triangles' data (None: lean)

    @classmethod
    def build(cls, points, tris, edge: float, d: int, cell=None, v=None) -> _Columns:
        """Columns along axis ``d`` for the triangles ``tris`` ``(E, 3)`` of ``points`` (their
        corners ``v`` ``(E, 3, 3)``, if at hand), of side ``cell``: by default the median ring
        edge ``edge``, or coarser if long triangles would each meet many."""
        v = _rows(points, tris) if v is None else v
        grid = _Grid(points, d, edge if cell is None else cell)
        data = _triangle_data(v, d)
        crossable = np.flatnonzero(data[6] != 0)  # a ray along the axis cannot cross edge-on
        box = [x[crossable] for x in _boxes(v, grid.plane)]
        while cell is None and grid.ranges(box)[3].sum() > 16 * len(tris):
            grid = _Grid(points, d, 2 * grid.cell)
        entry, key = grid.entries(box)
        if grid.span[0] * grid.span[1] < 2**31:
            key = key.astype(np.int32)  # sorts in 60% of the time
        srt = np.argsort(key)  # the order within a column does not matter
        return cls(points, d, grid, edge, tris, key[srt], crossable[entry[srt]], data)

    def lean(self) -> _Columns:
        """A copy without the triangles' data, in 32-bit triangle numbers where they fit."""
        tri = self.tri.astype(np.int32) if len(self.tris) < 2**31 else self.tri
        return dataclasses.replace(self, tri=tri, data=None)

    def hits(self, rows: np.ndarray, alive: np.ndarray | None = None):
        """The hits of the rays from ``rows`` on triangles other than their points' own (with
        ``alive`` ``(E,)``, only on those it marks): the ray of each (its index in ``rows``)
        and the height of the hit above the ray's point."""
        a, b = self.grid.plane
        q = _rows(self.points, rows)
        qkey = self.grid.key(q).astype(self.key.dtype)  # searching in another type is slower
        start = np.searchsorted(self.key, qkey)
        n_cand = np.searchsorted(self.key, qkey, side="right") - start
        ray, k = _runs(n_cand)
        tri = self.tri.take(start[ray] + k)  # the candidates
        fu, fv = np.repeat(q[:, a], n_cand), np.repeat(q[:, b], n_cand)
        if alive is not None:
            keep = np.flatnonzero(alive.take(tri))
            ray, tri, fu, fv = ray.take(keep), tri.take(keep), fu.take(keep), fv.take(keep)
        data, at = self.data, tri
        if data is None:  # lean: the candidates' data from their corners
            corners = _rows(self.points, _rows(self.tris, tri))
            data, at = _triangle_data(corners, self.d), np.arange(tri.size)
        ou, ov, e1u, e1v, e2u, e2v, inv_det = data[:7].take(at, axis=1)
        # Barycentric coordinates of the ray's foot in the triangle's projection.
        fu, fv = fu - ou, fv - ov
        s = (fu * e2v - fv * e2u) * inv_det
        r = (e1u * fv - e1v * fu) * inv_det
        hit = np.flatnonzero((s >= 0) & (r >= 0) & (s + r <= 1))
        own = rows.take(ray.take(hit))
        hit = hit[(self.tris.take(tri.take(hit), axis=0).T != own).all(axis=0)]
        ray, at, s, r = ray.take(hit), at.take(hit), s.take(hit), r.take(hit)
        z0, z1, z2 = data[7:].take(at, axis=1)
        height = z0 + s * z1 + r * z2
        return ray, height - self.points[rows, self.d].take(ray)

    def by_column(self, rows: np.ndarray) -> np.ndarray:
        """``rows`` in the order of their columns: the rays of one column then read the same
        entries, and the searches for their columns go forward."""
        return rows[np.argsort(self.grid.key(_rows(self.points, rows)), kind="stable")]

    def crossed(self, rows: np.ndarray) -> np.ndarray:
        """Whether the rays from ``rows`` pass through one of the triangles."""
        out = np.zeros(rows.size, bool)
        out[self.hits(rows)[0]] = True
        return out

    def votes(self, rows: np.ndarray) -> np.ndarray:
        """The :func:`_parity` votes of the rays from ``rows`` along the axis."""
        return _parity(rows.size, *self.hits(rows), self.edge)


# --------------------------------------------------------------------------------------------
# First rings


def _graham(zx, zy, alive, pri, pri_centre):
    """Convex hull of the images ``(zx, zy)`` and the origin, by a Graham scan per ring.

    Slot-major ``(K, M)`` inputs in angular order about the origin; ``pri`` holds the tie
    priority of each slot's point and ``pri_centre`` ``(M,)`` that of the centres. The scan
    starts at the farthest image, always a hull vertex, and walks the slots once, looping over
    the K slots and vectorised over the M rings: each new image pops the stack top while that
    lies inside the triangle spanned by the origin, the vertex below it and the new image. (It
    replaces rounds of parallel drops with the same test: the ring kernel takes a quarter less
    time at 100k points.) Returns the hull's slots ``(K, M)`` in angular order from the
    farthest image, their count and whether a cocircular tie was decided.
    """
    width, m = zx.shape
    cols = np.arange(m)
    far = np.argmax(np.where(alive, zx * zx + zy * zy, -1.0), axis=0)
    # The slots rotated to start at the farthest image, so that step s of the scan reads row
    # s of these for every ring. The stack keeps the images' coordinates and squared radii
    # beside their slots: the test then gathers them once, not through the slot. Both cut the
    # NumPy calls of a test by a third, and with them the GIL's hand-overs between threads.
    src = (far + np.arange(width)[:, None]) % width * m + cols
    x, y, live = zx.take(src), zy.take(src), alive.take(src)
    r2 = x * x + y * y
    stack = np.zeros((3, width, m))  # x, y and r2 of each stack entry
    sx, sy, sr = (s.reshape(-1) for s in stack)
    slots = np.zeros((width, m), np.int64)  # the rotated slot of each stack entry
    ss = slots.reshape(-1)
    sx[:m], sy[:m], sr[:m] = x[0], y[0], r2[0]
    top = np.zeros(m, np.int64)
    tie = np.zeros(m, bool)
    p_flat = pri.take(src).reshape(-1)

    def pop(rows, step, floor):
        # Pop the stack tops of ``rows`` while they lie inside the triangle (origin, the
        # vertex below, the image at ``step``), keeping at least ``floor`` + 1 vertices.
        xs, ys, rs = x[step], y[step], r2[step]
        while rows.size:
            b = top[rows] * m + rows
            a = b - m
            xa, ya, xb, yb, xc, yc = sx[a], sy[a], sx[b], sy[b], xs[rows], ys[rows]
            ux, uy, vx, vy = xb - xa, yb - ya, xc - xb, yc - yb
            turn = ux * vy - uy * vx
            is_tie = turn * turn <= _TIE_TOL**2 * (ux * ux + uy * uy) * (vx * vx + vy * vy)
            # The angle from a to c (through b) is below pi - tol: positive sine, and not a
            # sine within tol of zero on the far side.
            sin_ac, cos_ac = xa * yc - ya * xc, xa * xc + ya * yc
            far_side = sin_ac * sin_ac > _GAP_TOL**2 * sr[a] * rs[rows]
            narrow = (sin_ac > 0) & ((cos_ac > 0) | far_side)
            remove = narrow & (turn < 0)
            decide = narrow & is_tie
            if decide.any():
                # The global rule: keep b iff the highest index among centre, a, b, c is the
                # centre or b.
                d = np.flatnonzero(decide)
                r = rows[d]
                pa, pb = p_flat[ss[a[d]] * m + r], p_flat[ss[b[d]] * m + r]
                remove[d] = np.maximum(pb, pri_centre[r]) <= np.maximum(pa, p_flat[step * m + r])
                tie[r] = True
            rows = rows[remove]
            top[rows] -= 1
            rows = rows[top[rows] > floor]

    for step in range(1, width):
        ok = live[step]
        pop(np.flatnonzero(ok & (top >= 1)), step, 0)
        rows = np.flatnonzero(ok)
        top[rows] += 1
        at = top[rows] * m + rows
        sx[at], sy[at], sr[at], ss[at] = x[step][rows], y[step][rows], r2[step][rows], step
    pop(np.flatnonzero(top >= 2), 0, 1)  # close the loop back to the farthest image
    count = np.where(alive.any(axis=0), top + 1, 0)
    return (slots + far) % width, count, tie


def _tangent_coords(points, frames, centres, nbr):
    """Tangent coordinates (eq. 2) ``y0, y1`` and squared distances ``d2`` of the neighbours
    ``nbr`` about ``centres`` (any shape that broadcasts against ``nbr``), and whether each
    lies onto the normal (its projection vanishes: it cannot be ordered by angle and is left
    out). Coordinate by coordinate: the gathers then produce the layout of ``nbr`` directly
    (the ring kernel's slot-major one), with no ``(M, K, n)`` temporary."""
    frame = _rows(frames, centres)
    y0 = y1 = d2 = 0.0
    for d in range(points.shape[1]):
        coord = points[:, d]
        diff = coord[nbr] - coord[centres]
        y0, y1, d2 = y0 + diff * frame[..., d, 0], y1 + diff * frame[..., d, 1], d2 + diff * diff
    return y0, y1, d2, y0 * y0 + y1 * y1 <= 1e-16 * d2


def _ccw(d):
    """Differences ``d`` of angles in (-pi, pi], counter-clockwise in [0, 2 pi): the same
    values as ``np.mod(d, 2 * np.pi)`` at a third of the cost."""
    return np.where(d < 0, d + 2 * np.pi, d)


def _local_rings(points, frames, centres, nbr, priority):
    """First rings of ``centres`` from their candidate neighbours ``nbr`` ``(M, K)``.

    Candidates ``-1`` are padding. Returns ring vertices ``(M, K)`` (counter-clockwise, the
    open gap last, padded with -1), their count, per-row flags (open, tie, dropped on-normal
    neighbour) and the reach: the largest circumdiameter of the ring's triangles
    (infinite for an open ring), beyond which no further point can change the ring.
    Internally slot-major ``(K, M)``, so that every step is contiguous over the rings.
    """
    keep = (nbr >= 0).any(axis=0)  # trailing padding columns off, but one at least: in a
    keep[:1] = True  # pass that leaves out facing points, a ring can lose every candidate
    nbr = nbr[:, keep]
    m_rows, width = nbr.shape
    cols = np.arange(m_rows)
    padding = nbr < 0
    nbr = np.where(padding, centres[:, None], nbr)
    padding, nbr = np.ascontiguousarray(padding.T), np.ascontiguousarray(nbr.T)
    y0, y1, d2, on_normal = _tangent_coords(points, frames, centres, nbr)
    on_normal &= ~padding
    theta = np.arctan2(y1, y0)
    theta[theta == -np.pi] = np.pi
    theta[on_normal | padding] = np.inf  # sorted last
    order = np.argsort(theta, axis=0) * m_rows + cols
    theta, nbr = theta.take(order), nbr.take(order)
    alive = ~(on_normal | padding).take(order)
    n_alive = alive.sum(axis=0)
    # Inversion about the centre in R^n, x -> x / |x|^2, then projection onto the tangent plane
    # (eq. 2). Spheres through the centre become hyperplanes, so a circle through the centre
    # and three neighbours (a cocircular cell of a grid on a cylinder, a torus, a plane) becomes
    # a line, and every ring that contains those four points sees the same tie. Inverting in
    # the tangent plane after projecting would make each centre decide such near-ties its own
    # way and leave holes or double cover (+9% area on a cylinder grid, +1.1% on spot).
    inv = (1.0 / np.where(padding, 1.0, d2)).take(order)
    zx, zy = y0.take(order) * inv, y1.take(order) * inv
    # On one ray from the centre only the outermost image can be a hull vertex: the others lie
    # on the segment between it and the origin. A neighbour within _RAY_TOL of the direction
    # of a nearer one is left out, pair by pair: a farther point never removes a nearer one,
    # so points beyond the certified reach cannot change a ring this way either.
    theta[~alive] = 0.0  # beyond n_alive, never compared
    slot = np.arange(width)[:, None]
    # Angles are sorted, so a ring with no two consecutive neighbours that close has none.
    step_one = (slot + 1) % np.maximum(n_alive, 1) * m_rows + cols
    near_one = (slot < n_alive) & (_ccw(theta.take(step_one) - theta) < _RAY_TOL)
    sub = np.flatnonzero(near_one.any(axis=0) & (n_alive > 1))
    if sub.size:
        # C order: the flat indices below (and the writes through keep.reshape) assume it.
        t, dist, keep = (np.ascontiguousarray(a[:, sub]) for a in (theta, d2.take(order), alive))
        n_sub = n_alive[sub]
        for step in range(1, int(n_sub.max())):
            other = (slot + step) % n_sub * sub.size + np.arange(sub.size)  # cyclic, alive only
            close = (slot < n_sub) & (step < n_sub)
            close &= _ccw(t.take(other) - t) < _RAY_TOL
            if not close.any():
                break
            far = dist.take(other)
            keep &= ~(close & (dist > far))
            keep.reshape(-1)[other[close & (far > dist)]] = False
        alive[:, sub] = keep

    hull, count, tie = _graham(zx, zy, alive, priority.take(nbr), priority[centres])
    # Rotate open rings so that the open gap falls between the last and the first vertex.
    pos = hull * m_rows + cols
    verts, theta, zx, zy = nbr.take(pos), theta.take(pos), zx.take(pos), zy.take(pos)
    valid = slot < count
    nxt = np.where(slot + 1 < count, slot + 1, 0) * m_rows + cols
    gap = np.where(valid, _ccw(theta.take(nxt) - theta), 0.0)
    gap[0, count == 1] = 2 * np.pi
    is_open = (gap >= np.pi - _GAP_TOL).any(axis=0) | (count < 3)
    start = np.where(is_open, np.argmax(gap, axis=0) + 1, 0)
    shift = np.where(valid, (slot + start) % np.maximum(count, 1), slot) * m_rows + cols
    verts = np.where(valid, verts.take(shift), -1)
    ax, ay = zx.take(shift), zy.take(shift)
    # Certification. A neighbour left out is at least r_out away, so its image lies within
    # 1 / r_out of the origin; it cannot change the ring if every hull edge of the ring is
    # farther from the origin than that. The reach is 1 / (smallest edge distance): in the plane
    # it is the largest circumdiameter of the ring triangles.
    nxt = np.where(slot + 1 < count, slot + 1, 0) * m_rows + cols
    cx, cy = ax.take(nxt), ay.take(nxt)
    tri_valid = valid & ((slot + 1 < count) | ~is_open)
    edge = np.sqrt((cx - ax) ** 2 + (cy - ay) ** 2)
    with np.errstate(over="ignore"):  # inf: a reach no K certifies (e.g. a far component)
        inv_dist = np.where(tri_valid, edge / np.maximum(np.abs(ax * cy - ay * cx), 1e-300), 0.0)
    reach = np.where(is_open, np.inf, inv_dist.max(axis=0))
    return verts.T, count, is_open, tie, on_normal.any(axis=0), reach


def _can_change(points, frames, centres, verts, count, is_open, cand, old):
    """Which candidates ``cand`` ``(M, Q)`` can change the rings ``verts`` ``(M, R)`` (``count``
    vertices, at least 3, counter-clockwise with an open ring's gap last) of ``centres``, and
    which of the earlier candidates ``old`` ``(M, O)`` must then be offered again; -1 marks no
    candidate.

    Adding points to a hull only removes vertices from it, and a point whose image lies
    inside the hull of the ring's images and the origin stays out of every larger hull, so only
    images beyond the ring edge of their angular sector can change the ring. Those within the
    tie tolerance of that edge, on the ray of one of its ends, or onto the normal are kept too,
    and all those in the gap of an open ring (within ``2 * _GAP_TOL`` of pi or wider), where
    the hull runs through the origin: there the earlier candidates are kept as well. The ray
    rule of the ring kernel compares any two candidates, so every other candidate within
    ``_RAY_TOL`` of the direction of one that can change the ring is offered as well: the
    kernel then decides as it would have with all candidates at once.
    """
    base = np.arange(len(centres))[:, None] * verts.shape[1]

    def images(idx, sel=slice(None)):  # images, unit directions, whether onto the normal
        y0, y1, d2, on_normal = _tangent_coords(
            points, frames, centres[sel, None], np.maximum(idx, 0)
        )
        r = np.sqrt(y0 * y0 + y1 * y1)
        inv, unit = 1.0 / np.where(idx >= 0, d2, 1.0), 1.0 / np.where(r > 0, r, 1.0)
        return y0 * inv, y1 * inv, y0 * unit, y1 * unit, on_normal

    def sectors(cos, sin, sel=slice(None)):
        # Per candidate of the rows ``sel``: the flat indices of its sector's two vertices,
        # whether it lies on the ray of one of them and whether the sector is an open gap.
        turn = _ccw(np.arctan2(sin, cos) - ta[sel, :1])
        first = (turn_a[sel, :, None] <= turn[:, None, :]).sum(axis=1) - 1
        second = np.where(first + 1 < count[sel, None], first + 1, 0)
        first, second = base[sel] + first, base[sel] + second  # flat indices into (M, R)
        start = turn_a.take(first)
        end = np.where(second == base[sel], 2 * np.pi, turn_a.take(second))
        on_ray = (turn - start <= _RAY_TOL) | (end - turn <= _RAY_TOL)
        gap = is_open[sel, None] & (end - start >= np.pi - 2 * _GAP_TOL)
        return first, second, on_ray, gap

    ax, ay, ca, sa, _ = images(verts)
    qx, qy, cq, sq, on_normal = images(cand)
    ta = np.arctan2(sa, ca)
    # Angles from the ring's first vertex; the sector of q starts at the last vertex before it.
    turn_a = _ccw(ta - ta[:, :1])
    turn_a[np.arange(verts.shape[1]) >= count[:, None]] = np.inf
    first, second, on_ray, gap = sectors(cq, sq)
    xa, ya, xb, yb = ax.take(first), ay.take(first), ax.take(second), ay.take(second)
    ex, ey, ux, uy = xb - xa, yb - ya, qx - xa, qy - ya
    turn = ex * uy - ey * ux
    clear = (turn > 0) & (turn * turn > _TIE_TOL**2 * (ex * ex + ey * ey) * (ux * ux + uy * uy))
    can = (cand >= 0) & (~clear | on_ray | on_normal | gap)
    keep_new, keep_old = can.copy(), np.zeros(old.shape, bool)
    gaps = np.flatnonzero(is_open)
    if gaps.size:  # the earlier candidates in an open ring's gap or on the ray of its vertices
        old_gaps = _rows(old, gaps)
        _, _, co, so, _ = images(old_gaps, gaps)
        _, _, on_ray_old, gap_old = sectors(co, so, gaps)
        keep_old[gaps] = (old_gaps >= 0) & (on_ray_old | gap_old)
    row, col = np.nonzero(can)  # about 1.4 of 12 candidates per row on random points
    if row.size:  # within _RAY_TOL of the direction of a candidate that can change the ring
        first_of = np.flatnonzero(np.r_[True, row[1:] != row[:-1]])
        some = row[first_of]
        c, s = cq[row, col, None], sq[row, col, None]

        def close(cos, sin):  # (rows of ``some``, Q or O), by (row, candidate) pairs
            return np.logical_or.reduceat(cos * c + sin * s >= _COS_RAY, first_of, axis=0)

        keep_new[some] |= (_rows(cand, some) >= 0) & close(_rows(cq, row), _rows(sq, row))
        old_some = _rows(old, some)
        _, _, co, so, _ = images(old_some, some)
        pair = np.repeat(np.arange(some.size), np.diff(np.r_[first_of, row.size]))
        keep_old[some] |= (old_some >= 0) & close(_rows(co, pair), _rows(so, pair))
    return keep_new, keep_old


def _compact(a: np.ndarray) -> np.ndarray:
    """Rows of indices with their -1 padding moved last and the columns of padding only cut."""
    a = np.sort(a, axis=1)[:, ::-1]
    return a[:, : max(int((a >= 0).sum(axis=1).max(initial=0)), 1)]


def _facing(pts, unit, i, j, cos_min, exterior):
    """Whether the points ``j`` face away from the points ``i`` (index arrays that broadcast):
    their unit normals ``unit`` make a cosine below ``cos_min`` and, with ``exterior``, each
    lies on the outer side of the other. Two faces of a narrow gap face each other across the
    outside; the two faces of a thin part, back to back, have its inside between them, and
    there the rings are left as they are."""
    ui, uj = _rows(unit, i), _rows(unit, j)
    away = np.einsum("...d,...d->...", ui, uj) < cos_min
    if exterior:
        diff = _rows(pts, j) - _rows(pts, i)
        away &= np.einsum("...d,...d->...", ui, diff) > 0
        away &= np.einsum("...d,...d->...", uj, diff) < 0
    return away


def _facing_rows(pts, unit, verts, cos_min, exterior):
    """The rows of the ring vertex lists ``verts`` ``(M, R)`` (padded with -1) that have a
    vertex facing away from the row's point (see :func:`_facing`)."""
    # Coordinate by coordinate: three gathers of contiguous columns (4x faster at 1M points),
    # and the side test only where the normals turn that far.
    cols, nbr = np.ascontiguousarray(unit.T), np.maximum(verts, 0)
    cos = sum(c[:, None] * c[nbr] for c in cols)
    row, col = np.nonzero((cos < cos_min) & (verts >= 0))
    if exterior:
        row = row[_facing(pts, unit, row, nbr[row, col], cos_min, exterior)]
    return _sorted_unique(row)


def _adaptive_rings(
    pts,
    frames,
    find,
    dist,
    idx,
    todo,
    k0,
    k_max,
    priority,
    verbose,
    facing=None,
    cos_min=_FACING,
    exterior=False,
):
    """Rings of the points ``todo`` with adaptive K (see the module docstring).

    Starts from the ``k0`` nearest neighbours in ``idx`` and doubles K where a ring is not
    certain, up to ``k_max``. With unit normals ``facing``, candidates that face away from the
    centre (see :func:`_facing`) are left out. Returns per-row arrays for ``todo``: ring
    vertices (padded with -1), count, open, tie, certified, on-normal and the K used.
    """

    def drop_facing(centres, cand):
        if facing is None:
            return cand
        away = _facing(pts, facing, centres[:, None], np.maximum(cand, 0), cos_min, exterior)
        return np.where(away, -1, cand)

    m_rows = todo.size
    verts = np.full((m_rows, k0), -1, np.int64)
    count = np.zeros(m_rows, np.int64)
    is_open, tie, certified, on_normal = (np.zeros(m_rows, bool) for _ in range(4))
    k_used = np.full(m_rows, k0, np.int64)
    reach = np.zeros(m_rows)
    rows = np.arange(m_rows)  # the rows of ``todo`` still being worked on
    kk = k0
    nb = drop_facing(todo, _rows(idx[:, 1 : k0 + 1], todo))
    r_out = dist[todo, k0 + 1] if k0 + 1 < dist.shape[1] else np.full(m_rows, np.inf)
    bound = np.empty(m_rows)  # per row: every point closer than this has been a candidate
    compute = rows  # the rows whose candidates can change their rings
    n_cand = None
    while True:
        bound[rows] = r_out
        if compute.size:
            parts = _in_blocks(
                lambda c, b: _local_rings(pts, frames, c, b, priority),
                compute.size,
                todo[compute],
                nb,
                widths=n_cand,
            )
            width = max(p[0].shape[1] for p in parts)
            if width > verts.shape[1]:
                verts = np.pad(verts, ((0, 0), (0, width - verts.shape[1])), constant_values=-1)
            verts[compute] = -1
            start = 0
            for p in parts:
                block = compute[start : start + len(p[0])]
                verts[block, : p[0].shape[1]] = p[0]
                count[block], is_open[block], reach[block] = p[1], p[2], p[5]
                tie[block] |= p[3]
                on_normal[block] |= p[4]
                start += len(p[0])
        # Strictly inside, by a margin far above the tie tolerance: a left-out point at r_out
        # diametrically opposite the centre lies on the circle of a triangle of diameter
        # r_out, a tie that can change the ring. On a grid of 1 x 4 cells, 12 neighbours gave
        # rings of reach sqrt(17) with the 13th point at sqrt(17): certified, they missed a
        # triangle, and the area came out 16% low.
        certified[rows] = reach[rows] < r_out * (1 - _REACH_TOL)
        k_used[rows] = kk
        redo = rows[~certified[rows]]
        if verbose:
            print(
                f"build_rings: K={kk}: {redo.size} of {rows.size} rings not certain",
                file=sys.stderr,
            )
        if kk >= k_max or redo.size == 0:
            return verts, count, is_open, tie, certified, on_normal, k_used
        # Grow K where the ring is not certain. A point beyond the ring's reach cannot change
        # it, and neither can one whose image falls inside the hull, so the next round needs
        # only the current ring and the new neighbours that can change it, and only where
        # there are any (62% of the rings not certain at K = 12 on 100k random points).
        kk, rows = min(2 * kk, k_max), redo
        q = min(kk + 2, pts.shape[0])
        d2, i2 = find(_rows(pts, todo[rows]), q)
        ring_now = _rows(verts[:, : max(int(count[rows].max()), 1)], rows)
        # New candidates by distance, not by rank: another query may rank points at equal
        # distances (symmetric meshes, grids) differently, which would skip or repeat them.
        cand, d_cand = i2[:, 1 : kk + 1], d2[:, 1 : kk + 1]
        earlier = d_cand < bound[rows, None]  # a prefix of each row: the query sorts by distance
        near = ~earlier & (d_cand < reach[rows, None] * (1 + _REACH_TOL))
        tie_row, tie_col = np.nonzero(d_cand == bound[rows, None])  # may be in the ring
        member = (cand[tie_row, tie_col, None] == ring_now[tie_row]).any(axis=1)
        near[tie_row[member], tie_col[member]] = False
        # The new and the earlier candidates, -1 elsewhere, in the columns that can hold them:
        # their order does not matter until the ring kernel's candidates, sorted below.
        n_earlier = earlier.sum(axis=1)
        lo, hi = int(n_earlier.min()), max(int(n_earlier.max()), 1)
        new = drop_facing(todo[rows], np.where(near[:, lo:], cand[:, lo:], -1))
        # Earlier candidates are offered again along the directions of those that can change
        # the ring (and, to an open ring, in its gap), and all of them to a ring of fewer than
        # three vertices. Open rings, which go through every round up to k_max, were once
        # offered all: the ring kernel then took 0.23 s of a build of cheburashka, against
        # 0.09 s, and a random hemisphere of 8k points built in 1.4 times the time.
        again = drop_facing(todo[rows], np.where(earlier[:, :hi], cand[:, :hi], -1))
        tested = np.flatnonzero(count[rows] >= 3)
        if tested.size:
            new_t, again_t = _rows(new, tested), _rows(again, tested)
            keep = _in_blocks(
                lambda c, v, n, o, k, a: _can_change(pts, frames, c, v, n, o, k, a),
                tested.size,
                todo[rows[tested]],
                _rows(ring_now, tested),
                count[rows[tested]],
                is_open[rows[tested]],
                new_t,
                again_t,
            )
            new[tested] = np.where(np.concatenate([k[0] for k in keep]), new_t, -1)
            again[tested] = np.where(np.concatenate([k[1] for k in keep]), again_t, -1)
        some = np.flatnonzero((again >= 0).any(axis=1))  # those not in the ring now
        again_some = _rows(again, some)
        in_ring = (again_some[:, :, None] == _rows(ring_now, some)[:, None, :]).any(axis=2)
        again[some] = np.where(in_ring, -1, again_some)
        # The rings to recompute, by their number of candidates: each block of the ring
        # kernel is then only as wide as its own rows need.
        changes = np.flatnonzero((new >= 0).any(axis=1) | (again >= 0).any(axis=1))
        nb = _compact(np.concatenate([_rows(a, changes) for a in (ring_now, new, again)], axis=1))
        n_cand = (nb >= 0).sum(axis=1)
        by_width = np.argsort(n_cand, kind="stable")
        compute, nb, n_cand = rows[changes[by_width]], _rows(nb, by_width), n_cand[by_width]
        r_out = d2[:, kk + 1] if kk + 1 < q else np.full(rows.size, np.inf)


def _contradicted(pts, ring: list, find, k_max) -> np.ndarray:
    """The open rings that closed rings contradict: the points that closed rings list with a
    triangle whose other corners lie beyond their ``k_max`` nearest points. An open ring at
    ``k_max`` is a boundary only if its gap is empty, and those corners show it is not."""
    verts, count, is_open = ring[0], ring[1], ring[2]
    rows = np.flatnonzero(is_open & (count > 0))
    if rows.size == 0:
        return rows
    who, corners = _listed_in_closed_rings(verts, count, is_open, rows)
    d, _ = find(_rows(pts, rows), min(k_max + 1, len(pts)))
    beyond = np.linalg.norm(pts[corners] - pts[rows[who]], axis=1) > d[who, -1]
    return rows[np.unique(who[beyond])]


def _listed_in_closed_rings(verts, count, is_open, rows):
    """Where the points ``rows`` are vertices of closed rings: for each time one is, its index
    into ``rows`` (three times) and the corners of the two ring triangles there (the centre,
    the vertex before and the one after)."""
    where = np.full(len(count), -1, np.int64)
    where[rows] = np.arange(rows.size)
    width = verts.shape[1]
    listed = np.arange(width) < np.where(is_open, 0, count)[:, None]
    centre, pos = np.nonzero(listed & (_rows(where, np.maximum(verts, 0)) >= 0))
    at, c = centre * width, count[centre]
    who = where[verts.take(at + pos)]
    corners = [centre, verts.take(at + (pos - 1) % c), verts.take(at + (pos + 1) % c)]
    return np.tile(who, 3), np.concatenate(corners)


def _fold(p, q, x, y):
    """How far the triangles ``(p, q, x)`` and ``(p, q, y)`` fold about their edge ``p q``
    (rows of points in R^n): pi minus the angle between ``x`` and ``y`` seen along it."""
    e = q - p
    e = e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-300)
    u, v = x - p, y - p
    u = u - np.einsum("md,md->m", u, e)[:, None] * e
    v = v - np.einsum("md,md->m", v, e)[:, None] * e
    return np.pi - _angle(u, np.zeros_like(u), v)


def _angle(p, q, r):
    """The angles at ``q`` between ``p - q`` and ``r - q`` (rows of points in R^n)."""
    u, v = p - q, r - q
    dot = np.einsum("md,md->m", u, v)
    cross2 = np.einsum("md,md->m", u, u) * np.einsum("md,md->m", v, v) - dot * dot
    return np.arctan2(np.sqrt(np.maximum(cross2, 0.0)), dot)


def _slot(verts, count, ring, vert):
    """The slot of ``vert`` in each ``ring`` (rows of ring vertex lists), -1 where absent."""
    hit = (_rows(verts, ring) == vert[:, None]) & (np.arange(verts.shape[1]) < count[ring, None])
    return np.where(hit.any(axis=1), hit.argmax(axis=1), -1)


def _adjacent(verts, count, is_open, ring, x, y):
    """Whether ``x`` and ``y`` are consecutive in each ``ring`` (not across an open ring's
    gap), and their slots."""
    px, py = _slot(verts, count, ring, x), _slot(verts, count, ring, y)
    c = np.maximum(count[ring], 1)
    step = (px - py) % c
    ok = (px >= 0) & (py >= 0) & ((step == 1) | (step == c - 1))
    return ok & ~(is_open[ring] & (np.abs(px - py) != 1)), px, py


def _split_quadrilaterals(verts, count, is_open, rows):
    """The quadrilaterals that the rings ``rows`` and their neighbours split differently:
    ``(M, 4)`` of ``i, j, a, b``, diagonals ``i j`` and ``a b``, each once.

    A ring triangle ``(c, u, w)`` must be listed by ring ``u`` too. Where ring ``u`` lists
    ``c`` but not ``w``, it split the quadrilateral ``c, u, j, w`` by ``c j`` instead of
    ``u w``, ``j`` the vertex beside ``c`` in ring ``u`` that ring ``w`` lists. Tested slot
    by slot: the ring of the vertex at slot ``s`` must list those at ``s - 1`` and ``s + 1``
    (where they make triangles with it)."""
    width = int(count.max(initial=0))
    # Slot-major, so that the ring of each u is a column and the test runs along rows (the
    # lists are padded with -1, which no vertex equals). The later rounds test a few rows:
    # for them the transpose of the rows needed, not of every ring (0.015 s at 100k points).
    if 4 * rows.size < len(count):
        rows_needed = np.unique(np.r_[rows, verts[rows, :width].ravel()])
        rows_needed = rows_needed[rows_needed >= 0]
        lists = np.full((width, len(count)), -1, np.int32)
        lists[:, rows_needed] = verts[rows_needed, :width].T
    else:
        lists = np.ascontiguousarray(verts[:, :width].T, dtype=np.int32)

    def unlisted(rows):  # the triangles (c, u, w) of the rings ``rows`` that ring u lacks
        n, opened, found = count[rows], is_open[rows], []
        for s in range(width):
            at_s = (n >= 3) & (s < n)
            c, n_c, open_c = rows[at_s], n[at_s], opened[at_s]
            u = lists[s, c]
            ring_u = _coords_at(lists, u)
            for side in (1, -1):  # the triangles (c, u, next) and (c, previous, u)
                t = s + side
                w = lists.reshape(-1)[t % n_c * lists.shape[1] + c]
                listed = ring_u[0] == w
                for row in ring_u[1:]:
                    listed |= row == w
                bad = ~listed & (~open_c | ((t >= 0) & (t < n_c)))
                found.append(np.stack([c[bad], u[bad], w[bad]], 1))
        return np.concatenate(found) if found else np.zeros((0, 3), np.int64)

    c, u, w = unlisted(rows).T
    at_c = _slot(verts, count, u, c)
    c, u, w, at_c = c[at_c >= 0], u[at_c >= 0], w[at_c >= 0], at_c[at_c >= 0]
    n_u, found = count[u], []
    for step in (-1, 1):
        at = at_c + step
        inside = ((at >= 0) & (at < n_u)) | ~is_open[u]
        j = verts[u, at % np.maximum(n_u, 1)]
        good = inside & (j != w) & (_slot(verts, count, w, j) >= 0)
        found.append(np.stack([c[good], j[good], u[good], w[good]], 1))
    quads = np.concatenate(found)
    # One quadrilateral is found from several of its rings: once, by its two diagonals.
    d1, d2 = np.sort(quads[:, :2], axis=1), np.sort(quads[:, 2:], axis=1)
    first = d1[:, :1] < d2[:, :1]
    quads = np.concatenate([np.where(first, d1, d2), np.where(first, d2, d1)], axis=1)
    return np.unique(quads, axis=0)


def _agree_on_diagonals(pts, ring: list, priority, rows) -> np.ndarray:
    """Make the rings agree on the diagonal of each nearly flat, nearly cocircular
    quadrilateral that they split differently (see :func:`_split_quadrilaterals`, over the
    rings ``rows``), in place on ``ring``; returns the rows changed.

    Each ring decides the Delaunay diagonal of a quadrilateral in its own plane. Where its
    four points are not quite cocircular (a regular grid on a surface that twists: a height
    map, a Mobius strip) the planes of its four rings can decide differently, and the rings
    then leave holes and double cover with nothing flagged: a height map on a 40 x 40 grid
    lost 1.25% of its area, a 200 x 21 Mobius strip grid 24%. One rule seen alike by all
    four rings decides instead: the diagonal whose two opposite angles, measured in R^n, sum
    to less, and the highest priority at a tie. Only where the sums differ by less than
    ``_DIAGONAL_TOL`` and the quadrilateral folds by less than ``_FOLD`` about either
    diagonal: both diagonals are then nearly as good, and the quadrilateral is convex in
    every ring's plane.
    """
    verts, count, is_open = ring[0], ring[1], ring[2]
    i, j, a, b = _split_quadrilaterals(verts, count, is_open, rows).T
    if i.size == 0:
        return i
    sum_ij = _angle(pts[i], pts[a], pts[j]) + _angle(pts[i], pts[b], pts[j])
    sum_ab = _angle(pts[a], pts[i], pts[b]) + _angle(pts[a], pts[j], pts[b])
    flat = _fold(pts[i], pts[j], pts[a], pts[b]) < _FOLD
    flat &= _fold(pts[a], pts[b], pts[i], pts[j]) < _FOLD
    near = flat & (np.abs(sum_ij - sum_ab) < _DIAGONAL_TOL)
    tie = np.abs(sum_ij - sum_ab) <= _TIE_TOL * (sum_ij + sum_ab)
    top = np.maximum(priority[i], priority[j]) > np.maximum(priority[a], priority[b])
    keep_ij = np.where(tie, top, sum_ij < sum_ab)[near]
    i, j, a, b = i[near], j[near], a[near], b[near]
    # Diagonal (p, q) kept, (x, y) dropped: p lists q between x and y, x lists p, q together.
    p, q = np.where(keep_ij, i, a), np.where(keep_ij, j, b)
    x, y = np.where(keep_ij, a, i), np.where(keep_ij, b, j)
    inserts, removals = [], []
    for centre, other in ((p, q), (q, p)):
        adj, px, py = _adjacent(verts, count, is_open, centre, x, y)
        adj &= _slot(verts, count, centre, other) < 0
        inserts.append((centre[adj], other[adj], px[adj], py[adj]))
    for centre, other in ((x, y), (y, x)):
        at = _slot(verts, count, centre, other)
        gone = (at >= 0) & _adjacent(verts, count, is_open, centre, p, other)[0]
        gone &= _adjacent(verts, count, is_open, centre, q, other)[0]
        removals.append((centre[gone], at[gone]))
    return _edit_rings(ring, inserts, removals)


def _edit_rings(ring: list, inserts, removals) -> np.ndarray:
    """Insert vertices between consecutive ones and remove others, in place on ``ring``:
    ``inserts`` of ``(rows, vertex, slot, slot)``, ``removals`` of ``(rows, slot)``. Returns
    the rows changed, which get the tie flag (decided by a rule that all rings share)."""
    changed = np.unique(np.concatenate([r for r, *_ in inserts] + [r for r, _ in removals]))
    if changed.size == 0:
        return changed
    verts, count = ring[0], ring[1]
    local = functools.partial(np.searchsorted, changed)
    old = verts[changed]
    row, pos = np.nonzero(np.arange(old.shape[1]) < count[changed, None])
    dead = np.zeros(old.shape, bool)
    for r, at in removals:
        dead[local(r), at] = True
    keep = ~dead[row, pos]
    rows, keys, vals = [row[keep]], [2 * pos[keep]], [old[row, pos][keep]]
    for r, v, at_x, at_y in inserts:
        after = np.where(np.abs(at_x - at_y) == 1, np.minimum(at_x, at_y), count[r] - 1)
        rows.append(local(r))
        keys.append(2 * after + 1)
        vals.append(v)
    rows, keys, vals = map(np.concatenate, (rows, keys, vals))
    order = np.lexsort((keys, rows))
    rows, vals = rows[order], vals[order]
    new_count = np.bincount(rows, minlength=changed.size)
    start = np.r_[0, np.cumsum(new_count)[:-1]]
    new = np.full((changed.size, max(int(new_count.max()), 1)), -1, verts.dtype)
    new[rows, np.arange(rows.size) - start[rows]] = vals
    if new.shape[1] > verts.shape[1]:
        ring[0] = np.pad(verts, ((0, 0), (0, new.shape[1] - verts.shape[1])), constant_values=-1)
    ring[0][changed] = -1
    ring[0][changed, : new.shape[1]] = new
    count[changed] = new_count
    ring[3][changed] = True
    return changed


def _replace_rows(ring: list, rows: np.ndarray, out, keep: np.ndarray) -> np.ndarray:
    """Put the recomputed rings ``out`` of ``rows`` where ``keep`` into ``ring`` (in place: the
    list of per-point arrays from :func:`_adaptive_rings`); returns the rows replaced."""
    rows, part = rows[keep], out[0][keep]
    if part.shape[1] > ring[0].shape[1]:
        extra = part.shape[1] - ring[0].shape[1]
        ring[0] = np.pad(ring[0], ((0, 0), (0, extra)), constant_values=-1)
    ring[0][rows] = -1
    ring[0][rows, : part.shape[1]] = part
    for full, new in zip(ring[1:], out[1:], strict=True):
        full[rows] = new[keep]
    return rows


# --------------------------------------------------------------------------------------------
# Assembly


def _along_rows(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``np.take_along_axis(a, idx, axis=1)`` for 2-D arrays, by one flat gather (3x faster)."""
    return np.take(a, np.arange(a.shape[0])[:, None] * a.shape[1] + idx)


def _triangle_block(centre, verts, mask, nxt, dtype):
    """Triangles ``(M, T, 3)`` of ``dtype`` of the rings of ``centre`` ``(M,)`` with vertex
    lists ``verts`` ``(M, R)``: ``(centre, verts[t], verts[nxt[t]])`` where ``mask`` ``(M, T)``,
    ``(centre, centre, centre)`` elsewhere."""
    tris = np.empty(mask.shape + (3,), dtype)
    tris[:, :, 0] = centre[:, None]
    tris[:, :, 1] = np.where(mask, verts[:, : mask.shape[1]], centre[:, None])
    tris[:, :, 2] = np.where(mask, _along_rows(verts, nxt), centre[:, None])
    return tris


def _triangles_from_rings(verts, count, is_open):
    """Ring vertex lists ``(N, R)`` to triangles ``(N, T, 3)`` (int64) and their mask."""
    n_pts, width = verts.shape
    ar = np.arange(width)
    n_tri = np.where(is_open, np.maximum(count - 1, 0), count)
    t = max(int(n_tri.max()), 1)
    mask = ar[None, :t] < n_tri[:, None]
    tris = np.empty((n_pts, t, 3), np.int64)

    def block(rows):  # in row blocks: their temporaries stay in cache
        at = slice(rows[0], rows[-1] + 1)
        nxt = np.where(ar[:t] + 1 < count[at, None], ar[:t] + 1, 0)
        tris[at] = _triangle_block(rows, verts[at], mask[at], nxt, np.int64)

    _in_blocks(block, n_pts, np.arange(n_pts))
    return tris, mask


def _outward(points, normal, flip, labels):
    """Which components (in R^3) enclose negative volume once the rings ``flip`` are reversed.

    Reversing those gives the outward orientation of a closed component. A component with a
    boundary encloses nothing, but the same rule (positive signed volume about its centroid)
    still fixes its orientation deterministically, e.g. for a closed surface with a few open
    rings. A ring triangle ``(i, j, k)`` encloses ``(p_i - c) . (p_j - p_i) x (p_k - p_i)``
    about ``c``, so a ring encloses ``(p_i - c) . normal_i`` with its ring normal ``normal``
    ``(N, 3)`` (see :func:`_triangle_normals`), which does not depend on ``c`` or ``flip``.
    """
    n_comp = labels.max() + 1
    centre = np.stack([np.bincount(labels, weights=points[:, d]) for d in range(3)], 1)
    centre /= np.bincount(labels)[:, None]
    det = np.einsum("nd,nd->n", points - _rows(centre, labels), normal)
    vol = np.bincount(labels, weights=np.where(flip, -det, det), minlength=n_comp)
    return vol < 0


def _sorted_unique(keys: np.ndarray) -> np.ndarray:
    """``np.unique`` of a 1-D integer array (10x faster here: NumPy 2.4 hashes)."""
    keys = np.sort(keys)
    first = np.ones(keys.size, bool)
    first[1:] = keys[1:] != keys[:-1]
    return keys[first]


def _pattern(verts, in_tri, mask, tris):
    """The union neighbour pattern, twins, ring membership, the slot of each ring vertex and
    the entry of the edge opposite the centre of each ring triangle, and the number of
    connected components of the pattern.

    ``verts`` ``(N, R)`` are the ring vertex lists, ``in_tri`` marks the entries that are in
    a ring triangle, and ``tris`` and ``mask`` (from :func:`_triangles_from_rings`) are the
    triangles. Besides the ring edges both ways, the pattern holds the edge ``(j, k)``
    opposite the centre of every ring triangle ``(i, j, k)``, so that the element stiffness
    can couple it; on a consistent mesh it is a ring edge already. Only the sets of ring
    vertices and triangles matter, not their orientation, so this runs while the rings are
    being oriented; the vertex slots and the opposite entries ``(N, T)`` (flat indices
    ``j * J + s``) are then reordered with the lists.
    """
    n_pts = verts.shape[0]
    rows = np.arange(n_pts, dtype=np.int64)[:, None]
    shape = (n_pts, n_pts)
    # The ring entries and their reverse, as CSR with sorted rows, by linear transposes (a
    # transpose lists each row's columns in order), and entries looked up in it rather than
    # searched among sorted keys: 40% fewer instructions at 100k points.
    # Only the sets of entries matter here: int8 values, and temporaries deleted once used (a
    # float64 1 per entry, and all kept to the end, had made this the build's largest
    # temporaries: a peak of 159 MiB at 100k points, against 95 MiB now).
    ring_ptr = np.concatenate([[0], np.cumsum(in_tri.sum(axis=1))])
    ring = sp.csr_array((np.ones(ring_ptr[-1], np.int8), verts[in_tri], ring_ptr), shape)
    reverse = ring.T.tocsr()
    both = reverse + reverse.T.tocsr()
    indptr, col = both.indptr.astype(np.int64), both.indices.astype(np.int64)
    del ring, reverse, both

    def numbered(indptr, col):  # each entry's number + 1, to look entries up (0: absent)
        return sp.csr_array((np.arange(1, col.size + 1), col, indptr), shape)

    numbers = numbered(indptr, col)
    ends = [tris[:, :, 1][mask], tris[:, :, 2][mask]]  # of the edge opposite the centre
    where = numbers[ends[0], ends[1]] - 1
    absent = where < 0
    if absent.any():  # the set is symmetric, so (k, j) is missing too
        opp = ends[0] * n_pts + ends[1]
        mj, mk = ends[0][absent], ends[1][absent]
        extra = _sorted_unique(np.concatenate([opp[absent], mk * n_pts + mj]))
        keys = np.repeat(rows[:, 0], np.diff(indptr)) * n_pts + col
        col = np.insert(col, np.searchsorted(keys, extra), extra % n_pts)
        indptr = indptr + np.searchsorted(extra // n_pts, np.arange(n_pts + 1))
        numbers = numbered(indptr, col)
        # Entries move by the number of those inserted before them.
        shift = np.searchsorted(extra, opp)
        where += shift
        where[absent] = np.searchsorted(keys, opp[absent]) + shift[absent]
        del opp, keys, shift  # temporaries go as soon as they can: see ring above
    # Strong components of the symmetric pattern (no entry is 0) are its components, found
    # without the transpose that directed=False takes (half the time).
    n_components = csgraph.connected_components(numbers, connection="strong")[0]
    counts = np.diff(indptr)
    row = np.repeat(rows[:, 0], counts)
    slot = np.arange(col.size) - indptr[row]
    width = max(int(counts.max()), 1)
    entry = row * width + slot
    del row
    neighbors = np.tile(rows, (1, width))
    neighbors.reshape(-1)[entry] = col
    nmask = np.zeros((n_pts, width), bool)
    nmask.reshape(-1)[entry] = True
    twin = np.arange(n_pts * width).reshape(n_pts, width)
    # The pattern is symmetric, so its transpose, as CSR, lists the same entries in the same
    # order; with the entry numbers as values, it gives each entry the number of its twin
    # (3x faster than searching the keys at 100k points).
    twin.reshape(-1)[entry] = col * width + slot[numbers.T.tocsr().data - 1]
    # The ring entries, looked up in the pattern.
    in_ring = np.zeros((n_pts, width), bool)
    vert_slot = np.zeros(verts.shape, np.int64)
    ring_row = np.nonzero(in_tri)[0]
    vert_slot[in_tri] = ring_slot = slot[numbers[ring_row, verts[in_tri]] - 1]
    in_ring[ring_row, ring_slot] = True
    del ring_row, ring_slot, entry, numbers
    opposite = np.broadcast_to(rows * width, mask.shape).copy()  # padding: the row's slot 0
    opposite[mask] = ends[0] * width + slot[where]
    return neighbors, nmask, twin, in_ring, vert_slot, opposite, n_components


def _repair_with_normals(pts, given, frames, knn, ring: list, rebuild) -> np.ndarray:
    """What given normals allow beyond the planes, in place on ``frames`` and ``ring``.

    ``rebuild(todo, facing=None)`` recomputes the rings of the rows ``todo`` (adaptive K) in
    the current ``frames``. Returns the ``REPAIR_PCA_FRAME`` / ``REPAIR_FACING`` bits per point.
    """
    retried = np.zeros(len(pts), np.uint8)
    # A given normal can be a poor projection plane at a sharp tip, where every neighbour lies
    # on one side of it and the projected ring opens; retry those in the PCA frame (where
    # there is one), on the given normal's side (e1 x e2 of the normal frames is the normal),
    # and keep the rings that close.
    redo = np.flatnonzero(ring[2])
    if redo.size:
        pca, collinear, _ = _pca_frames(pts, knn[redo])
        redo, pca = redo[~collinear], pca[~collinear]
    if redo.size:
        turned = np.einsum("md,md->m", np.cross(pca[:, :, 0], pca[:, :, 1]), given[redo]) < 0
        frames[redo] = np.where(turned[:, None, None], pca[:, :, ::-1], pca)
        out = rebuild(redo)
        retried[_replace_rows(ring, redo, out, ~out[2])] |= REPAIR_PCA_FRAME
    # Oriented normals (orienting the rings flips at most 1% of them against their normal, in
    # every component) also tell the far face of a thin part: rebuild the rings that reach a
    # vertex facing away, without such candidates. Other rings cannot change (dropping points
    # that are not ring vertices keeps the hull), and a ring that would open keeps its form.
    tris, mask = _triangles_from_rings(ring[0], ring[1], ring[2])
    flip, _, labels, _, _ = _orient_rings(pts, tris, mask)
    flipped = np.bincount(labels, weights=flip) / np.bincount(labels)
    if np.any(np.minimum(flipped, 1 - flipped) > 0.01):
        return retried
    unit = given / np.linalg.norm(given, axis=1, keepdims=True)
    redo = _facing_rows(pts, unit, ring[0], _FACING, exterior=False)
    if redo.size:
        out = rebuild(redo, unit)
        retried[_replace_rows(ring, redo, out, ~out[2] | ring[2][redo])] |= REPAIR_FACING
    return retried


def _padded(*rows):
    """The ring vertex lists ``rows`` (each ``(M, R_i)``, padded with -1) at one width."""
    width = max(r.shape[1] for r in rows)
    return [np.pad(r, ((0, 0), (0, width - r.shape[1])), constant_values=-1) for r in rows]


def _oriented_units(normal, flip):
    """Unit ring normals ``(N, 3)`` of the rings as oriented (``flip``: reversed); zero where
    a ring has no area."""
    sign = np.where(flip, -1.0, 1.0) / np.maximum(np.linalg.norm(normal, axis=1), 1e-300)
    return normal * sign[:, None]


def _separate_facing(pts, frames, ring: list, verts, tris, mask, normal, flip, rebuild):
    """Rebuild, in place on ``frames`` and ``ring``, the rings that reach a point whose
    oriented ring normal faces away (see ``_FACING_RINGS``); returns the rows replaced.

    ``verts``, ``tris``, ``mask``, ``normal`` and ``flip`` are the assembled first pass (ring
    normals from :func:`_ring_normals`, orientation from :func:`_orient_rings`). Without given
    normals this is what tells the other face of a narrow gap: there the first rings join
    both faces, but orientation (with the ray votes) still turns most ring normals outward on
    each face, so across the gap they face each other.
    """
    unit = _oriented_units(normal, flip)
    redo = _facing_rows(pts, unit, verts, _FACING_RINGS, exterior=True)
    if redo.size == 0:
        return redo
    frames[redo] = _normal_frames(unit[redo])
    out = rebuild(redo, unit, _FACING_RINGS, exterior=True)
    new_tris, new_mask = _triangles_from_rings(out[0], out[1], out[2])
    new_tris[:, :, 0] = redo[:, None]  # the centres: the rows of ``out`` are ``redo``
    old_area = np.linalg.norm(_triangle_normals(pts, tris[redo], mask[redo]), axis=2).sum(1)
    new_area = np.linalg.norm(_triangle_normals(pts, new_tris, new_mask), axis=2).sum(1)
    keep = (~out[2] | ring[2][redo]) & (new_area <= _FACING_GROWTH * old_area)
    # Only the rings that change: a later round then stops where the last one left off.
    old, new = _padded(ring[0][redo], out[0])
    keep &= (old != new).any(axis=1)
    return _replace_rows(ring, redo, out, keep)


def _retry_uncertain(
    pts, frames, ring: list, near, spacing, normal, flip, rebuild, find
) -> np.ndarray:
    """Rebuild, in place on ``frames`` and ``ring``, the rings still open or not certain at
    ``k_max`` in better planes, and keep those that close (a closed one only if it keeps its
    nearest vertices). Returns the rows replaced.

    A closed surface sampled more coarsely than a sharp feature (the rim of an ear, a
    fingertip) has a PCA plane far from the surface there (60 degrees and more from the mesh
    normal at a hundred points of cheburashka): its projected ring opens, or takes long
    triangles across the feature whose circles no K can certify. The plane of the mean
    oriented ring normal of the certain, closed neighbours ``near`` ``(N, K)`` is better. A
    ring still open there goes to :func:`_close_tips`, and one still open after that to
    :func:`_close_folds`. A genuine boundary stays open in all, unless the rings around
    it closed (see :func:`_close_tips`).
    ``spacing`` ``(N,)``: each point's mean distance to its 6 nearest points.
    """
    redo = np.flatnonzero(~ring[4])
    redo, out = _rebuild_across(frames, redo, _closed_mean(ring, normal, flip, near[redo]), rebuild)
    if out is None:
        return redo
    # A closed ring must keep its vertices nearer than the mean distance to the 6 nearest
    # points: those are neighbours in any good plane (on cheburashka, rings that lost them
    # lengthened the paths: mean distance error from vertex 0 3.0% instead of 2.4%).
    old, new = _padded(ring[0][redo], out[0])
    lost = (old >= 0) & ~(old[:, :, None] == new[:, None, :]).any(axis=2)
    dist = np.linalg.norm(pts[old] - pts[redo, None], axis=2)
    near_lost = lost & (dist < spacing[redo, None])
    done = _replace_rows(ring, redo, out, ~out[2] & (ring[2][redo] | ~near_lost.any(axis=1)))
    tips = _close_tips(pts, frames, ring, near, spacing, redo[out[2] & ring[2][redo]], rebuild)
    folds = _close_folds(pts, frames, ring, redo, find, normal, flip, rebuild)
    return np.concatenate([done, tips, folds])


def _close_tips(pts, frames, ring: list, near, spacing, rows, rebuild) -> np.ndarray:
    """Rebuild, in place on ``frames`` and ``ring``, the open rings ``rows`` whose two ends
    are closed rings across the mean direction from the point to its neighbours ``near``
    ``(N, K)``; keep those that close. Returns the rows replaced.

    Between closed rings an open one is no boundary (whose open rings have open ends) but a
    sharp tip: every neighbour lies on one side of any plane near the surface, in a cone about
    their mean direction, and across that axis they surround the tip. A new ring is kept if it
    closes within ``_TIP_REACH`` times the point's ``spacing`` ``(N,)`` (its mean distance to
    its 6 nearest points).
    """
    rows = _between_closed(ring, rows)
    towards = pts[near[rows]] - pts[rows, None]
    axis = (towards / np.linalg.norm(towards, axis=2, keepdims=True)).sum(axis=1)
    rows, out = _rebuild_across(frames, rows, axis, rebuild)
    if out is None:
        return rows
    # A tip's ring is of its nearest points. One reaching farther closes a genuine boundary
    # whose neighbours' rings closed (an open cylinder's rims, sampled short of them: 2.8-6.6
    # spacings, across the mouth; tips of a thin pancake's rim and of cheburashka 1.1-3.3).
    verts, centre = out[0], pts[rows, None]
    reach = np.where(verts >= 0, np.linalg.norm(pts[np.maximum(verts, 0)] - centre, axis=2), 0)
    near_enough = reach.max(axis=1) <= _TIP_REACH * spacing[rows]
    return _replace_rows(ring, rows, out, ~out[2] & near_enough)


def _closed_mean(ring: list, normal, flip, near) -> np.ndarray:
    """The sum of the oriented ring normals of the closed, certain rings among ``near``
    ``(M, K)``: the direction of their mean."""
    closed = ring[4] & ~ring[2]
    return np.einsum("mkd,mk->md", _rows(_oriented_units(normal, flip), near), closed[near])


def _between_closed(ring: list, rows: np.ndarray) -> np.ndarray:
    """The open rings among ``rows`` whose two end vertices have closed rings."""
    rows = rows[ring[2][rows]]
    ends = ring[0][rows, 0], ring[0][rows, np.maximum(ring[1][rows] - 1, 0)]
    return rows[(ring[1][rows] > 0) & ~ring[2][ends[0]] & ~ring[2][ends[1]]]


def _close_folds(pts, frames, ring: list, rows, find, normal, flip, rebuild) -> np.ndarray:
    """Rebuild, in place on ``frames`` and ``ring``, the open rings ``rows`` between closed
    rings in the plane of the mean oriented ring normal of the closed, certain rings among
    their ``_FOLD_K`` nearest points; keep those that close. Returns the rows replaced.

    At a sharp edge whose one face is sampled sparsely near a point, the point's nearest
    neighbours can all lie on the other face: its PCA plane is that face, onto which the first
    face projects along the edge line through the point, so the ring stays open at any K (a
    cube's edge point among i.i.d. samples of its faces). The planes of those neighbours and
    their mean direction (:func:`_close_tips`) are that face too; over more points both faces
    count, and the plane between them closes the ring.
    """
    rows = _between_closed(ring, rows)
    if rows.size == 0:
        return rows
    near = find(pts[rows], min(_FOLD_K + 1, len(pts)))[1][:, 1:]
    rows, out = _rebuild_across(frames, rows, _closed_mean(ring, normal, flip, near), rebuild)
    return rows if out is None else _replace_rows(ring, rows, out, ~out[2])


def _rebuild_across(frames, rows, axis, rebuild):
    """Set the frames of ``rows`` to the planes across ``axis`` ``(M, 3)`` (rows with a zero
    axis are left out) and rebuild their rings: the rows and the new rings (``None`` if no
    row is left)."""
    ok = np.linalg.norm(axis, axis=1) > 0
    rows = rows[ok]
    frames[rows] = _normal_frames(axis[ok])
    return rows, (rebuild(rows) if rows.size else None)


def _caller_order(order, inv, verts, count, flip, mask, pattern):
    """The ring arrays of :class:`Rings`, built in the k-d tree's leaf order, in the caller's.

    The rings ``flip`` are reversed on the way: their vertex lists, the triangles' slots and
    opposite entries. Rows move from ``inv[r]`` to ``r``, point indices ``q`` become
    ``order[q]`` and flat entries ``row * J + s`` become ``order[row] * J + s`` (``inv`` is
    the inverse permutation of ``order``). Each block of the caller's rows is done at once, in
    threads, into int32 and bool arrays. Returns the arrays by field name.
    """
    n_pts = order.size
    neighbors, nmask, twin, in_ring, vert_slot, opposite = pattern
    width, n_tri = twin.shape[1], mask.shape[1]
    flat_twin = twin.reshape(-1)
    out = {
        "triangles": np.empty((n_pts, n_tri, 3), np.int32),
        "triangle_mask": _rows(mask, inv),
        "fan": np.empty((n_pts, n_tri + 1), np.int32),
        "triangle_slots": np.empty((n_pts, n_tri, 2), np.int32),
        "neighbors": np.empty((n_pts, width), np.int32),
        "neighbor_mask": _rows(nmask, inv),
        "twin": np.empty((n_pts, width), np.int32),
        "opposite": np.empty((n_pts, n_tri), np.int32),
        "in_ring": _rows(in_ring, inv),
    }
    n_ring = verts.shape[1]
    ar, t = np.arange(n_ring), np.arange(n_tri)
    # Rows gathered and reordered at once, through flat indices.
    flat_verts, flat_slot = np.ravel(verts), vert_slot.reshape(-1)
    flat_opposite = opposite.reshape(-1)

    def block(rows):
        at, leaf = slice(rows[0], rows[-1] + 1), inv[rows]
        c, f, m = count[leaf][:, None], flip[leaf][:, None], out["triangle_mask"][at]
        reverse = leaf[:, None] * n_ring + np.where(f & (ar < c), c - 1 - ar, ar)
        v = flat_verts.take(reverse)
        nxt = np.where(t + 1 < c, t + 1, 0)  # the ring triangle t is (i, v[t], v[nxt[t]])
        tris = _triangle_block(rows, np.where(v >= 0, order[v], -1), m, nxt, np.int32)
        out["triangles"][at] = tris
        # The fan: each triangle's j, then the last one's k (its padding, i, from the tris').
        fan = out["fan"][at]
        fan[:, :n_tri], fan[:, n_tri] = tris[:, :, 1], rows
        last = m.sum(axis=1)
        some = np.flatnonzero(last)
        fan[some, last[some]] = tris[some, last[some] - 1, 2]
        slots = flat_slot.take(reverse)
        out["triangle_slots"][at, :, 0] = slots[:, :n_tri] * m
        out["triangle_slots"][at, :, 1] = _along_rows(slots, nxt) * m
        # Reversing a list of c vertices turns the former triangle (i, a, b) at (c - 2 - t)
        # mod c into (i, b, a) at t: its opposite entry is the twin of (a, b).
        turned = f & m
        old_t = c - 2 - t
        old_t = np.where(turned, np.where(old_t < 0, old_t + c, old_t), t)
        opp = flat_opposite.take(leaf[:, None] * n_tri + old_t)
        opp[turned] = flat_twin[opp[turned]]
        # An entry's row is known without dividing: the opposite entry of (i, j, k) is in the
        # row of j (i for padding), and the twin of (i, j) in the row of j (i for padding:
        # the neighbour slots' padding value).
        j = np.where(m, v[:, :n_tri], leaf[:, None])
        out["opposite"][at] = tris[:, :, 1] * width + (opp - j * width)
        nbr = _rows(neighbors, leaf)
        out["neighbors"][at] = caller = order[nbr]
        out["twin"][at] = caller * width + (_rows(twin, leaf) - nbr * width)

    _in_blocks(block, n_pts, np.arange(n_pts))
    return out


def _median6(a: np.ndarray) -> np.ndarray:
    """The median of each column of ``a`` ``(6, M)``, by a sorting network (5x faster than
    ``np.partition`` along the short axis)."""
    a = list(a)
    for i, j in ((1, 2), (0, 2), (0, 1), (4, 5), (3, 5), (3, 4), (0, 3), (1, 4), (2, 5), (2, 4)):
        a[i], a[j] = np.minimum(a[i], a[j]), np.maximum(a[i], a[j])
    # Sorted but for the network's last exchanges, (1, 3) and (2, 3): the middle two are
    # a[2] and the larger of a[1] and a[3].
    return 0.5 * (np.maximum(a[1], a[3]) + a[2])


def _beyond_gap(dist, idx, spacing) -> np.ndarray:
    """The points beyond a gap (see :func:`_isolated`), from the KNN distances alone."""
    m_max = min(_ISOLATED_GROUP, dist.shape[1] - 1, (dist.shape[0] - 1) // 2)
    # Neighbour-major copies: the tests then run along contiguous rows (half the time).
    near = np.ascontiguousarray(dist[:, : m_max + 1].T)
    # The median spacing of the 6 nearest: a few outliers near one another do not raise it.
    ref = _ISOLATED * _median6(spacing.take(np.ascontiguousarray(idx[:, 1:7].T)))
    beyond = near[1:]
    return ((beyond > ref) & (beyond > 2.0 * near[:-1])).any(axis=0)


def _isolated(dist, idx, spacing, neighbors, nmask, twin, in_ring) -> np.ndarray:
    """Outliers, off the surface: the points beyond a gap, whose rings no ring outside them
    lists (by the pattern of :func:`_pattern`); their rings tie them to the surface with long
    triangles that no other ring shares.

    A point is beyond a gap when, for some ``m <= _ISOLATED_GROUP`` (a minority of the
    cloud), its ``m``-th nearest point lies more than twice as far as the one before and more
    than ``_ISOLATED`` times the median ``spacing`` of its 6 nearest points: a single
    outlier (``m = 1``), or one of a small group. Of those, the points whose rings are listed
    only by each other's are kept, by rounds that drop the points another ring lists (a few
    outliers far apart list one another and nobody else)."""
    n_pts = dist.shape[0]
    gap = _beyond_gap(dist, idx, spacing)
    out = np.zeros(n_pts, bool)
    rows = np.flatnonzero(gap)
    # Who lists each of them: the neighbours whose rings list it (the twin entries).
    listed = in_ring.reshape(-1)[_rows(twin, rows)] & _rows(nmask, rows)
    listers = np.where(listed, _rows(neighbors, rows), -1)
    out[rows] = True
    while rows.size:
        alone = ((listers < 0) | out[np.maximum(listers, 0)]).all(axis=1)
        if alone.all():
            break
        out[rows[~alone]] = False
        rows, listers = rows[alone], listers[alone]
    return out


def build_rings(
    points,
    k: int | None = None,
    *,
    k_pca: int | None = None,
    k_max: int | None = None,
    normals=None,
    separate_gaps: bool = True,
    allow_isolated: bool = False,
    verbose: bool = False,
) -> Rings:
    """Build the first rings of a point cloud (paper section 2.1, eq. 1-2).

    Args:
        points: ``(N, n)`` real array, ``n >= 2``, ``N >= 4``: a 2-manifold sampled in R^n. Host
            data (NumPy or a concrete JAX array); not differentiable, and not traceable.
        k: neighbours per point. ``None`` (default) adapts per point: start at 12 and double
            where the ring is open or not certain, up to ``k_max``. An integer uses exactly that
            many neighbours everywhere (the paper's fixed K), in ``[3, N - 1]``; a warning
            says how many rings it leaves uncertain (with k=12, 1816 of 4000 i.i.d. sphere
            points, and 16% of the area missing; none on the paper's grids).
        k_pca: neighbours of the PCA tangent estimate (eq. 1); default ``min(12, N // 2)``,
            or ``min(k, N // 2)`` when ``k`` is given. (A neighbourhood of all the others has
            no plane: the 12 vertices of an icosahedron, or a cube's 8, came out with nearly
            every ring open and 41% or 67% of the area missing; with ``N // 2`` both come out
            exact. ``k = N - 1`` on 1000 random sphere points left 4 rings open.)
        k_max: cap of the adaptive K; default ``min(96, N - 1)``, where the rings it leaves
            open although closed rings list them with triangles reaching beyond their 96
            nearest points (the edge of a cluster denser than its surroundings) get one more
            doubling, and keep it where it certifies them closed.
        normals: optional ``(N, 3)`` normals of a cloud in R^3 (e.g. from a scanner, or a mesh's
            vertex normals), used for the tangent planes instead of the PCA estimate (eq. 1);
            their length is ignored (a row shorter than 1e-12 of the longest counts as zero
            and is refused). Where a part of the surface is thinner than the sampling,
            PCA tilts towards the far side and given normals are more accurate. When they are
            consistently oriented (either side), they also keep the far face of a thin part or
            a narrow gap out of the rings (``REPAIR_FACING``); with arbitrary signs they give
            the planes only. A ring that stays open in the given plane is retried in the PCA
            plane (``REPAIR_PCA_FRAME``), and one still open between two closed rings (a
            tip) across the mean direction to its neighbours (``REPAIR_NEIGHBOR_FRAME``).
        separate_gaps: without ``normals`` in R^3, rebuild the rings that reach a point
            whose oriented ring normal is more than 90 degrees from theirs and that faces them
            across the outside (the other face of a gap thinner than the sampling; see the
            module docstring), and repeat with the new rings until none changes (at most 4
            rounds). Measured on cheburashka: eigenvalues 1..30 within 2.8% of FEM on its mesh
            instead of 5.2%; two unit spheres 0.1 apart come out as two components instead of
            one with a spurious low mode of 0.097. ``False`` skips it.
        allow_isolated: with ``k=None``, outliers are refused: points alone or in groups of
            up to 8, beyond a gap of more than twice the median spacing of their 6 nearest
            points, that no ring but each other's lists. ``True`` keeps them, tied to the rest
            by long triangles of their own rings (one point 0.3 off a unit sphere of 3000
            points adds 1.0% to its area, one 0.5 inside it 1.5%, 15 points 0.5 off it 26%).
            With a fixed ``k`` or a ``k_max`` below 12 they are not looked for: so few
            neighbours leave ordinary points unlisted too.
        verbose: print the progress of the adaptive rounds to stderr.

    Returns:
        :class:`Rings`, consistently oriented (outward for closed surfaces in R^3). In R^3
        without ``normals``, rings open or not certain at ``k_max`` are rebuilt once in the
        plane of their neighbours' ring normals, or at a tip across the mean direction to its
        neighbours, and kept if they close (``REPAIR_NEIGHBOR_FRAME``; see the module
        docstring): on cheburashka no ring stays open, the volume comes within 0.94% of its
        mesh's and eigenvalues 1..30 within 2.4% of FEM. Where rings
        disagree (e.g. across a gap thinner than the sampling), R^3 rings also vote by ray
        parity for the side that is outside, so a part tied to the rest by such rings does
        not come out inward (``REPAIR_RAY_PARITY`` marks the rings so turned); rings that
        still disagree are flagged ``REPAIR_ORIENTATION``.

    Raises:
        TypeError: non-real or non-numeric points, non-integer ``k``.
        ValueError: wrong shape, too few points, NaN/inf, ``k`` out of range, duplicate
            points, all points identical or collinear, degenerate neighbourhoods, isolated
            points (the error's ``rows`` attribute lists them, in the caller's order).
    """
    pts = _validate.host_points(points)
    n_pts, dim = pts.shape
    # Before the neighbour search (at 300k points 1.5 s went before a bad normals was seen).
    given = None if normals is None else _validate.host_normals(normals, pts.shape)
    separate_gaps = _validate.flag("separate_gaps", separate_gaps)
    allow_isolated = _validate.flag("allow_isolated", allow_isolated)
    verbose = _validate.flag("verbose", verbose)
    k_max_default = k_max is None
    if k is None:
        k_max = (
            min(_K_MAX, n_pts - 1)
            if k_max is None
            else _validate.integer("k_max", k_max, 3, n_pts - 1)
        )
        k0 = min(_K_START, k_max)
    else:
        k0 = _validate.integer("k", k, 3, n_pts - 1)
        if k_max is not None:  # it would be ignored
            raise ValueError(
                f"k_max caps the adaptive K of k=None; with k={k0} every point uses exactly k "
                "neighbours: leave k_max=None, or give k=None to adapt up to k_max"
            )
        k_max = k0
    kp = min(_K_START if k is None else k0, max(n_pts // 2, 2))
    kp = _validate.integer("k_pca", kp if k_pca is None else k_pca, 2, n_pts - 1)

    # The construction takes products of up to eight lengths or inverse lengths (the ring
    # kernel's tie tests on the inverted images), which leave float64's range long before the
    # coordinates do: at 1e60 the rings gave 30% more area, at 1e-60 rings opened, at 1e200
    # the k-d tree's distances overflowed. So a cloud beyond 2**+-16 is scaled to unit size by
    # a power of two: exactly, and the rings do not depend on scale (they are the same bits).
    big = np.abs(pts).max()
    shift = 0 if 2.0**-16 <= big <= 2.0**16 else int(np.frexp(big)[1])
    pts = np.ldexp(pts, -shift)
    centred = pts - pts.mean(axis=0)
    spread = np.linalg.eigvalsh(centred.T @ centred)[::-1]
    if spread[0] == 0.0:
        raise ValueError("points are all identical: a surface needs distinct points")
    # Only a suspicion: one point far from the rest (1e12 off a unit sphere) makes any cloud
    # look like a line. The local PCA below decides (points on a line in general position
    # have a spread off it of 1e-16 of their spread along it, from rounding).
    line = spread[1] <= 1e-12 * spread[0]

    # Work in the k-d tree's leaf order: neighbours are then close in memory, which makes the
    # gathers of the construction faster (10% at 100k points, 35% at 400k). Results are
    # mapped back at the end; ties are decided by the original indices.
    tree = cKDTree(pts)
    order = tree.indices
    inv = np.empty_like(order)
    inv[order] = np.arange(n_pts)
    pts = _rows(pts, order)

    def find(x, k):  # distances and leaf-order indices of the k nearest points of x
        d, i = tree.query(x, k=k, workers=-1)
        return d, inv[i]

    dist, idx = find(pts, min(max(k0, kp) + 2, n_pts))
    spacing = dist[:, 1:7].mean(axis=1)  # each point's mean distance to its 6 nearest
    # Relative to the spacing around each point, not to the cloud's size: a far outlier or a
    # far component made the size huge and close neighbours "duplicates". Closer than this,
    # the cotangents of its triangles (~ 1 / this) cost the eigenvalues 1e-7 of their digits.
    dup = dist[:, 1] <= _DUPLICATE * spacing
    if dup.any():
        dup_rows = np.zeros(n_pts, bool)
        dup_rows[order[dup]] = True
        first = np.flatnonzero(dup)[np.argmin(order[dup])]
        raise ValueError(
            f"points has duplicate (coincident) points: {np.count_nonzero(dup)} points have a "
            f"twin closer than {_DUPLICATE:g} of their mean distance to their 6 nearest points "
            f"(first: {_validate._first_bad(dup_rows)}; row {order[first]} has one at "
            f"{np.ldexp(dist[first, 1], shift):.3g}); remove or merge them first, e.g. points "
            "= np.unique(points, axis=0) for exact duplicates"
        )
    if line or normals is None:
        frames, collinear, thickness = _pca_frames(pts, idx[:, : kp + 1])
        if line and collinear.all():
            raise ValueError("points are collinear: they sample a curve, not a 2-manifold")
    if normals is None:
        # Only where the neighbourhoods are small parts of the cloud: the 6 neighbours of an
        # icosahedron's vertex, a cap of the whole, are 0.51 thick.
        median = np.median(thickness)
        if n_pts >= 8 * (kp + 1) and median > _VOLUME:
            raise ValueError(
                f"points do not sample a surface: the {kp} nearest neighbours of half the "
                f"points spread off their best plane by more than {median:.2f} of their "
                f"spread along it (above {_VOLUME}): a volume, or noise as large as the "
                "spacing (which adds area: Gaussian noise of the spacing on a unit sphere gave "
                "2.6 times its area); denoise or smooth the cloud first"
            )
        # With the adaptive K, a point alone beyond a gap is left to the outlier test below,
        # whose error names it (a point 1e5 off a unit sphere has a collinear neighbourhood:
        # the sphere seen from afar); its plane is then arbitrary.
        if collinear.any() and k is None and k_max >= _K_START:
            collinear &= ~_beyond_gap(dist, idx, spacing)
        if collinear.any():
            raise ValueError(
                f"degenerate neighbourhoods: the {kp} nearest neighbours of "
                f"{np.count_nonzero(collinear)} points (first: "
                f"{_validate._first_bad(collinear[inv])}) are collinear, so no tangent plane "
                "exists there; sample those regions more densely, remove the points, or pass "
                "a larger k_pca"
            )
    else:
        given = given[order]
        frames = _normal_frames(given)

    def rebuild(todo, facing=None, cos_min=_FACING, exterior=False, cap=k_max):
        return _adaptive_rings(
            pts, frames, find, dist, idx, todo, k0, cap, order, verbose, facing, cos_min, exterior
        )

    ring = list(rebuild(np.arange(n_pts)))
    near = idx[:, 1 : kp + 1]
    if normals is None:
        retried = np.zeros(n_pts, np.uint8)
    else:
        retried = _repair_with_normals(pts, given, frames, idx[:, : kp + 1], ring, rebuild)
        tips = _close_tips(pts, frames, ring, near, spacing, np.flatnonzero(ring[2]), rebuild)
        retried[tips] |= REPAIR_NEIGHBOR_FRAME
    if k is None and k_max_default and k_max < n_pts - 1:
        # Open rings that closed rings contradict get one more doubling of K, kept where it
        # certifies them closed. Not the closed rings left uncertain: on a pancake thinner
        # than its sampling more of them then reached the far face (area +0.93%, not +0.62%).
        redo = _contradicted(pts, ring, find, k_max)
        if redo.size:
            out = rebuild(redo, cap=min(2 * k_max, n_pts - 1))
            _replace_rows(ring, redo, out, out[4] & ~out[2])

    rows = np.arange(n_pts)
    for _ in range(3):  # then only where rings changed: their neighbours' quadrilaterals
        changed = _agree_on_diagonals(pts, ring, order, rows)
        if changed.size == 0:
            break
        rows = np.unique(np.concatenate([changed, ring[0][changed].ravel()]))
        rows = rows[rows >= 0]

    ray_votes = _RayVotes(pts)

    def assemble(rebuilt=None, normal=None, when="disagree", pattern_now=True, before=None):
        # ``rebuilt``: the rows replaced since the last assembly, whose ring normals were
        # ``normal`` and orientation ``before``. The lists are copied: the passes below
        # replace rows of ring[0] while the pattern may be read.
        verts = ring[0][:, : max(int(ring[1].max()), 1)].copy()
        count, is_open = ring[1], ring[2]
        # The mask depends on the counts only, so it holds after reversal.
        tris, mask = _triangles_from_rings(verts, count, is_open)
        in_tri = (np.arange(verts.shape[1]) < count[:, None]) & mask.any(axis=1, keepdims=True)
        # NumPy's sorts and gathers release the GIL: the pattern, which depends on the sets of
        # ring vertices only, is built on another core meanwhile (and while the passes below
        # test the rings). After a gap pass, which another usually follows, it waits until it
        # is needed: on two touching random spheres of 20k points, five of six patterns were of
        # rings replaced later, and deferring four made the build 2-8% faster (same rings).
        job = functools.partial(_pattern, verts, in_tri, mask, tris)
        pattern = _pool("pattern", 1).submit(job).result if pattern_now else job
        if rebuilt is not None:  # a ring's normal depends on its own triangles only
            normal = normal.copy()
            normal[rebuilt] = _ring_normals(pts, _rows(tris, rebuilt), rebuilt)
        elif dim == 3:
            normal = _ring_normals(pts, tris)

        prior = None
        if before is not None:  # the signs of the rings kept since
            prior = np.where(before, -1, 1)
            prior[rebuilt] = 0

        def votes(t, rows=None):  # of all rings, or of the rings ``rows`` alone
            if rows is None:
                return ray_votes(tris, mask, normal, t)
            return ray_votes.sample(normal, t, rows)

        flip, conflict, labels, voted, checked = _orient_rings(
            pts,
            tris,
            mask,
            frames_oriented=normals is not None,
            votes=votes if dim == 3 else None,
            when=when,
            prior=prior,
            is_open=is_open,
        )
        if dim == 3:
            flip ^= _outward(pts, normal, flip, labels)[labels]
        return verts, tris, mask, normal, flip, conflict, voted, pattern, checked

    # Only rings across a gap below the spacing can agree on a part turned inside out, and the
    # PCA neighbourhoods there are thick (they reach both faces): on a smooth cloud no sample
    # of votes is needed. Given normals measure nothing of the kind: then always checked.
    check = "check" if normals is not None or (thickness > _THICK).any() else "disagree"
    verts, tris, mask, normal, flip, conflict, voted, pattern, checked = assemble(when=check)
    if dim == 3 and normals is None:
        # Passes that use the oriented ring normals. The rebuilt rings can agree on a
        # consistent orientation that has a part inside out (two faces bridged by the rings
        # left): where the first pass needed the ray votes, the later ones take them too.
        when = "always" if conflict.any() or checked else check
        for _ in range(_FACING_ROUNDS if separate_gaps else 0):
            rebuilt = _separate_facing(pts, frames, ring, verts, tris, mask, normal, flip, rebuild)
            if rebuilt.size == 0:
                break
            retried[rebuilt] |= REPAIR_FACING
            again = assemble(rebuilt, normal, when, pattern_now=False, before=flip)
            verts, tris, mask, normal, flip, conflict, voted, pattern, _ = again
        rebuilt = _retry_uncertain(pts, frames, ring, near, spacing, normal, flip, rebuild, find)
        if rebuilt.size:
            retried[rebuilt] |= REPAIR_NEIGHBOR_FRAME
            again = assemble(rebuilt, normal, when, before=flip)
            verts, tris, mask, normal, flip, conflict, voted, pattern, _ = again
    _, count, is_open, tie, certified, on_normal, k_used = ring
    *pattern, n_components = pattern()
    # k_max >= 12 also means 13 points or more: the 7 columns of ``dist`` that _isolated reads.
    if k is None and k_max >= _K_START and not allow_isolated:
        isolated = _isolated(dist, idx, spacing, *pattern[:4])[inv]
        if isolated.any():
            rows = np.flatnonzero(isolated)
            err = ValueError(
                f"points has {rows.size} isolated point(s) (rows "
                f"{_validate._first_bad(isolated, 10)}): alone or in groups of up to "
                f"{_ISOLATED_GROUP}, beyond a gap of more than {_ISOLATED:g} times the spacing "
                "around them, and in no ring but each other's, so their rings would tie them "
                "to the rest with long triangles (outliers); remove them (the error's rows "
                "attribute lists them: points = np.delete(points, err.rows, axis=0)), or pass "
                "allow_isolated=True (on the command line --allow-isolated) to keep them"
            )
            err.rows = rows
            raise err
    uncertain = ~certified & ~is_open
    if k is not None and uncertain.any():
        # The paper's fixed K, read plainly: with k=12 on 4000 i.i.d. sphere points 1816 rings
        # were uncertain and the area came out 16% low, without a word.
        warnings.warn(
            f"k={k0} leaves {np.count_nonzero(uncertain)} of {n_pts} rings uncertain (a point "
            f"beyond the {k0} nearest could still change them, and a ring that misses a triangle "
            "lowers the area); k=None grows K where a ring needs it",
            stacklevel=2,
        )
    repairs = (
        tie * REPAIR_TIE
        + uncertain * REPAIR_UNCERTIFIED
        + conflict * REPAIR_ORIENTATION
        + voted * REPAIR_RAY_PARITY
        + on_normal * REPAIR_ON_NORMAL
        + retried
    ).astype(np.uint8)
    out = _caller_order(order, inv, verts, count, flip, mask, pattern)
    # device_put of host arrays: jnp.asarray would compile a conversion kernel per array.
    put = jax.device_put
    return Rings(
        **{name: put(a) for name, a in out.items()},
        boundary=put(is_open[inv]),
        repairs=put(repairs[inv]),
        k=put(k_used[inv].astype(np.int32)),
        knn=put(order.astype(np.int32)[_rows(idx[:, : kp + 1], inv)]),
        n_points=n_pts,
        dim=dim,
        n_boundary=int(is_open.sum()),
        n_components=n_components,
    )
