"""The ``lmm-jax`` command: a built-in demo, and ring statistics, spectra and geodesic
distances of point clouds read from files.

Results go to stdout; progress lines (with timings) and warnings go to stderr, so the output can
be piped. Bad input (a missing or unreadable file, an unknown format, an option out of range,
anything the library rejects with ``ValueError``/``TypeError``) prints ``lmm-jax: error: ...``
and exits with status 2; a computation that fails (``RuntimeError``, e.g. an eigensolver that
did not converge) exits with 1; a closed pipe on stdout (``| head``) ends it quietly with 141.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # only for annotations: importing lmm_jax (and JAX) is slow, see main()
    from ._rings import Rings

_LABEL = 16  # width of the label column of the printed reports
_CACHE_BYTES = 256 * 2**20  # size of the compilation cache folder that starts a trim (--cache)


# --------------------------------------------------------------------------------------------
# Progress and output helpers


class _Progress:
    """Progress lines on stderr: ``lmm-jax: building rings ... 362 points, 0.12 s``."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.open_line = False  # a step has printed its label and not yet its timing

    @contextlib.contextmanager
    def step(self, label: str) -> Iterator[dict[str, str]]:
        """Time the enclosed block; a ``note`` set in the yielded dict is printed with it."""
        info: dict[str, str] = {}
        if not self.quiet:
            print(f"lmm-jax: {label} ...", end="", file=sys.stderr, flush=True)
            self.open_line = True
        start = time.perf_counter()
        try:
            yield info
        except BaseException:
            self.end_line(" failed")
            raise
        note = info.get("note")
        timing = f"{note + ', ' if note else ''}{time.perf_counter() - start:.2f} s"
        if self.open_line:
            self.end_line(f" {timing}")
        elif not self.quiet:  # a warning broke the line: repeat the label with the timing
            print(f"lmm-jax: {label}: done, {timing}", file=sys.stderr, flush=True)

    def end_line(self, text: str = "") -> None:
        """Finish a step's line (before a warning, an error or the step's timing)."""
        if self.open_line:
            print(text, file=sys.stderr, flush=True)
            self.open_line = False

    def say(self, text: str) -> None:
        """A one-off progress line (e.g. a file written)."""
        if not self.quiet:
            self.end_line()
            print(f"lmm-jax: {text}", file=sys.stderr, flush=True)


def _row(label: str, text: str) -> None:
    print(f"{label:{_LABEL - 1}s} {text}")


def _check_out(
    path: str | None, allowed: tuple[str, ...], option: str, source: str | None = None
) -> None:
    """Reject an output file the command could not write (or should not: the input file
    ``source``), before any long computation."""
    if path is None:
        return
    if source is not None and Path(path).resolve() == Path(source).resolve():
        raise ValueError(f"{option} {path} is the input file; name another file")
    suffix = Path(path).suffix.lower()
    if suffix not in allowed:
        raise ValueError(
            f"{option} {path}: unknown output format {suffix or '(no extension)'!r}; use "
            + " or ".join(allowed)
        )
    parent = Path(path).parent
    if not parent.is_dir():
        raise FileNotFoundError(f"{option} {path}: directory {parent} does not exist")
    if Path(path).is_dir():
        raise IsADirectoryError(f"{option} {path}: is a directory; name a file in it")
    if not os.access(parent, os.W_OK):
        raise PermissionError(f"{option} {path}: directory {parent} is not writable")


def _check_plot(path: str | None) -> None:
    """Check matplotlib is there and knows the picture's format, before computing anything."""
    if path is None:
        return
    try:
        from matplotlib.backend_bases import FigureCanvasBase
    except ImportError as err:
        raise ImportError(
            'plotting needs the optional dependency matplotlib: pip install "lmm-jax[plot]"'
        ) from err
    # PGF needs a LaTeX installation, which failed only after the whole computation.
    formats = set(FigureCanvasBase.get_supported_filetypes()) - {"pgf"}
    _check_out(path, tuple("." + ext for ext in sorted(formats)), "--plot")


@contextlib.contextmanager
def _writing(option: str, path: str) -> Iterator[None]:
    """Name the file in a write error (a full disk's alone does not)."""
    try:
        yield
    except OSError as err:
        raise OSError(f"{option} {path}: cannot write it ({err.strerror or err})") from err


def _write_table(path: str, header: str, index: np.ndarray, values: np.ndarray) -> None:
    """A two-column CSV ``index,value``: integers, then floats to full double precision."""
    table = np.column_stack([index, values])
    np.savetxt(path, table, fmt=["%d", "%.17g"], delimiter=",", header=header, comments="")


# --------------------------------------------------------------------------------------------
# Plots (matplotlib is imported only here: it is optional and slow to import)


