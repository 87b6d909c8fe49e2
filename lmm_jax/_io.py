"""Reading point clouds from files (used by the ``lmm-jax`` command).

Two entry points, :func:`read_points` and :func:`read_cloud` (which also returns a PLY file's
normals), pick the reader from the file name's extension:

- ``.npy``: a 2-D array;
- ``.npz``: the array named ``points``, else the only 2-D array in the archive;
- ``.xyz``, ``.txt``, ``.csv``: a numeric table, one point per row, whitespace or comma
  delimited, ``#`` comments, an optional header line of column names (no field a number; a
  first line with a number in it is data, and must parse), UTF-8 with or without a
  byte-order mark;
- ``.ply`` (ASCII, binary little- and big-endian): the ``x``, ``y``, ``z`` properties of the
  ``vertex`` element, in whatever order and among whatever other properties the file has, and
  its normals when it has all three of ``nx``, ``ny``, ``nz`` (or ``normal_x``, ...);
- ``.obj``: the ``v`` lines, x, y and z of each (a fourth value is a weight, three more a
  colour);
- ``.off`` (also ``COFF``, ``NOFF``, ``STOFF`` ...): the vertex lines, x, y and z of each.

The mesh formats are read here, not with ``meshio``, which took the first three PLY properties
for x, y, z and dropped the normals, and refused OFF files with comments among the vertices,
quads or face colours, and OBJ files whose ``v`` lines differ in length. Faces are ignored:
the local mesh method builds its own connectivity from the points. The element counts of a
PLY or OFF header must match the data.

Every failure raises ``FileNotFoundError`` (no such file) or ``ValueError`` (unknown
extension, unreadable or non-numeric content), with a message that names the file and the fix.
"""

from __future__ import annotations

import contextlib
import os
import re
import warnings
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["read_cloud", "read_points", "ARRAY_FORMATS", "TEXT_FORMATS", "MESH_FORMATS", "FORMATS"]

