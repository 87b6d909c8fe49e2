"""Benchmarks of lmm_jax against the paper (Lai, Liang, Zhao, Table 1) and robust_laplacian.

Run from the repository root::

    python benchmarks/run.py            # full run (about 7 minutes on 2 cores)
    python benchmarks/run.py --quick    # skips the 1M-point speed rows (under 3 minutes)

Prints markdown tables and writes ``issue2.md`` (the tables) and ``issue2.json`` (the raw
numbers) to ``--out`` (default ``benchmarks/results``). See ``benchmarks/README.md``.

Speed and memory are measured in fresh subprocesses of this script (``--worker``), one per
library and size, so each peak RSS belongs to one measurement and "cold" really is the first
call in a new process.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib.metadata
import json
import os
import platform
import resource
import shlex
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DATA = (REPO / ".." / "shared" / "data").resolve()

SPHERE_AREA = 4.0 * np.pi
SPHERE_VOLUME = 4.0 * np.pi / 3.0
TORUS_AREA = 4.0 * np.pi**2

# Paper, Table 1: uniform sampling on S^2 (N = 10 nu^2 + 2) and the flat torus in R^4 (N = m^2).
PAPER_SPHERE = {
    10: dict(area=12.5278, area_err=0.307, volume=4.1605, volume_err=0.675),
    14: dict(area=12.5466, area_err=0.157, volume=4.1743, volume_err=0.345),
    20: dict(area=12.5567, area_err=0.077, volume=4.1817, volume_err=0.169),
    28: dict(area=12.5614, area_err=0.039, volume=4.1852, volume_err=0.086),
    40: dict(area=12.5640, area_err=0.019, volume=4.1870, volume_err=0.042),
}
PAPER_TORUS = {
    32: dict(area=39.3517, area_err=0.321),
    45: dict(area=39.4143, area_err=0.162),
    64: dict(area=39.4467, area_err=0.080),
    90: dict(area=39.4624, area_err=0.041),
    127: dict(area=39.4704, area_err=0.020),
}
RANDOM_SIZES = (2000, 4000, 8000, 16000)
RANDOM_SEED = 0
TOUCH_N = 3000  # points per sphere of section 3c
TOUCH_GAPS = (0.01, 0.02, 0.04)
TOUCH_SPEED_N, TOUCH_SPEED_GAP = 20_000, 0.02  # points per sphere and gap of 3c's speed row
DIAG_SIZES = (16000, 32000)
SPEED_SIZES = (100_000, 1_000_000)
# Fresh-process pairs (ours, then robust_laplacian) at the first size. This shared machine's
# speed drifts: robust_laplacian alone took 5.2-12.4 s at 100k over ten runs, so one pair's
# ratio moves with it; the tables show the pair with the median first-call ratio.
SPEED_PAIRS = 3
CACHE_VAR = "JAX_COMPILATION_CACHE_DIR"  # JAX's persistent compilation cache folder
SHAPES = ("spot", "cheburashka")
SHAPE_REPEATS = 3  # timed calls per library and shape of section 4

# robust_laplacian.point_cloud_laplacian(points, mollify_factor=1e-05, n_neighbors=30): we call
# it with its defaults; it returns (L, M) with M the diagonal (lumped) mass matrix.
RL_CALL = "robust_laplacian.point_cloud_laplacian(points)  # mollify_factor=1e-5, n_neighbors=30"


# ------------------------------------------------------------------------------------------
# Helpers


def rel(value: float, truth: float) -> float:
    """Signed relative error ``(value - truth) / truth``."""
    return (value - truth) / truth


def fmt(x, render) -> str:
    """A table cell: ``-`` for missing, strings (error notes) as they are, else ``render(x)``."""
    if x is None:
        return "-"
    return x if isinstance(x, str) else render(x)


def pct(x, digits: int = 3) -> str:
    """``|x|`` as a percentage, the paper's convention; strings pass through."""
    return fmt(x, lambda v: f"{abs(v) * 100:.{digits}f}%")


def num(x, digits: int = 4) -> str:
    return fmt(x, lambda v: f"{v:.{digits}f}")


def short_error(exc: BaseException, limit: int = 600) -> str:
    msg = f"{type(exc).__name__}: {exc}".replace("\n", " ").replace("|", "/")
    return msg if len(msg) <= limit else msg[: limit - 3] + "..."