def _plot_fields(
    path: str,
    points: np.ndarray,
    panels: list[tuple[str, np.ndarray, str]],
    title: str,
    marks: np.ndarray | None = None,
) -> None:
    """Scatter the points, one panel per field, coloured by its values.

    Args:
        path: the picture; its format follows the extension.
        points: ``(N, n)``. In R^2 the panels are flat, in R^3 3-D; beyond R^3 the points are
            shown on their first three principal axes (a projection, said in the title).
        panels: ``(title, values (N,), kind)``; kind ``"signed"`` (a diverging map centred on
            zero, for eigenfunctions) or ``"positive"`` (for distances). Non-finite values
            (unreachable points) are drawn in grey.
        title: the figure's title.
        marks: indices of points to mark on the ``"positive"`` panels (distance sources).
    """
    from matplotlib.figure import Figure

    pts = np.asarray(points, dtype=np.float64)
    n_pts, dim = pts.shape
    if dim > 3:
        centred = pts - pts.mean(axis=0)
        axes3 = np.linalg.svd(centred, full_matrices=False)[2][:3]
        pts = centred @ axes3.T
        title += f" (R^{dim} shown on its first 3 principal axes)"
    flat = pts.shape[1] == 2
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig = Figure(figsize=(4.2 * cols, 4.0 * rows + 0.4))
    fig.suptitle(title)
    size = float(np.clip(3000.0 / n_pts, 0.3, 20.0))  # dots shrink as the cloud grows
    for slot, (name, values, kind) in enumerate(panels):
        ax = fig.add_subplot(rows, cols, slot + 1, **({} if flat else {"projection": "3d"}))
        values = np.asarray(values, dtype=np.float64)
        good = np.isfinite(values)
        if kind == "signed":
            top = float(np.abs(values[good]).max()) if good.any() else 1.0
            style = {"cmap": "RdBu_r", "vmin": -top, "vmax": top}
        else:
            style = {"cmap": "viridis"}
        coords = pts.T
        if (~good).any():
            ax.scatter(*coords[:, ~good], c="lightgrey", s=size, linewidths=0)
        art = ax.scatter(*coords[:, good], c=values[good], s=size, linewidths=0, **style)
        if marks is not None and len(marks) and kind == "positive":  # sources of a distance
            ax.scatter(*coords[:, marks], c="red", s=40, marker="*", linewidths=0)
        fig.colorbar(art, ax=ax, shrink=0.7)
        ax.set_title(name)
        if flat:
            ax.set_aspect("equal")
        else:
            ax.set_box_aspect(tuple(np.ptp(pts, axis=0) + 1e-12), zoom=1.3)
            ax.set_axis_off()
    with _writing("--plot", path):
        fig.savefig(path, dpi=100)


# --------------------------------------------------------------------------------------------
# Shared steps


def _dtype(args: argparse.Namespace) -> type:
    return np.float64 if args.x64 else np.float32


def _build(
    points: np.ndarray, args: argparse.Namespace, progress: _Progress, normals=None
) -> Rings:
    import lmm_jax as lmm

    n_pts = points.shape[0]
    k = args.neighbors
    # Checked here as well as in build_rings so that the message names the option.
    if k is not None and not 3 <= k <= n_pts - 1:
        raise ValueError(
            f"--neighbors {k} is out of range: it must be in [3, N - 1] = [3, {n_pts - 1}] "
            f"for this cloud of N = {n_pts} points"
        )
    with progress.step("building rings" + (f" with K = {k}" if k else " (adaptive K)")) as step:
        rings = lmm.build_rings(
            points,
            k,
            normals=normals,
            separate_gaps=args.gap_pass,
            allow_isolated=args.allow_isolated,
        )
        stats = rings.stats()
        step["note"] = f"K {stats['k_min']}..{stats['k_max']}, {stats['boundary']} open"
    return rings


