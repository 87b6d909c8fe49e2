"""The ``lmm-jax`` command line and the file readers, run in-process on small clouds."""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import jax
import meshio  # a dev dependency: writes the mesh formats read through the optional extra io
import numpy as np
import pytest

import lmm_jax as lmm
from lmm_jax._cli import _trim_cache, main
from lmm_jax._io import read_cloud, read_points

PNG = b"\x89PNG\r\n\x1a\n"
NU = 6  # 362 points: every command takes well under a second on it
# The rings of a geodesic grid tile the grid's own triangles, so area and volume are those of
# the inscribed polyhedron: 0.85% and 1.5% below 4 pi and 4 pi / 3 at nu = 6.
EXACT = np.repeat([0.0, 2.0, 6.0], [1, 3, 5])  # l(l+1) with multiplicity 2l + 1


@pytest.fixture(scope="module")
def sphere():
    """The geodesic sphere, its faces, and its polyhedral area and volume."""
    points, faces = lmm.icosphere(NU, return_faces=True)
    a, b, c = (points[faces[:, i]] for i in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    return points, faces, area, volume


@pytest.fixture(scope="module")
def npy(sphere, tmp_path_factory):
    path = tmp_path_factory.mktemp("cloud") / "sphere.npy"
    np.save(path, sphere[0])
    return path


def run(capsys, *args) -> tuple[int, str, str]:
    """``lmm-jax ARGS`` in-process: exit status, stdout, stderr."""
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def value(out: str, label: str) -> float:
    """The number after ``label`` at the start of a report line."""
    match = re.search(rf"^{re.escape(label)}\s+(\S+)", out, re.MULTILINE)
    assert match, f"no line {label!r} in\n{out}"
    return float(match.group(1))


def spectrum_values(out: str) -> np.ndarray:
    rows = [line.split() for line in out.splitlines() if line and not line.startswith("#")]
    assert [int(r[0]) for r in rows] == list(range(len(rows)))
    return np.array([float(r[1]) for r in rows])


# --------------------------------------------------------------------------------------------
# Writers of every supported format, all holding the same sphere.


def _write(kind: str, path, points, faces) -> None:
    if kind == "npz":
        np.savez(path, points=points, faces=faces)
    elif kind == "npz-only-2d":
        np.savez(path, cloud=points, scale=np.float64(1.0))
    elif kind == "csv-header":
        np.savetxt(path, points, delimiter=",", header="x,y,z", comments="")
    elif kind == "csv":
        np.savetxt(path, points, delimiter=", ", fmt="%.17g")
    elif kind == "xyz":
        np.savetxt(path, points, fmt="%.17g")
    elif kind == "txt-comments":
        np.savetxt(path, points, fmt="%.17g", header="a sphere\nx y z")  # '# ' comment lines
    elif kind == "txt-header":
        np.savetxt(path, points, fmt="%.17g", header="x y z", comments="")
    elif kind == "csv-bom":  # a byte-order mark before the first row (it was dropped)
        text = "".join(",".join(f"{c:.17g}" for c in p) + "\n" for p in points)
        path.write_text(text, encoding="utf-8-sig")
    elif kind == "obj-weights":  # "v x y z w" (w a weight, 1 by default), as some writers do
        path.write_text("".join(f"v {x:.17g} {y:.17g} {z:.17g} 1\n" for x, y, z in points))
    elif kind in ("ply-ascii", "ply-binary"):
        meshio.write_points_cells(
            path, points, [("triangle", faces.astype(np.int32))], binary=kind == "ply-binary"
        )
    else:  # obj, off
        meshio.write_points_cells(path, points, [("triangle", faces)])


FORMATS = {
    "npz": "npz",
    "npz-only-2d": "npz",
    "csv-header": "csv",
    "csv": "csv",
    "xyz": "xyz",
    "txt-comments": "txt",
    "txt-header": "txt",
    "csv-bom": "csv",
    "obj-weights": "obj",
    "ply-ascii": "ply",
    "ply-binary": "ply",
    "obj": "obj",
    "off": "off",
}


@pytest.mark.parametrize("kind", FORMATS)
def test_read_points_every_format(kind, sphere, tmp_path):
    points, faces = sphere[:2]
    path = tmp_path / f"sphere.{FORMATS[kind]}"
    _write(kind, path, points, faces)
    got = read_points(path)
    assert got.dtype == np.float64 and got.flags.c_contiguous
    np.testing.assert_allclose(got, points, rtol=0, atol=1e-15)


def _ply_bytes(fmt: str, elements) -> bytes:
    """A PLY file written here, independently of the reader: ``elements`` is a list of
    ``(name, [(property, type or ("list", count type, type))], rows)``, each row a list of
    the properties' values (a list for a list property)."""
    codes = {"uchar": "u1", "int": "i4", "float": "f4", "double": "f8"}
    head = [f"ply\nformat {fmt} 1.0\ncomment written by the test\nobj_info none"]
    for name, props, rows in elements:
        head.append(f"element {name} {len(rows)}")
        for prop, kind in props:
            head.append(f"property {' '.join(kind) if isinstance(kind, tuple) else kind} {prop}")
    data = ("\n".join(head) + "\nend_header\n").encode()
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    for _, props, rows in elements:
        for row in rows:
            if order is None:
                fields = [
                    [len(v), *map(float, v)] if isinstance(v, list) else [float(v)] for v in row
                ]
                data += (" ".join(repr(x) for f in fields for x in f) + "\n").encode()
                continue
            for (_, kind), v in zip(props, row, strict=True):
                if isinstance(kind, tuple):
                    data += np.array(len(v), order + codes[kind[1]]).tobytes()
                    data += np.array(v, order + codes[kind[2]]).tobytes()
                else:
                    data += np.array(v, order + codes[kind]).tobytes()
    return data


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("vertex_list", [False, True])
def test_read_ply_by_property_name_with_normals(fmt, vertex_list, sphere, tmp_path):
    # Properties in any order among others, faces ahead of the vertices, the normals under
    # either name, a list property among the vertices'. meshio took the first three
    # properties for x, y, z (this file came out rotated) and dropped the normals.
    points, faces = sphere[:2]
    normals = -2.0 * points  # any length and sign: the reader passes them on as they are
    nx, ny, nz = ("normal_x", "normal_y", "normal_z") if vertex_list else ("nx", "ny", "nz")
    props = [("z", "double"), ("red", "uchar"), (nx, "float"), ("x", "double")]
    props += [(ny, "float"), ("y", "double"), (nz, "float")]
    rows = [[p[2], 7, n[0], p[0], n[1], p[1], n[2]] for p, n in zip(points, normals, strict=True)]
    if vertex_list:
        props.insert(2, ("extra", ("list", "uchar", "float")))
        rows = [r[:2] + [[1.0] * (i % 3)] + r[2:] for i, r in enumerate(rows)]
    faces_element = (
        "face",
        [("vertex_indices", ("list", "uchar", "int"))],
        [[f] for f in faces[:3].tolist()],
    )
    path = tmp_path / "scan.ply"
    path.write_bytes(_ply_bytes(fmt, [faces_element, ("vertex", props, rows)]))
    got, got_normals = read_cloud(path)
    single = np.float64 if fmt == "ascii" else np.float32  # text keeps every digit written
    np.testing.assert_array_equal(got, points)
    np.testing.assert_array_equal(got_normals, normals.astype(single))
    assert got_normals.dtype == np.float64
    # Without normals, none come back.
    plain = [("x", "float"), ("y", "float"), ("z", "float"), ("nx", "float")]
    path.write_bytes(_ply_bytes(fmt, [("vertex", plain, np.hstack([points, normals[:, :1]]))]))
    got, got_normals = read_cloud(path)
    assert got_normals is None
    np.testing.assert_array_equal(got, points.astype(single))


def test_info_uses_ply_normals(tmp_path, capsys):
    # A pancake thinner than its sampling, where PCA planes tilt towards the far face and the
    # given normals change the rings (area 7% apart).
    axes = np.array([1.0, 0.7, 0.05])
    points = lmm.random_ellipsoid(800, axes=tuple(axes), seed=3)
    normals = points / axes**2
    props = [(c, "double") for c in ("x", "y", "z", "nx", "ny", "nz")]
    path = tmp_path / "scan.ply"
    data = _ply_bytes("binary_little_endian", [("vertex", props, np.hstack([points, normals]))])
    path.write_bytes(data)
    with_normals = float(lmm.area(points, lmm.build_rings(points, normals=normals)))
    pca = float(lmm.area(points, lmm.build_rings(points)))
    assert abs(with_normals / pca - 1) > 0.05  # the two are told apart
    code, out, err = run(capsys, "info", path)
    assert code == 0, err
    assert "with normals (used for the tangent planes" in err
    assert value(out, "area") == pytest.approx(with_normals, rel=1e-9)
    code, out, err = run(capsys, "info", path, "--normals", "pca")
    assert code == 0, err
    assert value(out, "area") == pytest.approx(pca, rel=1e-9)
    code, out, err = run(capsys, "info", path, "--normals", "3,4,5")
    assert code == 2 and "a PLY file's normals are its vertex properties nx, ny, nz" in err
    # --columns reorders the normals with the coordinates: they were kept in x, y, z order,
    # and the area came out 7.46 against 4.49 with --columns 2,1,0.
    code, out, err = run(capsys, "info", path, "--columns", "2,1,0")
    assert code == 0, err
    swapped = points[:, ::-1]
    expected = float(lmm.area(swapped, lmm.build_rings(swapped, normals=normals[:, ::-1])))
    assert value(out, "area") == pytest.approx(expected, rel=1e-9)
    assert value(out, "area") == pytest.approx(with_normals, rel=1e-6)
    code, out, err = run(capsys, "info", path, "--columns", "0,1")
    assert code == 2 and "normals are in R^3" in err and "--normals pca" in err


def test_read_text_and_ply_oddities(sphere, tmp_path):
    points, faces = sphere[:2]
    rows = "".join(f"{x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in points)
    # A Latin-1 byte in a comment or a header line rejected the whole file (strict UTF-8).
    path = tmp_path / "scan.xyz"
    path.write_bytes("# Température\nx y z\n".encode("latin-1") + rows.encode())
    np.testing.assert_array_equal(read_points(path), points)
    # A comment holding the word end_header ended the header there.
    vertex = [("vertex", [(c, "double") for c in "xyz"], points)]
    data = _ply_bytes("binary_little_endian", vertex)
    path = tmp_path / "scan.ply"
    path.write_bytes(data.replace(b"obj_info none", b"comment see end_header below"))
    np.testing.assert_array_equal(read_points(path), points)
    # Faces after the vertices are read (all at once where every face has three corners, item
    # by item otherwise) so that the data's end can confirm the vertex count.
    for polygons in (faces.tolist(), [f + [f[0]] * (i % 2) for i, f in enumerate(faces.tolist())]):
        face = ("face", [("vertex_indices", ("list", "uchar", "int"))], [[f] for f in polygons])
        path.write_bytes(_ply_bytes("binary_big_endian", vertex + [face]))
        np.testing.assert_array_equal(read_points(path), points)
        path.write_bytes(_ply_bytes("binary_big_endian", vertex + [face])[:-1])
        with pytest.raises(ValueError, match="ends within its face element"):
            read_points(path)


def test_read_obj_and_off_that_meshio_refused(sphere, tmp_path):
    points, faces = sphere[:2]
    rows = [f"{x:.17g} {y:.17g} {z:.17g}" for x, y, z in points]
    quads = [f"4 {a} {b} {c} {a}" for a, b, c in faces[:4]]
    cases = {
        # comments among the vertices, quads and face colours ("unmatched data", "can only
        # read triangular faces" from meshio)
        "comments.off": [
            "OFF",
            f"{len(rows)} 4 0",
            "# vertices",
            *rows[:5],
            "# more",
            *rows[5:],
            *quads,
        ],
        "colours.off": [
            "COFF",
            f"{len(rows)} 2 0",
            *(r + " 255 0 0 255" for r in rows),
            "3 0 1 2 255 0 0",
            "3 1 2 3 0 255 0",
        ],
        "counts_on_header.off": [f"OFF {len(rows)} 0 0", *rows],
        # v lines of different lengths ("inhomogeneous shape")
        "mixed.obj": [f"v {r}" + (" 1.0" if i % 2 else " 0.5 0.5 0.5") for i, r in enumerate(rows)]
        + ["vn 0 0 1", "f 1 2 3"],
    }
    for name, lines in cases.items():
        path = tmp_path / name
        path.write_text("\n".join(lines) + "\n")
        np.testing.assert_array_equal(read_points(path), points, err_msg=name)
    bad = {
        "faceless.obj": (["f 1 2 3"], "no vertices"),
        "word.obj": (["v 0 0 1", "v 0 one 0"], "line 2, a vertex, is not x, y, z numbers"),
        "short.off": (["OFF", "3 0 0", "0 0 1", "0 1", "1 0 0"], "line 4, a vertex"),
        "four.off": (["4OFF", "1 0 0", "0 0 0 1"], "4OFF and nOFF"),
    }
    for name, (lines, words) in bad.items():
        path = tmp_path / name
        path.write_text("\n".join(lines) + "\n")
        with pytest.raises(ValueError, match=words):
            read_points(path)


def test_read_points_npy_and_integer_arrays(tmp_path):
    grid = np.stack(np.meshgrid(np.arange(4), np.arange(3)), -1).reshape(-1, 2)
    with open(tmp_path / "grid.NPY", "wb") as fh:  # np.save would append ".npy" to the name
        np.save(fh, grid)  # the extension is matched case-insensitively
    got = read_points(tmp_path / "grid.NPY")
    assert got.dtype == np.float64 and np.array_equal(got, grid)


@pytest.mark.parametrize("kind", ["csv-header", "xyz", "ply-binary", "obj", "off"])
def test_info_reads_each_format(kind, sphere, tmp_path, capsys):
    points, faces, area, volume = sphere
    path = tmp_path / f"sphere.{FORMATS[kind]}"
    _write(kind, path, points, faces)
    code, out, err = run(capsys, "info", path)
    assert code == 0, err
    assert re.search(r"^points\s+362 in R\^3 \(float64\)", out, re.MULTILINE)
    assert value(out, "area") == pytest.approx(area, rel=1e-9)
    assert value(out, "volume") == pytest.approx(volume, rel=1e-9)
    assert abs(value(out, "area") / (4 * np.pi) - 1) < 0.009
    assert value(out, "components") == 1
    assert re.search(r"^boundary\s+0 open rings \(closed surface\)", out, re.MULTILINE)
    assert "repairs         ties=0, uncertified=0, orientation=0, on_normal=0, pca_frame=0, " in out
    assert "k_min=12" in out and "triangles_max=6" in out
    # Progress goes to stderr, with timings; stdout holds only the report.
    assert "reading" in err and "building rings" in err and re.search(r"\d\.\d\d s", err)
    assert "lmm-jax:" not in out


def test_info_open_surface_and_higher_dimension(tmp_path, capsys):
    np.save(tmp_path / "plane.npy", lmm.planar_grid(12))
    code, out, err = run(capsys, "info", tmp_path / "plane.npy", "-q")
    assert code == 0, err
    assert err == ""  # --quiet
    assert value(out, "boundary") == 44  # the rim of a 12 x 12 grid
    assert value(out, "area") == pytest.approx(1.0, rel=1e-9)  # the unit square, exactly
    assert "volume          not computed: 44 rings are open" in out

    np.save(tmp_path / "torus.npy", lmm.flat_torus(16))
    code, out, err = run(capsys, "info", tmp_path / "torus.npy", "-q")
    assert code == 0, err
    assert re.search(r"^points\s+256 in R\^4", out, re.MULTILINE)
    assert "volume          not computed: the points are in R^4, volume needs R^3" in out


def test_info_fixed_k_float32_and_columns(sphere, tmp_path, capsys):
    points, _, area, _ = sphere
    normals = points  # an .xyz with normals: six columns, of which the first three are points
    np.savetxt(tmp_path / "oriented.xyz", np.hstack([points, normals]))
    x64 = jax.config.jax_enable_x64
    code, out, err = run(
        capsys, "info", tmp_path / "oriented.xyz", "--columns", "0,1,2", "--neighbors", "10",
        "--no-x64",
    )  # fmt: skip
    assert code == 0, err
    assert jax.config.jax_enable_x64 == x64  # main restores the setting
    assert "(float32)" in out and "K = 10" in err and "k_max=10" in out
    assert value(out, "area") == pytest.approx(area, rel=1e-5)

    code, out, err = run(capsys, "info", tmp_path / "oriented.xyz", "--columns", "0,1,6")
    assert code == 2 and "--columns 6 is out of range" in err


def test_info_gap_pass_can_be_turned_off(tmp_path, capsys):
    # Two unit spheres 0.1 apart: the gap pass rebuilds the rings that bridge them.
    pair = np.concatenate([lmm.random_sphere(3000, seed=1), lmm.random_sphere(3000, seed=2)])
    pair[3000:, 0] += 2.1
    np.save(tmp_path / "pair.npy", pair)
    facing = {}
    for flag in ("--gap-pass", "--no-gap-pass"):
        code, out, err = run(capsys, "info", tmp_path / "pair.npy", flag)
        assert code == 0, err
        facing[flag] = int(re.search(r"facing=(\d+)", out).group(1))
    assert facing["--gap-pass"] > 0 and facing["--no-gap-pass"] == 0


def test_info_refuses_isolated_points_unless_allowed(tmp_path, capsys):
    points = np.concatenate([lmm.random_sphere(3000, seed=10), [[0.0, 0.0, 1.5]]])
    np.save(tmp_path / "outlier.npy", points)
    code, out, err = run(capsys, "info", tmp_path / "outlier.npy")
    assert code == 2 and out == ""
    assert "isolated point(s) (rows 3000)" in err and "--allow-isolated" in err
    code, out, err = run(capsys, "info", tmp_path / "outlier.npy", "--allow-isolated")
    assert code == 0, err


def test_info_with_normals_from_the_file(sphere, tmp_path, capsys):
    points, _, area, _ = sphere
    np.savetxt(tmp_path / "oriented.xyz", np.hstack([points, -2.0 * points]))
    code, out, err = run(
        capsys, "info", tmp_path / "oriented.xyz", "--columns", "0,1,2", "--normals", "3,4,5"
    )
    assert code == 0, err
    expected = float(lmm.area(points, lmm.build_rings(points, normals=points)))
    assert value(out, "area") == pytest.approx(expected, rel=1e-9)  # printed to 10 digits
    assert value(out, "area") == pytest.approx(area, rel=1e-3)
    # A sphere has no far face.
    assert "facing=0, ray_parity=0, neighbor_frame=0 (points with each flag)" in out
    # Without --columns, the coordinates are the columns that are not normals.
    assert main(["info", str(tmp_path / "oriented.xyz"), "--normals", "3,4,5", "-q"]) == 0
    assert value(capsys.readouterr().out, "area") == pytest.approx(expected, rel=1e-9)
    for normals, message in (("3,4,9", "--normals 9 is out of range"), ("3,4", "shape")):
        code, out, err = run(
            capsys, "info", tmp_path / "oriented.xyz", "--columns", "0,1,2", "--normals", normals
        )
        assert code == 2 and message in err, err
    # Normals in every column but one leave no coordinates ("n = 0" had said the points live in
    # R^0).
    code, out, err = run(capsys, "info", tmp_path / "oriented.xyz", "--normals", "1,2,3,4,5")
    assert code == 2 and "leaves 1 for the coordinates" in err, err


def test_spectrum_prints_writes_and_plots(npy, sphere, tmp_path, capsys):
    out_npz, out_csv, png = tmp_path / "s.npz", tmp_path / "s.csv", tmp_path / "s.png"
    code, out, err = run(capsys, "spectrum", npy, "-k", 9, "--out", out_npz, "--plot", png)
    assert code == 0, err
    values = spectrum_values(out)
    assert len(values) == 9
    assert abs(values[0]) < 1e-10
    np.testing.assert_allclose(values[1:], EXACT[1:], rtol=0.02)  # 5.94 for 6 at this size
    with np.load(out_npz) as saved:
        assert set(saved.files) == {"eigenvalues", "eigenvectors", "points"}
        np.testing.assert_allclose(saved["eigenvalues"], values, rtol=1e-9, atol=1e-12)
        assert saved["eigenvectors"].shape == (362, 9)
        np.testing.assert_array_equal(saved["points"], sphere[0])
        first = saved["eigenvectors"][:, 0]
        assert np.ptp(first) < 1e-8 * np.abs(first).max()  # the constant eigenfunction
    assert png.read_bytes()[:8] == PNG
    assert "solving for 9 eigenpairs" in err and f"wrote {out_npz}" in err

    code, out, err = run(capsys, "spectrum", npy, "--count", 4, "--out", out_csv, "-q")
    assert code == 0, err
    table = np.loadtxt(out_csv, delimiter=",", skiprows=1)
    assert out_csv.read_text().splitlines()[0] == "index,eigenvalue"
    np.testing.assert_array_equal(table[:, 0], np.arange(4))
    np.testing.assert_allclose(table[:, 1], values[:4], rtol=1e-9, atol=1e-12)


def test_warnings_go_to_stderr_between_progress_lines(tmp_path, capsys):
    small = lmm.icosphere(3)  # two disjoint spheres: eigs warns, one zero per component
    np.save(tmp_path / "two.npy", np.vstack([small, small + [3.0, 0.0, 0.0]]))
    code, out, err = run(capsys, "spectrum", tmp_path / "two.npy", "-k", 3)
    assert code == 0, err
    np.testing.assert_allclose(spectrum_values(out)[:2], 0, atol=1e-9)
    lines = err.splitlines()
    warning = next(i for i, line in enumerate(lines) if line.startswith("lmm-jax: warning:"))
    assert "2 connected components" in lines[warning]
    assert lines[warning - 1] == "lmm-jax: solving for 3 eigenpairs ..."
    assert re.fullmatch(r"lmm-jax: solving for 3 eigenpairs: done, \d+\.\d\d s", lines[warning + 1])


def test_spectrum_options(npy, capsys):
    code, out, err = run(
        capsys, "spectrum", npy, "-k", 4, "--mass", "consistent", "--symmetrize", "select",
        "--method", "sparse", "-q",
    )  # fmt: skip
    assert code == 0, err
    np.testing.assert_allclose(spectrum_values(out)[1:], 2.0, rtol=0.02)


def test_demo(tmp_path, capsys):
    png = tmp_path / "demo.png"
    code, out, err = run(capsys, "demo", "--nu", NU, "--plot", png)
    assert code == 0, err
    assert "area" in out and "volume" in out and "rings" in out
    assert abs(value(out, "area") / (4 * np.pi) - 1) < 0.009
    line = re.search(r"^eigenvalues\s+(.*)$", out, re.MULTILINE).group(1)
    eigenvalues = np.array(line.split(), dtype=float)
    assert len(eigenvalues) == 16
    np.testing.assert_allclose(eigenvalues[1:9], EXACT[1:], rtol=0.02)
    assert "exact l(l+1)" in out and "d area / d p" in out
    pole_to_pole = value(out, "distance")
    assert 0.97 * np.pi < pole_to_pole <= np.pi  # the polyhedron's path is slightly shorter
    assert png.read_bytes()[:8] == PNG


def test_distance_from_the_pole(npy, sphere, tmp_path, capsys):
    points = sphere[0]
    pole, antipode = int(np.argmax(points[:, 2])), int(np.argmin(points[:, 2]))
    out_npz, png = tmp_path / "d.NPZ", tmp_path / "d.png"  # np.savez would add ".npz"
    code, out, err = run(
        capsys, "distance", npy, "--source", pole, "--out", out_npz, "--plot", png,
        "--method", "sweep",  # the same equations as the default fmm; faster on tiny clouds
    )  # fmt: skip
    assert code == 0, err
    assert value(out, "source") == pole
    line = re.search(r"^distance\s+min (\S+)\s+mean (\S+)\s+max (\S+)$", out, re.MULTILINE)
    low, mean, high = map(float, line.groups())
    # The ring distances are those of the inscribed polyhedron: slightly below the angle.
    assert low == 0 and 0.97 * np.pi < high <= np.pi
    assert re.search(
        rf"^farthest\s+point {antipode} at distance {high:.10g}, \(", out, re.MULTILINE
    )
    assert "unreachable" not in out
    with np.load(out_npz) as saved:
        assert set(saved.files) == {"distance", "points", "sources"}
        dist = saved["distance"]
        np.testing.assert_array_equal(saved["sources"], [pole])
        np.testing.assert_array_equal(saved["points"], points)
    exact = np.arccos(np.clip(points @ points[pole], -1, 1))
    assert np.abs(dist - exact).max() < 0.1 and dist.mean() == pytest.approx(mean, rel=1e-9)
    assert png.read_bytes()[:8] == PNG
    assert "geodesic distance from 1 source" in err


def test_distance_several_sources_and_components(tmp_path, capsys):
    """Two disjoint spheres, sources on the first: the second is unreachable (inf)."""
    small = lmm.icosphere(4)  # 162 points
    points = np.vstack([small, small + [3.0, 0.0, 0.0]])
    np.save(tmp_path / "two.npy", points)
    north, south = int(np.argmax(small[:, 2])), int(np.argmin(small[:, 2]))
    out_csv = tmp_path / "d.csv"
    code, out, err = run(
        capsys, "distance", tmp_path / "two.npy", "--source", south, "--source", north,
        "--source", north, "--method", "sweep", "--out", out_csv,
    )  # fmt: skip
    assert code == 0, err
    assert f"sources         {min(north, south)}, {max(north, south)}\n" in out  # sorted, unique
    assert "unreachable     162 points (distance inf)" in out
    assert out_csv.read_text().splitlines()[0] == "index,distance"
    table = np.loadtxt(out_csv, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(table[:, 0], np.arange(324))
    dist = table[:, 1]
    assert np.isinf(dist[162:]).all() and np.isfinite(dist[:162]).all()
    exact = np.arccos(np.clip(small @ small[[north, south]].T, -1, 1)).min(axis=1)
    assert dist[[north, south]].tolist() == [0, 0]
    assert np.abs(dist[:162] - exact).max() < 0.1
    # Over the reachable points: 0 at the sources, ~ pi / 2 at the equator.
    assert re.search(r"^distance\s+min 0\s+mean \S+\s+max 1\.5", out, re.MULTILINE)


def test_help_explains_every_option(capsys):
    assert main(["--help"]) == 0
    top = capsys.readouterr().out
    assert all(name in top for name in ("demo", "info", "spectrum", "distance"))
    assert main(["spectrum", "--help"]) == 0
    text = capsys.readouterr().out
    options = "--count --out --plot --neighbors --gap-pass --no-gap-pass --x64 --no-x64 --quiet"
    options += " --columns --mass --allow-isolated --cache --no-cache"
    for option in options.split() + ["--symmetrize", "--method", ".ply", ".obj", ".off"]:
        assert option in text, option
    assert main(["distance", "--help"]) == 0
    text = capsys.readouterr().out
    for option in ("--source", "--method", "--out", "--plot", "--neighbors", "--normals"):
        assert option in text, option
    # Every method of lmm_jax.distance, and the default named as the library's.
    words = " ".join(text.split())
    assert all(f"{method} (" in words for method in lmm.DISTANCE_METHODS)
    assert "parallel (the default" in words


def console(*args, env: dict) -> subprocess.CompletedProcess:
    """``lmm-jax ARGS`` as the console script runs it, in a process of its own, with ``env``
    added to the environment (and no JAX cache folder of the caller's)."""
    environ = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    return subprocess.run(
        [sys.executable, "-m", "lmm_jax._cli", *map(str, args)],
        env={**environ, **env},
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_console_keeps_compiled_kernels(npy, tmp_path):
    folder = tmp_path / "home" / "lmm-jax" / "xla"
    first = console("info", npy, "-q", env={"XDG_CACHE_HOME": str(tmp_path / "home")})
    assert first.returncode == 0 and first.stderr == "", first.stderr
    written = sorted(folder.iterdir())
    assert written, "nothing cached"
    # A second run finds every kernel there: the same output, no new entry.
    again = console("info", npy, "-q", env={"XDG_CACHE_HOME": str(tmp_path / "home")})
    assert again.returncode == 0 and again.stdout == first.stdout
    assert sorted(folder.iterdir()) == written
    # --no-cache writes nothing; JAX's own setting takes precedence over ours.
    off = console("info", npy, "-q", "--no-cache", env={"XDG_CACHE_HOME": str(tmp_path / "off")})
    assert off.returncode == 0 and off.stdout == first.stdout and not (tmp_path / "off").exists()
    own = {"XDG_CACHE_HOME": str(tmp_path / "x"), "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "j")}
    own["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"  # JAX's default, 1 s, keeps none
    assert console("info", npy, "-q", env=own).returncode == 0
    assert any((tmp_path / "j").iterdir()) and not (tmp_path / "x").exists()


def test_cache_folder_is_trimmed_oldest_first(tmp_path):
    for i in range(10):
        f = tmp_path / f"entry{i}"
        f.write_bytes(b"x" * 100)
        os.utime(f, (1000 + i, 1000 + i))
    _trim_cache(tmp_path, 1000)  # at the limit: kept
    assert len(list(tmp_path.iterdir())) == 10
    _trim_cache(tmp_path, 900)  # over it: the oldest go, down to half the limit
    assert sorted(f.name for f in tmp_path.iterdir()) == [f"entry{i}" for i in range(6, 10)]
    _trim_cache(tmp_path / "missing", 0)  # no folder yet: nothing to do


# --------------------------------------------------------------------------------------------
# Errors: status 2 and one line naming the problem, never a traceback.


def _bad_files(tmp_path, points):
    """(file, words the message must contain) for each unreadable input."""
    cases = []

    def add(name, words, write):
        path = tmp_path / name
        write(path)
        cases.append((path, words))

    add("cloud.vtk", ["unknown file format '.vtk'", ".npy", ".ply"], lambda p: p.write_text("x"))
    add("noext", ["unknown file format '(no extension)'"], lambda p: p.write_text("x"))
    add(
        "keys.npz",
        ["no array named 'points'", "several 2-D arrays", "a (362, 3)", "b (362, 3)"],
        lambda p: np.savez(p, a=points, b=points),
    )
    add(
        "flat.npz",
        ["no 2-D array", "x (5,)"],
        lambda p: np.savez(p, x=np.zeros(5)),
    )
    add(
        "words.csv",
        ["not a numeric table", "line 3", "'1,oops,2'"],
        lambda p: p.write_text("x,y,z\n0,0,1\n1,oops,2\n"),
    )
    add(
        "commas.csv",
        ["line 2 is not numeric", "an empty field: a trailing or doubled comma?"],
        lambda p: p.write_text("0,0,1\n0,1,0,\n1,0,0\n"),
    )
    add(
        "binary.xyz",
        ["line 2 is not numeric", "control characters: is the file binary?"],
        lambda p: p.write_bytes(b"0 0 1\n0 1\x00 0\n1 0 0\n"),
    )
    add(
        "ragged.txt",
        ["line 3 has 2 columns, earlier lines 3"],
        lambda p: p.write_text("0 0 1\n0 1 0\n1 0\n"),
    )
    add("empty.xyz", ["no data"], lambda p: p.write_text("# only a comment\n\n"))
    add("header.csv", ["no data rows after the header"], lambda p: p.write_text("x,y,z\n"))
    add("vector.npy", ["2-D array", "(362,)"], lambda p: np.save(p, points[:, 0]))
    add("text.npy", ["real numeric array", "dtype <U1"], lambda p: np.save(p, np.full((4, 3), "a")))
    add("broken.npy", ["not a readable .npy"], lambda p: p.write_bytes(b"\x93NUMPY garbage"))
    add("broken.npz", ["not a readable .npz"], lambda p: p.write_bytes(b"PK not a zip"))
    # meshio loops forever on a truncated PLY or OFF header: the reader must refuse it first.
    add(
        "truncated.ply",
        ["PLY header has no end_header"],
        lambda p: p.write_text("ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\n"),
    )
    add(
        "truncated.off", ["ends before its vertex and face counts"], lambda p: p.write_text("OFF\n")
    )
    add("notply.ply", ["not a PLY file"], lambda p: p.write_text("solid cube\n"))
    add(
        "broken.ply",
        ["PLY vertices have no y or z property", "(they have: x)"],
        lambda p: p.write_text(
            "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nend_header\n1\n"
        ),  # fmt: skip
    )
    add("broken.off", ["counts line", "'3 1'"], lambda p: p.write_text("OFF\n3 1\n0 0 0\n"))
    # Headers that made meshio exit the interpreter (SystemExit), or that it read silently
    # wrong: counts that are not the data's, a first row taken for a header.
    ply = "ply\nformat {} 1.0\nelement vertex {}\n" + "".join(
        f"property float {c}\n" for c in "xyz"
    )
    rows = "".join(f"{x} {y} {z}\n" for x, y, z in points[:5])
    for name, fmt, count, words in (
        ("count.ply", "ascii", "abc", ["bad PLY element line", "'element vertex abc'"]),
        ("negative.ply", "ascii", "-5", ["bad PLY element line"]),
        ("format.ply", "weird", "5", ["PLY format line", "weird"]),
        ("high.ply", "ascii", "7", ["declares 7 vertices", "5 data lines"]),
        ("low.ply", "ascii", "3", ["declares 3 vertices", "5 data lines"]),
        ("short.ply", "binary_little_endian", "7", ["declares 7", "5 readable vertices"]),
    ):
        body = points[:5].astype("<f4").tobytes() if fmt != "ascii" else rows.encode()
        data = (ply.format(fmt, count) + "end_header\n").encode() + body
        add(name, words, functools.partial(Path.write_bytes, data=data))
    vertex = "element vertex 5\n" + "".join(f"property float {c}\n" for c in "xyz")
    for name, header, words in (
        ("property.ply", "element vertex 5\nproperty float\n", ["bad PLY property line"]),
        ("type.ply", "element vertex 5\nproperty float128 x\n", ["'property float128 x'"]),
        ("twice.ply", vertex + "property float x\n", ["element vertex has two 'x'"]),
        ("typo.ply", "elemnt vertex 5\n", ["unexpected PLY header line 'elemnt vertex 5'"]),
        ("novertex.ply", "element face 0\n", ["declares no vertex element"]),
    ):
        text = f"ply\nformat ascii 1.0\n{header}end_header\n{rows}"
        add(name, words, functools.partial(Path.write_text, data=text))
    add("noformat.ply", ["no format line"], lambda p: p.write_text(f"ply\n{vertex}end_header\n"))
    add(
        "row.ply",
        ["PLY vertex 1 is not 3 numeric properties", "'0 1'"],
        lambda p: p.write_text(
            f"ply\nformat ascii 1.0\n{vertex}end_header\n0 0 1\n0 1\n" + rows[-16:] * 3
        ),
    )
    faces_first = "ply\nformat binary_big_endian 1.0\nelement face 2\n"
    faces_first += "property list uchar int vertex_indices\n" + vertex + "end_header\n"
    add(
        "faces.ply",
        ["ends within its face element (item 1 of 2 declared)"],
        lambda p: p.write_bytes(faces_first.encode() + b"\x03" + b"\x00" * 12 + b"\x03\x00"),
    )
    add("noheader.off", ["not an OFF file"], lambda p: p.write_text(rows))
    add("negative.off", ["counts line", "'-5 0 0'"], lambda p: p.write_text(f"OFF\n-5 0 0\n{rows}"))
    add(
        "low.off",
        ["declares 3 vertices", "5 data lines"],
        lambda p: p.write_text(f"OFF\n3 0 0\n{rows}"),
    )
    add(
        "flat.obj", ["need x, y and z", "2 values"], lambda p: p.write_text("v 0 1\nv 1 0\nv 1 1\n")
    )
    add(
        "firstrow.xyz",
        ["line 1 is not numeric", "'0 abc 1'"],
        lambda p: p.write_text("0 abc 1\n" + rows),
    )
    add(
        "member.npz",
        ["member 'points' is not a .npy array"],
        lambda p: zipfile.ZipFile(p, "w").writestr("points.npy", b"not an array"),
    )

    def save_npy(path):  # under any name: np.save(path) would append ".npy"
        with path.open("wb") as file:
            np.save(file, points)

    add("array.npz", ["a .npy array, not a .npz archive", "rename"], save_npy)

    # It gave a traceback (np.load returns an archive, which was taken for an array).
    def save_npz(path):
        with path.open("wb") as file:
            np.savez(file, points=points)

    add("archive.npy", ["a .npz archive", "rename it to .npz"], save_npz)
    add(
        "utf16.csv",
        ["looks UTF-16", "save it as UTF-8"],
        lambda p: p.write_text("".join(f"{x},{y},{z}\n" for x, y, z in points[:9]), "utf-16"),
    )
    # A binary PLY whose header declares fewer vertices than it holds: the rest were dropped
    # without a word (300 of 362 points, area 11.7 against 12.5).
    add(
        "fewer.ply",
        ["bytes follow the elements the header declares (3 vertices)", "fix the counts"],
        lambda p: p.write_bytes(
            (ply.format("binary_little_endian", 3) + "end_header\n").encode()
            + points[:5].astype("<f4").tobytes()
        ),
    )
    # A value too many on one line and one too few on a later one: the totals agree, and
    # every row between them was shifted.
    add(
        "shifted.ply",
        ["PLY vertex 1 is not 3 numeric properties"],
        lambda p: p.write_text(
            ply.format("ascii", 5) + "end_header\n0 0 1\n0 1 0 7\n1 0 0\n0 0\n0 0 -1\n"
        ),
    )
    add(
        "text.npz",
        ["no array named 'points'", "readme.txt (not an array)"],
        lambda p: zipfile.ZipFile(p, "w").writestr("readme.txt", b"hello"),
    )
    add(
        "times.npy",
        ["real numeric array", "timedelta64"],
        lambda p: np.save(p, np.zeros((5, 3), "m8[s]")),
    )
    # Files that read but that the library rejects (its ValueError / TypeError).
    add("line.csv", ["n >= 2"], lambda p: np.savetxt(p, points[:, 0]))
    add("twins.npy", ["duplicate", "np.unique"], lambda p: np.save(p, np.vstack([points] * 2)))
    add("nan.npy", ["NaN"], lambda p: np.save(p, np.where(points > 0.99, np.nan, points)))
    return cases


def test_unreadable_files_exit_2(sphere, tmp_path, capsys):
    for path, words in _bad_files(tmp_path, sphere[0]):
        code, out, err = run(capsys, "info", path)
        assert code == 2, path
        message = err.strip().splitlines()[-1]
        assert message.startswith("lmm-jax: error: "), err
        assert all(w in message for w in words), (words, message)
        assert "Traceback" not in err and out == ""


def test_missing_file_and_directory(tmp_path, capsys):
    code, _, err = run(capsys, "spectrum", tmp_path / "absent.npy")
    assert code == 2 and "absent.npy: no such file" in err
    code, _, err = run(capsys, "info", tmp_path)
    assert code == 2 and "not a file" in err


def test_optional_dependencies_missing(sphere, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "meshio", None)  # makes `import meshio` fail
    for kind in ("obj", "off", "ply-binary"):  # the mesh formats do not need it
        path = tmp_path / f"sphere.{FORMATS[kind]}"
        _write(kind, path, *sphere[:2])
        assert main(["info", str(path), "-q"]) == 0
    capsys.readouterr()
    for name in ("matplotlib", "matplotlib.backend_bases", "matplotlib.figure"):
        monkeypatch.setitem(sys.modules, name, None)
    code, out, err = run(capsys, "demo", "--plot", tmp_path / "demo.png")
    assert code == 2 and 'pip install "lmm-jax[plot]"' in err
    assert out == ""  # refused before computing anything


def test_bad_options_exit_2(npy, sphere, tmp_path, capsys):
    (tmp_path / "dir.npz").mkdir()
    cloud_npz, big, wide = tmp_path / "cloud.npz", tmp_path / "big.npy", tmp_path / "wide.xyz"
    np.savez(cloud_npz, points=sphere[0])
    np.save(big, lmm.random_sphere(600, seed=0))  # "auto" solves it with the sparse solver
    np.savetxt(wide, np.hstack([sphere[0], sphere[0], np.ones((len(sphere[0]), 1))]))
    cases = [
        (["info", npy, "--neighbors", 400], "--neighbors 400 is out of range", "[3, 361]"),
        (["info", npy, "--neighbors", 2], "--neighbors 2 is out of range", "[3, 361]"),
        (["spectrum", npy, "-k", 362], "-k 362 is out of range", "[1, 361]"),
        (["spectrum", npy, "-k", 0], "argument -k/--count", "positive integer"),
        (["spectrum", npy, "-k", "many"], "argument -k/--count", "'many'"),
        (["spectrum", npy, "--out", tmp_path / "s.txt"], "unknown output format '.txt'", ".npz"),
        (["spectrum", npy, "--out", tmp_path / "no" / "s.npz"], "does not exist", "no"),
        (["spectrum", npy, "--plot", tmp_path / "s.xyz"], "--plot", "unknown output format"),
        (["spectrum", npy, "--method", "magic"], "argument --method", "invalid choice"),
        (["info", npy, "--columns", "x"], "argument --columns", "comma-separated"),
        (["distance", npy, "--source", 362], "--source 362 is out of range", "0 .. 361"),
        (["distance", npy, "--source", -1], "argument --source", "start at 0"),
        (["distance", npy], "required", "--source"),
        (["distance", npy, "--source", 0, "--method", "magic"], "--method", "invalid choice"),
        (["distance", npy, "--source", 0, "--out", tmp_path / "d.npy"], "'.npy'", ".csv"),
        (["info", npy, "--columns", "0,0,1"], "--columns names column 0 twice"),
        (["info", npy, "--columns", "0,1,-3"], "--columns names column 0 twice"),
        (["info", npy, "--columns", "0,1", "--normals", "1,2,0"], "both name column 0"),
        (["spectrum", npy, "--method", "sparse", "-k", 361], "-k 361", "with --method sparse"),
        (["spectrum", npy, "--out", tmp_path / "dir.npz"], "is a directory", "--out"),
        (["spectrum", npy, "--plot", tmp_path / "s.pgf"], "unknown output format '.pgf'"),
        (["distance", cloud_npz, "--source", 0, "--out", cloud_npz], "is the input file"),
        (["spectrum", big, "-k", 599], "-k 599", "auto picks it above 500 points"),
        (["info", wide, "--normals", "3,4,5"], "--normals needs coordinates in R^3", "0,1,2,6"),
        (["demo", "--nu", 1], "argument --nu", "at least 2"),
        (["info"], "required", "FILE"),
        (["transmogrify"], "invalid choice", "transmogrify"),
        ([], "required", "COMMAND"),
    ]
    for args, *words in cases:
        code, out, err = run(capsys, *args)
        assert code == 2, args
        assert all(w in err for w in words), (args, err)
        assert "Traceback" not in err
        assert err.count("error:") == 1 and "usage:" not in err, err  # argparse's too
    # Options that cannot work are refused before the (long) solve, and nothing is written.
    assert "solving" not in run(capsys, "spectrum", npy, "--out", tmp_path / "s.txt")[2]
    assert not (tmp_path / "s.txt").exists()


def test_text_table_of_more_columns_warns(sphere, tmp_path, capsys):
    # x y z nx ny nz read as a cloud in R^6 gave twice the area, without a word.
    path = tmp_path / "scan.xyz"
    np.savetxt(path, np.hstack([sphere[0], sphere[0]]))
    code, out, err = run(capsys, "info", path, "-q")
    assert code == 0 and "all 6 columns of" in err and "--columns" in err
    code, out, err = run(capsys, "info", path, "-q", "--columns", "0,1,2")
    assert code == 0 and "warning" not in err
    assert value(out, "area") == pytest.approx(sphere[2], rel=0.01)


def test_demo_with_open_rings(capsys):
    # Three neighbours leave rings open: the volume is not computed, the rest still runs.
    code, out, err = run(capsys, "demo", "--nu", 4, "--neighbors", 3, "-q")
    assert code == 0, err
    assert re.search(r"^volume +not computed: \d+ rings are open", out, re.MULTILINE), out
    assert "eigenvalues" in out and "distance" in out


def test_closed_stdout_ends_quietly(npy):
    """``lmm-jax info FILE | head -1``: the reader goes away; no error, no traceback."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "lmm_jax._cli", "info", str(npy), "-q", "--no-cache"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # every write to stdout now fails with EPIPE
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141 and err == "", err
