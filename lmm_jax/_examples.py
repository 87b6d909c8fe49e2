"""Built-in example clouds with known answers (spheres, tori, ellipsoids, planes)."""

from __future__ import annotations

import numpy as np

from ._validate import flag, host_points, integer, real

__all__ = [
    "icosphere",
    "random_sphere",
    "flat_torus",
    "random_ellipsoid",
    "random_hemisphere",
    "planar_grid",
    "embed",
    "spot",
]

# Sizes of the example clouds: a surface needs 4 points; the bounds keep a typo (an extra
# zero or three) from asking for terabytes.
_MIN_POINTS, _MAX_POINTS = 4, 10**9
_MAX_GRID = int(_MAX_POINTS**0.5)  # m x m grids
_MAX_NU = int(((_MAX_POINTS - 2) / 10) ** 0.5)  # 10 nu^2 + 2 points
_MAX_DIM = 1000  # embed's random orthogonal matrix is dim x dim


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    t = (1.0 + 5.0**0.5) / 2.0
    v = np.array(
        [
            [-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0],
            [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
            [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1],
        ],
        dtype=np.float64,
    )  # fmt: skip
    f = np.array(
        [
            [0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
            [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
            [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
            [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1],
        ]
    )  # fmt: skip
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


def icosphere(nu: int, *, return_faces: bool = False):
    """Class-I geodesic icosahedral grid on the unit sphere (the paper's uniform spheres).

    Each icosahedron face is split into ``nu**2`` triangles by the barycentric grid
    ``(a, b, c) / nu`` with ``a + b + c = nu``, and the grid points are projected radially to
    the sphere. The result has ``10 * nu**2 + 2`` points (1002, 1962, 4002, 7842, 16002 for
    ``nu`` = 10, 14, 20, 28, 40), float64, shape ``(N, 3)``.

    With ``return_faces=True`` also returns the grid's own triangles, ``(20 * nu**2, 3)``
    int64, oriented outward.
    """
    nu = integer("nu", nu, 1, _MAX_NU)
    return_faces = flag("return_faces", return_faces)
    v, f = _icosahedron()
    a, b = np.meshgrid(np.arange(nu + 1), np.arange(nu + 1), indexing="ij")
    keep = a + b <= nu
    a, b = a[keep], b[keep]
    c = nu - a - b
    bary = np.stack([a, b, c], axis=1) / nu  # (P, 3)
    pts = np.einsum("pk,fkd->fpd", bary, v[f]).reshape(-1, 3)
    # Shared edge and corner points appear on several faces: merge them by integer keys.
    key = np.round(pts * (4 * nu)).astype(np.int64)  # exact on the barycentric lattice
    pts = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    points = pts[first]
    if not return_faces:
        return points
    # Local grid triangles of one face, as indices into the (P,) barycentric list.
    index = -np.ones((nu + 1, nu + 1), dtype=np.int64)
    index[a, b] = np.arange(a.size)
    ia, ib = np.meshgrid(np.arange(nu), np.arange(nu), indexing="ij")
    up = ia + ib <= nu - 1
    t1 = np.stack([index[ia, ib], index[ia + 1, ib], index[ia, ib + 1]], -1)[up]
    dn = ia + ib <= nu - 2
    t2 = np.stack([index[ia + 1, ib], index[ia + 1, ib + 1], index[ia, ib + 1]], -1)[dn]
    local = np.concatenate([t1, t2])
    faces = (np.arange(20)[:, None, None] * a.size + local[None]).reshape(-1, 3)
    faces = inverse.reshape(-1)[faces]
    n = np.cross(
        points[faces[:, 1]] - points[faces[:, 0]], points[faces[:, 2]] - points[faces[:, 0]]
    )
    flip = np.einsum("ij,ij->i", n, points[faces[:, 0]]) < 0
    faces[flip] = faces[flip][:, ::-1]
    return points, faces


def _rng(seed) -> np.random.Generator:
    """NumPy's generator for ``seed``: ``None`` (fresh entropy) or a non-negative integer."""
    return np.random.default_rng(None if seed is None else integer("seed", seed, 0, 2**63 - 1))


def random_sphere(n: int, *, seed: int | None = 0) -> np.ndarray:
    """``n >= 4`` i.i.d. uniform random points on the unit sphere in R^3, float64
    ``(n, 3)``."""
    x = _rng(seed).standard_normal((integer("n", n, _MIN_POINTS, _MAX_POINTS), 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def random_hemisphere(n: int, n_rim: int | None = None, *, seed: int | None = 0) -> np.ndarray:
    """The upper unit hemisphere with a sampled boundary: ``n`` i.i.d. uniform points with
    ``z > 0`` and ``n_rim`` equally spaced points on the equator (default ``2 sqrt(n)``, close to
    the interior spacing); float64 ``(n + n_rim, 3)``.

    The rim matters: an i.i.d. sample alone has a ragged boundary whose Delaunay rings are long
    slivers, which spoil Neumann eigenvalues by tens of percent.
    """
    x = random_sphere(n, seed=seed)
    x[:, 2] = np.abs(x[:, 2])  # a reflection: still uniform on the upper half
    m = int(round(2 * np.sqrt(n))) if n_rim is None else integer("n_rim", n_rim, 0, _MAX_POINTS)
    a = 2 * np.pi * np.arange(m) / m
    return np.concatenate([x, np.stack([np.cos(a), np.sin(a), np.zeros(m)], axis=1)])


def random_ellipsoid(n: int, axes=(1.0, 0.8, 0.6), *, seed: int | None = 0) -> np.ndarray:
    """``n`` random points on the ellipsoid with semi-axes ``axes`` (the sphere's uniform
    points, stretched; not uniform on the ellipsoid), float64 ``(n, 3)``."""
    try:
        arr = np.asarray(axes)
    except (TypeError, ValueError):  # ragged sequences
        arr = np.zeros(0)
    if arr.shape != (3,) or arr.dtype.kind not in "fiu" or not np.all(np.isfinite(arr) & (arr > 0)):
        raise ValueError(f"axes must be three positive finite semi-axes, got {axes!r}")
    axes = arr.astype(np.float64)
    return random_sphere(n, seed=seed) * axes


def flat_torus(m: int) -> np.ndarray:
    """The flat torus ``(cos u, sin u, cos v, sin v)`` in R^4 on an ``m x m`` grid of
    ``(u, v)``, ``m >= 3``; float64 ``(m**2, 4)``; area ``4 pi^2``, intrinsically flat."""
    m = integer("m", m, 3, _MAX_GRID)
    t = 2 * np.pi * np.arange(m) / m
    u, v = (a.reshape(-1) for a in np.meshgrid(t, t, indexing="ij"))
    return np.stack([np.cos(u), np.sin(u), np.cos(v), np.sin(v)], axis=1)


def planar_grid(m: int, dim: int = 3) -> np.ndarray:
    """An ``m x m`` regular grid on the unit square ``[0, 1]^2``, in the first two coordinates
    of R^dim (the rest zero), ``m >= 2``, ``dim >= 2``; float64 ``(m**2, dim)``; area 1, open
    (a boundary)."""
    m, dim = integer("m", m, 2, _MAX_GRID), integer("dim", dim, 2, _MAX_POINTS)
    t = np.linspace(0.0, 1.0, m)
    u, v = (a.reshape(-1) for a in np.meshgrid(t, t, indexing="ij"))
    out = np.zeros((m * m, dim))
    out[:, 0], out[:, 1] = u, v
    return out


def embed(points: np.ndarray, dim: int, *, seed: int | None = 0, shift: float = 1.0) -> np.ndarray:
    """Embed a cloud isometrically in R^dim: pad with zeros, apply a random orthogonal matrix
    and a random translation of size ``shift`` (the paper's R^10 experiments). ``points`` as
    for :func:`lmm_jax.build_rings`; ``dim`` from the cloud's own dimension to 1000; returns
    float64 ``(N, dim)``."""
    points = host_points(points, "embed")
    dim = integer("dim", dim, points.shape[1], max(_MAX_DIM, points.shape[1]))
    shift = real("shift", shift)
    if not np.isfinite(shift):
        raise ValueError(f"shift must be finite, got {shift}")
    rng = _rng(seed)
    q, r = np.linalg.qr(rng.standard_normal((dim, dim)))
    q = q * np.sign(np.diag(r))
    padded = np.zeros((points.shape[0], dim))
    padded[:, : points.shape[1]] = points
    return padded @ q.T + shift * rng.standard_normal(dim)


def spot(*, return_faces: bool = False):
    """Keenan Crane's "spot" cow (CC0), shipped with the package: its 2930 mesh vertices as a
    float64 ``(2930, 3)`` cloud, a closed genus-0 surface.

    With ``return_faces=True`` returns ``(points, faces, mesh_area, mesh_volume)``: the int64
    ``(5856, 3)`` outward-oriented triangles and the mesh's own area and volume (a reference for
    comparison, not exact values of the smooth shape).
    """
    from importlib.resources import files

    return_faces = flag("return_faces", return_faces)
    with np.load(files("lmm_jax") / "data" / "spot.npz") as data:
        points = np.asarray(data["points"], dtype=np.float64)
        if not return_faces:
            return points
        return (
            points,
            data["faces"].astype(np.int64),
            float(data["mesh_area"]),
            float(data["mesh_volume"]),
        )
