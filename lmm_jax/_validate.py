"""Input checks shared by the host construction and the JAX kernels.

Every check raises ``TypeError`` (wrong kind of object or dtype) or ``ValueError`` (wrong shape
or value) with a message that names the argument and says how to fix it.
"""

from __future__ import annotations

import numbers
import operator

import jax
import jax.numpy as jnp
import numpy as np


def _first_bad(mask: np.ndarray, limit: int = 5) -> str:
    bad = np.flatnonzero(mask)
    shown = ", ".join(str(int(b)) for b in bad[:limit])
    return shown + (", ..." if bad.size > limit else "")


def check_dtype(name: str, dtype: np.dtype, *, allow_int: bool) -> None:
    """Reject complex, boolean and non-numeric dtypes (and integers unless ``allow_int``)."""
    dtype = np.dtype(dtype)
    if np.issubdtype(dtype, np.complexfloating):
        raise TypeError(f"{name} must be real, got complex dtype {dtype}; pass the real part")
    if dtype == np.bool_ or not np.issubdtype(dtype, np.number):
        raise TypeError(
            f"{name} must be a real numeric array (float32 or float64), got dtype {dtype}"
        )
    if not allow_int and not np.issubdtype(dtype, np.floating):
        raise TypeError(
            f"{name} must be floating (float32 or float64) to be differentiated, got {dtype}; "
            f"cast it, e.g. {name}.astype(np.float64)"
        )


def host_points(points, caller: str = "build_rings") -> np.ndarray:
    """Validate a point cloud given to the host function ``caller``; returns float64
    ``(N, n)``."""
    if isinstance(points, jax.core.Tracer):
        then = (
            "pass the resulting Rings into the traced function"
            if caller == "build_rings"
            else "on concrete points (it is not differentiable)"
        )
        raise TypeError(
            f"{caller} runs on the host and cannot be traced: call it outside jax.jit / "
            f"jax.grad and {then}"
        )
    try:
        arr = np.asarray(points)
    except Exception as err:  # pragma: no cover - exotic inputs
        raise TypeError(f"points must be an array of shape (N, n), got {type(points)}") from err
    check_dtype("points", arr.dtype, allow_int=True)
    if arr.ndim != 2:
        raise ValueError(f"points must have shape (N, n) (N points in R^n), got shape {arr.shape}")
    n_pts, dim = arr.shape
    if dim < 2:
        raise ValueError(
            f"points must live in R^n with n >= 2 (a 2-manifold needs two tangent directions), "
            f"got n = {dim}"
        )
    if n_pts < 4:
        raise ValueError(f"points must hold at least 4 points to form a triangle ring, got {n_pts}")
    arr = arr.astype(np.float64, copy=False)
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        raise ValueError(
            f"points contains NaN or infinite coordinates in {np.count_nonzero(~finite)} rows "
            f"(first: {_first_bad(~finite)}); remove or repair those rows"
        )
    return arr


def host_normals(normals, shape: tuple[int, int]) -> np.ndarray:
    """Validate normals given to the host construction; returns float64 ``(N, 3)``."""
    arr = np.asarray(normals)
    check_dtype("normals", arr.dtype, allow_int=True)
    if shape[1] != 3:
        raise ValueError(
            f"normals define a tangent plane only in R^3, but points are in R^{shape[1]}; "
            "leave normals=None to estimate the planes by PCA"
        )
    if arr.shape != shape:
        raise ValueError(f"normals must have the points' shape {shape}, got {arr.shape}")
    arr = arr.astype(np.float64, copy=False)
    # Their length is ignored, so they are scaled by a power of two first: the lengths of
    # normals of 1e-300 or 1e300 underflowed or overflowed, and they were called zero or
    # infinite.
    big = np.max(np.abs(arr), initial=0.0, where=np.isfinite(arr))
    if big > 0:
        arr = np.ldexp(arr, -int(np.frexp(big)[1]))
    length = np.linalg.norm(arr, axis=1)
    bad = ~np.isfinite(length) | (
        length <= 1e-12 * np.max(length, initial=0.0, where=np.isfinite(length))
    )
    if bad.any():
        raise ValueError(
            f"normals has {np.count_nonzero(bad)} rows that are zero, NaN or infinite, or "
            f"shorter than 1e-12 of the longest (first: {_first_bad(bad)}); give every point "
            "a finite nonzero normal"
        )
    return arr