def _load(
    args: argparse.Namespace,
    progress: _Progress,
    check: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, Rings]:
    """Read the file named on the command line and build its rings.

    ``check(N)`` validates options that depend on the number of points, before the rings are
    built, so that a bad option fails fast.
    """
    from ._io import TEXT_FORMATS, read_cloud

    with progress.step(f"reading {args.file}") as step:
        table, file_normals = read_cloud(args.file)
        step["note"] = f"{table.shape[0]} points in R^{table.shape[1]}"
        if file_normals is not None and args.normals is None:
            step["note"] += ", with normals (used for the tangent planes; --normals pca: not)"

    width = table.shape[1]

    def columns(option: str, chosen: list[int]) -> list[int]:
        bad = [c for c in chosen if not -width <= c < width]
        if bad:
            raise ValueError(f"{option} {bad[0]} is out of range: {args.file} has {width} columns")
        chosen = [c % width for c in chosen]
        twice = sorted({c for c in chosen if chosen.count(c) > 1})
        if twice:
            raise ValueError(f"{option} names column {twice[0]} twice")
        return chosen

    normals = None if args.normals == "pca" else file_normals  # a PLY file's own, or none
    normal_cols = []
    if isinstance(args.normals, list):
        if Path(args.file).suffix.lower() == ".ply":
            raise ValueError(
                "--normals takes columns of a text table; a PLY file's normals are its vertex "
                "properties nx, ny, nz, used when it has them (--normals pca: PCA planes)"
            )
        normal_cols = columns("--normals", args.normals)
    if args.columns is not None:
        coord_cols = columns("--columns", args.columns)
        shared = sorted(set(coord_cols) & set(normal_cols))
        if shared:
            raise ValueError(f"--columns and --normals both name column {shared[0]}")
    else:  # all columns, less those of the normals
        coord_cols = [c for c in range(width) if c not in normal_cols]
        if normal_cols and len(coord_cols) < 2:
            raise ValueError(
                f"--normals takes {len(normal_cols)} of the file's {width} columns, which leaves "
                f"{len(coord_cols)} for the coordinates (at least 2 needed); name them with "
                "--columns"
            )
    if normal_cols and len(coord_cols) != 3:
        raise ValueError(
            f"--normals needs coordinates in R^3, but the coordinates are columns "
            f"{','.join(map(str, coord_cols))} (R^{len(coord_cols)}): name three with --columns"
        )
    if (
        len(coord_cols) > 3
        and args.columns is None
        and Path(args.file).suffix.lower() in TEXT_FORMATS
    ):
        # Text exports often carry normals, colours or labels after x, y, z.
        warnings.warn(
            f"all {len(coord_cols)} columns of {args.file} are read as coordinates (a cloud "
            f"in R^{len(coord_cols)}); if some are normals, colours or labels, pick the "
            "coordinates with --columns (e.g. --columns 0,1,2) and normals with --normals",
            stacklevel=2,
        )
    points = np.ascontiguousarray(table[:, coord_cols], dtype=_dtype(args))
    if normal_cols:
        normals = table[:, normal_cols]
    elif normals is not None and args.columns is not None:  # a PLY file's, in x, y, z order
        if len(coord_cols) != 3:
            raise ValueError(
                f"--columns keeps {len(coord_cols)} of the coordinates, but {args.file}'s "
                "normals are in R^3; keep all three, or add --normals pca"
            )
        normals = normals[:, coord_cols]  # reordered with the coordinates
    if check is not None:
        check(points.shape[0])
    return points, _build(points, args, progress, normals)


def _check_count(count: int, n_pts: int, method: str = "auto") -> None:
    from ._spectrum import _DENSE_MAX

    if method == "auto":  # as lmm.eigs resolves it
        method = "dense" if n_pts <= _DENSE_MAX else "sparse"
    high = n_pts - 2 if method == "sparse" else n_pts - 1  # ARPACK needs k < N - 1
    if not 1 <= count <= high:
        bound = "N - 2" if method == "sparse" else "N - 1"
        raise ValueError(
            f"-k {count} is out of range: the number of eigenpairs must be in [1, {bound}] = "
            f"[1, {high}] for this cloud of N = {n_pts} points"
            + (
                f" with --method sparse (auto picks it above {_DENSE_MAX} points; "
                "--method dense allows N - 1)"
                if method == "sparse"
                else ""
            )
        )


def _eigs(
    points: np.ndarray, rings: Rings, count: int, progress: _Progress, **options: Any
) -> tuple[np.ndarray, np.ndarray]:
    import lmm_jax as lmm

    _check_count(count, points.shape[0])
    with progress.step(f"solving for {count} eigenpairs"):
        values, vectors = lmm.eigs(points, rings, count, **options)
        values, vectors = np.asarray(values), np.asarray(vectors)  # waits for the solve
    return values, vectors


def _eigen_panels(values: np.ndarray, vectors: np.ndarray) -> list[tuple[str, np.ndarray, str]]:
    """Up to six eigenfunctions, from the first non-constant one (index 1) when there is one."""
    first = 1 if len(values) > 1 else 0
    return [
        (f"eigenfunction {i}, lambda = {values[i]:.4g}", vectors[:, i], "signed")
        for i in range(first, min(len(values), first + 6))
    ]


# --------------------------------------------------------------------------------------------
# Subcommands


