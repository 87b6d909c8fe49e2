"""Reading point clouds from files (used by the ``lmm-jax`` command).

One entry point, :func:`read_points`, picks the reader from the file name's extension:

- ``.npy``: a 2-D array;
- ``.npz``: the array named ``points``, else the only 2-D array in the archive;
- ``.xyz``, ``.txt``, ``.csv``: a numeric table, one point per row, whitespace or comma
  delimited, ``#`` comments, an optional (non-numeric) header line;
- ``.ply`` (ASCII and binary), ``.obj``, ``.off``: the vertices of a mesh, read with ``meshio``
  (the optional extra ``io``: ``pip install "lmm-jax[io]"``). Faces are ignored: the local mesh
  method builds its own connectivity from the points.

Every failure raises ``FileNotFoundError`` (no such file), ``ImportError`` (``meshio`` missing) or
``ValueError`` (unknown extension, unreadable or non-numeric content), with a message that names
the file and the fix.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["read_points", "ARRAY_FORMATS", "TEXT_FORMATS", "MESH_FORMATS", "FORMATS"]

ARRAY_FORMATS = (".npy", ".npz")
TEXT_FORMATS = (".xyz", ".txt", ".csv")
# Extension -> meshio's file_format name. Passing it explicitly keeps meshio from guessing.
_MESHIO_FORMAT = {".ply": "ply", ".obj": "obj", ".off": "off"}
MESH_FORMATS = tuple(_MESHIO_FORMAT)
FORMATS = ARRAY_FORMATS + TEXT_FORMATS + MESH_FORMATS


def read_points(path: str | os.PathLike) -> np.ndarray:
    """Read a point cloud from a file; the format is chosen by the extension.

    Args:
        path: a ``.npy``, ``.npz``, ``.xyz``, ``.txt``, ``.csv``, ``.ply``, ``.obj`` or ``.off``
            file (extension matched case-insensitively).

    Returns:
        ``(N, n)`` float64 array, one point per row. It is not checked further here (NaN,
        duplicates, too few points): :func:`lmm_jax.build_rings` does that.

    Raises:
        FileNotFoundError: ``path`` does not exist or is not a file.
        ImportError: a mesh format was asked for and ``meshio`` is not installed.
        ValueError: unknown extension, or a file that cannot be read as its format says, or
            whose content is not a 2-D numeric table.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a file")
    ext = path.suffix.lower()
    if ext == ".npy":
        arr = _read_npy(path)
    elif ext == ".npz":
        arr = _read_npz(path)
    elif ext in TEXT_FORMATS:
        arr = _read_text(path)
    elif ext in _MESHIO_FORMAT:
        arr = _read_mesh(path, _MESHIO_FORMAT[ext])
    else:
        raise ValueError(
            f"{path}: unknown file format {ext or '(no extension)'!r}; supported: "
            + ", ".join(FORMATS)
        )
    return _as_points(path, arr)


def _as_points(path: Path, arr: np.ndarray) -> np.ndarray:
    """Check that what a reader found is a 2-D real table and return it as float64."""
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise ValueError(f"{path}: points must be a real numeric array, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise ValueError(
            f"{path}: points must be a 2-D array (one point per row), got shape {arr.shape}"
        )
    return np.ascontiguousarray(arr, dtype=np.float64)


def _read_npy(path: Path) -> np.ndarray:
    try:
        # allow_pickle=False: a .npy of points never needs pickled objects, and unpickling a
        # file from elsewhere can run arbitrary code.
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise ValueError(f"{path}: not a readable .npy file ({err})") from err