def flag(name: str, value) -> bool:
    """A boolean option: ``True`` or ``False`` (NumPy's too, and 0-d boolean arrays). Anything
    else is refused, since a string such as ``"False"`` is truthy and would silently choose the
    other branch."""
    if isinstance(value, np.ndarray) and value.shape == () and value.dtype == np.bool_:
        value = value[()]
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r} ({type(value).__name__})")
    return bool(value)


def real(name: str, value):
    """A real scalar argument: a Python or NumPy number, a 0-d array, or a traced scalar
    (returned as is). Booleans, strings, complex numbers and sequences are refused."""
    if isinstance(value, jax.core.Tracer):  # an integer too, as it is when concrete
        kind = jnp.issubdtype(value.dtype, jnp.floating) or jnp.issubdtype(value.dtype, jnp.integer)
        if value.shape != () or not kind:
            raise TypeError(f"{name} must be a real scalar, got {value.dtype}{value.shape}")
        return value
    arr = np.asarray(value) if isinstance(value, (numbers.Number, np.ndarray, jax.Array)) else None
    if arr is None or arr.shape != () or arr.dtype.kind not in "fiu":
        raise TypeError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    return float(arr)


def integer(name: str, value, low: int, high: int) -> int:
    """An integer argument in ``[low, high]``: a Python or NumPy integer, or a 0-d integer
    array (NumPy's or a concrete JAX array's)."""
    try:
        if isinstance(value, bool) or np.dtype(getattr(value, "dtype", "i1")).kind == "b":
            raise TypeError
        value = operator.index(value)  # integers and 0-d integer arrays, not 2.0 or "2"
    except Exception:  # noqa: BLE001 - a traced value raises JAX's own error here
        static = (
            " known before tracing (a Python int: under jit, a static argument)"
            if isinstance(value, jax.core.Tracer)
            else ""
        )
        raise TypeError(
            f"{name} must be an integer{static}, got {value!r} ({type(value).__name__})"
        ) from None
    if not low <= value <= high:
        raise ValueError(f"{name} must be in [{low}, {high}], got {value}")
    return value


_KERNEL_RANGE = {"float64": (1e-70, 1e76), "float32": (1e-15, 1e18)}  # of max |coordinate|


def check_rings(rings) -> None:
    """A :class:`Rings`, or a TypeError that says where to get one."""
    from ._rings import Rings  # here: _rings imports this module

    if not isinstance(rings, Rings):
        raise TypeError(
            f"rings must be the Rings of lmm_jax.build_rings(points), got {type(rings).__name__}"
        )


def check_shape(points, rings) -> None:
    """``rings`` a :class:`Rings` built for a cloud of the shape of ``points``."""
    check_rings(rings)
    expected = (rings.n_points, rings.dim)
    if tuple(points.shape) != expected:
        raise ValueError(
            f"points has shape {tuple(points.shape)} but rings were built for a cloud of shape "
            f"{expected}; rebuild them with lmm_jax.build_rings(points)"
        )