def _demo(args: argparse.Namespace, progress: _Progress) -> int:
    import jax

    import lmm_jax as lmm

    _check_plot(args.plot)
    print(f"lmm-jax {lmm.__version__} demo: the paper's geodesic sphere (nu={args.nu})")
    points = np.asarray(lmm.icosphere(args.nu), dtype=_dtype(args))
    rings = _build(points, args, progress)
    exact_a, exact_v = 4 * np.pi, 4 * np.pi / 3
    with progress.step("area and volume"):
        rows = [("area", float(lmm.area(points, rings)), exact_a)]
        if rings.closed:  # with a small --neighbors some rings may stay open
            rows += [
                ("volume", float(lmm.volume(points, rings)), exact_v),
                ("volume, eq. 20", float(lmm.volume(points, rings, method="pca")), exact_v),
            ]
    print(f"points          {points.shape[0]} in R^{points.shape[1]}")
    for name, value, exact in rows:
        print(f"{name:15s} {value:.6f}  exact {exact:.6f}  error {abs(value / exact - 1):.3%}")
    if not rings.closed:
        _row("volume", f"not computed: {rings.n_boundary} rings are open (raise --neighbors)")
    stats = rings.stats()
    print("rings           " + ", ".join(f"{k}={v:.4g}" for k, v in stats.items()))
    values, vectors = _eigs(points, rings, 16, progress)
    exact = np.repeat([0, 2, 6, 12], [1, 3, 5, 7])
    print("eigenvalues     " + " ".join(f"{v:.4f}" for v in values))
    print("exact l(l+1)    " + " ".join(f"{v:.4f}" for v in exact))
    with progress.step("area gradient"):
        grad = np.asarray(jax.grad(lmm.area)(jax.numpy.asarray(points), rings))
    radial = np.einsum("ij,ij->i", grad, points).mean()
    ideal = 8 * np.pi / len(points)  # d area = 8 pi r dr spread over N points
    print(f"d area / d p    mean radial part {radial:.6f}  (8 pi / N = {ideal:.6f})")
    pole = int(np.argmax(points[:, 2]))
    with progress.step("geodesic distance from the north pole"):
        dist = np.asarray(lmm.distance(points, rings, pole))
    # On the unit sphere the geodesic distance is the angle between the two points.
    exact_d = np.arccos(np.clip(points @ points[pole], -1.0, 1.0))
    far = int(np.argmax(dist))
    print(
        f"distance        {dist[far]:.6f}  exact {exact_d[far]:.6f}  error "
        f"{abs(dist[far] / exact_d[far] - 1):.3%}  (pole to pole; largest error over all points "
        f"{np.abs(dist - exact_d).max():.4f})"
    )
    if args.plot:
        with progress.step(f"plotting {args.plot}"):
            _plot_fields(
                args.plot,
                points,
                _eigen_panels(values, vectors)[:5] + [("distance from the pole", dist, "positive")],
                f"Eigenfunctions and geodesic distance, geodesic sphere, {len(points)} points",
                marks=np.array([pole]),
            )
    return 0


def _info(args: argparse.Namespace, progress: _Progress) -> int:
    from scipy.spatial import cKDTree

    import lmm_jax as lmm

    points, rings = _load(args, progress)
    with progress.step("area"):  # first: a cloud the kernels refuse fails before any report
        area = float(lmm.area(points, rings))
    n_pts, dim = points.shape
    _row("file", str(args.file))
    _row("points", f"{n_pts} in R^{dim} ({np.dtype(points.dtype).name})")
    low, high = points.min(axis=0), points.max(axis=0)
    _row("extent", " x ".join(f"[{a:.4g}, {b:.4g}]" for a, b in zip(low, high, strict=True)))
    # The median distance to the nearest other point: the sampling's scale.
    spacing = float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))
    _row("spacing", f"{spacing:.4g} (median nearest-neighbour distance)")
    stats = rings.stats()
    _row("rings", ", ".join(f"{k}={v:.4g}" for k, v in stats.items()))
    repairs = np.asarray(rings.repairs)
    flags = [
        ("ties", lmm.REPAIR_TIE),
        ("uncertified", lmm.REPAIR_UNCERTIFIED),
        ("orientation", lmm.REPAIR_ORIENTATION),
        ("on_normal", lmm.REPAIR_ON_NORMAL),
        ("pca_frame", lmm.REPAIR_PCA_FRAME),
        ("facing", lmm.REPAIR_FACING),
        ("ray_parity", lmm.REPAIR_RAY_PARITY),
        ("neighbor_frame", lmm.REPAIR_NEIGHBOR_FRAME),
    ]
    _row(
        "repairs",
        ", ".join(f"{name}={np.count_nonzero(repairs & flag)}" for name, flag in flags)
        + " (points with each flag)",
    )
    _row(
        "boundary",
        f"{rings.n_boundary} open rings"
        + (" (closed surface)" if rings.closed else " (a boundary, or rings that failed)"),
    )
    _row("components", str(rings.n_components))
    _row("area", f"{area:.10g}")
    if dim != 3:
        _row("volume", f"not computed: the points are in R^{dim}, volume needs R^3")
    elif not rings.closed:
        _row(
            "volume",
            f"not computed: {rings.n_boundary} rings are open, the surface is not closed",
        )
    else:
        with progress.step("volume"):
            volume = float(lmm.volume(points, rings))
        _row("volume", f"{volume:.10g}")
    return 0