ARRAY_FORMATS = (".npy", ".npz")
TEXT_FORMATS = (".xyz", ".txt", ".csv")
MESH_FORMATS = (".ply", ".obj", ".off")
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
        ValueError: unknown extension, or a file that cannot be read as its format says, or
            whose content is not a 2-D numeric table.
    """
    return read_cloud(path)[0]


def read_cloud(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`read_points`, and the normals the file holds: ``(N, 3)`` float64 from a PLY file
    whose vertices have ``nx``, ``ny``, ``nz`` (or ``normal_x``, ``normal_y``, ``normal_z``),
    ``None`` otherwise (a text table's normals are columns: the caller picks them)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a file")
    ext = path.suffix.lower()
    normals = None
    if ext == ".npy":
        arr = _read_npy(path)
    elif ext == ".npz":
        arr = _read_npz(path)
    elif ext in TEXT_FORMATS:
        arr = _read_text(path)
    elif ext == ".ply":
        arr, normals = _read_ply(path)
    elif ext == ".obj":
        arr = _read_obj(path)
    elif ext == ".off":
        arr = _read_off(path)
    else:
        raise ValueError(
            f"{path}: unknown file format {ext or '(no extension)'!r}; supported: "
            + ", ".join(FORMATS)
        )
    return _as_points(path, arr), normals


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
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise ValueError(f"{path}: not a readable .npy file ({err})") from err
    if not isinstance(arr, np.ndarray):  # np.load reads by content: an archive under this name
        arr.close()
        raise ValueError(
            f"{path}: a .npz archive (or another zip file), not a .npy array; rename it to .npz"
        )
    return arr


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


def _text_lines(path: Path) -> list[str]:
    """The file's lines, decoded as UTF-8. A byte that is not UTF-8 (a Latin-1 accent in a
    comment or a header) is replaced, not an error: in a data row it fails to parse anyway,
    and the error then names that line."""
    data = path.read_bytes()
    head = data[:4096]
    # UTF-16 (a byte-order mark, or text in which every other byte is zero): a stray zero
    # byte is left to the line-by-line message.
    if head[:2] in (b"\xff\xfe", b"\xfe\xff") or head.count(0) > len(head) // 4:
        raise ValueError(
            f"{path}: the file looks UTF-16, not a text table in UTF-8 or ASCII; save it as UTF-8"
        )
    return data.decode(_TEXT_ENCODING, errors="replace").splitlines()


def _first_data_line(lines: list[str]) -> tuple[int, str] | None:
    """The (0-based) number and text of the first line that is neither blank nor a comment."""
    for number, line in enumerate(lines):
        text = line.split("#", 1)[0].strip()
        if text:
            return number, text
    return None


def _is_number(field: str) -> bool:
    if "_" in field:  # float() reads "1_0" as 10, NumPy's parser refuses it
        return False
    try:
        float(field)
    except ValueError:
        return False
    return True


def _is_numeric_row(text: str, delimiter: str | None) -> bool:
    return all(_is_number(field) for field in text.split(delimiter))


def _read_text(path: Path) -> np.ndarray:
    lines = _text_lines(path)
    first = _first_data_line(lines)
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
                lines[skip:], delimiter=delimiter, comments="#", ndmin=2, dtype=np.float64
            )
    except ValueError as err:
        # numpy counts rows after the skipped ones and not always from the same origin; name
        # the file's own line number instead, found by a second pass on this error path only.
        raise ValueError(
            f"{path}: not a numeric table: {_first_bad_line(lines, skip, delimiter) or err}"
        ) from err
    if arr.size == 0:
        raise ValueError(f"{path}: no data rows after the header line")
    return arr


def _first_bad_line(lines: list[str], skip: int, delimiter: str | None) -> str | None:
    """Describe the first line after ``skip`` that is not a numeric row of the expected width."""
    width = None
    for number, line in enumerate(lines):
        text = line.split("#", 1)[0].strip()
        if number < skip or not text:
            continue
        fields = text.split(delimiter)
        if not _is_numeric_row(text, delimiter):
            shown = f"line {number + 1} is not numeric: {line.strip()[:60]!r}"
            if any(not c.isprintable() and not c.isspace() for c in text):
                return shown + " (it holds control characters: is the file binary?)"
            if delimiter and any(not f.strip() for f in fields):
                return shown + " (an empty field: a trailing or doubled comma?)"
            return shown
        if width is None:
            width = len(fields)
        elif len(fields) != width:
            return f"line {number + 1} has {len(fields)} columns, earlier lines {width}"
    return None


_HEADER_BYTES = 1 << 16  # PLY and OFF headers are a few lines; this is far more than enough

# PLY scalar types (both spellings of the format's versions) -> NumPy type codes.
_PLY_TYPES = {
    **dict.fromkeys(("char", "int8"), "i1"),
    **dict.fromkeys(("uchar", "uint8"), "u1"),
    **dict.fromkeys(("short", "int16"), "i2"),
    **dict.fromkeys(("ushort", "uint16"), "u2"),
    **dict.fromkeys(("int", "int32"), "i4"),
    **dict.fromkeys(("uint", "uint32"), "u4"),
    **dict.fromkeys(("float", "float32"), "f4"),
    **dict.fromkeys(("double", "float64"), "f8"),
}
_PLY_NORMALS = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


class _PlyElement(NamedTuple):
    name: str
    count: int
    # (name, type code, type code of the count or None for a scalar), in the file's order
    properties: list


def _ply_header(path: Path, data: bytes) -> tuple[str | None, list[_PlyElement], int]:
    """The byte order (``None`` for ASCII), the elements and the offset of the body."""
    if not data.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (it does not start with 'ply')")
    # The line "end_header", not the word (which a comment line can hold).
    end_line = re.search(rb"^end_header[ \t]*\r?$", data[:_HEADER_BYTES], re.MULTILINE)
    if end_line is None:
        raise ValueError(f"{path}: the PLY header has no end_header line (truncated file?)")
    end = end_line.start()
    body = data.find(b"\n", end) + 1 or len(data)
    order, elements = "unset", []
    for line in data[:end].decode("ascii", "replace").splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if len(words) < 2 or words[1] not in _PLY_FORMATS:
                raise ValueError(
                    f"{path}: the PLY format line must say ascii, binary_little_endian or "
                    f"binary_big_endian, got {' '.join(words[1:2]) or 'none'}"
                )
            order = _PLY_FORMATS[words[1]]
        elif words[0] == "element":
            if len(words) != 3 or not re.fullmatch(r"\d+", words[2]):
                raise ValueError(f"{path}: bad PLY element line {line.strip()!r}")
            elements.append(_PlyElement(words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            types = words[2:4] if words[1:2] == ["list"] else words[1:2]
            shape_ok = len(words) == (5 if words[1:2] == ["list"] else 3)
            if not shape_ok or not all(t in _PLY_TYPES for t in types):
                raise ValueError(f"{path}: bad PLY property line {line.strip()!r}")
            codes = [_PLY_TYPES[t] for t in types]
            prop = (words[-1], codes[-1], codes[0] if len(codes) == 2 else None)
            if any(p[0] == prop[0] for p in elements[-1].properties):
                raise ValueError(f"{path}: the PLY element {elements[-1].name} has two {prop[0]!r}")
            elements[-1].properties.append(prop)
        else:
            raise ValueError(f"{path}: unexpected PLY header line {line.strip()!r}")
    if order == "unset":
        raise ValueError(f"{path}: the PLY header has no format line")
    return order, elements, body


def _read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """The vertices' ``x y z`` and, where all three are there, their normals."""
    data = path.read_bytes()
    order, elements, body = _ply_header(path, data)
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise ValueError(f"{path}: the PLY header declares no vertex element")
    names = [p[0] for p in vertex.properties]
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise ValueError(
            f"{path}: the PLY vertices have no {' or '.join(missing)} property (they have: "
            f"{', '.join(names) or 'none'})"
        )
    normal = next((list(n) for n in _PLY_NORMALS if set(n) <= set(names)), [])
    columns = [names.index(c) for c in ["x", "y", "z", *normal]]
    before = elements[: elements.index(vertex)]
    if order is None:
        table = _ply_text_vertices(path, data[body:], elements, before, vertex)
    else:
        table = _ply_binary_vertices(path, data, body, order, elements, vertex)
    table = table[:, columns].astype(np.float64)
    return table[:, :3], (table[:, 3:] if normal else None)