def _read_npz(path: Path) -> np.ndarray:
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {key: archive[key] for key in archive.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a readable .npz file ({err})") from err
    if "points" in arrays:
        return arrays["points"]
    two_d = [key for key, arr in arrays.items() if arr.ndim == 2]
    if len(two_d) == 1:
        return arrays[two_d[0]]
    listing = ", ".join(f"{key} {arr.shape}" for key, arr in arrays.items()) or "none"
    why = "no 2-D array" if not two_d else "several 2-D arrays"
    raise ValueError(
        f"{path}: no array named 'points' and {why} to use instead (keys: {listing}); "
        "save the cloud as np.savez(file, points=points)"
    )


def _first_data_line(path: Path) -> tuple[int, str] | None:
    """The (0-based) number and text of the first line that is neither blank nor a comment."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        for number, line in enumerate(fh):
            text = line.split("#", 1)[0].strip()
            if text:
                return number, text
    return None


def _is_numeric_row(text: str, delimiter: str | None) -> bool:
    try:
        [float(field) for field in text.split(delimiter)]
    except ValueError:
        return False
    return True


def _read_text(path: Path) -> np.ndarray:
    first = _first_data_line(path)
    if first is None:
        raise ValueError(f"{path}: no data (the file is empty or holds only comments)")
    number, text = first
    # The delimiter is decided once from the first line, header or not: a comma there means a
    # comma-separated table (spaces around the commas are fine, float() strips them).
    delimiter = "," if "," in text else None
    # A first line that does not parse is a header (column names): skip it. Any later line
    # that does not parse is an error, which numpy reports with its row and column.
    skip = number + (0 if _is_numeric_row(text, delimiter) else 1)
    try:
        arr = np.loadtxt(
            path, delimiter=delimiter, skiprows=skip, comments="#", ndmin=2, dtype=np.float64
        )
    except ValueError as err:
        # numpy counts rows after the skipped ones and not always from the same origin; name
        # the file's own line number instead, found by a second pass on this error path only.
        raise ValueError(
            f"{path}: not a numeric table: {_first_bad_line(path, skip, delimiter) or err}"
        ) from err
    if arr.size == 0:
        raise ValueError(f"{path}: no data rows after the header line")
    return arr


def _first_bad_line(path: Path, skip: int, delimiter: str | None) -> str | None:
    """Describe the first line after ``skip`` that is not a numeric row of the expected width."""
    width = None
    with open(path, encoding="utf-8", errors="replace") as fh:
        for number, line in enumerate(fh):
            text = line.split("#", 1)[0].strip()
            if number < skip or not text:
                continue
            fields = text.split(delimiter)
            if not _is_numeric_row(text, delimiter):
                return f"line {number + 1} is not numeric: {line.strip()[:60]!r}"
            if width is None:
                width = len(fields)
            elif len(fields) != width:
                return f"line {number + 1} has {len(fields)} columns, earlier lines {width}"
    return None


_HEADER_BYTES = 1 << 16  # PLY and OFF headers are a few lines; this is far more than enough


def _check_mesh_header(path: Path, file_format: str) -> None:
    """Refuse a PLY or OFF file whose header ends early.

    meshio 5.3 skips blank lines until it finds the next header line and never checks for the
    end of the file, so a truncated header makes it loop forever instead of raising.
    """
    with open(path, "rb") as fh:
        head = fh.read(_HEADER_BYTES)
    if file_format == "ply":
        if not head.startswith(b"ply"):
            raise ValueError(f"{path}: not a PLY file (it does not start with 'ply')")
        if b"end_header" not in head:
            raise ValueError(f"{path}: the PLY header has no end_header line (truncated file?)")
    elif file_format == "off":
        lines = [ln.split(b"#", 1)[0].strip() for ln in head.splitlines()[1:]]
        if not any(lines):
            raise ValueError(
                f"{path}: the OFF file ends before its vertex and face counts (truncated file?)"
            )


def _read_mesh(path: Path, file_format: str) -> np.ndarray:
    try:
        import meshio
    except ImportError as err:
        raise ImportError(
            f"reading {path.suffix} files needs the optional dependency meshio: "
            'pip install "lmm-jax[io]" (or pip install meshio)'
        ) from err
    _check_mesh_header(path, file_format)
    try:
        mesh = meshio.read(path, file_format=file_format)
    except Exception as err:
        # meshio raises its own ReadError for malformed headers but plain IndexError,
        # struct.error, UnicodeDecodeError ... for malformed bodies: all mean "unreadable".
        raise ValueError(
            f"{path}: cannot read as {file_format.upper()} ({type(err).__name__}: {err})"
        ) from err
    return np.asarray(mesh.points)