def kernel_points(points, rings, ranges=None, label: str = "the {dtype} kernels'"):
    """Validate ``points`` against ``rings`` in a JAX kernel; returns a floating JAX array.

    Shape and dtype are checked always (they are static under ``jit``); finiteness and the
    magnitude only when the values are concrete, since a traced value cannot be inspected.
    ``ranges`` narrows ``_KERNEL_RANGE`` for a kernel that needs it (named by ``label``).
    """
    from ._rings import Rings  # here: see check_rings

    if isinstance(points, Rings):
        raise TypeError("points come first: call f(points, rings), not f(rings, points)")
    if not hasattr(points, "shape") or not hasattr(points, "dtype"):
        points = np.asarray(points)
    check_dtype("points", points.dtype, allow_int=False)
    points = native(points)
    if isinstance(points, np.ndarray):
        # As JAX will compute: float64 NumPy points are float32 with x64 off, and checked as
        # float64 they passed ranges whose float32 results were inf, 0 or NaN.
        points = points.astype(jax.dtypes.canonicalize_dtype(points.dtype), copy=False)
    if points.dtype not in (np.float32, np.float64):
        # float16 would be computed in float16 (and its eps marks good triangles degenerate);
        # long double is no JAX type.
        raise TypeError(
            f"points must be float32 or float64 in the kernels, got {points.dtype}; cast it, "
            "e.g. points.astype(np.float64)"
        )
    check_shape(points, rings)
    value = concrete(points)  # (B, N, n) for a vmapped batch
    big = None if value is None else _magnitude(value)
    if big is not None and not np.isfinite(big):
        rows = _bad_rows(np.asarray(value).reshape(-1, *points.shape[1:]))
        raise ValueError(
            "points contains NaN or infinite coordinates (rows "
            f"{_first_bad(rows.reshape(-1, points.shape[0]).any(axis=0))}); the operators need "
            "finite coordinates"
        )
    # The kernels form products of four coordinates (the Gram determinant); float64 is not
    # rescaled (see _geometry._parts), so beyond these its areas came out inf or exactly 0.
    # float32 is rescaled, but areas and distances still leave its range: on a sphere of
    # radius 1e19 distances were 7% off and at 1e20 inf, at 1e-18 rings lost their area.
    low, high = (ranges or _KERNEL_RANGE)[np.dtype(points.dtype).name]
    if big is not None and not (big == 0 or low <= big <= high):
        raise ValueError(
            f"points has coordinates of magnitude up to {big:.3g}, outside "
            f"{label.format(dtype=points.dtype)} range (about {low:.0e} .. {high:.0e}); "
            f"rescale the cloud, e.g. points / {big:.3g} (the rings do not depend on scale), "
            "and scale the results back"
        )
    if big is not None and not isinstance(rings.triangles, jax.core.Tracer):
        for cloud in np.asarray(value).reshape((-1,) + points.shape):  # each of a batch
            check_match(cloud, rings)
    # device_put moves a host array without compiling a conversion kernel (jnp.asarray does).
    return jax.device_put(points) if isinstance(points, np.ndarray) else jnp.asarray(points)


_MATCH_POINTS = 50  # clouds this large are checked by check_match
_MATCH_ROWS = 256  # rings sampled
_MATCH_RATIO = 0.25  # median ring edge over the cloud's extent beyond which rings mismatch


def check_match(points, rings) -> None:
    """Refuse concrete ``points`` that the ``rings`` (of the same shape) were clearly not built
    for: reordered, or another cloud. Their ring edges then join random points, as long as
    the cloud is wide: the median of those of 256 evenly spread rings was 31-50% of the
    rows' bounding box diagonal on a dozen permuted clouds (42 to 2930 points, R^3 and R^4),
    against at most 17% for the clouds themselves (an icosphere of 42 points; 2% for spot).
    Moved points (shape optimisation, scaling, rotation) keep short edges and pass; a few
    swapped points are not detected. Costs a gather of 256 rows (zero-copy on the CPU)."""
    if rings.n_points < _MATCH_POINTS:
        return
    p = np.asarray(points)
    rows = np.linspace(0, rings.n_points - 1, _MATCH_ROWS).astype(np.int64)
    # The extent of the rows, in any order of the points spread over the cloud (of all
    # points it took 7 ms at 100k points, against 0.3 ms for the rest).
    extent = float(np.linalg.norm(np.ptp(p[rows], axis=0)))
    if extent == 0:
        return
    tri = np.asarray(rings.triangles)[rows]
    edges = np.linalg.norm(p[tri[..., 1]] - p[tri[..., 0]], axis=-1)[
        np.asarray(rings.triangle_mask)[rows]
    ]
    median = float(np.median(edges)) if edges.size else 0.0
    if median > _MATCH_RATIO * extent:
        raise ValueError(
            f"points do not match rings: their ring edges are {median:.3g} long "
            f"(median), {median / extent:.0%} of the cloud's extent, as between "
            "random points (the rings' own cloud has a few percent); were the points "
            "reordered, or are they another cloud of the same shape? Rebuild the rings with "
            "lmm_jax.build_rings(points)"
        )


def finite_result(name: str, value):
    """``value``, or a ValueError where a concrete one holds inf or NaN: from finite inputs
    that is an overflow, which a result under ``jit`` (not inspected) passes on."""
    big = _magnitude(value)
    if big is not None and not np.isfinite(big):
        raise ValueError(
            f"{name} overflowed to inf or NaN from finite values: rescale its fields (e.g. by "
            "their largest magnitude) and the result back"
        )
    return value