def _spectrum(args: argparse.Namespace, progress: _Progress) -> int:
    _check_out(args.out, (".npz", ".csv"), "--out", args.file)
    _check_plot(args.plot)
    points, rings = _load(
        args, progress, lambda n_pts: _check_count(args.count, n_pts, args.method)
    )
    values, vectors = _eigs(
        points,
        rings,
        args.count,
        progress,
        lumped=args.mass == "lumped",
        symmetrize=args.symmetrize,
        method=args.method,
    )
    print(f"# {len(values)} smallest eigenvalues of S v = lambda M v, {len(points)} points")
    print("# index eigenvalue")
    for i, value in enumerate(values):
        print(f"{i:7d} {value:.10g}")
    if args.out:
        arrays = dict(eigenvalues=values, eigenvectors=vectors, points=points)
        _save(args.out, progress, arrays, "index,eigenvalue", values)
    if args.plot:
        with progress.step(f"plotting {args.plot}"):
            _plot_fields(
                args.plot,
                points,
                _eigen_panels(values, vectors),
                f"Laplace-Beltrami eigenfunctions of {Path(args.file).name}",
            )
    return 0


def _save(path: str, progress: _Progress, arrays: dict, header: str, values) -> None:
    """``--out``: all ``arrays`` to .npz, or one row per value (``header``) to .csv."""
    with _writing("--out", path):
        if Path(path).suffix.lower() == ".npz":
            with open(path, "wb") as file:  # np.savez would append ".npz" to "out.NPZ"
                np.savez(file, **arrays)
        else:
            _write_table(path, header, np.arange(len(values)), values)
    progress.say(f"wrote {path}")


def _check_sources(sources: list[int], n_pts: int) -> None:
    bad = [i for i in sources if not 0 <= i < n_pts]
    if bad:
        raise ValueError(
            f"--source {bad[0]} is out of range: point indices are 0 .. {n_pts - 1} for this "
            f"cloud of {n_pts} points"
        )


def _distance(args: argparse.Namespace, progress: _Progress) -> int:
    import lmm_jax as lmm

    _check_out(args.out, (".npz", ".csv"), "--out", args.file)
    _check_plot(args.plot)
    sources = sorted(set(args.source))
    points, rings = _load(args, progress, lambda n_pts: _check_sources(sources, n_pts))
    label = f"source{'s' if len(sources) > 1 else ''}"
    with progress.step(f"geodesic distance from {len(sources)} {label}"):
        dist = np.asarray(lmm.distance(points, rings, sources, method=args.method))
    reached = np.isfinite(dist)
    _row(label, ", ".join(map(str, sources)))
    _row(
        "distance",
        f"min {dist[reached].min():.10g}  mean {dist[reached].mean():.10g}  "
        f"max {dist[reached].max():.10g}",
    )
    far = int(np.flatnonzero(reached)[np.argmax(dist[reached])])
    coords = ", ".join(f"{x:.6g}" for x in points[far])
    _row("farthest", f"point {far} at distance {dist[far]:.10g}, ({coords})")
    if not reached.all():
        # inf: no ring path from any source (another component of the cloud).
        _row("unreachable", f"{np.count_nonzero(~reached)} points (distance inf)")
    if args.out:
        arrays = dict(distance=dist, points=points, sources=np.asarray(sources))
        _save(args.out, progress, arrays, "index,distance", dist)
    if args.plot:
        with progress.step(f"plotting {args.plot}"):
            _plot_fields(
                args.plot,
                points,
                [(f"distance from {label} {', '.join(map(str, sources[:5]))}", dist, "positive")],
                f"Geodesic distance on {Path(args.file).name}",
                marks=np.asarray(sources),
            )
    return 0


# --------------------------------------------------------------------------------------------
# Command line


