"""Reading point clouds from files (used by the ``lmm-jax`` command).

One entry point, :func:`read_points`, picks the reader from the file name's extension:

- ``.npy``: a 2-D array;
- ``.npz``: the array named ``points``, else the only 2-D array in the archive;
- ``.xyz``, ``.txt``, ``.csv``: a numeric table, one point per row, whitespace or comma
  delimited, ``#`` comments, an optional header line of column names (no field a number; a
  first line with a number in it is data, and must parse), UTF-8 with or without a
  byte-order mark;
- ``.ply`` (ASCII and binary), ``.obj``, ``.off``: the vertices of a mesh, read with ``meshio``
  (the optional extra ``io``: ``pip install "lmm-jax[io]"``). Faces are ignored: the local mesh
  method builds its own connectivity from the points. The counts of a PLY or OFF header must
  match the data; of an OBJ ``v`` line, x, y and z are taken (a fourth value is a weight, or
  three more a colour).

Every failure raises ``FileNotFoundError`` (no such file), ``ImportError`` (``meshio`` missing) or
``ValueError`` (unknown extension, unreadable or non-numeric content), with a message that names
the file and the fix.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import warnings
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
# Text tables are UTF-8; a byte-order mark (spreadsheet exports) is not part of the first row.
_TEXT_ENCODING = "utf-8-sig"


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
    if arr.dtype.kind not in "fiu":  # timedelta64 is an integer subtype, not a coordinate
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
        archive = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a readable .npz file ({err})") from err
    if isinstance(archive, np.ndarray):  # np.load reads by content: a .npy under this name
        raise ValueError(f"{path}: a .npy array, not a .npz archive; rename it to .npy")
    try:
        with archive:
            arrays = {key: archive[key] for key in archive.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a readable .npz file ({err})") from err
    # A member that is not a .npy array comes back as its raw bytes: it is no cloud.
    if "points" in arrays and not isinstance(arrays["points"], np.ndarray):
        raise ValueError(f"{path}: the member 'points' is not a .npy array")
    if "points" in arrays:
        return arrays["points"]
    two_d = [k for k, arr in arrays.items() if isinstance(arr, np.ndarray) and arr.ndim == 2]
    if len(two_d) == 1:
        return arrays[two_d[0]]
    listing = (
        ", ".join(
            f"{key} {arr.shape if isinstance(arr, np.ndarray) else '(not an array)'}"
            for key, arr in arrays.items()
        )
        or "none"
    )
    why = "no 2-D array" if not two_d else "several 2-D arrays"
    raise ValueError(
        f"{path}: no array named 'points' and {why} to use instead (keys: {listing}); "
        "save the cloud as np.savez(file, points=points)"
    )


def _first_data_line(path: Path) -> tuple[int, str] | None:
    """The (0-based) number and text of the first line that is neither blank nor a comment."""
    with open(path, encoding=_TEXT_ENCODING, errors="replace") as fh:
        for number, line in enumerate(fh):
            text = line.split("#", 1)[0].strip()
            if text:
                return number, text
    return None


def _is_number(field: str) -> bool:
    try:
        float(field)
    except ValueError:
        return False
    return True


def _is_numeric_row(text: str, delimiter: str | None) -> bool:
    return all(_is_number(field) for field in text.split(delimiter))


def _read_text(path: Path) -> np.ndarray:
    first = _first_data_line(path)
    if first is None:
        raise ValueError(f"{path}: no data (the file is empty or holds only comments)")
    number, text = first
    # The delimiter is decided once from the first line, header or not: a comma there means a
    # comma-separated table (spaces around the commas are fine, float() strips them).
    delimiter = "," if "," in text else None
    # A first line of names only (no field a number) is a header: skip it. Any other line
    # that does not parse is an error, a first one too ("0 abc 1" is a broken row, not a
    # header), which numpy reports with its row and column.
    fields = text.split(delimiter)
    skip = number + (1 if not any(_is_number(field) for field in fields) else 0)
    try:
        with warnings.catch_warnings():  # "input contained no data": said below instead
            warnings.simplefilter("ignore", UserWarning)
            arr = np.loadtxt(
                path,
                delimiter=delimiter,
                skiprows=skip,
                comments="#",
                ndmin=2,
                dtype=np.float64,
                encoding=_TEXT_ENCODING,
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
    with open(path, encoding=_TEXT_ENCODING, errors="replace") as fh:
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


def _header_counts(path: Path, file_format: str) -> tuple[int, int, bool] | None:
    """What a PLY or OFF header declares: the vertices, all elements (vertices, faces, ...)
    and whether the body is text; ``None`` for OBJ, which declares nothing.

    Checked before meshio reads the file: meshio 5.3 skips blank lines until it finds the next
    header line and never checks for the end of the file, so a truncated header made it loop
    forever, and a count that is not a number made it exit the interpreter.
    """
    if file_format == "obj":
        return None
    with open(path, "rb") as fh:
        head = fh.read(_HEADER_BYTES)
    if file_format == "ply":
        if not head.startswith(b"ply"):
            raise ValueError(f"{path}: not a PLY file (it does not start with 'ply')")
        if b"end_header" not in head:
            raise ValueError(f"{path}: the PLY header has no end_header line (truncated file?)")
        header = head[: head.index(b"end_header")].decode("ascii", "replace").splitlines()
        fmt = next((ln.split()[1:2] for ln in header if ln.startswith("format")), [])
        if fmt not in (["ascii"], ["binary_little_endian"], ["binary_big_endian"]):
            raise ValueError(
                f"{path}: the PLY format line must say ascii, binary_little_endian or "
                f"binary_big_endian, got {' '.join(fmt) or 'none'}"
            )
        counts = {}
        for line in header:
            if line.startswith("element"):
                words = line.split()
                if len(words) != 3 or not re.fullmatch(r"\d+", words[2]):
                    raise ValueError(f"{path}: bad PLY element line {line.strip()!r}")
                counts[words[1]] = int(words[2])
        if "vertex" not in counts:
            raise ValueError(f"{path}: the PLY header declares no vertex element")
        return counts["vertex"], sum(counts.values()), fmt == ["ascii"]
    lines = [ln.split(b"#", 1)[0].strip() for ln in head.splitlines()]
    if not head.strip():
        raise ValueError(f"{path}: the file is empty")
    if lines[0] != b"OFF":
        raise ValueError(f"{path}: not an OFF file (its first line is not 'OFF')")
    numbers = next((ln.split() for ln in lines[1:] if ln), None)
    if numbers is None:
        raise ValueError(
            f"{path}: the OFF file ends before its vertex and face counts (truncated file?)"
        )
    if len(numbers) != 3 or not all(re.fullmatch(rb"\d+", n) for n in numbers):
        shown = b" ".join(numbers).decode("ascii", "replace")
        raise ValueError(
            f"{path}: the OFF counts line must be three non-negative integers "
            f"(vertices faces edges), got {shown!r}"
        )
    return int(numbers[0]), int(numbers[0]) + int(numbers[1]), True


def _body_lines(path: Path, file_format: str) -> int:
    """The data lines after a text PLY or OFF header (blank lines and OFF comments left out)."""
    with open(path, "rb") as fh:
        lines = fh.read().splitlines()
    if file_format == "ply":
        body = lines[next(i for i, ln in enumerate(lines) if ln.strip() == b"end_header") + 1 :]
    else:  # after the "OFF" line and the counts line
        body = [ln.split(b"#", 1)[0] for ln in lines[1:]]
        body = body[next(i for i, ln in enumerate(body) if ln.strip()) + 1 :]
    return sum(1 for ln in body if ln.strip())


def _read_mesh(path: Path, file_format: str) -> np.ndarray:
    try:
        import meshio
    except ImportError as err:
        raise ImportError(
            f"reading {path.suffix} files needs the optional dependency meshio: "
            'pip install "lmm-jax[io]" (or pip install meshio)'
        ) from err
    declared = _header_counts(path, file_format)
    said = io.StringIO()
    try:
        # meshio prints some errors and then raises SystemExit: keep both from the caller.
        with contextlib.redirect_stdout(said), contextlib.redirect_stderr(said):
            mesh = meshio.read(path, file_format=file_format)
    except (Exception, SystemExit) as err:
        # meshio raises its own ReadError for malformed headers but plain IndexError,
        # struct.error, UnicodeDecodeError ... for malformed bodies: all mean "unreadable".
        why = " ".join(said.getvalue().split()) or f"{type(err).__name__}: {err}"
        raise ValueError(f"{path}: cannot read as {file_format.upper()} ({why})") from err
    points = np.asarray(mesh.points)
    if declared is not None:
        n_vertex, n_elements, text = declared
        # meshio reads as many rows as it finds: a count above the data gave fewer points,
        # and one below took the rest of the vertices for faces, both without a word.
        n_lines = _body_lines(path, file_format) if text else n_elements
        if len(points) != n_vertex or n_lines != n_elements:
            raise ValueError(
                f"{path}: the header declares {n_vertex} vertices and {n_elements} elements "
                f"in all, but the file holds {n_lines if text else len(points)} "
                f"{'data lines' if text else 'readable vertices'}; fix the counts in the header"
            )
    elif points.ndim == 2 and 0 < points.shape[1] < 3:
        raise ValueError(f"{path}: OBJ vertices need x, y and z, got {points.shape[1]} values")
    elif points.ndim == 2 and points.shape[1] > 3:
        # "v x y z w" (w a weight, 1 by default) or "v x y z r g b" (vertex colours).
        points = points[:, :3]
    return points