def md_table(headers: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def maxrss_mib() -> float:
    """Peak resident set size of this process so far, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def machine_info() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    try:
        commit = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--", "lmm_jax"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        commit += " (lmm_jax/ has uncommitted changes)" if dirty else ""
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    import jax

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "memory_gib": mem,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "x64": bool(jax.config.jax_enable_x64),
        "git_commit": commit,
        "versions": {
            d: version(d)
            for d in ("lmm-jax", "jax", "jaxlib", "numpy", "scipy", "robust_laplacian")
        },
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }


def rl_area(points: np.ndarray):
    """Area as the sum of robust_laplacian's point-cloud mass matrix, or the error text."""
    import robust_laplacian

    try:
        _, mass = robust_laplacian.point_cloud_laplacian(np.ascontiguousarray(points))
    except Exception as exc:  # noqa: BLE001 - recorded in the table
        return short_error(exc), None
    return float(mass.sum()), {"nnz": int(mass.nnz), "diagonal": bool(mass.nnz == mass.shape[0])}


def vertex_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh (what a scanner or mesher provides)."""
    p = points[faces]
    face_normals = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    normals = np.zeros_like(points)
    for s in range(3):
        np.add.at(normals, faces[:, s], face_normals)
    return normals


def ours(points: np.ndarray, *, volume: bool, normals=None):
    """Our area and (optionally) both volumes; each value is a float or an error string."""
    import lmm_jax as lmm

    out: dict = {}
    t0 = time.perf_counter()
    rings = lmm.build_rings(points, normals=normals)
    out["build_s"] = time.perf_counter() - t0
    out["rings"] = rings.stats()
    out["area"] = float(lmm.area(points, rings))
    out["mass_sum"] = float(lmm.mass_matrix(points, rings).sum())
    if volume:
        for method in ("tetra", "pca"):
            try:
                out[f"volume_{method}"] = float(lmm.volume(points, rings, method=method))
            except Exception as exc:  # noqa: BLE001 - recorded in the table
                out[f"volume_{method}"] = short_error(exc)
                if rings.n_boundary:  # newer lmm_jax: an approximation that skips open rings
                    try:
                        v = lmm.volume(points, rings, method=method, allow_open=True)
                        out[f"volume_{method}_allow_open"] = float(v)
                    except Exception as exc2:  # noqa: BLE001
                        out[f"volume_{method}_allow_open"] = short_error(exc2)
    return out


class Footnotes:
    """Long error messages as numbered footnotes, so table cells stay short."""

    def __init__(self) -> None:
        self.items: list[str] = []

    def ref(self, msg: str) -> str:
        if msg not in self.items:
            self.items.append(msg)
        return f"raises [{self.items.index(msg) + 1}]"

    def cell(self, value, fmt) -> str:
        return self.ref(value) if isinstance(value, str) else fmt(value)

    def lines(self) -> list[str]:
        return [f"[{i + 1}] `{m}`" for i, m in enumerate(self.items)]


def err_or_text(value, truth):
    return rel(value, truth) if isinstance(value, float) else value


# ------------------------------------------------------------------------------------------
# Sections


def section_sphere() -> dict:
    import lmm_jax as lmm

    raw = []
    for nu, paper in PAPER_SPHERE.items():
        p = lmm.icosphere(nu)
        o = ours(p, volume=True)
        ra, rinfo = rl_area(p)
        raw.append(dict(nu=nu, n=len(p), paper=paper, ours=o, rl_area=ra, rl_mass=rinfo))
    area_rows, vol_rows = [], []
    notes = Footnotes()
    for r in raw:
        o, pa = r["ours"], r["paper"]
        ra = r["rl_area"]
        diff = f"{o['area'] - ra:+.1e}" if isinstance(ra, float) else "-"
        area_rows.append(
            [
                r["n"],
                f"{pa['area']:.4f}",
                f"{pa['area_err']:.3f}%",
                num(o["area"]),
                pct(rel(o["area"], SPHERE_AREA)),
                notes.cell(ra, num),
                notes.cell(ra, lambda x: pct(rel(x, SPHERE_AREA))),
                diff,
            ]
        )
        vol_rows.append(
            [
                r["n"],
                f"{pa['volume']:.4f}",
                f"{pa['volume_err']:.3f}%",
                notes.cell(o["volume_tetra"], num),
                notes.cell(o["volume_tetra"], lambda x: pct(rel(x, SPHERE_VOLUME))),
                notes.cell(o["volume_pca"], num),
                notes.cell(o["volume_pca"], lambda x: pct(rel(x, SPHERE_VOLUME))),
            ]
        )
    same = all(
        isinstance(r["rl_area"], float) and abs(r["ours"]["area"] - r["rl_area"]) < 1e-9
        for r in raw
    )
    text = [
        "### 1. Paper Table 1: uniform (geodesic icosahedral) points on the unit sphere",
        "",
        "`lmm.icosphere(nu)`, nu = 10, 14, 20, 28, 40. Truth: area 4 pi = 12.5664, "
        "volume 4 pi / 3 = 4.1888. Error = |result - truth| / truth.",
        "",
        "Area:",
        "",
        md_table(
            [
                "N",
                "paper area",
                "paper err",
                "ours area",
                "ours err",
                "robust_laplacian area",
                "RL err",
                "ours - RL",
            ],
            area_rows,
        ),
        "",
        'Volume (ours: `method="tetra"`, the default, and `method="pca"`, eq. 20):',
        "",
        md_table(
            [
                "N",
                "paper volume",
                "paper err",
                "ours tetra",
                "tetra err",
                "ours pca (eq. 20)",
                "pca err",
            ],
            vol_rows,
        ),
        "",
        f"robust_laplacian: `{RL_CALL}`; area = `M.sum()` of its (diagonal) mass matrix.",
    ]
    if same:
        text.append(
            "Our area and robust_laplacian's agree to rounding on every icosphere: both are a "
            "third of the summed areas of the local Delaunay rings, and on this grid the local "
            "Delaunay triangulations are the same."
        )
    if notes.items:
        text += [""] + notes.lines()
    return {"key": "sphere_uniform", "markdown": "\n".join(text), "raw": raw}


def section_torus() -> dict:
    import lmm_jax as lmm

    raw, rows, rl_msgs = [], [], set()
    for m, paper in PAPER_TORUS.items():
        p = lmm.flat_torus(m)
        o = ours(p, volume=False)
        ra, _ = rl_area(p)
        if isinstance(ra, str):
            rl_msgs.add(ra)
        raw.append(dict(m=m, n=len(p), paper=paper, ours=o, rl_area=ra))
        rows.append(
            [
                len(p),
                f"{paper['area']:.4f}",
                f"{paper['area_err']:.3f}%",
                num(o["area"]),
                pct(rel(o["area"], TORUS_AREA)),
                "fails (3-D only)" if isinstance(ra, str) else num(ra),
            ]
        )
    text = [
        "### 2. Paper Table 1: flat torus (cos u, sin u, cos v, sin v) in R^4",
        "",
        "`lmm.flat_torus(m)`, m = 32, 45, 64, 90, 127 (an m x m grid). Truth: 4 pi^2 = 39.4784.",
        "",
        md_table(
            ["N", "paper area", "paper err", "ours area", "ours err", "robust_laplacian"], rows
        ),
        "",
    ]
    if rl_msgs:
        fails = [(r["n"], r["rl_area"]) for r in raw if isinstance(r["rl_area"], str)]
        text.append(
            "robust_laplacian works in R^3 only; calling it on these R^4 points raises, e.g. for "
            f"N = {fails[0][0]}: `{fails[0][1]}` ({len(fails)} of {len(raw)} sizes fail)."
        )
    return {"key": "flat_torus", "markdown": "\n".join(text), "raw": raw}


def section_random() -> dict:
    import lmm_jax as lmm

    raw, rows = [], []
    notes = Footnotes()
    for n in RANDOM_SIZES:
        p = lmm.random_sphere(n, seed=RANDOM_SEED)
        o = ours(p, volume=True)
        ra, _ = rl_area(p)
        raw.append(dict(n=n, seed=RANDOM_SEED, ours=o, rl_area=ra))
        rows.append(
            [
                n,
                num(o["area"]),
                pct(rel(o["area"], SPHERE_AREA)),
                notes.cell(o["volume_tetra"], lambda x: pct(rel(x, SPHERE_VOLUME))),
                notes.cell(o["volume_pca"], lambda x: pct(rel(x, SPHERE_VOLUME))),
                notes.cell(ra, num),
                notes.cell(ra, lambda x: pct(rel(x, SPHERE_AREA))),
                o["rings"]["boundary"],
            ]
        )
    text = [
        "### 3. i.i.d. uniform random points on the unit sphere",
        "",
        f"`lmm.random_sphere(n, seed={RANDOM_SEED})`. Truth: area 4 pi, volume 4 pi / 3.",
        "",
        md_table(
            [
                "N",
                "ours area",
                "ours area err",
                "ours vol err (tetra)",
                "ours vol err (pca)",
                "robust_laplacian area",
                "RL area err",
                "open rings",
            ],
            rows,
        ),
        "",
        "robust_laplacian's area error does not shrink with N on random points; see 3b.",
    ]
    if notes.items:
        text += [""] + notes.lines()
    return {"key": "sphere_random", "markdown": "\n".join(text), "raw": raw}


def section_rl_diagnosis() -> dict:
    """Where robust_laplacian's area goes wrong on larger random clouds (see section 3)."""
    import robust_laplacian

    import lmm_jax as lmm

    shift = np.array([3.0, 0.0, 0.0])
    raw, rows = [], []
    for n in DIAG_SIZES:
        p = lmm.random_sphere(n, seed=RANDOM_SEED)
        rings = lmm.build_rings(p)
        ours_area = float(lmm.area(p, rings))
        lap, mass = robust_laplacian.point_cloud_laplacian(p)
        ra = float(mass.sum())
        rl_edges = (lap.nnz - n) / 2 / n  # L's off-diagonal pattern, one per edge and side
        our_edges = float(np.asarray(rings.neighbor_mask).sum()) / 2 / n
        ra_shift, _ = rl_area(p + shift)
        tris = np.asarray(rings.triangles)[np.asarray(rings.triangle_mask)]
        _, mass = robust_laplacian.mesh_laplacian(p, np.ascontiguousarray(tris, dtype=np.int64))
        rl_on_ours = float(mass.sum()) / 3.0
        raw.append(
            dict(
                n=n,
                ours=ours_area,
                rl=ra,
                rl_shifted=ra_shift,
                rl_mesh_on_our_rings=rl_on_ours,
                rl_edges_per_point=rl_edges,
                our_edges_per_point=our_edges,
            )
        )
        rows.append(
            [
                n,
                pct(rel(ours_area, SPHERE_AREA)),
                pct(err_or_text(ra, SPHERE_AREA)),
                pct(err_or_text(ra_shift, SPHERE_AREA)),
                pct(rel(rl_on_ours, SPHERE_AREA)),
                f"{our_edges:.4f}",
                f"{rl_edges:.4f}",
                f"{3 - 6 / n:.4f}",
            ]
        )
    text = [
        "### 3b. Why robust_laplacian's area drifts on larger random clouds",
        "",
        "robust_laplacian's point-cloud mass matrix is its tufted-cover mass matrix of the union "
        "of all local Delaunay rings, divided by 3 (each triangle appears in up to three rings), "
        "so `M.sum()` should be the area, as it is, to rounding, on the icospheres of section 1. "
        "On i.i.d. random points it is not. Below: the same clouds shifted by (3, 0, 0), which "
        "changes nothing in exact arithmetic, and robust_laplacian's own mesh routine "
        "`robust_laplacian.mesh_laplacian(points, faces)` applied to the union of *our* ring "
        "triangles (each listed once per ring, as in its point-cloud code), divided by 3.",
        "",
        md_table(
            [
                "N",
                "ours area err",
                "RL point_cloud area err",
                "RL, points shifted by (3,0,0)",
                "RL mesh_laplacian on our rings / 3",
                "edges/N ours",
                "edges/N RL",
                "edges/N of a triangulated sphere",
            ],
            rows,
        ),
        "",
        "Its mesh routine on our rings gives our area to rounding, so its mass-matrix step is "
        "sound. Its point-cloud graph (the pattern of L) has more edges than any triangulation "
        "of the sphere (3N - 6): neighbouring local triangulations disagree, and a triangle that "
        "is missing from some of its vertices' rings is weighted less than the 3 x 1/3 the "
        "division by 3 assumes, so area is lost, more as N grows. The result also moves when the "
        "points are translated. So the loss happens in its per-point local triangulation "
        "(k nearest neighbours, normal, projection, a 2-D Voronoi diagram by jc_voronoi); we "
        "did not trace it further.",
    ]
    return {"key": "rl_diagnosis", "markdown": "\n".join(text), "raw": raw}


def missing_data(key: str, head: str, data_dir: Path) -> dict:
    """The section that stands in for one needing ``../shared/data`` when it is absent."""
    note = f"Skipped: the data folder `{data_dir}` does not exist (it is not in the repo)."
    return {"key": key, "markdown": f"{head}\n\n{note}", "raw": None, "skipped": note}


def section_touching() -> dict:
    """Two unit spheres closer than their spacing: rings across the gap (orientation)."""
    import lmm_jax as lmm

    a, b = lmm.random_sphere(TOUCH_N, seed=1), lmm.random_sphere(TOUCH_N, seed=2)
    raw, rows = [], []
    notes = Footnotes()
    for gap in TOUCH_GAPS:
        shift = np.array([2.0 + gap, 0.0, 0.0])
        p = np.concatenate([a, b + shift])
        o = ours(p, volume=True)
        rings = lmm.build_rings(p)
        tris, mask = np.asarray(rings.triangles), np.asarray(rings.triangle_mask)
        t = p[tris]
        normal = (np.cross(t[:, :, 1] - t[:, :, 0], t[:, :, 2] - t[:, :, 0]) * mask[..., None]).sum(
            1
        )
        centre = np.where(np.arange(len(p))[:, None] < TOUCH_N, 0.0, shift)
        inward = np.einsum("ij,ij->i", normal, p - centre) < 0
        ra, _ = rl_area(p)
        per_sphere = [int(inward[:TOUCH_N].sum()), int(inward[TOUCH_N:].sum())]
        raw.append(dict(gap=gap, n=len(p), ours=o, rl_area=ra, inward=per_sphere))
        rows.append(
            [
                gap,
                f"{gap / np.sqrt(SPHERE_AREA / TOUCH_N):.2f}",
                pct(rel(o["area"], 2 * SPHERE_AREA)),
                notes.cell(ra, lambda x: pct(rel(x, 2 * SPHERE_AREA))),
                notes.cell(o["volume_tetra"], lambda x: pct(rel(x, 2 * SPHERE_VOLUME))),
                f"{per_sphere[0]} + {per_sphere[1]}",
                o["rings"]["orientation_conflicts"],
            ]
        )
    # Speed on a larger pair: every pass (gaps, sharp features, ray votes) runs here.
    m = TOUCH_SPEED_N
    big = np.concatenate([lmm.random_sphere(m, seed=6), lmm.random_sphere(m, seed=7)])
    big[m:, 0] += 2.0 + TOUCH_SPEED_GAP
    race(big, 1)  # compiles our kernels for this size
    t_ours, t_rl = race(big, 2)
    text = [
        "### 3c. Two touching spheres (orientation across a thin gap)",
        "",
        f"`lmm.random_sphere({TOUCH_N}, seed=1)` and `seed=2`, the second moved by 2 + gap "
        "along x. Rings reach across the gap and join the spheres into one component. "
        "Truth: twice the sphere's area and volume. 'Inward rings' counts, per sphere, the "
        "rings whose normal points to that sphere's centre. At commit 1814747, before the ray "
        "parity votes, one whole sphere came out inward here (volume -100%).",
        "",
        md_table(
            [
                "gap",
                "gap / spacing",
                "ours area err",
                "RL area err",
                "ours vol err (tetra)",
                "inward rings",
                "orientation conflicts",
            ],
            rows,
        ),
        "",
        f"Speed on two spheres of {m:,} points (`random_sphere`, seeds 6 and 7), gap "
        f"{TOUCH_SPEED_GAP}: `build_rings` + `mass_matrix` {fmt_s(t_ours)} s, robust-laplacian's "
        f"`point_cloud_laplacian` {fmt_s(t_rl)} s (best of 2 interleaved calls after one that "
        f"compiles our kernels), ratio ours/RL {ratio(t_ours, t_rl)}.",
    ]
    if notes.items:
        text += [""] + notes.lines()
    speed = {"n": 2 * m, "gap": TOUCH_SPEED_GAP, "ours_s": t_ours, "rl_s": t_rl}
    return {"key": "touching_spheres", "markdown": "\n".join(text), "raw": raw, "speed": speed}


def section_shapes(data_dir: Path) -> dict:
    head = "### 4. Real shapes (reference: the mesh's own area and volume)"
    if not data_dir.is_dir():
        return missing_data("real_shapes", head, data_dir)
    raw, area_rows, vol_rows, speed_rows = [], [], [], []
    notes = Footnotes()
    for name in SHAPES:
        path = data_dir / f"{name}.npz"
        if not path.exists():
            area_rows.append([name, "missing file", "", "", "", "", "", ""])
            continue
        d = np.load(path)
        p = np.asarray(d["points"], dtype=np.float64)
        ref_a, ref_v = float(d["mesh_area"]), float(d["mesh_volume"])
        ra, _ = rl_area(p)
        t_ours, t_rl = race(p, SHAPE_REPEATS)  # our first call compiles the kernels
        speed_rows.append([name, len(p), fmt_s(t_ours), fmt_s(t_rl), ratio(t_ours, t_rl)])
        mesh_normals = vertex_normals(p, d["faces"])
        for label, normals in ((name, None), (f"{name}, mesh normals", mesh_normals)):
            try:
                o = ours(p, volume=True, normals=normals)
            except Exception as exc:  # noqa: BLE001 - recorded in the table
                msg = short_error(exc)
                o = {"area": msg, "volume_tetra": msg, "volume_pca": msg, "rings": {}}
            st = o["rings"]
            raw.append(
                dict(name=label, n=len(p), mesh_area=ref_a, mesh_volume=ref_v, ours=o, rl_area=ra)
            )
            rl = normals is None  # robust_laplacian takes no normals: one row per shape
            area_rows.append(
                [
                    label,
                    len(p),
                    f"{ref_a:.4f}",
                    notes.cell(o["area"], num),
                    notes.cell(o["area"], lambda x, r=ref_a: pct(rel(x, r))),
                    notes.cell(ra, num) if rl else "-",
                    notes.cell(ra, lambda x, r=ref_a: pct(rel(x, r))) if rl else "-",
                    ", ".join(
                        f"{st.get(k, '?')} {k.replace('_', ' ')}"
                        for k in ("boundary", "uncertified", "orientation_conflicts")
                    ),
                ]
            )
            variants = [(label, "")]
            if "volume_tetra_allow_open" in o or "volume_pca_allow_open" in o:
                open_label = f"{label}, `allow_open=True` ({st.get('boundary', '?')} open rings)"
                variants.append((open_label, "_allow_open"))
            for row_label, suffix in variants:
                vt, vp = o.get(f"volume_tetra{suffix}", "-"), o.get(f"volume_pca{suffix}", "-")
                vol_rows.append(
                    [
                        row_label,
                        f"{ref_v:.5f}",
                        notes.cell(vt, lambda x: num(x, 5)),
                        notes.cell(vt, lambda x, r=ref_v: pct(rel(x, r))),
                        notes.cell(vp, lambda x: num(x, 5)),
                        notes.cell(vp, lambda x, r=ref_v: pct(rel(x, r))),
                    ]
                )
    text = [
        head,
        "",
        f"`{data_dir}/{{spot,cheburashka}}.npz`: only `points` are used; `mesh_area` and "
        "`mesh_volume` (computed from the mesh's faces) are the reference. The rows "
        "'mesh normals' also pass `build_rings(points, normals=...)` the mesh's area-weighted "
        "vertex normals, as a scanner would supply them (the faces are not used otherwise).",
        "",
        "Area:",
        "",
        md_table(
            [
                "shape",
                "N",
                "mesh area",
                "ours area",
                "ours err",
                "robust_laplacian area",
                "RL err",
                "rings (lmm)",
            ],
            area_rows,
        ),
        "",
        "Volume:",
        "",
        md_table(
            ["shape", "mesh volume", "ours tetra", "tetra err", "ours pca (eq. 20)", "pca err"],
            vol_rows,
        ),
    ]
    text += [
        "",
        f"Speed, best of {SHAPE_REPEATS} interleaved calls in this process (our first call "
        "compiles the kernels for the shape): ours = `build_rings(points)` + `mass_matrix` "
        "(with the gap and sharp-feature passes and the ray votes these shapes take), theirs = "
        "`robust_laplacian.point_cloud_laplacian(points)`. Ratio = ours / theirs.",
        "",
        md_table(["shape", "N", "ours (s)", "robust_laplacian (s)", "ratio ours/RL"], speed_rows),
    ]
    if notes.items:
        text += [""] + notes.lines()
    if any("volume_tetra_allow_open" in r["ours"] for r in raw):
        text += [
            "",
            "Where `lmm.volume` refuses (open rings on a closed shape), the extra row is "
            "`lmm.volume(points, rings, allow_open=True)`, the library's approximation that "
            "leaves out the open rings' share.",
        ]
    return {"key": "real_shapes", "markdown": "\n".join(text), "raw": raw, "speed": speed_rows}


REUSED_N = 4000
REUSED_MOTIONS = [
    ("twist", (0.5, 1.0, 2.0, 3.0, 4.0)),
    ("stretch", (1.5, 2.0, 3.0, 4.0)),
    ("jitter", (0.1, 0.3, 0.5, 1.0)),
]


def moved(points: np.ndarray, motion: str, amount: float) -> np.ndarray:
    """The unit sphere's points after a ``motion``: a twist of ``amount`` radians per unit
    height about the z axis and a tangential jitter of ``amount`` times the mean spacing (both
    keep the points on the sphere), or a stretch by ``amount`` along x and 1 / ``amount``
    along z."""
    if motion == "twist":
        turn = amount * points[:, 2]
        c, s = np.cos(turn), np.sin(turn)
        x, y = points[:, 0], points[:, 1]
        return np.stack([c * x - s * y, s * x + c * y, points[:, 2]], axis=1)
    if motion == "stretch":
        return points * np.array([amount, 1.0, 1.0 / amount])
    spacing = np.sqrt(4 * np.pi / len(points))
    noisy = points + amount * spacing * np.random.default_rng(1).standard_normal(points.shape)
    return noisy / np.linalg.norm(noisy, axis=1, keepdims=True)


def section_reused() -> dict:
    import lmm_jax as lmm

    points = lmm.random_sphere(REUSED_N, seed=0)
    rings = lmm.build_rings(points)
    own = lmm.ring_quality(points, rings)
    raw, rows = [], []
    for motion, amounts in REUSED_MOTIONS:
        for amount in amounts:
            q = moved(points, motion, amount)
            fresh = lmm.build_rings(q)
            quality = lmm.ring_quality(q, rings)
            edges = int(quality.edges.sum())
            r = dict(
                motion=motion,
                amount=amount,
                non_delaunay=int(quality.non_delaunay.sum()) / edges,
                folded=int(quality.folded.sum()),
                triangles=int(rings.triangle_mask.sum()),
                area=rel(float(lmm.area(q, rings)), float(lmm.area(q, fresh))),
                eigs=float(
                    np.max(
                        np.abs(lmm.eigs(q, rings, 16)[0][1:] / lmm.eigs(q, fresh, 16)[0][1:] - 1)
                    )
                ),
            )
            raw.append(r)
            rows.append(
                [
                    f"{motion} {amount:g}",
                    pct(r["non_delaunay"], 1),
                    r["folded"],
                    pct(r["area"]),
                    pct(r["eigs"]),
                ]
            )
    text = [
        "### 4b. Rings reused after the points move",
        "",
        f"`lmm.random_sphere({REUSED_N}, seed=0)` and its rings, then the points moved: a twist "
        "of a radians per unit height about the z axis, a stretch by c along x and 1/c along z, "
        "a tangential jitter of s times the mean spacing (seeded; twist and jitter keep the "
        "points on the sphere). `lmm.ring_quality(moved, rings)` counts the ring edges that are "
        "no longer locally Delaunay and the triangles folded against their ring; the last two "
        "columns compare the old rings with rings built for the moved points: the relative "
        "difference of the areas, and the largest relative difference of eigenvalues 1..15 "
        f"(`lmm.eigs(points, rings, 16)`). On the unmoved points the rings have "
        f"{int(own.non_delaunay.sum())} non-Delaunay edges of {int(own.edges.sum())} and "
        f"{int(own.folded.sum())} folded triangles of {raw[0]['triangles']}.",
        "",
        md_table(
            [
                "motion",
                "non-Delaunay edges",
                "folded triangles",
                "area: abs(old / rebuilt - 1)",
                "eigenvalues 1..15: max abs(old / rebuilt - 1)",
            ],
            rows,
        ),
    ]
    return {"key": "reused_rings", "markdown": "\n".join(text), "raw": raw}


# ------------------------------------------------------------------------------------------
# Speed and memory


def vm_hwm_mib() -> float | None:
    """High-water RSS of this process image (``VmHWM``), MiB; reset by ``exec``."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def worker(kind: str, points_file: str, repeat: int) -> dict:
    """Runs inside a fresh subprocess; returns timings, the area and peak RSS."""
    pts = np.load(points_file)
    calls = []
    if kind == "ours":
        import jax

        jax.config.update("jax_enable_x64", True)
        import lmm_jax as lmm

        pts = np.asarray(pts, dtype=np.float64)
        rss_setup, hwm_setup = maxrss_mib(), vm_hwm_mib()
        for _ in range(repeat):
            c0, t0 = time.process_time(), time.perf_counter()
            rings = lmm.build_rings(pts)
            t1 = time.perf_counter()
            mass = jax.block_until_ready(lmm.mass_matrix(pts, rings))
            t2, c2 = time.perf_counter(), time.process_time()
            calls.append(
                {
                    "build_rings_s": t1 - t0,
                    "mass_matrix_s": t2 - t1,
                    "total_s": t2 - t0,
                    "cpu_s": c2 - c0,
                }
            )
            area = float(mass.sum())
            extra = {"rings": rings.stats()}
            del rings, mass  # the next call starts from the same memory state
    elif kind == "kernels":
        import jax

        jax.config.update("jax_enable_x64", True)
        import lmm_jax as lmm

        rings = lmm.build_rings(pts)
        x = jax.device_put(np.asarray(pts, dtype=np.float64))
        f = x[:, 0]
        rss_setup, hwm_setup = maxrss_mib(), vm_hwm_mib()
        kernels = {
            "mass_matrix": lambda: lmm.mass_matrix(x, rings),
            "mass_matrix(lumped=True)": lambda: lmm.mass_matrix(x, rings, lumped=True),
            "stiffness_matrix": lambda: lmm.stiffness_matrix(x, rings),
            "area": lambda: lmm.area(x, rings),
            "volume": lambda: lmm.volume(x, rings),
            "laplacian": lambda: lmm.laplacian(x, rings, f),
            "gradient": lambda: lmm.gradient(x, rings, f),
            "jax.grad(area)": lambda: jax.grad(lmm.area)(x, rings),
            "jax.grad(volume)": lambda: jax.grad(lmm.volume)(x, rings),
        }
        # A jitted loss, with the rings as its argument or closed over (then constants of the
        # program: see "Rings under jit" in the README). Each is a new program to compile.
        mass_sum = lambda p, r: lmm.mass_matrix(p, r).sum()  # noqa: E731
        as_argument = jax.jit(jax.grad(mass_sum))
        closed_over = jax.jit(jax.grad(lambda p: mass_sum(p, rings)))
        kernels["jit(grad(M.sum)), rings as argument"] = lambda: as_argument(x, rings)
        kernels["jit(grad(M.sum)), rings closed over"] = lambda: closed_over(x)
        for name, fn in kernels.items():
            times = [timed(lambda fn=fn: jax.block_until_ready(fn()))[1] for _ in range(4)]
            calls.append({"kernel": name, "cold_s": times[0], "warm_s": min(times[1:])})
        area = float(lmm.area(x, rings))
        extra = {}
    elif kind == "rl":
        import robust_laplacian

        rss_setup, hwm_setup = maxrss_mib(), vm_hwm_mib()
        for _ in range(repeat):
            c0, t0 = time.process_time(), time.perf_counter()
            mass = robust_laplacian.point_cloud_laplacian(pts)[1]
            t1, c1 = time.perf_counter(), time.process_time()
            calls.append({"total_s": t1 - t0, "cpu_s": c1 - c0})
            area = float(mass.sum())
            del mass
        extra = {}
    else:
        raise ValueError(kind)
    return {
        "kind": kind,
        "n": len(pts),
        "calls": calls,
        "area": area,
        "rss_setup_mib": rss_setup,
        "peak_rss_mib": maxrss_mib(),
        "vm_hwm_setup_mib": hwm_setup,
        "vm_hwm_mib": vm_hwm_mib(),
        **extra,
    }


def run_worker(
    kind: str, points_file: str, repeat: int, timeout: float, *, script=None, extra=(), env=None
) -> dict:
    """Run :func:`worker` in a fresh process and return its JSON.

    ``ru_maxrss`` survives ``exec``: a child that this (large) process forks or vforks and
    that then execs Python starts with this process's peak RSS as its own. So the worker is
    started by ``/bin/sh``, which forks a fresh child for it (``cmd; exit $?`` keeps dash and
    bash from exec'ing the command in place), and its ``ru_maxrss`` counts only itself.
    ``script`` and ``extra`` let another benchmark script reuse this for its own workers;
    ``env`` is added to its environment, from which a compilation cache folder of the caller's
    (``JAX_COMPILATION_CACHE_DIR``) is removed: first calls compile.
    """
    cmd = [sys.executable, str(Path(script or __file__).resolve()), "--worker", kind]
    cmd += ["--points", points_file, "--repeat", str(repeat), *extra]
    line = " ".join(shlex.quote(c) for c in cmd) + "; exit $?"
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(
            ["/bin/sh", "-c", line],
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=REPO,
            env={**{k: v for k, v in os.environ.items() if k != CACHE_VAR}, **(env or {})},
        )
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        return {"error": f"worker exit {proc.returncode}: " + " / ".join(tail)}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["process_wall_s"] = wall
    return out


def section_speed(quick: bool) -> dict:
    import lmm_jax as lmm

    sizes = SPEED_SIZES[:1] if quick else SPEED_SIZES
    raw = []
    with tempfile.TemporaryDirectory(prefix="lmm_bench_") as tmp:
        for n in sizes:
            f = os.path.join(tmp, f"sphere_{n}.npy")
            np.save(f, lmm.random_sphere(n, seed=RANDOM_SEED))
            timeout = 120 + n * 6e-4
            pairs = [
                {lib: run_worker(lib, f, repeat=2, timeout=timeout) for lib in ("ours", "rl")}
                for _ in range(SPEED_PAIRS if n == sizes[0] else 1)
            ]
            timed = timed_pairs(pairs)
            if timed:  # the pair with the median first-call ratio
                timed.sort(key=lambda p: call_s(p["ours"], 0) / call_s(p["rl"], 0))
                mine, theirs = timed[(len(timed) - 1) // 2].values()
            else:
                mine, theirs = pairs[0].values()
            raw.append({"n": n, "ours": mine, "rl": theirs, "pairs": pairs})
            if n == sizes[0]:
                raw[-1]["kernels"] = run_worker("kernels", f, repeat=1, timeout=timeout)
                # Again with JAX's persistent compilation cache, filled by a run before.
                cache = {
                    CACHE_VAR: os.path.join(tmp, "xla"),
                    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
                }
                run_worker("kernels", f, repeat=1, timeout=timeout, env=cache)
                cached = run_worker("kernels", f, repeat=1, timeout=timeout, env=cache)
                raw[-1]["kernels_cached"] = cached
            print(f"  speed n={n}: ours {mine}, rl {theirs}", file=sys.stderr)

    t = call_s
    rows, per_point, mem_rows = [], [], []
    for r in raw:
        o, th = r["ours"], r["rl"]
        for label, i in (("cold", 0), ("warm", 1)):
            rows.append(
                [
                    r["n"],
                    label,
                    fmt_s(t(o, i, "build_rings_s")),
                    fmt_s(t(o, i, "mass_matrix_s")),
                    fmt_s(t(o, i)),
                    fmt_s(t(th, i)),
                    ratio(t(o, i), t(th, i)),
                    ratio(t(o, i, "cpu_s"), t(o, i)),
                    ratio(t(th, i, "cpu_s"), t(th, i)),
                ]
            )
        us = lambda x, n=r["n"]: "-" if x is None else f"{x / n * 1e6:.1f}"  # noqa: E731
        per_point.append([r["n"], us(t(o, 0)), us(t(o, 1)), us(t(th, 0)), us(t(th, 1))])
        for lib, res in (("lmm_jax", o), ("robust_laplacian", th)):
            if "error" in res:
                mem_rows.append([r["n"], lib, res["error"], "-", "-", "-", "-"])
                continue
            peak, base = res["peak_rss_mib"], res["rss_setup_mib"]
            hwm = res.get("vm_hwm_mib")
            mem_rows.append(
                [
                    r["n"],
                    lib,
                    f"{peak:.0f}",
                    "-" if hwm is None else f"{hwm:.0f}",
                    f"{base:.0f}",
                    f"{peak - base:.0f}",
                    pct(rel(res["area"], SPHERE_AREA)),
                ]
            )
    errors = [
        f"{lib} at n={r['n']}: {r[lib]['error']}"
        for r in raw
        for lib in ("ours", "rl")
        if "error" in r[lib]
    ]

    scaling = ""
    if len(raw) == 2 and all("calls" in raw[i][k] for i in (0, 1) for k in ("ours", "rl")):
        n0, n1 = raw[0]["n"], raw[1]["n"]
        parts = []
        for lib, key in (("ours", "ours"), ("robust_laplacian", "rl")):
            for label, i in (("cold", 0), ("warm", 1)):
                g = (t(raw[1][key], i) / n1) / (t(raw[0][key], i) / n0)
                parts.append(f"{lib} {label} {g:.2f}")
        scaling = (
            f"Time per point at {n1:,} divided by time per point at {n0:,} (1.00 = linear, "
            f"{n1 / n0:.0f}x more points): " + ", ".join(parts) + "."
        )

    text = [
        "### 5. Speed and peak memory: i.i.d. random sphere points",
        "",
        f"`lmm.random_sphere(n, seed={RANDOM_SEED})`, float64. Ours: "
        "`rings = lmm.build_rings(points); M = lmm.mass_matrix(points, rings)` with "
        f"`jax.block_until_ready(M)`. Theirs: `{RL_CALL}` on the same points. Each library and "
        "size runs in its own fresh subprocess and calls twice: cold = first call in the process "
        "(ours includes JIT compilation; imports and point loading are not timed), warm = "
        "second call on the same shape. `build_rings` is NumPy/SciPy on the host (nothing to "
        "compile), so its cold/warm gap is allocation and caches; the JIT cost is in "
        "`mass_matrix`. Ratio = ours / theirs (above 1: we are slower). CPU time over wall time "
        "of the call shows how many of the cores each library keeps busy.",
        "",
        md_table(
            [
                "N",
                "call",
                "build_rings (s)",
                "mass_matrix (s)",
                "ours total (s)",
                "robust_laplacian (s)",
                "ratio ours/RL",
                "ours CPU/wall",
                "RL CPU/wall",
            ],
            rows,
        ),
        "",
        "Time per point (microseconds):",
        "",
        md_table(["N", "ours cold", "ours warm", "RL cold", "RL warm"], per_point),
        "",
    ]
    if scaling:
        text += [scaling, ""]
    for r in raw:
        timed = timed_pairs(r["pairs"])
        if len(timed) > 1:
            each = "; ".join(
                f"{t(p['ours'], 0):.2f} / {t(p['rl'], 0):.2f} s = "
                f"{t(p['ours'], 0) / t(p['rl'], 0):.2f} (second call "
                f"{t(p['ours'], 1) / t(p['rl'], 1):.2f})"
                for p in timed
            )
            text += [
                f"At {r['n']:,} points {len(timed)} fresh-process pairs ran one after the other; "
                "the rows above are the pair with the median first-call ratio. First call, "
                f"ours / robust_laplacian, pair by pair: {each}.",
                "",
            ]
    text += [
        "Peak memory: `resource.getrusage(RUSAGE_SELF).ru_maxrss` of the measuring subprocess "
        "at its end (MiB), covering both calls; `VmHWM` from /proc/self/status is the same "
        "high-water mark read another way (a cross-check). Baseline = the peak after imports "
        "and loading the points, before the first call. The last column is the area error of "
        "the matrix each library returned (`M.sum()` vs 4 pi): a check on what was timed.",
        "",
        md_table(
            [
                "N",
                "library",
                "peak RSS (MiB)",
                "VmHWM (MiB)",
                "baseline (MiB)",
                "peak - baseline",
                "area err of M",
            ],
            mem_rows,
        ),
    ]
    kern = raw[0].get("kernels", {})
    cached = {c["kernel"]: c["cold_s"] for c in raw[0].get("kernels_cached", {}).get("calls", [])}
    if kern.get("calls"):
        text += [
            "",
            f"The kernels on the same {raw[0]['n']:,} points, in another fresh subprocess after "
            "`build_rings` (points already on the device): cold = first call (tracing and "
            "compilation included), warm = best of the next three. The last two rows are a "
            "jitted gradient of `mass_matrix(p, rings).sum()`, with the rings as an argument "
            "of the jitted function or closed over (constants of its program; the kernels' "
            "optimization barrier keeps XLA from folding them). Closed over, the warm call can "
            "be shorter: XLA computes what depends on the rings alone at compile time. "
            "Cold, cache filled: the first call in a third subprocess, with JAX's persistent "
            "compilation cache (`JAX_COMPILATION_CACHE_DIR`, "
            "`JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0`) filled by a second one before.",
            "",
            md_table(
                ["kernel", "cold (s)", "cold, cache filled (s)", "warm (s)"],
                [
                    [
                        f"`{c['kernel']}`",
                        f"{c['cold_s']:.3f}",
                        "-" if c["kernel"] not in cached else f"{cached[c['kernel']]:.3f}",
                        f"{c['warm_s']:.3f}",
                    ]
                    for c in kern["calls"]
                ],
            ),
        ]
    elif kern:
        errors.append(f"kernels: {kern.get('error')}")
    if quick:
        text += ["", f"`--quick`: the {SPEED_SIZES[1]:,}-point rows are skipped."]
    if errors:
        text += ["", "Failures: " + "; ".join(errors)]
    return {"key": "speed", "markdown": "\n".join(text), "raw": raw}


# ------------------------------------------------------------------------------------------


def _first(calls: list, key: str = "total_s") -> float:
    return calls[0][key]


def targets(sections: list[dict]) -> list[tuple[str, str, bool]]:
    """Issue 2's measured targets: ``(requirement, measured, met)``, from the sections' raw
    numbers (a section that failed or was skipped gives no row)."""
    raw = {s["key"]: s.get("raw") for s in sections}
    rows = []
    for r in raw.get("sphere_random") or []:
        if r["n"] == 16000:
            err = abs(rel(r["ours"]["area"], 4 * np.pi))
            rows.append(("i.i.d. sphere, 16k points: area error <= 0.5%", pct(err), err <= 0.005))
    for r in raw.get("real_shapes") or []:
        if "mesh normals" in r["name"]:
            continue
        area = abs(rel(r["ours"]["area"], r["mesh_area"]))
        rows.append((f"{r['name']}: area error <= 1%", pct(area), area <= 0.01))
        if "volume_tetra" in r["ours"]:
            vol = abs(rel(r["ours"]["volume_tetra"], r["mesh_volume"]))
            rows.append((f"{r['name']}: volume error <= 1.5%", pct(vol), vol <= 0.015))
    speed = {r["n"]: r for r in raw.get("speed") or [] if "calls" in r.get("ours", {})}
    if 100000 in speed and "calls" in speed[100000].get("rl", {}):
        ours, theirs = speed[100000]["ours"]["calls"], speed[100000]["rl"]["calls"]
        for i, call in ((0, "first"), (1, "second")):
            ratio = ours[i]["total_s"] / theirs[i]["total_s"]
            rows.append(
                (
                    f"100k points, {call} call: build_rings + mass_matrix <= 0.2x robust_laplacian",
                    f"{ratio:.2f}x",
                    ratio <= 0.2,
                )
            )
    if 100000 in speed and 1000000 in speed:
        growth = _first(speed[1000000]["ours"]["calls"]) / _first(speed[100000]["ours"]["calls"])
        rows.append(
            (
                "1M points: near-linear (time per point within 1.5x of 100k's)",
                f"{growth / 10:.2f}x",
                growth / 10 <= 1.5,
            )
        )
    return rows


def targets_markdown(rows: list[tuple[str, str, bool]]) -> str:
    table = md_table(
        ["target", "measured", "met"], [[t, m, "yes" if ok else "**no**"] for t, m, ok in rows]
    )
    return "### Targets\n\n" + table


def atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def run_sections(steps) -> list[dict]:
    """Run ``(key, fn)`` benchmark sections in order; a failing section is reported, not fatal."""
    sections = []
    for key, fn in steps:
        t0 = time.perf_counter()
        print(f"[{key}] ...", file=sys.stderr, flush=True)
        try:
            sec = fn()
        except Exception as exc:  # noqa: BLE001 - keep the other sections
            traceback.print_exc()
            sec = {
                "key": key,
                "markdown": f"### {key}\n\nFailed: `{short_error(exc, 400)}`",
                "raw": None,
                "error": traceback.format_exc(),
            }
        sec["seconds"] = time.perf_counter() - t0
        print(f"[{key}] done in {sec['seconds']:.1f} s", file=sys.stderr, flush=True)
        sections.append(sec)
    return sections


def timed(fn, *args, **kwargs):
    """``(fn(*args, **kwargs), seconds)``, or ``(error text, seconds)`` if ``fn`` raises."""
    t0 = time.perf_counter()
    try:
        out = fn(*args, **kwargs)
    except Exception as exc:  # noqa: BLE001 - recorded in the table
        out = short_error(exc)
    return out, time.perf_counter() - t0


def race(points: np.ndarray, repeats: int) -> tuple[float, float]:
    """Best wall times of ``repeats`` interleaved calls of ours (``build_rings`` +
    ``mass_matrix``) and robust-laplacian's ``point_cloud_laplacian`` on ``points``."""
    import jax
    import robust_laplacian

    import lmm_jax as lmm

    def one():
        return jax.block_until_ready(lmm.mass_matrix(points, lmm.build_rings(points)))

    t_ours, t_rl = [], []
    for _ in range(repeats):
        t_ours.append(timed(one)[1])
        t_rl.append(timed(robust_laplacian.point_cloud_laplacian, points)[1])
    return min(t_ours), min(t_rl)


def timed_pairs(pairs: list) -> list:
    """The pairs of worker results in which both workers timed their calls."""
    return [p for p in pairs if all("calls" in res for res in p.values())]


def call_s(r: dict, i: int, key: str = "total_s"):
    """Seconds of call ``i`` of a worker result, or None if the worker failed."""
    return r["calls"][i][key] if "calls" in r else None


def fmt_s(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def ratio(a, b) -> str:
    return "-" if a is None or b is None else f"{a / b:.2f}"


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend, or None when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def loglog_plot(series: dict, path: Path, *, xlabel: str, ylabel: str, title: str) -> bool:
    """A log-log figure, written atomically to ``path``; False when matplotlib is missing.

    ``series`` maps a label to ``(style, points)`` or ``(style, points, plot kwargs)``, with
    ``points`` a list of ``(x, y)``; empty series are left out.
    """
    plt = pyplot()
    if plt is None:
        return False
    fig, ax = plt.subplots(figsize=(5.5, 4.0), dpi=120)
    for label, (style, points, *kw) in series.items():
        if points:
            ax.loglog(*zip(*points, strict=True), style, label=label, **(kw[0] if kw else {}))
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name("tmp_" + path.name)
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return True


def report_header(
    title: str, cmd: str, info: dict, total: float, sections: list[dict]
) -> list[str]:
    """The first lines of a report: title, command, machine, versions, section times."""
    return [
        f"# {title}",
        "",
        f"Command: `{cmd}`; {info['date']}; total {total / 60:.1f} min.",
        "",
        f"Machine: {info['cpu']}, {info['cores']} cores ({info['affinity']} usable), "
        f"{info['memory_gib']} GiB RAM; {info['platform']}; Python {info['python']}; "
        f"JAX backend {info['jax_backend']}, x64 {'on' if info['x64'] else 'off'}.",
        "",
        "Versions: "
        + ", ".join(f"{k} {val}" for k, val in info["versions"].items())
        + f"; lmm_jax git {info['git_commit']}.",
        "",
        "Section times: "
        + ", ".join(f"{s['key']} {s['seconds']:.0f} s" for s in sections if "seconds" in s)
        + ".",  # (not the targets table, assembled from the others)
    ]


def write_report(out: Path, stem: str, header: list[str], sections: list[dict], meta: dict):
    """Print the markdown report; write it and the raw numbers to ``out/stem.{md,json}``."""
    md = "\n\n".join(["\n".join(header)] + [s["markdown"] for s in sections]) + "\n"
    print(md)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / f"{stem}.md", md)
    raw = {s["key"]: {k: s[k] for k in s if k not in ("key", "markdown")} for s in sections}
    atomic_write(
        out / f"{stem}.json", json.dumps({**meta, "sections": raw}, indent=1, default=str) + "\n"
    )
    print(f"wrote {out / (stem + '.md')} and {out / (stem + '.json')}", file=sys.stderr)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip the 1M-point speed rows")
    ap.add_argument("--out", type=Path, default=HERE / "results", help="output folder")
    ap.add_argument("--data", type=Path, default=DATA, help="folder with spot/cheburashka.npz")
    ap.add_argument("--worker", choices=["ours", "rl", "kernels"], help=argparse.SUPPRESS)
    ap.add_argument("--points", help=argparse.SUPPRESS)
    ap.add_argument("--repeat", type=int, default=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        print(json.dumps(worker(args.worker, args.points, args.repeat)))
        return 0

    import jax

    jax.config.update("jax_enable_x64", True)

    t_start = time.perf_counter()
    info = machine_info()
    steps = [
        ("sphere_uniform", section_sphere),
        ("flat_torus", section_torus),
        ("sphere_random", section_random),
        ("rl_diagnosis", section_rl_diagnosis),
        ("touching_spheres", section_touching),
        ("real_shapes", lambda: section_shapes(args.data)),
        ("reused_rings", section_reused),
        ("speed", lambda: section_speed(args.quick)),
    ]
    sections = run_sections(steps)
    total = time.perf_counter() - t_start
    goals = targets(sections)
    sections.append({"key": "targets", "markdown": targets_markdown(goals), "raw": goals})

    command = " ".join(["python", "benchmarks/run.py"] + (["--quick"] if args.quick else []))
    title = "lmm_jax benchmarks: area, volume, speed (issue 2)"
    header = report_header(title, command, info, total, sections)
    meta = {"command": command, "quick": args.quick, "total_seconds": total, "machine": info}
    write_report(args.out, "issue2", header, sections, {**meta, "robust_laplacian_call": RL_CALL})
    return 0 if all(met for _, _, met in goals) else 1  # a target missed: say so


if __name__ == "__main__":
    sys.exit(main())