def _ply_text_vertices(path, body: bytes, elements, before, vertex) -> np.ndarray:
    # One item per line (as every writer does); the element counts must match the lines, or
    # the vertices would be read from the wrong lines.
    lines = [ln for ln in body.splitlines() if ln.strip()]
    total = sum(e.count for e in elements)
    if len(lines) != total:
        raise ValueError(
            f"{path}: the header declares {vertex.count} vertices and {total} elements in "
            f"all, but the file holds {len(lines)} data lines; fix the counts in the header"
        )
    first = sum(e.count for e in before)
    rows = lines[first : first + vertex.count]
    width = len(vertex.properties)
    if all(p[2] is None for p in vertex.properties):
        with contextlib.suppress(ValueError):  # then the loop below names the line
            values = np.array(b" ".join(rows).split(), dtype=np.float64)
            # Every line, not just the total: a value too many on one line and one too few on
            # a later one shifted every row between them.
            if values.size == vertex.count * width and all(
                len(row.split()) == width for row in rows
            ):
                return values.reshape(vertex.count, width)
    out = np.full((vertex.count, width), np.nan)  # a list property's column stays NaN
    for number, line in enumerate(rows):
        words, at = line.split(), 0
        try:
            for column, (_, _, count_type) in enumerate(vertex.properties):
                if count_type is None:
                    out[number, column] = float(words[at])
                at += 1 if count_type is None else 1 + int(words[at])
            if at != len(words):
                raise IndexError
        except (ValueError, IndexError):
            shown = line.strip()[:60].decode("ascii", "replace")
            raise ValueError(
                f"{path}: PLY vertex {number} is not {width} numeric properties: {shown!r}"
            ) from None
    return out


def _ply_binary_vertices(path, data: bytes, offset: int, order: str, elements, vertex):
    # Every element is read, those after the vertices too: only where the data ends can tell
    # a header that declares too few vertices (the rest were dropped without a word).
    for element in elements:
        table, offset = _ply_items(path, data, offset, order, element)
        if element is vertex:
            vertices = table
    if data[offset:].strip():
        raise ValueError(
            f"{path}: {len(data) - offset} bytes follow the elements the header declares "
            f"({vertex.count} vertices); fix the counts in the header"
        )
    return vertices


def _ply_items(path, data: bytes, offset: int, order: str, element):
    """The scalar properties of a binary element's items, ``(count, properties)`` (NaN in the
    columns of list properties), and the offset after them."""
    props = element.properties
    record = _ply_record(data, offset, order, props) if element.count else None
    if record is not None:  # records of one size (lists as long as the first item's): at once
        readable = max(len(data) - offset, 0) // max(record.itemsize, 1)
        if readable < element.count and all(p[2] is None for p in props):
            noun = "vertices" if element.name == "vertex" else f"{element.name} elements"
            raise ValueError(
                f"{path}: the header declares {element.count} {noun}, but the file holds "
                f"{readable} readable {noun}; fix the counts in the header (or the file is "
                "truncated)"
            )
        items = np.frombuffer(data, record, min(readable, element.count), offset)
        lists = [name for name, _, count_type in props if count_type is not None]
        same = all(np.all(items[f"{name} length"] == record[name].shape[0]) for name in lists)
        if readable >= element.count and same:
            table = np.full((element.count, len(props)), np.nan)
            for column, (name, _, count_type) in enumerate(props):
                if count_type is None:
                    table[:, column] = items[name]
            return table, offset + element.count * record.itemsize
    out = np.full((element.count, len(props)), np.nan)
    try:
        for item in range(element.count):  # item by item: a list's length is in the data
            for column, (_, code, count_type) in enumerate(props):
                if count_type is None:
                    out[item, column] = np.frombuffer(data, order + code, 1, offset)[0]
                    offset += np.dtype(code).itemsize
                else:
                    n = int(np.frombuffer(data, order + count_type, 1, offset)[0])
                    offset += np.dtype(count_type).itemsize + n * np.dtype(code).itemsize
            if offset > len(data):  # a list's values, skipped, end beyond the data
                raise ValueError
    except ValueError:  # or np.frombuffer beyond the end of the data
        raise ValueError(
            f"{path}: the file ends within its {element.name} element (item {item} of "
            f"{element.count} declared); fix the counts in the header (or the file is truncated)"
        ) from None
    return out, offset