def _integer(low: int, what: str, rule: str):
    """An argparse type: an integer of at least ``low`` (``rule`` says so when it is not)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from err
        if value < low:
            raise argparse.ArgumentTypeError(f"{rule}, got {value}")
        return value

    return parse


_positive_int = _integer(1, "a positive integer", "must be a positive integer")
# nu = 1 gives the 12 vertices of the icosahedron: too few for the demo's 16 eigenpairs.
_subdivision = _integer(2, "an integer", "must be at least 2 (nu = 1 gives 12 points)")
_index = _integer(0, "a point index", "point indices start at 0")


def _columns(text: str) -> list[int]:
    try:
        return [int(part) for part in text.split(",")]
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated column numbers like 0,1,2, got {text!r}"
        ) from err


def _normal_columns(text: str) -> list[int] | str:
    return "pca" if text == "pca" else _columns(text)


_FORMATS_HELP = (
    "FILE is a point cloud, one point per row, in R^n (n >= 2): .npy (a 2-D array), .npz "
    "(the array 'points', or the only 2-D one), .xyz/.txt/.csv (numeric columns, whitespace or "
    "comma separated, '#' comments, an optional header line), the vertices of a .ply file "
    "(ASCII or binary: x, y, z and, where it has them, the normals nx, ny, nz), or of a mesh in "
    ".obj or .off."
)


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors on one line like the others (it prints the usage first)."""

    def error(self, message: str):
        self.exit(2, f"lmm-jax: error: {message} (see '{self.prog} --help')\n")