def concrete(a):
    """The values behind ``a``: ``a`` itself, the primal of a ``jax.grad`` / ``jax.jvp`` tracer
    or the stacked values of a ``jax.vmap`` one (batch axis first), found without tracing;
    ``None`` for a value traced by ``jit`` (abstract: it cannot be inspected). The checks on
    values used to stop at any tracer, so that ``jax.grad(area)`` of points that did not match
    the rings gave a gradient 30 times too large, and ``vmap(area)`` an area of 447 for 7.9.
    (The attributes are JAX's own; a tracer without them counts as abstract.)"""
    while isinstance(a, jax.core.Tracer):
        if hasattr(a, "primal"):  # JVP and linearize tracers
            a = a.primal
        elif hasattr(a, "val") and hasattr(a, "batch_dim"):  # vmap
            if a.batch_dim is None:
                a = a.val
            elif isinstance(a.val, jax.core.Tracer):  # vmap of another transformation
                return None
            else:
                return np.moveaxis(np.asarray(a.val), a.batch_dim, 0)
        else:
            return None
    return a


def _magnitude(a) -> float | None:
    """``max |a|`` of a concrete array (NaN if it holds NaN), ``None`` if ``a`` is traced
    (its values cannot be inspected). One reduction, on the host for NumPy arrays (no device
    kernel to compile)."""
    a = concrete(a)
    if a is None:
        return None
    if a.size == 0:
        return 0.0
    if isinstance(a, np.ndarray):
        return float(np.max(np.abs(a)))
    big = jnp.max(jnp.abs(a))
    if isinstance(big, jax.core.Tracer):  # a constant of a function being traced
        return None
    return float(big)


def _bad_rows(a) -> np.ndarray:
    return ~np.isfinite(np.asarray(a)).reshape(a.shape[0], -1).all(axis=1)


def native(a):
    """``a`` in native byte order: JAX takes no other (big-endian arrays come from files)."""
    if isinstance(a, np.ndarray) and not a.dtype.isnative:
        return a.astype(a.dtype.newbyteorder("="))
    return a


def point_field(name: str, values, n_points: int, dtype, *, finite: bool = True):
    """A per-point field ``(N, ...)``, cast to the points' floating dtype (float32 points make a
    float64 field float32); with ``finite`` (where a NaN would give a finite wrong answer, e.g.
    a solve) concrete NaN/inf refused."""
    if not hasattr(values, "shape") or not hasattr(values, "dtype"):
        values = np.asarray(values)
    check_dtype(name, values.dtype, allow_int=True)
    if values.ndim == 0 or values.shape[0] != n_points:
        raise ValueError(
            f"{name} must have one value per point, shape ({n_points}, ...), got {values.shape}"
        )
    # Host data cost no device sync to inspect, so their range is checked even when NaN may
    # pass (a product): the cast to float32 would make a finite value inf.
    host = isinstance(values, np.ndarray) and values.dtype.kind == "f"
    big = _magnitude(native(values)) if finite or host else None
    if finite and big is not None and not np.isfinite(big):
        bad = _bad_rows(values)
        raise ValueError(
            f"{name} contains NaN or infinite values at {np.count_nonzero(bad)} points "
            f"(first: {_first_bad(bad)}); give every point a finite value"
        )
    target = jnp.result_type(dtype, jnp.float32)
    largest = float(jnp.finfo(target).max)
    if big is not None and big > largest:  # the cast would make it inf
        raise ValueError(
            f"{name} has values of magnitude up to {big:.3g}, beyond the points' dtype "
            f"{np.dtype(target).name} (at most {largest:.3g}); rescale the field (the "
            "operators are linear in it), or use float64 points"
        )
    return jnp.asarray(values, dtype=target)


def nan_unless_finite(x, *data):
    """``x``, or NaN if the problem's ``data`` (pytrees) hold a NaN or inf: for solvers that
    would give a finite wrong answer on NaN data that were traced (so not checked on entry),
    such as CG (it stops at once on a NaN residual and returns its start) or a dense ``eigh``
    (finite eigenvalues beside NaN ones). Checked once per solve, not per step."""
    leaves = [a for a in jax.tree_util.tree_leaves(data) if jnp.issubdtype(a.dtype, jnp.inexact)]
    ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in leaves]))  # not the index arrays
    return jax.tree_util.tree_map(lambda y: jnp.where(ok, y, jnp.nan), x)