def _ply_record(data: bytes, offset: int, order: str, props) -> np.dtype | None:
    """The record type of an element's items if every list is as long as in the first item
    (triangles, say), ``None`` if the first item is not in the data."""
    fields = []
    for name, code, count_type in props:
        if count_type is None:
            fields.append((name, order + code))
            offset += np.dtype(code).itemsize
            continue
        if offset + np.dtype(count_type).itemsize > len(data):
            return None
        n = int(np.frombuffer(data, order + count_type, 1, offset)[0])
        if n < 0:
            return None
        fields += [(f"{name} length", order + count_type), (name, order + code, (n,))]
        offset += np.dtype(count_type).itemsize + n * np.dtype(code).itemsize
    return np.dtype(fields)


def _data_lines(path: Path) -> list[tuple[int, bytes]]:
    """The (1-based) number and text of every line that is not blank once ``#`` comments are
    cut off."""
    data = path.read_bytes().removeprefix(b"\xef\xbb\xbf")  # a UTF-8 byte-order mark
    lines = (ln.split(b"#", 1)[0].strip() for ln in data.splitlines())
    return [(number, ln) for number, ln in enumerate(lines, 1) if ln]


def _xyz_rows(path: Path, rows: list[tuple[int, list[bytes]]]) -> np.ndarray:
    """x, y, z: the first three numbers of each row (more are a weight, a colour, a normal)."""
    out = np.empty((len(rows), 3))
    for i, (number, words) in enumerate(rows):
        try:
            out[i] = [float(w) for w in words[:3]]
        except ValueError:
            shown = b" ".join(words).decode("ascii", "replace")[:60]
            raise ValueError(
                f"{path}: line {number}, a vertex, is not x, y, z numbers: {shown!r}"
            ) from None
    return out


def _read_obj(path: Path) -> np.ndarray:
    """The ``v x y z`` lines of a Wavefront OBJ file: x, y and z of each (a fourth value is a
    weight, three more a colour); every other line (faces, normals ``vn``, texture ``vt``,
    groups, materials) is skipped."""
    rows = [(number, w) for number, ln in _data_lines(path) if (w := ln.split())[0] == b"v"]
    short = next(((number, w) for number, w in rows if len(w) < 4), None)
    if short is not None:
        raise ValueError(
            f"{path}: OBJ vertices need x, y and z, got {len(short[1]) - 1} values on line "
            f"{short[0]}"
        )
    if not rows:
        raise ValueError(f"{path}: no vertices (no 'v x y z' lines)")
    return _xyz_rows(path, [(number, w[1:]) for number, w in rows])


def _read_off(path: Path) -> np.ndarray:
    """The vertices of an OFF file (``OFF``, or ``COFF``, ``NOFF``, ``STOFF`` ... with colours,
    normals or texture coordinates after x, y, z). The counts line must be three integers and
    the data lines as many as it declares vertices and faces (which are not read)."""
    lines = _data_lines(path)
    if not lines:
        raise ValueError(f"{path}: the file is empty")
    head = lines[0][1].split()
    if not re.fullmatch(rb"(ST)?C?N?OFF", head[0]):
        hint = " (4OFF and nOFF, in other dimensions, are not read)" if b"OFF" in head[0] else ""
        raise ValueError(f"{path}: not an OFF file (its first line is not 'OFF'){hint}")
    rest = lines[1:]
    if len(head) > 1:  # the counts on the header line, as some writers put them
        rest = [(lines[0][0], b" ".join(head[1:])), *rest]
    if not rest:
        raise ValueError(
            f"{path}: the OFF file ends before its vertex and face counts (truncated file?)"
        )
    numbers = rest[0][1].split()
    if len(numbers) != 3 or not all(re.fullmatch(rb"\d+", n) for n in numbers):
        shown = b" ".join(numbers).decode("ascii", "replace")
        raise ValueError(
            f"{path}: the OFF counts line must be three non-negative integers "
            f"(vertices faces edges), got {shown!r}"
        )
    n_vertex, n_face = int(numbers[0]), int(numbers[1])
    body = rest[1:]
    if len(body) != n_vertex + n_face:
        raise ValueError(
            f"{path}: the header declares {n_vertex} vertices and {n_vertex + n_face} elements "
            f"in all, but the file holds {len(body)} data lines; fix the counts in the header"
        )
    return _xyz_rows(path, [(number, ln.split()) for number, ln in body[:n_vertex]])