class _Formatter(argparse.HelpFormatter):
    """Wraps descriptions like argparse does, but keeps their paragraphs (blank lines)."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return "\n\n".join(
            super(_Formatter, self)._fill_text(part, width, indent) for part in text.split("\n\n")
        )


def _parser() -> argparse.ArgumentParser:
    formatter = _Formatter
    parser = _Parser(
        prog="lmm-jax",
        description="The local mesh method (Lai, Liang, Zhao) on point clouds, in JAX: "
        "area, volume, Laplace-Beltrami spectra and geodesic distances of a raw point cloud.",
        epilog="Run 'lmm-jax COMMAND --help' for the options of each command. Results go to "
        "stdout, progress lines to stderr. Exit status: 0 done, 2 bad input or options, "
        "1 a computation failed.",
        formatter_class=formatter,
    )

    common = argparse.ArgumentParser(add_help=False)
    group = common.add_argument_group("ring and precision options")
    group.add_argument(
        "--neighbors",
        type=_positive_int,
        default=None,
        metavar="K",
        help="use exactly K nearest neighbours per point to build the rings (the paper's fixed "
        "K, 3 <= K < N); default: adaptive, from 12 doubling where a ring is open or not "
        "certain, up to 96",
    )
    group.add_argument(
        "--gap-pass",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="without --normals, in R^3: rebuild the rings that reach a point facing them "
        "across the outside (the other face of a gap thinner than the sampling, e.g. touching "
        "feet); --no-gap-pass keeps the first rings (see build_rings(separate_gaps=...))",
    )
    group.add_argument(
        "--allow-isolated",
        action="store_true",
        help="keep outliers, refused by default: points alone or in groups of up to 8, beyond "
        "a gap of more than twice the spacing around them, that no ring but each other's "
        "lists (see build_rings(allow_isolated=...))",
    )
    group.add_argument(
        "--x64",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="compute in float64 (the accuracy the tests and README claim); --no-x64 computes "
        "in float32",
    )
    group.add_argument(
        "--cache",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="keep the compiled JAX kernels on disk, in $XDG_CACHE_HOME/lmm-jax/xla (default "
        "~/.cache/lmm-jax/xla; JAX's own JAX_COMPILATION_CACHE_DIR takes precedence), so that "
        "later runs skip their compilation; --no-cache compiles afresh and writes nothing",
    )
    group.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")

    from_file = argparse.ArgumentParser(add_help=False)
    from_file.add_argument("file", metavar="FILE", help="the point cloud (formats below)")
    from_file.add_argument(
        "--columns",
        type=_columns,
        default=None,
        metavar="I,J,...",
        help="use only these columns of the file as coordinates (0-based), e.g. 0,1,2 for an "
        ".xyz file that also holds normals or colours; default: all columns, less those of "
        "--normals; negative numbers count from the last column, written with '=' "
        "(--columns=-3,-2,-1), as argparse takes a word that starts with '-' for an option",
    )
    from_file.add_argument(
        "--normals",
        type=_normal_columns,
        default=None,
        metavar="I,J,K",
        help="columns of the file that hold normals (e.g. 3,4,5 for x y z nx ny nz), used for "
        "the tangent planes instead of PCA; oriented normals also keep the far face of thin "
        "parts out of the rings (R^3 only); 'pca': PCA planes. Default: a .ply file's vertex "
        "normals (nx ny nz) where it has them, else PCA planes",
    )

    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser(
        "demo",
        parents=[common],
        formatter_class=formatter,
        help="the built-in example: area, volume, rings, eigenvalues, an area gradient, a "
        "geodesic distance",
        description="The paper's geodesic sphere: area and volume against the exact values, "
        "ring statistics, the first 16 Laplace-Beltrami eigenvalues against l(l+1), the "
        "gradient of the area with respect to the points (by jax.grad), and the geodesic "
        "distance from the north pole against the exact angle.",
    )
    demo.add_argument(
        "--nu",
        type=_subdivision,
        default=10,
        help="geodesic sphere subdivision: 10 nu^2 + 2 points (default 10: 1002 points)",
    )
    demo.add_argument(
        "--plot",
        metavar="PNG",
        help="also draw a few eigenfunctions and the distance map on the points to this file",
    )
    demo.set_defaults(run=_demo)

    info = sub.add_parser(
        "info",
        parents=[from_file, common],
        formatter_class=formatter,
        help="points, rings, repairs, boundary, components, area and volume of a cloud",
        description="Read a point cloud, build its rings and report: size and extent, ring "
        "statistics (rings.stats()), how many points needed each repair (ties: a cocircular "
        "tie decided by the global rule; uncertified: a farther point could still change the "
        "ring; orientation: the ring disagrees with a neighbour, a non-orientable or folded "
        "surface; on_normal: a neighbour on the normal line was left out; ray_parity: the "
        "ring's side was decided by ray parity against its neighbours, where rings cross a "
        "thin gap; facing: neighbours whose normals (given, or the rings' own) face away were "
        "left out; with --normals, pca_frame: the ring closed only in the PCA plane; "
        "neighbor_frame: a ring open or not certain in its plane was rebuilt in one from its "
        "neighbours, their ring normals or, at a tip, their directions), open rings, "
        "connected components, the area, and the volume when the surface is closed and in R^3."
        "\n\n" + _FORMATS_HELP,
    )
    info.set_defaults(run=_info)

    spectrum = sub.add_parser(
        "spectrum",
        parents=[from_file, common],
        formatter_class=formatter,
        help="the smallest Laplace-Beltrami eigenvalues (and eigenvectors) of a cloud",
        description="The K smallest eigenpairs of S v = lambda M v (the paper's eq. 26), "
        "ascending; eigenvalues are printed to stdout as 'index value' rows after two '#' "
        "lines. Surfaces with boundary "
        "get the natural (Neumann) condition.\n\n" + _FORMATS_HELP,
    )
    spectrum.add_argument(
        "-k",
        "--count",
        type=_positive_int,
        default=10,
        metavar="K",
        help="number of eigenpairs, 1 <= K < N, and K < N - 1 with the sparse solver (default 10)",
    )
    spectrum.add_argument(
        "--out",
        metavar="FILE",
        help="write the results: .npz (eigenvalues, eigenvectors (N, K), points) or .csv "
        "(index,eigenvalue, one row per eigenvalue)",
    )
    spectrum.add_argument(
        "--plot", metavar="PNG", help="draw up to six eigenfunctions on the points to this file"
    )
    spectrum.add_argument(
        "--mass",
        choices=("lumped", "consistent"),
        default="lumped",
        help="mass matrix: lumped (diagonal, default, the more accurate here) or consistent "
        "(eq. 15, the paper's local-mesh row of Fig. 4)",
    )
    spectrum.add_argument(
        "--symmetrize",
        choices=("elements", "average", "average-raw", "select"),
        default="elements",
        help="stiffness: elements (ring triangles as linear elements counted a third, "
        "positive semi-definite; default), average (eq. 24 without one-sided positive "
        "weights), average-raw (eq. 24 as printed) or select (eq. 25)",
    )
    spectrum.add_argument(
        "--method",
        choices=("auto", "dense", "sparse", "jax-dense"),
        default="auto",
        help="eigensolver: auto (default: SciPy dense up to 500 points, shift-invert sparse "
        "above), dense, sparse, or jax-dense (dense in JAX, for small clouds)",
    )
    spectrum.set_defaults(run=_spectrum)

    distance = sub.add_parser(
        "distance",
        parents=[from_file, common],
        formatter_class=formatter,
        help="the geodesic distance map from one or more source points of a cloud",
        description="The geodesic distance from the source points to every point: the "
        "Eikonal equation (the paper's eq. 27) solved on the rings. Prints the sources, the "
        "minimum, mean and maximum distance and the farthest point; points with no path from "
        "a source (another component) get distance inf.\n\n" + _FORMATS_HELP,
    )
    distance.add_argument(
        "--source",
        type=_index,
        action="append",
        required=True,
        metavar="I",
        help="index of a source point (0-based row of FILE); repeat for several sources",
    )
    distance.add_argument(
        "--method",
        choices=("parallel", "fmm", "sweep"),  # lmm_jax.DISTANCE_METHODS (tested)
        default="parallel",
        help="Eikonal solver of lmm_jax.distance: parallel (the default: the fast iterative "
        "method, parallel updates near the front), fmm (fast marching) or sweep "
        "(Gauss-Seidel sweeps in order of the current estimate)",
    )
    distance.add_argument(
        "--out",
        metavar="FILE",
        help="write the results: .npz (distance, points, sources) or .csv (index,distance, "
        "one row per point)",
    )
    distance.add_argument(
        "--plot", metavar="PNG", help="draw the distance map on the points to this file"
    )
    distance.set_defaults(run=_distance)
    return parser


def _use_compilation_cache(jax) -> None:
    """Turn on JAX's persistent compilation cache for this process, unless the user set one.

    Every run of the command is a new process that would compile the same kernels again: the
    demo took 5.9-8.7 s, and 3.0-3.3 s with the cache filled by an earlier run. Once a process
    has compiled anything, JAX keeps its first cache setting, so this is done only for a
    process of the command's own (:func:`console`), never for a caller's.
    """
    if jax.config.jax_compilation_cache_dir is None:  # else the user's, e.g. from the environment
        base = os.environ.get("XDG_CACHE_HOME", "")
        if not os.path.isabs(base):  # unset, or relative, which the XDG spec says to ignore
            base = os.path.join(os.path.expanduser("~"), ".cache")
        folder = Path(base, "lmm-jax", "xla")
        _trim_cache(folder, _CACHE_BYTES)
        jax.config.update("jax_compilation_cache_dir", str(folder))
    # The kernels compile in 0.01-1 s each, below JAX's default threshold of 1 s (with which
    # a cache named by JAX_COMPILATION_CACHE_DIR kept one kernel of the demo's).
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def _trim_cache(folder: Path, limit: int) -> None:
    """Delete the oldest files of ``folder`` until it holds at most half of ``limit`` bytes,
    if it holds more. (JAX's own size limit needs the ``filelock`` package, not a dependency;
    each cloud size adds about 10 kB per kernel, 0.3 MB for the demo.)"""
    with contextlib.suppress(OSError):  # no folder yet, or not readable: JAX reports that
        stats = {f: f.stat() for f in folder.iterdir() if f.is_file()}
        total = sum(st.st_size for st in stats.values())
        if total <= limit:
            return
        for f in sorted(stats, key=lambda f: stats[f].st_mtime):
            if total <= limit // 2:
                break
            f.unlink(missing_ok=True)
            total -= stats[f].st_size


def main(argv: list[str] | None = None, *, compilation_cache: bool = False) -> int:
    """Run the command line ``lmm-jax ARGS`` (``argv`` defaults to ``sys.argv[1:]``).

    Returns the exit status instead of exiting, so that it can be called in-process; the
    float64 setting of JAX is restored on return. ``compilation_cache`` turns on JAX's
    persistent compilation cache (``--cache``, on by default) for the rest of the process:
    the console script does it, an in-process call leaves JAX's settings alone.
    """
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits on --help (0) and on bad options (2)
        return exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 2

    # JAX is imported only now, so that --help and option errors are immediate.
    import jax

    if compilation_cache and args.cache:
        _use_compilation_cache(jax)
    elif compilation_cache:  # --no-cache: not even a cache the environment names
        jax.config.update("jax_enable_compilation_cache", False)
    progress = _Progress(args.quiet)
    previous_x64 = bool(jax.config.jax_enable_x64)
    jax.config.update("jax_enable_x64", args.x64)

    def show_warning(message, category, filename, lineno, file=None, line=None) -> None:
        progress.end_line()
        print(f"lmm-jax: warning: {message}", file=sys.stderr, flush=True)

    run: Callable[[argparse.Namespace, _Progress], int] = args.run
    try:
        with warnings.catch_warnings():  # restores warnings.showwarning on exit
            warnings.showwarning = show_warning
            return run(args, progress)
    except BrokenPipeError:
        # The reader of stdout went away (e.g. `| head`): stop quietly, as cat or ls do. The
        # interpreter would report the same error again when it flushes stdout at exit.
        with contextlib.suppress(OSError, ValueError):  # no file descriptor (in-process)
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE
    except (ValueError, TypeError, OSError, ImportError) as err:
        # Bad input: the message names the file or option and the fix; no traceback.
        progress.end_line()
        print(f"lmm-jax: error: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:
        progress.end_line()
        print(f"lmm-jax: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        progress.end_line()
        print("lmm-jax: interrupted", file=sys.stderr)
        return 130
    finally:
        jax.config.update("jax_enable_x64", previous_x64)


def console() -> int:
    """The ``lmm-jax`` console script (and ``python -m lmm_jax._cli``): :func:`main` in a
    process of its own, with the persistent compilation cache unless ``--no-cache``."""
    return main(compilation_cache=True)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(console())
