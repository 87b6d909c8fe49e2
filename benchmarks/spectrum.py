"""Laplace-Beltrami spectrum benchmarks of lmm_jax (issue 3): paper Fig. 4 and beyond.

Run from the repository root::

    python benchmarks/spectrum.py            # full run (about 4 minutes on 2 idle cores)
    python benchmarks/spectrum.py --quick    # fewer sizes, 20k-point speed rows (about 1 minute)

Prints markdown tables and writes ``issue3.md`` (the tables), ``issue3.json`` (the raw
numbers, every eigenvalue included) and ``random_sphere_convergence.png`` to ``--out``
(default ``benchmarks/results``). See ``benchmarks/README.md``.

Eigenvalues are compared with the exact ones of the unit sphere (n(n+1), multiplicity 2n+1),
the Neumann hemisphere, the flat torus and, on real shapes, linear FEM on the shape's own
mesh (libigl). References are robust_laplacian and libigl, each solved with the same SciPy
shift-invert ``eigsh`` as ours. Speed is measured in fresh subprocesses of this script
(``--worker``), as in ``run.py``, whose helpers this script reuses.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


sys.path.insert(0, str(HERE))
import run as base  # noqa: E402  (benchmarks/run.py: tables, machine info, memory, workers)

md_table, short_error, Footnotes, timed = (
    base.md_table,
    base.short_error,
    base.Footnotes,
    base.timed,
)
maxrss_mib, vm_hwm_mib, atomic_write = base.maxrss_mib, base.vm_hwm_mib, base.atomic_write
DATA, SHAPES, RANDOM_SEED = base.DATA, base.SHAPES, base.RANDOM_SEED

# Paper, Fig. 4: E_max on geodesic icosahedral spheres (N = 10 nu^2 + 2), lambda = 20 and 72.
PAPER_FIG4 = {
    "LMM": {
        20: (0.0206, 0.0105, 0.0051, 0.0026, 0.0013),
        72: (0.0721, 0.0363, 0.0176, 0.0090, 0.0044),
    },
    "FEM": {
        20: (0.0165, 0.0085, 0.0042, 0.0021, 0.0010),
        72: (0.0660, 0.0342, 0.0169, 0.0087, 0.0043),
    },
    "MLS": {
        20: (0.0516, 0.0306, 0.0135, 0.0046, 0.0020),
        72: (0.1541, 0.0774, 0.0476, 0.0298, 0.0138),
    },
}
ICO_NUS = (10, 14, 20, 28, 40)
QUICK_NUS = (10, 14, 20)
SPHERE_K = 81  # indices 0..80: n = 0..8, so lambda = 72 (n = 8) is complete
RANDOM_SIZES = (2000, 4000, 8000, 16000)
QUICK_RANDOM_SIZES = (2000, 4000, 8000)
RANDOM_K = 25  # n = 0..4
HEMI_N, HEMI_SEED, HEMI_K = 8000, 3, 15
TORUS_M, TORUS_K = 64, 25
SHAPE_K = 31  # eigenvalues 0..30; 1..30 are compared
SPEED_N, QUICK_SPEED_N, SPEED_K = 100_000, 20_000, 50

RL_CALL = "robust_laplacian.point_cloud_laplacian(points)  # mollify_factor=1e-5, n_neighbors=30"
EIGSH_CALL = (
    'scipy.sparse.linalg.eigsh(L, k, M, sigma=-1e-6 * trace(L) / trace(M), which="LM", v0=...)'
)


# ------------------------------------------------------------------------------------------
# Helpers


def e_max(vals, n: int) -> float:
    """``max |lambda_i / (n (n + 1)) - 1|`` over indices ``n^2 .. (n+1)^2 - 1`` (paper sec. 4.2)."""
    v = np.asarray(vals, dtype=np.float64)[n * n : (n + 1) ** 2]
    if len(v) != 2 * n + 1:
        raise ValueError(f"need {(n + 1) ** 2} eigenvalues for n = {n}, got {n * n + len(v)}")
    return float(np.max(np.abs(v / (n * (n + 1)) - 1.0)))


fmt_e = base.num


def fmt_pct(x, digits: int = 2) -> str:
    """Signed percentage (unlike ``run.pct``, which prints the paper's absolute errors)."""
    return base.fmt(x, lambda v: f"{v * 100:.{digits}f}%")


def slope(ns, errs) -> float | None:
    """Least-squares slope of log E against log N (-1 is first order in N, second in h)."""
    pairs = [(n, e) for n, e in zip(ns, errs, strict=True) if isinstance(e, float) and e > 0]
    if len(pairs) < 2:
        return None
    x, y = np.log([p[0] for p in pairs]), np.log([p[1] for p in pairs])
    return float(np.polyfit(x, y, 1)[0])


def shift_sigma(stiff, mass) -> float:
    """The shift lmm.eigs uses: just below zero, relative to the matrices' scale."""
    return -1e-6 * float(stiff.diagonal().sum() / mass.diagonal().sum())


def gen_eigsh(stiff, mass, k: int, *, vectors: bool = False):
    """The k smallest eigenvalues (ascending) of ``stiff v = lambda mass v``, shift-invert."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    stiff, mass = sp.csc_matrix(stiff), sp.csc_matrix(mass)
    v0 = np.random.default_rng(0).standard_normal(stiff.shape[0])
    out = spla.eigsh(
        stiff,
        k,
        mass,
        sigma=shift_sigma(stiff, mass),
        which="LM",
        v0=v0,
        return_eigenvectors=vectors,
    )
    vals = out[0] if vectors else out
    order = np.argsort(vals)
    return (vals[order], out[1][:, order]) if vectors else vals[order]


def ours_vals(points, rings, k: int, **kw) -> np.ndarray:
    import lmm_jax as lmm

    return np.asarray(lmm.eigs(points, rings, k, **kw)[0], dtype=np.float64)


def rl_vals(points, k: int) -> np.ndarray:
    import robust_laplacian

    lap, mass = robust_laplacian.point_cloud_laplacian(np.ascontiguousarray(points))
    return gen_eigsh(lap, mass, k)


IGL_MASS = ("barycentric", "voronoi", "full")


def igl_vals(points, faces, k: int) -> dict:
    """Linear FEM on the mesh: ``-cotmatrix`` against each libigl mass matrix type."""
    import igl

    v = np.ascontiguousarray(points, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    stiff = -igl.cotmatrix(v, f)  # igl's cotmatrix is negative semi-definite
    types = {
        "barycentric": igl.MASSMATRIX_TYPE_BARYCENTRIC,
        "voronoi": igl.MASSMATRIX_TYPE_VORONOI,
        "full": igl.MASSMATRIX_TYPE_FULL,
    }
    out = {}
    for name in IGL_MASS:
        out[name], out[f"{name}_s"] = timed(
            lambda t=types[name]: gen_eigsh(stiff, igl.massmatrix(v, f, t), k)
        )
    return out


def tolist(x):
    return x.tolist() if isinstance(x, np.ndarray) else x


def cluster_errors(vals, exact: np.ndarray) -> dict:
    """Relative error of each eigenvalue against ``exact`` (zero eigenvalue left out)."""
    v = np.asarray(vals, dtype=np.float64)[: len(exact)]
    nz = exact > 0
    rel_err = np.abs(v[nz] / exact[nz] - 1.0)
    per = {}
    for lam in np.unique(exact[nz]):
        sel = exact[nz] == lam
        per[f"{lam:g}"] = float(rel_err[sel].max())
    return {
        "max": float(rel_err.max()),
        "mean": float(rel_err.mean()),
        "per_value": per,
        "lambda0": float(v[0]),
    }


def auto_text() -> str:
    """What ``method="auto"`` does in the installed lmm_jax (its private threshold, if any)."""
    try:
        limit = importlib.import_module("lmm_jax._spectrum")._DENSE_MAX
    except (ImportError, AttributeError):
        return "the library's choice"
    return f"dense SciPy `eigh` up to {limit} points, else sparse shift-invert `eigsh`"


def versions() -> dict:
    return {d: base.version(d) for d in ("libigl", "matplotlib")}


# ------------------------------------------------------------------------------------------
# 1. Paper Fig. 4: uniform sphere


def section_fig4(quick: bool) -> dict:
    import lmm_jax as lmm

    nus = QUICK_NUS if quick else ICO_NUS
    raw = []
    for nu in nus:
        p, faces = lmm.icosphere(nu, return_faces=True)
        rings = lmm.build_rings(p)
        r: dict = {"nu": nu, "n": len(p), "rings": rings.stats(), "vals": {}, "seconds": {}}
        for key, kw in (("ours_consistent", {"lumped": False}), ("ours_lumped", {"lumped": True})):
            r["vals"][key], r["seconds"][key] = timed(ours_vals, p, rings, SPHERE_K, **kw)
        r["vals"]["rl"], r["seconds"]["rl"] = timed(rl_vals, p, SPHERE_K)
        fem = igl_vals(p, faces, SPHERE_K)
        for name in IGL_MASS:
            r["vals"][f"igl_{name}"], r["seconds"][f"igl_{name}"] = fem[name], fem[f"{name}_s"]
        # Paper: on uniform data eq. (24) and (25) agree to 1e-10; compare the matrices.
        try:
            s_sel = lmm.stiffness_matrix(p, rings, symmetrize="select").to_scipy()
            s_avg = lmm.stiffness_matrix(p, rings, symmetrize="average").to_scipy()
            r["select_minus_average_max"] = float(abs(s_sel - s_avg).max())
            r["stiffness_max"] = float(abs(s_sel).max())
        except Exception as exc:  # noqa: BLE001
            r["select_minus_average_max"] = short_error(exc)
        r["emax"] = {
            key: (
                {str(lam): e_max(v, n) for lam, n in ((20, 4), (72, 8))}
                if isinstance(v, np.ndarray)
                else v
            )
            for key, v in r["vals"].items()
        }
        r["vals"] = {key: tolist(v) for key, v in r["vals"].items()}
        raw.append(r)
        print(f"  fig4 nu={nu}: {r['emax']} {r['seconds']}", file=sys.stderr, flush=True)

    # Same-answer checks: ours lumped vs RL vs igl barycentric; ours consistent vs igl full.
    def maxdiff(r, a, b):
        va, vb = r["vals"][a], r["vals"][b]
        if isinstance(va, str) or isinstance(vb, str):
            return None
        return float(np.max(np.abs(np.asarray(va) - np.asarray(vb)) / np.maximum(vb, 1.0)))

    same = {
        f"{a} vs {b}": max((d for r in raw if (d := maxdiff(r, a, b)) is not None), default=None)
        for a, b in (
            ("ours_lumped", "rl"),
            ("ours_lumped", "igl_barycentric"),
            ("ours_consistent", "igl_full"),
        )
    }
    # Dense vs sparse solver on one icosphere that "auto" solves densely.
    try:
        p = lmm.icosphere(14)
        rings = lmm.build_rings(p)
        dense = ours_vals(p, rings, SPHERE_K, method="dense")
        sparse = ours_vals(p, rings, SPHERE_K, method="sparse")
        dense_sparse = float(np.max(np.abs(dense - sparse) / np.maximum(dense, 1.0)))
    except Exception as exc:  # noqa: BLE001
        dense_sparse = short_error(exc)

    ns = [r["n"] for r in raw]
    idx = [ICO_NUS.index(nu) for nu in nus]
    notes = Footnotes()
    methods = [
        ("paper LMM (eq. 24 or 25)", "paper:LMM"),
        ("ours, `lumped=False` (consistent M, eq. 15)", "ours_consistent"),
        ("paper FEM (mesh)", "paper:FEM"),
        ("ours, `lumped=True` (default)", "ours_lumped"),
        ("robust_laplacian", "rl"),
        ("libigl FEM, barycentric M", "igl_barycentric"),
        ("libigl FEM, voronoi M", "igl_voronoi"),
        ("libigl FEM, full M", "igl_full"),
        ("paper MLS", "paper:MLS"),
    ]
    tables = []
    for lam in (20, 72):
        rows = []
        for label, key in methods:
            if key.startswith("paper:"):
                errs = [PAPER_FIG4[key[6:]][lam][i] for i in idx]
            else:
                errs = [
                    r["emax"][key][str(lam)] if isinstance(r["emax"][key], dict) else r["emax"][key]
                    for r in raw
                ]
            s = slope(ns, errs)
            rows.append(
                [label] + [notes.cell(e, fmt_e) for e in errs] + ["-" if s is None else f"{s:.2f}"]
            )
        tables.append((lam, md_table(["method"] + [f"N = {n}" for n in ns] + ["slope vs N"], rows)))
    sel_avg = [r.get("select_minus_average_max") for r in raw]
    text = [
        "### 1. Paper Fig. 4: E_max on uniform (geodesic icosahedral) points of the unit sphere",
        "",
        f"`lmm.icosphere(nu)`, nu = {', '.join(map(str, nus))}; `lmm.eigs(points, rings, "
        f'{SPHERE_K}, lumped=...)` (default symmetrize="elements", method="auto": {auto_text()}). '
        "E_max,n = max over the 2n+1 eigenvalues of index "
        "n^2 .. (n+1)^2 - 1 of |lambda_i / (n(n+1)) - 1|. robust_laplacian: "
        f"`{RL_CALL}`; libigl: `-igl.cotmatrix(V, F)` with `igl.massmatrix(V, F, type)` on the "
        "icosphere's own faces (`lmm.icosphere(nu, return_faces=True)`). Every reference "
        f"eigenproblem is solved by `{EIGSH_CALL}`. Slope: least-squares slope of log E_max "
        "against log N (-1 = second order in the mesh size).",
        "",
    ]
    for lam, table in tables:
        text += [f"lambda = {lam} (n = {4 if lam == 20 else 8}):", "", table, ""]
    agree = ", ".join(
        f"{k.replace('_', ' ')} {'-' if v is None else f'{v:.1e}'}" for k, v in same.items()
    )
    text += [
        "Largest relative difference between whole spectra (all 81 eigenvalues, all sizes): "
        f"{agree}. On the icosphere every local Delaunay ring is the mesh's own 1-ring, so our "
        "lumped matrices are the mesh's cotangent Laplacian with barycentric mass (robust_"
        "laplacian's and libigl's), and our consistent mass matrix is libigl's full P1 mass "
        "matrix. The paper's LMM row is our `lumped=False` one and its FEM row [11] is our "
        "lumped one, to the 4 digits printed.",
        "",
        "Paper: eq. (24) and (25) give the same results on uniform data. Largest "
        "|S_select - S_average| entry: "
        + ", ".join(
            f"N={r['n']}: {x:.1e}" if isinstance(x, float) else f"N={r['n']}: {x}"
            for r, x in zip(raw, sel_avg, strict=True)
        )
        + f" (largest |S| entry {raw[-1].get('stiffness_max', float('nan')):.2f}).",
        "",
        'Solver check, N = 1962: `method="dense"` against `method="sparse"`, largest '
        "relative eigenvalue difference "
        + (f"{dense_sparse:.1e}." if isinstance(dense_sparse, float) else f"`{dense_sparse}`."),
    ]
    if quick:
        text += ["", f"`--quick`: nu = {', '.join(map(str, QUICK_NUS))} only."]
    if notes.items:
        text += [""] + notes.lines()
    return {
        "key": "fig4_uniform_sphere",
        "markdown": "\n".join(text),
        "raw": {"sizes": raw, "agreement": same, "dense_vs_sparse_1962": dense_sparse},
    }


# ------------------------------------------------------------------------------------------
# 2. i.i.d. random sphere


RANDOM_METHODS = (
    ("ours", "ours, defaults (lumped, elements)", {}),
    ("ours_average", 'ours, `symmetrize="average"` (eq. 24)', {"symmetrize": "average"}),
    ("ours_select", 'ours, `symmetrize="select"` (eq. 25)', {"symmetrize": "select"}),
    ("ours_consistent", "ours, `lumped=False`", {"lumped": False}),
)


def section_random(quick: bool, out_dir: Path) -> dict:
    import lmm_jax as lmm

    sizes = QUICK_RANDOM_SIZES if quick else RANDOM_SIZES
    raw = []
    for n in sizes:
        p = lmm.random_sphere(n, seed=RANDOM_SEED)
        rings = lmm.build_rings(p)
        r: dict = {"n": n, "seed": RANDOM_SEED, "rings": rings.stats(), "vals": {}, "seconds": {}}
        for key, _, kw in RANDOM_METHODS:
            r["vals"][key], r["seconds"][key] = timed(ours_vals, p, rings, RANDOM_K, **kw)
        r["vals"]["rl"], r["seconds"]["rl"] = timed(rl_vals, p, RANDOM_K)
        r["emax"] = {
            key: ({str(m): e_max(v, m) for m in (1, 2, 3, 4)} if isinstance(v, np.ndarray) else v)
            for key, v in r["vals"].items()
        }
        r["vals"] = {key: tolist(v) for key, v in r["vals"].items()}
        raw.append(r)
        print(f"  random n={n}: {r['emax']}", file=sys.stderr, flush=True)

    keys = [(k, label) for k, label, _ in RANDOM_METHODS] + [("rl", "robust_laplacian")]
    notes = Footnotes()

    def e(r, key, m):
        x = r["emax"][key]
        return x[str(m)] if isinstance(x, dict) else x

    rows = []
    for key, label in keys:
        errs = [e(r, key, 4) for r in raw]
        s = slope(sizes, errs)
        rows.append(
            [label] + [notes.cell(x, fmt_e) for x in errs] + ["-" if s is None else f"{s:.2f}"]
        )
    low_rows = []
    for key, label in keys:
        low_rows.append(
            [label]
            + [notes.cell(e(r, key, 1), fmt_e) for r in raw]
            + [notes.cell(e(raw[-1], key, m), fmt_e) for m in (2, 3)]
        )
    plot = plot_random(raw, out_dir)
    rl1 = [x for r in raw if isinstance(x := e(r, "rl", 1), float)]
    rl_low = f"{min(rl1):.3f} to {max(rl1):.3f}" if rl1 else "not available"
    sel_avg = []
    for r in raw:
        a, b = r["vals"]["ours"], r["vals"]["ours_select"]
        if not (isinstance(a, str) or isinstance(b, str)):
            d = np.max(np.abs(np.asarray(a[1:]) / np.asarray(b[1:]) - 1.0))
            sel_avg.append(f"N={r['n']}: {d:.1e} ({r['rings']['one_sided_edges'] * 100:.2f}%)")
    text = [
        "### 2. E_max on i.i.d. uniform random points of the unit sphere",
        "",
        f"`lmm.random_sphere(n, seed={RANDOM_SEED})`, k = {RANDOM_K}. The paper's non-uniform "
        "set (Fig. 5) is not published, so these are not its numbers; for scale, its LMM2 "
        "(eq. 25) row for lambda = 20 at N = 1002 .. 16002 is 0.0633, 0.0375, 0.0251, 0.0144, "
        "0.0092 and its LMM1 (eq. 24) row 0.0734, 0.0454, 0.0425, 0.0195, 0.0329.",
        "",
        "E_max for lambda = 20 (n = 4):",
        "",
        md_table(["method"] + [f"N = {n}" for n in sizes] + ["slope vs N"], rows),
        "",
        f"Lower modes: E_max for lambda = 2 (n = 1) at each N, and for lambda = 6, 12 at "
        f"N = {sizes[-1]}:",
        "",
        md_table(
            ["method"]
            + [f"lambda=2, N = {n}" for n in sizes]
            + [f"lambda=6, N = {sizes[-1]}", f"lambda=12, N = {sizes[-1]}"],
            low_rows,
        ),
        "",
        plot,
        "",
        "select (eq. 25) against average (eq. 24): largest relative difference of the 24 "
        "non-zero eigenvalues, with the share of ring edges that only one of their two end "
        "points has in its ring (`rings.stats()['one_sided_edges']`; only those edges can "
        "differ between the two rules): " + ", ".join(sel_avg) + ".",
        "",
        "robust_laplacian's error does not fall with N on these clouds (E_max for lambda = 2 "
        f"is {rl_low} over these N); `run.py` section 3b shows the same for its mass matrix "
        "(area) and traces it to its per-point local triangulations.",
    ]
    if quick:
        text += ["", f"`--quick`: N = {', '.join(map(str, QUICK_RANDOM_SIZES))} only."]
    if notes.items:
        text += [""] + notes.lines()
    return {"key": "random_sphere", "markdown": "\n".join(text), "raw": raw}


def plot_random(raw: list, out_dir: Path) -> str:
    """Log-log E_max (lambda = 20) against N; returns a markdown line about the figure."""
    styles = {
        "ours": ("ours (defaults)", "o-"),
        "ours_select": ('ours, symmetrize="select"', "s--"),
        "ours_consistent": ("ours, lumped=False", "^:"),
        "rl": ("robust_laplacian", "D-"),
    }
    series = {
        label: (style, [(r["n"], r["emax"][key]["4"]) for r in raw
                        if isinstance(r["emax"][key], dict)])
        for key, (label, style) in styles.items()
    }  # fmt: skip
    first = raw[0]["emax"]["ours"]
    if isinstance(first, dict):
        n0 = raw[0]["n"]
        line = [(r["n"], first["4"] * n0 / r["n"]) for r in raw]
        series["slope -1 (1/N)"] = ("k-", line, {"lw": 0.6, "alpha": 0.5})
    path = out_dir / "random_sphere_convergence.png"
    if not base.loglog_plot(
        series,
        path,
        xlabel="N (i.i.d. uniform points on the unit sphere)",
        ylabel="E_max for lambda = 20",
        title="Random sphere: Laplace-Beltrami eigenvalue error",
    ):
        return "No plot: matplotlib is not available."
    return f"Plot: `{path.name}` (log-log E_max for lambda = 20 against N)."


# ------------------------------------------------------------------------------------------
# 3. Hemisphere (Neumann) and flat torus


OURS_VARIANTS = (
    ("ours_lumped", {"lumped": True}),
    ("ours_consistent", {"lumped": False}),
    ("ours_average", {"symmetrize": "average"}),
    ("ours_select", {"symmetrize": "select"}),
    ("ours_raw", {"symmetrize": "average-raw"}),
)
OURS_LABELS = {
    "ours_lumped": 'ours, defaults (`lumped=True`, `symmetrize="elements"`)',
    "ours_average": 'ours, `symmetrize="average"` (eq. 24 without one-sided positive weights)',
    "ours_consistent": "ours, `lumped=False`",
    "ours_select": 'ours, `symmetrize="select"` (eq. 25)',
    "ours_raw": 'ours, `symmetrize="average-raw"` (eq. 24 as printed)',
}
NORMAL_VARIANTS = (
    ("ours_normals", {}),
    ("ours_normals_average", dict(OURS_VARIANTS)["ours_average"]),
    ("ours_normals_raw", dict(OURS_VARIANTS)["ours_raw"]),
)


def hemisphere_exact() -> np.ndarray:
    """Neumann eigenvalues of the unit hemisphere: l(l+1), multiplicity l+1, l = 0..4."""
    return np.array([lv * (lv + 1) for lv in range(5) for _ in range(lv + 1)], dtype=float)


def torus_exact(count: int) -> np.ndarray:
    """Eigenvalues a^2 + b^2 of the flat torus (R/2piZ)^2, ascending, with multiplicity."""
    r = int(np.ceil(np.sqrt(count))) + 2
    vals = sorted(a * a + b * b for a in range(-r, r + 1) for b in range(-r, r + 1))
    return np.array(vals[:count], dtype=float)


def section_hemi_torus() -> dict:
    import lmm_jax as lmm

    raw = {}
    cases = []
    p = lmm.random_hemisphere(HEMI_N, seed=HEMI_SEED)
    rings = lmm.build_rings(p)
    exact = hemisphere_exact()
    assert len(exact) == HEMI_K
    hemi = {"n": len(p), "seed": HEMI_SEED, "rings": rings.stats(), "exact": exact.tolist()}
    for key, kw in OURS_VARIANTS:
        hemi[key], hemi[f"{key}_s"] = timed(ours_vals, p, rings, HEMI_K, **kw)
    hemi["rl"], hemi["rl_s"] = timed(rl_vals, p, HEMI_K)
    raw["hemisphere"] = hemi
    cases.append(("hemisphere", hemi, exact, tuple(k for k, _ in OURS_VARIANTS) + ("rl",)))

    p = lmm.flat_torus(TORUS_M)
    rings = lmm.build_rings(p)
    exact = torus_exact(TORUS_K)
    torus = {"m": TORUS_M, "n": len(p), "rings": rings.stats(), "exact": exact.tolist()}
    for key, kw in OURS_VARIANTS:
        torus[key], torus[f"{key}_s"] = timed(ours_vals, p, rings, TORUS_K, **kw)
    torus["rl"] = "robust_laplacian takes points in R^3 only (the flat torus is in R^4)"
    raw["flat_torus"] = torus
    cases.append(("flat_torus", torus, exact, tuple(k for k, _ in OURS_VARIANTS)))

    labels = dict(OURS_LABELS, rl="robust_laplacian")
    notes = Footnotes()
    tables = {}
    for name, d, ex, keys in cases:
        lams = [f"{x:g}" for x in np.unique(ex[ex > 0])]
        rows = []
        for key in keys:
            v = d[key]
            if isinstance(v, str):
                rows.append([labels[key], notes.ref(v)] + ["-"] * (len(lams) + 2))
                continue
            ce = cluster_errors(v, ex)
            d[f"{key}_errors"] = ce
            rows.append(
                [labels[key], f"{ce['lambda0']:.1e}"]
                + [fmt_pct(ce["per_value"][lam]) for lam in lams]
                + [fmt_pct(ce["mean"]), fmt_pct(ce["max"])]
            )
            d[key] = tolist(v)
        mult = {lam: int(np.sum(ex == float(lam))) for lam in lams}
        tables[name] = md_table(
            ["method", "lambda_0"]
            + [f"lambda={lam} (x{mult[lam]})" for lam in lams]
            + ["mean", "max"],
            rows,
        )
    text = [
        "### 3. Hemisphere (Neumann boundary) and flat torus",
        "",
        f"`lmm.random_hemisphere({HEMI_N}, seed={HEMI_SEED})` ({raw['hemisphere']['n']} points: "
        f"{HEMI_N} i.i.d. on the upper half plus {raw['hemisphere']['n'] - HEMI_N} on the rim; "
        f"{raw['hemisphere']['rings']['boundary']} open rings). First {HEMI_K} eigenvalues "
        "against the Neumann spectrum l(l+1) with multiplicity l+1 (0, 2,2, 6,6,6, 12 x4, "
        "20 x5). Each cell: the largest relative error |lambda_i / exact - 1| over that "
        "eigenvalue's cluster; mean and max are over the non-zero ones.",
        "",
        tables["hemisphere"],
        "",
        f"`lmm.flat_torus({TORUS_M})` ({TORUS_M} x {TORUS_M} grid in R^4): first {TORUS_K} "
        "eigenvalues against a^2 + b^2 (0, 1 x4, 2 x4, 4 x4, 5 x8, 8 x4). robust_laplacian "
        "is not run (R^3 only).",
        "",
        tables["flat_torus"],
    ]
    if notes.items:
        text += [""] + notes.lines()
    return {"key": "hemisphere_torus", "markdown": "\n".join(text), "raw": raw}


# ------------------------------------------------------------------------------------------
# 4. Real shapes against libigl FEM on their own meshes


def section_shapes(data_dir: Path) -> dict:
    import lmm_jax as lmm

    head = "### 4. Real shapes: eigenvalues 1..30 against linear FEM on the shape's own mesh"
    if not data_dir.is_dir():
        return base.missing_data("real_shapes", head, data_dir)
    raw, rows, ref_rows, first_rows = [], [], [], []
    notes = Footnotes()
    tested = tuple(OURS_LABELS.items()) + (
        ("ours_normals", "ours, defaults, mesh normals given (`build_rings(points, normals=...)`)"),
        ("ours_normals_average", 'ours, mesh normals given, `symmetrize="average"`'),
        ("ours_normals_raw", 'ours, mesh normals given, `symmetrize="average-raw"`'),
        ("rl", "robust_laplacian (points only)"),
    )
    for name in SHAPES:
        path = data_dir / f"{name}.npz"
        if not path.exists():
            rows.append([name, "missing file"] + [""] * 7)
            continue
        d = np.load(path)
        p = np.asarray(d["points"], dtype=np.float64)
        faces = np.asarray(d["faces"])
        r: dict = {"name": name, "n": len(p), "faces": len(faces), "vals": {}, "seconds": {}}
        try:
            rings = lmm.build_rings(p)
            r["rings"] = rings.stats()
        except Exception as exc:  # noqa: BLE001
            rings, r["rings"] = None, short_error(exc)
        for key, kw in OURS_VARIANTS:
            if rings is None:
                r["vals"][key] = r["rings"]
                continue
            r["vals"][key], r["seconds"][key] = timed(ours_vals, p, rings, SHAPE_K, **kw)
        try:
            rings_n = lmm.build_rings(p, normals=base.vertex_normals(p, faces))
            r["rings_normals"] = rings_n.stats()
            for key, kw in NORMAL_VARIANTS:
                r["vals"][key], r["seconds"][key] = timed(ours_vals, p, rings_n, SHAPE_K, **kw)
        except Exception as exc:  # noqa: BLE001
            r["rings_normals"] = short_error(exc)
            for key, _ in NORMAL_VARIANTS:
                r["vals"][key] = r["rings_normals"]
        r["vals"]["rl"], r["seconds"]["rl"] = timed(rl_vals, p, SHAPE_K)
        fem = igl_vals(p, faces, SHAPE_K)
        for m in IGL_MASS:
            r["vals"][f"igl_{m}"], r["seconds"][f"igl_{m}"] = fem[m], fem[f"{m}_s"]
        r["errors"] = {}
        for key, _ in tested + tuple((f"igl_{m}", "") for m in IGL_MASS):
            for m in IGL_MASS:
                a, b = r["vals"][key], r["vals"][f"igl_{m}"]
                if isinstance(a, str) or isinstance(b, str) or key == f"igl_{m}":
                    continue
                err = np.abs(a[1:SHAPE_K] / b[1:SHAPE_K] - 1.0)
                r["errors"][f"{key} vs igl_{m}"] = {
                    "mean": float(err.mean()),
                    "max": float(err.max()),
                    "argmax": int(err.argmax()) + 1,
                }

        def ring_text(st):
            if not isinstance(st, dict):
                return ""
            txt = ", ".join(
                f"{st.get(k, '?')} {k.replace('_', ' ')}"
                for k in ("boundary", "uncertified", "orientation_conflicts")
            )
            return txt + f", {st['one_sided_edges'] * 100:.1f}% one-sided edges"

        ring_txt = {
            "ours_lumped": ring_text(r["rings"]),
            "ours_normals": ring_text(r.get("rings_normals")),
        }
        for key, label in tested:
            cells = []
            for m in IGL_MASS:
                ev = r["errors"].get(f"{key} vs igl_{m}")
                if ev is None:
                    v = r["vals"][key] if isinstance(r["vals"][key], str) else r["vals"][f"igl_{m}"]
                    cells += [notes.cell(v, str), "-"]
                else:
                    cells += [fmt_pct(ev["mean"]), f"{fmt_pct(ev['max'])} (#{ev['argmax']})"]
            rows.append([name, label] + cells + [ring_txt.get(key, "")])
        for a, b in (("barycentric", "full"), ("voronoi", "full"), ("barycentric", "voronoi")):
            ev = r["errors"].get(f"igl_{a} vs igl_{b}")
            if ev:
                ref_rows.append(
                    [name, f"libigl {a} vs {b}", fmt_pct(ev["mean"]), fmt_pct(ev["max"])]
                )
        for key in [k for k, _ in tested] + [f"igl_{m}" for m in IGL_MASS]:
            v = r["vals"][key]
            label = dict(tested).get(key, f"libigl FEM, {key[4:]} M")
            first_rows.append(
                [name, label] + (["-"] * 8 if isinstance(v, str) else [f"{x:.3f}" for x in v[1:9]])
            )
        r["vals"] = {key: tolist(v) for key, v in r["vals"].items()}
        raw.append(r)
        print(f"  shape {name}: {r['errors']}", file=sys.stderr, flush=True)
    lam1 = []
    for r in raw:
        ref = r["vals"]["igl_barycentric"]
        if isinstance(ref, str):
            continue
        parts = [
            f"{label} {(r['vals'][key][1] / ref[1] - 1) * 100:+.1f}%"
            for key, label in (("ours_lumped", "elements"), ("ours_select", "select"), ("rl", "RL"))
            if not isinstance(r["vals"][key], str)
        ]
        lam1.append(f"{r['name']}: " + ", ".join(parts))
    header = ["shape", "method"]
    for m in IGL_MASS:
        header += [f"mean vs {m}", f"max vs {m} (#index)"]
    text = [
        head,
        "",
        f"`{data_dir}/{{spot,cheburashka}}.npz`. Ours and robust_laplacian see only `points` "
        "(the 'mesh normals' row also gets the mesh's area-weighted vertex normals); "
        "the reference is linear FEM on the shape's own `faces`: `-igl.cotmatrix(V, F)` against "
        "`igl.massmatrix(V, F, type)` for the barycentric (lumped), voronoi (lumped) and full "
        f"(consistent) mass matrices, solved by `{EIGSH_CALL}`. Relative error "
        "|lambda_i / lambda_i^FEM - 1| over i = 1..30 (the zero eigenvalue skipped): mean and "
        "max, with the index of the max.",
        "",
        md_table(header + ["rings (lmm)"], rows),
        "",
        "How far apart the references are (same statistics between libigl's own spectra):",
        "",
        md_table(["shape", "pair", "mean", "max"], ref_rows),
        "",
        "The first eight non-zero eigenvalues (unscaled: the shapes' own units):",
        "",
        md_table(["shape", "method"] + [f"lambda_{i}" for i in range(1, 9)], first_rows),
        "",
        "lambda_1 against libigl FEM (barycentric): " + "; ".join(lam1) + ". Eq. (25), "
        '`symmetrize="select"` (the paper\'s choice), couples two '
        "points only when each is in the other's ring (its rule (a)), so the one-sided ring "
        "edges get no stiffness at all; eq. "
        "(24) keeps them at half weight. Where one-sided edges gather along a curve, "
        '`"select"` weakens the coupling across it and lowers the low eigenvalues. Errors '
        "are matched by index, so a mode that one method misses or adds near a close FEM pair "
        "shifts every later index.",
    ]
    if notes.items:
        text += [""] + notes.lines()
    return {"key": "real_shapes", "markdown": "\n".join(text), "raw": raw}


# ------------------------------------------------------------------------------------------
# 5. Speed: eigs and its VJP at 100k points, in fresh subprocesses


def worker(kind: str, points_file: str, k: int, repeat: int) -> dict:
    """Runs inside a fresh subprocess: timings, the eigenvalue check and peak RSS."""
    pts = np.asarray(np.load(points_file), dtype=np.float64)
    load_start = os.getloadavg()[0]
    calls = []
    extra: dict = {}
    if kind == "ours":
        import jax

        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp

        import lmm_jax as lmm

        rss_setup, hwm_setup = maxrss_mib(), vm_hwm_mib()
        for _ in range(repeat):
            c0, t0 = time.process_time(), time.perf_counter()
            rings = lmm.build_rings(pts)
            t1 = time.perf_counter()
            vals, vecs = jax.block_until_ready(lmm.eigs(pts, rings, k))
            t2, c2 = time.perf_counter(), time.process_time()
            calls.append(
                {
                    "build_rings_s": t1 - t0,
                    "eigs_s": t2 - t1,
                    "total_s": t2 - t0,
                    "cpu_s": c2 - c0,
                    "load_after": os.getloadavg()[0],
                }
            )
            del vecs
        vals = np.asarray(vals)
        extra["rings"] = rings.stats()
        # The VJP of the eigenvalues: jax.grad (forward solve + pullback), cold then warm,
        # then the two halves apart through jax.vjp.
        points = jnp.asarray(pts)
        grad = jax.grad(lambda q: jnp.sum(lmm.eigs(q, rings, k)[0]))
        grads = []
        for _ in range(repeat):
            c0, t0 = time.process_time(), time.perf_counter()
            g = jax.block_until_ready(grad(points))
            grads.append(
                {
                    "grad_s": time.perf_counter() - t0,
                    "cpu_s": time.process_time() - c0,
                    "load_after": os.getloadavg()[0],
                }
            )
        g = np.asarray(g)
        t0 = time.perf_counter()
        vals_v, pullback = jax.vjp(lambda q: lmm.eigs(q, rings, k)[0], points)
        jax.block_until_ready(vals_v)
        t1 = time.perf_counter()
        (g2,) = pullback(jnp.ones_like(vals_v))
        jax.block_until_ready(g2)
        t2 = time.perf_counter()
        extra["grad_calls"] = grads
        extra["vjp_split"] = {"forward_s": t1 - t0, "pullback_s": t2 - t1}
        # Sanity: the gradient of sum(lambda) is translation invariant (sums to 0 per axis) and
        # jax.vjp gives the same gradient as jax.grad.
        extra["grad_norm"] = float(np.linalg.norm(g))
        extra["grad_column_sums"] = np.abs(g.sum(axis=0)).tolist()
        extra["grad_vs_vjp"] = float(np.max(np.abs(g - np.asarray(g2))))
    elif kind == "rl":
        import robust_laplacian

        rss_setup, hwm_setup = maxrss_mib(), vm_hwm_mib()
        for _ in range(repeat):
            c0, t0 = time.process_time(), time.perf_counter()
            lap, mass = robust_laplacian.point_cloud_laplacian(pts)
            t1 = time.perf_counter()
            vals, vecs = gen_eigsh(lap, mass, k, vectors=True)
            t2, c2 = time.perf_counter(), time.process_time()
            calls.append(
                {
                    "laplacian_s": t1 - t0,
                    "eigsh_s": t2 - t1,
                    "total_s": t2 - t0,
                    "cpu_s": c2 - c0,
                    "load_after": os.getloadavg()[0],
                }
            )
            del lap, mass, vecs
    else:
        raise ValueError(kind)
    return {
        "kind": kind,
        "n": len(pts),
        "k": k,
        "load_start": load_start,
        "calls": calls,
        "vals": np.asarray(vals).tolist(),
        "emax": {str(m): e_max(vals, m) for m in range(1, 7) if (m + 1) ** 2 <= k},
        "rss_setup_mib": rss_setup,
        "peak_rss_mib": maxrss_mib(),
        "vm_hwm_setup_mib": hwm_setup,
        "vm_hwm_mib": vm_hwm_mib(),
        **extra,
    }


def run_worker(kind: str, points_file: str, k: int, repeat: int, timeout: float) -> dict:
    """:func:`worker` in a fresh process started by ``/bin/sh`` (see ``run.run_worker``)."""
    extra = ["--k", str(k)]
    return base.run_worker(kind, points_file, repeat, timeout, script=__file__, extra=extra)


def section_speed(quick: bool) -> dict:
    import lmm_jax as lmm

    n = QUICK_SPEED_N if quick else SPEED_N
    with tempfile.TemporaryDirectory(prefix="lmm_bench_") as tmp:
        f = os.path.join(tmp, f"sphere_{n}.npy")
        np.save(f, lmm.random_sphere(n, seed=RANDOM_SEED))
        timeout = 300 + n * 3e-3
        mine = run_worker("ours", f, SPEED_K, repeat=2, timeout=timeout)
        print(f"  speed ours n={n}: {mine.get('calls', mine)}", file=sys.stderr, flush=True)
        theirs = run_worker("rl", f, SPEED_K, repeat=2, timeout=timeout)
        print(f"  speed rl n={n}: {theirs.get('calls', theirs)}", file=sys.stderr, flush=True)
    raw = {"n": n, "k": SPEED_K, "ours": mine, "rl": theirs}

    t, fmt_s, ratio = base.call_s, base.fmt_s, base.ratio
    rows = []
    for label, i in (("cold", 0), ("warm", 1)):
        rows.append(
            [
                label,
                fmt_s(t(mine, i, "build_rings_s")),
                fmt_s(t(mine, i, "eigs_s")),
                fmt_s(t(mine, i)),
                fmt_s(t(theirs, i, "laplacian_s")),
                fmt_s(t(theirs, i, "eigsh_s")),
                fmt_s(t(theirs, i)),
                ratio(t(mine, i), t(theirs, i)),
                ratio(t(mine, i, "cpu_s"), t(mine, i)),
                ratio(t(theirs, i, "cpu_s"), t(theirs, i)),
            ]
        )
    grad_rows, vjp_line = [], ""
    if "grad_calls" in mine:
        for label, i in (("cold", 0), ("warm", 1)):
            gs = mine["grad_calls"][i]["grad_s"]
            grad_rows.append(
                [label, fmt_s(t(mine, i, "eigs_s")), fmt_s(gs), ratio(gs, t(mine, i, "eigs_s"))]
            )
        vs = mine["vjp_split"]
        warm_eigs = t(mine, 1, "eigs_s")
        vjp_line = (
            f"Warm `jax.vjp` split: forward (solve and residuals) {vs['forward_s']:.2f} s, "
            f"pullback {vs['pullback_s']:.2f} s; pullback / warm forward eigs = "
            f"{ratio(vs['pullback_s'], warm_eigs)}. Checks: the gradient of sum(lambda) sums "
            f"to {max(mine['grad_column_sums']):.1e} over the points on each axis (translation "
            f"invariance; its norm is {mine['grad_norm']:.3g}) and `jax.vjp` gives the "
            f"`jax.grad` gradient to {mine['grad_vs_vjp']:.1e}."
        )
    mem_rows, check_rows = [], []
    for lib, res in (("lmm_jax", mine), ("robust_laplacian", theirs)):
        if "error" in res:
            mem_rows.append([lib, res["error"], "-", "-", "-"])
            check_rows.append([lib, res["error"], "-", "-", "-"])
            continue
        peak, base_rss = res["peak_rss_mib"], res["rss_setup_mib"]
        hwm = res.get("vm_hwm_mib")
        mem_rows.append(
            [
                lib,
                f"{peak:.0f}",
                "-" if hwm is None else f"{hwm:.0f}",
                f"{base_rss:.0f}",
                f"{peak - base_rss:.0f}",
            ]
        )
        v = res["vals"]
        check_rows.append(
            [lib, f"{v[1]:.4f}", f"{v[-1]:.3f}", fmt_e(res["emax"]["1"]), fmt_e(res["emax"]["6"])]
        )
    errors = [f"{lib}: {r['error']}" for lib, r in (("ours", mine), ("rl", theirs)) if "error" in r]
    loads = []
    for lib, res in (("ours", mine), ("robust_laplacian", theirs)):
        if "calls" in res:
            ls = [res["load_start"]] + [c["load_after"] for c in res["calls"]]
            ls += [c["load_after"] for c in res.get("grad_calls", [])]
            loads.append(f"{lib} {min(ls):.1f} to {max(ls):.1f}")
    load_line = (
        "1-minute load average of the machine around the calls: "
        + ", ".join(loads)
        + f" ({os.cpu_count()} cores; well above 1 per core means other processes shared the "
        "CPUs, which slows both libraries and makes the ratio less reliable)."
    )
    text = [
        f"### 5. Speed: {SPEED_K} eigenpairs and their VJP, {n:,} i.i.d. random sphere points",
        "",
        f"`lmm.random_sphere({n}, seed={RANDOM_SEED})`, float64. Ours: "
        f"`rings = lmm.build_rings(points); vals, vecs = lmm.eigs(points, rings, {SPEED_K})` "
        '(defaults: lumped, symmetrize="elements", method="auto" = sparse here) with '
        f"`jax.block_until_ready`. Theirs: `{RL_CALL}`, then `{EIGSH_CALL}` with k = "
        f"{SPEED_K} and eigenvectors (the shift rule lmm.eigs uses, so both ARPACK runs start "
        "from the same kind of shift). Each library runs in its own fresh subprocess and calls "
        "twice: cold = first call in the process (ours includes JIT compilation; imports and "
        "point loading are not timed), warm = the second. Ratio = ours / theirs (above 1: we "
        "are slower).",
        "",
        md_table(
            [
                "call",
                "build_rings (s)",
                "eigs (s)",
                "ours total (s)",
                "RL laplacian (s)",
                "RL eigsh (s)",
                "RL total (s)",
                "ratio ours/RL",
                "ours CPU/wall",
                "RL CPU/wall",
            ],
            rows,
        ),
        "",
        load_line,
        "",
        "The VJP: `jax.grad(lambda p: jnp.sum(lmm.eigs(p, rings, "
        f"{SPEED_K})[0]))(points)` (the forward solve plus the custom-VJP pullback, eigenvectors "
        "held fixed), against the forward `lmm.eigs` of the same call number (same process, "
        "after the timings above; cold = first grad call, which compiles the pullback). With "
        f"k = {SPEED_K} the sum stops inside the lambda = 56 cluster (indices 49..63), which "
        "only matters for what the gradient means, not for its cost:",
        "",
        md_table(["call", "forward eigs (s)", "jax.grad (s)", "ratio grad/forward"], grad_rows),
        "",
        vjp_line,
        "",
        "What was timed (eigenvalues returned; exact lambda_1 = 2, lambda_49 = 56):",
        "",
        md_table(
            ["library", "lambda_1", "lambda_49", "E_max, lambda=2", "E_max, lambda=42"], check_rows
        ),
        "",
        "Peak memory of each subprocess, as in `run.py` (MiB; `ru_maxrss`, VmHWM cross-check, "
        "baseline after imports and loading the points):",
        "",
        md_table(["library", "peak RSS", "VmHWM", "baseline", "peak - baseline"], mem_rows),
    ]
    if quick:
        text += ["", f"`--quick`: {QUICK_SPEED_N:,} points instead of {SPEED_N:,}."]
    if errors:
        text += ["", "Failures: " + "; ".join(errors)]
    return {"key": "speed", "markdown": "\n".join(text), "raw": raw}


# ------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer sizes; 20k-point speed rows")
    ap.add_argument("--out", type=Path, default=HERE / "results", help="output folder")
    ap.add_argument("--data", type=Path, default=DATA, help="folder with spot/cheburashka.npz")
    ap.add_argument("--worker", choices=["ours", "rl"], help=argparse.SUPPRESS)
    ap.add_argument("--points", help=argparse.SUPPRESS)
    ap.add_argument("--k", type=int, default=SPEED_K, help=argparse.SUPPRESS)
    ap.add_argument("--repeat", type=int, default=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        print(json.dumps(worker(args.worker, args.points, args.k, args.repeat)))
        return 0

    import jax

    jax.config.update("jax_enable_x64", True)

    t_start = time.perf_counter()
    info = base.machine_info()
    info["versions"].update(versions())
    steps = [
        ("fig4_uniform_sphere", lambda: section_fig4(args.quick)),
        ("random_sphere", lambda: section_random(args.quick, args.out)),
        ("hemisphere_torus", section_hemi_torus),
        ("real_shapes", lambda: section_shapes(args.data)),
        ("speed", lambda: section_speed(args.quick)),
    ]
    sections = base.run_sections(steps)
    total = time.perf_counter() - t_start
    goals = targets(sections)
    sections.append({"key": "targets", "markdown": base.targets_markdown(goals), "raw": goals})

    cmd = "python benchmarks/spectrum.py" + (" --quick" if args.quick else "")
    title = "lmm_jax benchmarks: Laplace-Beltrami spectrum (issue 3)"
    header = base.report_header(title, cmd, info, total, sections)
    meta = {"command": cmd, "quick": args.quick, "total_seconds": total, "machine": info}
    meta |= {"robust_laplacian_call": RL_CALL, "reference_eigensolver": EIGSH_CALL}
    base.write_report(args.out, "issue3", header, sections, meta)
    return 0 if all(met for _, _, met in goals) else 1  # a target missed: say so


def targets(sections: list[dict]) -> list[tuple[str, str, bool]]:
    """Issue 3's measured targets, ``(requirement, measured, met)``, from the raw numbers."""
    raw = {s["key"]: s.get("raw") for s in sections}
    rows = []
    random = raw.get("random_sphere") or []
    if random:
        emax = [r["emax"]["ours"]["4"] for r in random]
        falls = all(b < a for a, b in zip(emax, emax[1:], strict=False))
        rows.append(
            (
                "i.i.d. sphere: E_max (lambda = 20) falls with N",
                "falls" if falls else ", ".join(f"{e:.4f}" for e in emax),
                falls,
            )
        )
        last = random[-1]
        rows.append(
            (
                f"i.i.d. sphere, {last['n']} points: E_max (lambda = 20) <= 0.015",
                f"{emax[-1]:.4f}",
                emax[-1] <= 0.015,
            )
        )
    for r in raw.get("real_shapes") or []:
        mean = r["errors"]["ours_lumped vs igl_barycentric"]["mean"]
        rows.append(
            (
                f"{r['name']}: eigenvalues 1..30 within 3% of linear FEM on average",
                base.pct(mean),
                mean <= 0.03,
            )
        )
    speed = raw.get("speed") or {}
    ours, theirs = speed.get("ours", {}), speed.get("rl", {})
    for i, call in ((0, "first"), (1, "second")):
        if "calls" in ours and "calls" in theirs:
            ratio = ours["calls"][i]["total_s"] / theirs["calls"][i]["total_s"]
            rows.append(
                (
                    f"100k points, k = 50, {call} call: build_rings + eigs <= 0.7x "
                    "robust_laplacian + eigsh",
                    f"{ratio:.2f}x",
                    ratio <= 0.7,
                )
            )
        if "grad_calls" in ours:
            ratio = ours["grad_calls"][i]["grad_s"] / ours["calls"][i]["eigs_s"]
            rows.append(
                (
                    f"100k points, {call} call: eigenvalue VJP <= 2x the forward eigs",
                    f"{ratio:.2f}x",
                    ratio <= 2.0,
                )
            )
    return rows


if __name__ == "__main__":
    sys.exit(main())
