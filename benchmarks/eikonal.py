"""Eikonal distance and geodesic-path benchmarks of lmm_jax (issue 4): paper Table 2 and beyond.

Run from the repository root::

    python benchmarks/eikonal.py            # full run (about 6 minutes on 2 shared cores)
    python benchmarks/eikonal.py --quick    # fewer sizes, one seed, 20k-point speed rows

Prints markdown tables and writes ``issue4.md`` (the tables), ``issue4.json`` (the raw
numbers) and ``geodesic_random_sphere_error.png`` to ``--out`` (default
``benchmarks/results``). See ``benchmarks/README.md``.

Distances are compared with the exact ones of the unit sphere (``arccos`` of the dot product;
pole to pole pi) and, on real shapes, with exact polyhedral geodesics on the shape's own mesh
(libigl's ``exact_geodesic``, the Mitchell-Mount-Papadimitriou algorithm). The reference is
potpourri3d's heat method (point cloud and mesh). Speed and memory are measured in fresh
subprocesses of this script (``--worker``), as in ``run.py``, whose helpers this script reuses.
"""

from __future__ import annotations

import argparse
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

md_table, short_error, Footnotes = base.md_table, base.short_error, base.Footnotes
timed, fmt_s, ratio = base.timed, base.fmt_s, base.ratio
maxrss_mib, vm_hwm_mib = base.maxrss_mib, base.vm_hwm_mib
DATA, SHAPES = base.DATA, base.SHAPES

# Paper, Table 2: length of the traced geodesic from the south to the north pole of the unit
# sphere embedded in R^10 (truth pi), and |L - pi| / pi in percent.
PAPER_T2_UNIFORM = {  # nu: (L, err %); N = 10 nu^2 + 2
    10: (3.140372, 0.0389),
    14: (3.140995, 0.0190),
    20: (3.141278, 0.0100),
    28: (3.141425, 0.0053),
    40: (3.141503, 0.0029),
}
PAPER_T2_RANDOM = {  # N (random points + the 2 poles): (L, err %)
    1004: (3.141159, 0.0138),
    1964: (3.143439, 0.0588),
    4004: (3.143498, 0.0606),
    7844: (3.141948, 0.0113),
    16004: (3.142561, 0.0308),
}
QUICK_NUS = (10, 14, 20)
QUICK_T2_RANDOM = (1004, 1964, 4004)
T2_SEEDS, QUICK_T2_SEEDS = (0, 1, 2), (0,)
EMBED_DIM = 10
T2_GOAL = 1e-3  # non-uniform path length within 0.1% at 16k

ACC_SIZES, QUICK_ACC_SIZES = (2000, 4000, 8000, 16000), (2000, 4000, 8000)
ACC_SEED = 0
ACC_GOAL = 20.0  # potpourri3d mean abs error / ours at 16k

SHAPE_SOURCES = 2  # vertex 0 and vertex N // 2
SHAPE_FAR_EDGES = 3.0  # relative errors over points more than this many mean edges away

METHOD_SIZES, QUICK_METHOD_SIZES = (16_000, 100_000), (16_000,)
GRAD_N = 16_000
SPEED_N, QUICK_SPEED_N = 100_000, 20_000
SPEED_SEED = 0
FD_EPS = 1e-6

PP3D_CLOUD = "potpourri3d.PointCloudHeatSolver(points).compute_distance(source)  # t_coef=1"
PP3D_MESH = "potpourri3d.MeshHeatMethodDistanceSolver(V, F).compute_distance(source)"
IGL_EXACT = "igl.exact_geodesic(V, F, VS=[source], VT=arange(N))"


# ------------------------------------------------------------------------------------------
# Helpers


def sci(x) -> str:
    return base.fmt(x, lambda v: f"{v:.2e}")


def path_length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


def default_method() -> str:
    """The installed ``lmm.distance``'s default ``method``."""
    import inspect

    import lmm_jax as lmm

    return inspect.signature(lmm.distance).parameters["method"].default


def versions() -> dict:
    return {d: base.version(d) for d in ("potpourri3d", "libigl", "matplotlib")}


def our_distance(points, rings, source, **kw) -> np.ndarray:
    import lmm_jax as lmm

    return np.asarray(lmm.distance(points, rings, source, **kw), dtype=np.float64)


def pole_run(points, rings, north: int, south: int, scheme: str, exact=None) -> dict:
    """Distance from ``north``, then the path traced from ``south``; lengths against pi.
    ``exact``: a reference distance map (the mesh's polyhedral one) to compare the map with."""
    import lmm_jax as lmm

    d, t_d = timed(our_distance, points, rings, north, scheme=scheme)
    out: dict = {"scheme": scheme, "distance_s": t_d}
    if isinstance(d, str):
        return out | {"d_south": d, "length": d}
    out["d_south"] = float(d[south])
    out["n_inf"] = int(np.sum(~np.isfinite(d)))
    if exact is not None:
        diff = d - exact
        out["vs_polyhedral"] = {
            "mean_abs": float(np.mean(np.abs(diff))),
            "min": float(diff.min()),
            "max": float(diff.max()),
            "south": float(diff[south]),
            "min_at_polyhedral": float(exact[int(np.argmin(diff))]),
        }
    path, t_p = timed(lmm.geodesic_path, points, rings, d, south)
    out["path_s"] = t_p
    if isinstance(path, str):
        out["length"] = path
    else:
        out["length"] = path_length(path)
        out["path_points"] = len(path)
        out["path_end_gap"] = float(np.linalg.norm(path[-1] - points[north]))
    return out


def err_pi(x):
    return (x - np.pi) / np.pi if isinstance(x, float) else x


def polyhedral(points, faces, source: int):
    """Exact polyhedral geodesic distances from ``source`` on a mesh (libigl, MMP)."""
    import igl

    n = len(points)
    return np.asarray(
        igl.exact_geodesic(
            np.ascontiguousarray(points, dtype=np.float64),
            np.ascontiguousarray(faces, dtype=np.int64),
            np.array([source], np.int64),
            np.array([], np.int64),
            np.arange(n, dtype=np.int64),
            np.array([], np.int64),
        ),
        dtype=np.float64,
    )


# ------------------------------------------------------------------------------------------
# 1. Paper Table 2, uniform


def section_t2_uniform(quick: bool) -> dict:
    import lmm_jax as lmm

    nus = QUICK_NUS if quick else tuple(PAPER_T2_UNIFORM)
    raw = []
    for nu in nus:
        p, faces = lmm.icosphere(nu, return_faces=True)
        north, south = int(np.argmax(p[:, 2])), int(np.argmin(p[:, 2]))
        q = lmm.embed(p, EMBED_DIM, seed=0)
        rings, t_r = timed(lmm.build_rings, q)
        r = {"nu": nu, "n": len(p), "north": north, "south": south, "build_rings_s": t_r}
        r["rings"] = rings.stats()
        # The icosphere's own mesh (inscribed): its exact distances bound every path on it.
        exact, r["polyhedral_s"] = timed(polyhedral, p, faces, north)
        if isinstance(exact, str):
            r["polyhedral_south"], exact = exact, None
        else:
            r["polyhedral_south"] = float(exact[south])
        r["circular"] = pole_run(q, rings, north, south, "circular", exact)
        r["planar"] = pole_run(q, rings, north, south, "planar", exact)
        raw.append(r)
        print(f"  t2 uniform nu={nu}: {r['circular']} {r['planar']}", file=sys.stderr, flush=True)
    notes = Footnotes()
    rows, map_rows = [], []
    for r in raw:
        pl, pe = PAPER_T2_UNIFORM[r["nu"]]
        c, pn = r["circular"], r["planar"]
        rows.append(
            [
                r["n"],
                f"{pl:.6f}",
                f"{pe:.4f}%",
                notes.cell(c["length"], lambda x: f"{x:.6f}"),
                notes.cell(err_pi(c["length"]), lambda x: base.pct(x, 4)),
                notes.cell(pn["length"], lambda x: f"{x:.6f}"),
                notes.cell(err_pi(pn["length"]), lambda x: base.pct(x, 4)),
            ]
        )
        map_rows.append(
            [
                r["n"],
                notes.cell(c["d_south"], lambda x: f"{x:.6f}"),
                notes.cell(err_pi(c["d_south"]), lambda x: base.pct(x, 3)),
                notes.cell(pn["d_south"], lambda x: f"{x:.6f}"),
                notes.cell(err_pi(pn["d_south"]), lambda x: base.pct(x, 3)),
                notes.cell(r["polyhedral_south"], lambda x: f"{x:.6f}"),
                notes.cell(err_pi(r["polyhedral_south"]), lambda x: base.pct(x, 3)),
            ]
            + [
                (
                    f"{x['vs_polyhedral']['mean_abs']:.2e} / {x['vs_polyhedral']['min']:+.2e} "
                    f"(at {x['vs_polyhedral']['min_at_polyhedral']:.2f}) / "
                    f"{x['vs_polyhedral']['max']:+.1e}"
                    if "vs_polyhedral" in x
                    else "-"
                )
                for x in (c, pn)
            ]
        )
    text = [
        "### 1. Paper Table 2: geodesic from pole to pole, uniform (icosahedral) points in R^10",
        "",
        f"`lmm.icosphere(nu)`, nu = {', '.join(map(str, nus))}, embedded by "
        f"`lmm.embed(points, {EMBED_DIM}, seed=0)` (a random rotation into R^10 and a shift). "
        f"`d = lmm.distance(points, rings, north, scheme=...)` (default method, "
        f"{default_method()}) from the north pole (the index of the largest z before "
        "embedding), then `lmm.geodesic_path(points, rings, d, south)` (defaults) traced from "
        "the south pole; L = the polyline's length (sum of segment norms). Truth: pi. Error = "
        "|x - pi| / pi.",
        "",
        md_table(
            [
                "N",
                "paper L",
                "paper err",
                "ours L (circular, default)",
                "err",
                "ours L (planar)",
                "err",
            ],
            rows,
        ),
        "",
        "The distance map itself at the south pole, d(S) (no path), beside the exact geodesic "
        "distance on the icosphere's own mesh (`igl.exact_geodesic` on "
        "`lmm.icosphere(nu, return_faces=True)`; on this grid every ring is the mesh's 1-ring, "
        "so that is the polyhedral surface the scheme discretises), and the whole map against "
        "that polyhedral distance: mean |d - d_poly| / min (d - d_poly) (at the d_poly "
        "where it occurs) / max (d - d_poly) over all points.",
        "",
        md_table(
            [
                "N",
                "d(S) circular",
                "err",
                "d(S) planar",
                "err",
                "polyhedral d(S)",
                "err",
                "circular vs polyhedral",
                "planar vs polyhedral",
            ],
            map_rows,
        ),
        "",
        "The path is traced on local MLS fits of the smooth surface, so its length can approach "
        "pi from either side. No path on the inscribed mesh is shorter than its polyhedral "
        "distance, so a negative min (d - d_poly) means the upwind map undershoots the mesh it "
        "discretises; a d_poly near pi puts the worst undershoot at the antipode of the source "
        "(the cut locus, where fronts from every direction meet and the minimum over ring "
        "triangles picks the lowest of their errors).",
    ]
    if notes.items:
        text += [""] + notes.lines()
    return {"key": "t2_uniform", "markdown": "\n".join(text), "raw": raw}


# ------------------------------------------------------------------------------------------
# 2. Paper Table 2, non-uniform


def poles_cloud(n: int, seed: int) -> np.ndarray:
    """``n - 2`` i.i.d. random sphere points and the two exact poles (last two rows)."""
    import lmm_jax as lmm

    return np.vstack([lmm.random_sphere(n - 2, seed=seed), [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])


def section_t2_random(quick: bool) -> dict:
    import lmm_jax as lmm

    sizes = QUICK_T2_RANDOM if quick else tuple(PAPER_T2_RANDOM)
    seeds = QUICK_T2_SEEDS if quick else T2_SEEDS
    raw = []
    for n in sizes:
        for seed in seeds:
            p = poles_cloud(n, seed)
            north, south = n - 2, n - 1
            q = lmm.embed(p, EMBED_DIM, seed=seed)
            rings, t_r = timed(lmm.build_rings, q)
            r = {"n": n, "seed": seed, "build_rings_s": t_r, "rings": rings.stats()}
            r["circular"] = pole_run(q, rings, north, south, "circular")
            if seed == seeds[0]:
                r["planar"] = pole_run(q, rings, north, south, "planar")
            raw.append(r)
            print(f"  t2 random n={n} seed={seed}: {r['circular']}", file=sys.stderr, flush=True)
    notes = Footnotes()
    rows = []
    for r in raw:
        pl, pe = PAPER_T2_RANDOM[r["n"]]
        c, pn = r["circular"], r.get("planar")
        rows.append(
            [
                r["n"],
                r["seed"],
                f"{pl:.6f}",
                f"{pe:.4f}%",
                notes.cell(c["length"], lambda x: f"{x:.6f}"),
                notes.cell(err_pi(c["length"]), lambda x: base.pct(x, 4)),
                "-" if pn is None else notes.cell(pn["length"], lambda x: f"{x:.6f}"),
                "-" if pn is None else notes.cell(err_pi(pn["length"]), lambda x: base.pct(x, 4)),
                notes.cell(c["d_south"], lambda x: f"{x:.6f}"),
                notes.cell(err_pi(c["d_south"]), lambda x: base.pct(x, 3)),
                "-" if pn is None else notes.cell(err_pi(pn["d_south"]), lambda x: base.pct(x, 3)),
                r["rings"].get("boundary", "?"),
            ]
        )
    summary, goal = [], None
    for n in sizes:
        errs = [abs(err_pi(r["circular"]["length"])) for r in raw if r["n"] == n]
        errs = [e for e in errs if isinstance(e, float)]
        derrs = [abs(err_pi(r["circular"]["d_south"])) for r in raw if r["n"] == n]
        derrs = [e for e in derrs if isinstance(e, float)]
        if not errs:
            continue
        summary.append(
            [
                n,
                f"{PAPER_T2_RANDOM[n][1]:.4f}%",
                base.pct(float(np.mean(errs)), 4),
                base.pct(float(np.max(errs)), 4),
                base.pct(float(np.mean(derrs)), 3) if derrs else "-",
            ]
        )
        if n == max(PAPER_T2_RANDOM):
            goal = float(np.max(errs))
    text = [
        "### 2. Paper Table 2: pole to pole on i.i.d. random points in R^10",
        "",
        "`np.vstack([lmm.random_sphere(N - 2, seed=s), [[0, 0, 1], [0, 0, -1]]])` (the paper's "
        f"N: random points plus the two poles), embedded by `lmm.embed(points, {EMBED_DIM}, "
        f"seed=s)`, seeds {', '.join(map(str, seeds))}; otherwise as in section 1 (distance "
        "from the north pole, path from the south pole, truth pi). The planar scheme is run "
        f"for seed {seeds[0]} only.",
        "",
        md_table(
            [
                "N",
                "seed",
                "paper L",
                "paper err",
                "ours L (circular)",
                "err",
                "ours L (planar)",
                "err",
                "d(S) circular",
                "err",
                "d(S) planar err",
                "open rings",
            ],
            rows,
        ),
        "",
        "Over the seeds (circular scheme):",
        "",
        md_table(
            ["N", "paper err", "ours mean err of L", "ours max err of L", "mean err d(S)"], summary
        ),
    ]
    if goal is not None:
        met = "met" if goal < T2_GOAL else "missed"
        text += [
            "",
            f"Goal (path length within {T2_GOAL:.1%} at N = {max(PAPER_T2_RANDOM)}, every seed): "
            f"{met}, worst seed {goal:.4%}.",
        ]
    if notes.items:
        text += [""] + notes.lines()
    return {"key": "t2_random", "markdown": "\n".join(text), "raw": raw, "goal_worst": goal}


# ------------------------------------------------------------------------------------------
# 3. Distance-map accuracy on random spheres in R^3


def map_errors(d, exact, far: int) -> dict:
    d = np.asarray(d, dtype=np.float64)
    fin = np.isfinite(d)
    err = np.where(fin, d - exact, np.inf)
    worst = int(np.argmax(np.abs(err)))
    return {
        "mean_abs": float(np.mean(np.abs(err))),
        "mean_signed": float(np.mean(err)),
        "rms": float(np.sqrt(np.mean(err**2))),
        "max": float(np.max(np.abs(err))),
        "max_at_exact": float(exact[worst]),
        "pole_to_pole": float(abs(err[far])),
        "n_inf": int(np.sum(~fin)),
    }


def pp3d_cloud(points, source: int) -> np.ndarray:
    import potpourri3d as pp3d

    return np.asarray(
        pp3d.PointCloudHeatSolver(np.ascontiguousarray(points)).compute_distance(source)
    )


def section_accuracy(quick: bool, out_dir: Path) -> dict:
    import lmm_jax as lmm

    sizes = QUICK_ACC_SIZES if quick else ACC_SIZES
    raw = []
    for n in sizes:
        p = lmm.random_sphere(n, seed=ACC_SEED)
        src, far = int(np.argmax(p[:, 2])), int(np.argmin(p[:, 2]))
        exact = np.arccos(np.clip(p @ p[src], -1.0, 1.0))
        rings, t_r = timed(lmm.build_rings, p)
        r: dict = {"n": n, "source": src, "far": far, "exact_far": float(exact[far])}
        r["build_rings_s"], r["rings"], r["errors"], r["seconds"] = t_r, rings.stats(), {}, {}
        for scheme in ("circular", "planar"):
            d, r["seconds"][scheme] = timed(our_distance, p, rings, src, scheme=scheme)
            r["errors"][scheme] = d if isinstance(d, str) else map_errors(d, exact, far)
        d, r["seconds"]["pp3d"] = timed(pp3d_cloud, p, src)
        r["errors"]["pp3d"] = d if isinstance(d, str) else map_errors(d, exact, far)
        raw.append(r)
        print(f"  accuracy n={n}: {r['errors']} {r['seconds']}", file=sys.stderr, flush=True)

    notes = Footnotes()
    rows, ratio_rows = [], []
    labels = (
        ("circular", "ours, circular (default)"),
        ("planar", "ours, planar (paper)"),
        ("pp3d", "potpourri3d PointCloudHeatSolver"),
    )
    for r in raw:
        for key, label in labels:
            e = r["errors"][key]
            if isinstance(e, str):
                rows.append([r["n"], label, notes.ref(e), "", "", "", "", "", ""])
                continue
            rows.append(
                [
                    r["n"],
                    label,
                    sci(e["mean_abs"]),
                    sci(e["mean_signed"]),
                    sci(e["max"]),
                    f"{e['max_at_exact']:.3f}",
                    sci(e["pole_to_pole"]),
                    e["n_inf"],
                    f"{r['seconds'][key]:.2f}",
                ]
            )
        pe = r["errors"]["pp3d"]
        cells = [r["n"]]
        for key in ("circular", "planar"):
            e = r["errors"][key]
            if isinstance(e, str) or isinstance(pe, str):
                cells += ["-", "-"]
            else:
                cells += [
                    f"{pe['mean_abs'] / e['mean_abs']:.1f}",
                    f"{pe['max'] / e['max']:.1f}",
                ]
        ratio_rows.append(cells)
    slopes = []
    for key, label in labels:
        pts = [
            (r["n"], r["errors"][key]["mean_abs"])
            for r in raw
            if isinstance(r["errors"][key], dict)
        ]
        if len(pts) >= 2:
            s = np.polyfit(np.log([x[0] for x in pts]), np.log([x[1] for x in pts]), 1)[0]
            slopes.append(f"{label} {s:.2f}")
    goal_line, g = "", None
    last = raw[-1]
    if last["n"] == ACC_SIZES[-1] and all(
        isinstance(last["errors"][k], dict) for k in ("circular", "pp3d")
    ):
        g = last["errors"]["pp3d"]["mean_abs"] / last["errors"]["circular"]["mean_abs"]
        goal_line = (
            f"Goal (potpourri3d mean abs error / ours >= {ACC_GOAL:.0f} at N = {last['n']}, "
            f"default scheme): {'met' if g >= ACC_GOAL else 'missed'}, ratio {g:.1f}."
        )
    plot = plot_accuracy(raw, out_dir)
    text = [
        "### 3. Distance-map accuracy: i.i.d. random points on the unit sphere in R^3",
        "",
        f"`lmm.random_sphere(N, seed={ACC_SEED})`; source = the point nearest the north pole "
        "(largest z); exact distance arccos(p . p_src). Ours: `lmm.distance(points, rings, src, "
        f"scheme=...)` (default method, {default_method()}). Reference: `{PP3D_CLOUD}` on the "
        "same cloud. "
        "Errors over all N points: mean |d - exact|, mean signed (d - exact; negative = short), "
        "max, the exact distance where the max occurs, and the error at the point nearest the "
        "south pole (pole to pole). Times are single calls in this process (ours include JIT "
        "compilation for each new N; see sections 5 and 6 for timings).",
        "",
        md_table(
            [
                "N",
                "method",
                "mean abs err",
                "mean signed",
                "max err",
                "max at exact d",
                "pole-to-pole err",
                "inf",
                "time (s)",
            ],
            rows,
        ),
        "",
        "potpourri3d error / ours (above 1: ours is more accurate):",
        "",
        md_table(
            ["N", "mean abs, circular", "max, circular", "mean abs, planar", "max, planar"],
            ratio_rows,
        ),
        "",
        "Slope of log(mean abs err) against log N: " + ", ".join(slopes) + " (-0.5 = first "
        "order in the spacing h ~ N^-1/2).",
    ]
    if goal_line:
        text += ["", goal_line]
    text += ["", plot]
    if notes.items:
        text += [""] + notes.lines()
    return {
        "key": "accuracy_random_sphere",
        "markdown": "\n".join(text),
        "raw": raw,
        "goal_ratio": g,
    }


def plot_accuracy(raw, out_dir: Path) -> str:
    styles = {
        "circular": ("ours, circular (default)", "o-"),
        "planar": ("ours, planar", "s--"),
        "pp3d": ("potpourri3d PointCloudHeatSolver", "D-"),
    }
    series = {
        label: (style, [(r["n"], r["errors"][key]["mean_abs"]) for r in raw
                        if isinstance(r["errors"][key], dict)])
        for key, (label, style) in styles.items()
    }  # fmt: skip
    path = out_dir / "geodesic_random_sphere_error.png"
    if not base.loglog_plot(
        series,
        path,
        xlabel="N (i.i.d. random points on the unit sphere)",
        ylabel="mean |d - exact geodesic distance|",
        title="Distance from the north pole",
    ):
        return "No plot: matplotlib is not available."
    return f"Plot: `{path.name}` (mean absolute error against N, log-log)."


# ------------------------------------------------------------------------------------------
# 4. Real shapes


def load_shape(name: str, data_dir: Path):
    """``(V, F, where)`` of a shape, or ``None``; spot also ships with lmm_jax."""
    path = data_dir / f"{name}.npz"
    if path.exists():
        with np.load(path) as d:
            return (
                np.asarray(d["points"], dtype=np.float64),
                np.asarray(d["faces"], dtype=np.int64),
                str(path),
            )
    if name == "spot":
        import lmm_jax as lmm

        v, f, _, _ = lmm.spot(return_faces=True)
        return np.asarray(v, np.float64), np.asarray(f, np.int64), "lmm.spot(return_faces=True)"
    return None


def shape_errors(d, exact, far_mask) -> dict:
    d = np.asarray(d, dtype=np.float64)
    fin = np.isfinite(d)
    err = np.abs(d - exact)
    ok = fin & far_mask
    return {
        "mean_rel_far": float(np.mean(err[ok] / exact[ok])),
        "max_rel_far": float(np.max(err[ok] / exact[ok])),
        "mean_abs_over_mean": float(np.mean(err[fin]) / np.mean(exact)),
        "max_abs_over_max": float(np.max(err[fin]) / np.max(exact)),
        "mean_signed_over_mean": float(np.mean((d - exact)[fin]) / np.mean(exact)),
        "n_inf": int(np.sum(~fin)),
    }


def heat_distance(solver, source: int) -> np.ndarray:
    return np.asarray(solver.compute_distance(source), dtype=np.float64)


def section_shapes(data_dir: Path) -> dict:
    import potpourri3d as pp3d

    import lmm_jax as lmm

    head = "### 4. Real shapes: distance maps against exact polyhedral geodesics"
    loaded = {name: load_shape(name, data_dir) for name in SHAPES}
    if not any(loaded.values()):
        return base.missing_data("real_shapes", head, data_dir)
    raw = []
    for name, shape in loaded.items():
        if shape is None:
            raw.append({"name": name, "missing": f"no {data_dir / (name + '.npz')}"})
            continue
        v, f, where = shape
        n = len(v)
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        mean_edge = float(np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1).mean())
        rings, t_r = timed(lmm.build_rings, v)
        r: dict = {"name": name, "n": n, "where": where, "mean_edge": mean_edge}
        r["build_rings_s"], r["rings"], r["sources"] = t_r, rings.stats(), []
        mesh_solver, t_mesh_setup = timed(pp3d.MeshHeatMethodDistanceSolver, v, f)
        cloud_solver, t_cloud_setup = timed(pp3d.PointCloudHeatSolver, v)
        r["pp3d_setup_s"] = {"mesh": t_mesh_setup, "cloud": t_cloud_setup}
        for src in [0, n // 2][:SHAPE_SOURCES]:
            exact, t_x = timed(polyhedral, v, f, src)
            s: dict = {"source": src, "exact_s": t_x, "errors": {}, "seconds": {}}
            if isinstance(exact, str):
                s["exact"] = exact
                r["sources"].append(s)
                continue
            exact = np.asarray(exact, dtype=np.float64)
            far = exact > SHAPE_FAR_EDGES * mean_edge
            s["exact_max"], s["exact_mean"], s["n_far"] = (
                float(exact.max()),
                float(exact.mean()),
                int(far.sum()),
            )
            cands = {
                "circular": (our_distance, v, rings, src, "circular"),
                "planar": (our_distance, v, rings, src, "planar"),
                "pp3d_cloud": (heat_distance, cloud_solver, src),
                "pp3d_mesh": (heat_distance, mesh_solver, src),
            }
            for key, (fn, *args) in cands.items():
                if key.startswith("pp3d") and isinstance(args[0], str):  # its setup raised
                    s["errors"][key] = args[0]
                    continue
                if fn is our_distance:
                    d, s["seconds"][key] = timed(fn, *args[:3], scheme=args[3])
                else:
                    d, s["seconds"][key] = timed(fn, *args)
                s["errors"][key] = d if isinstance(d, str) else shape_errors(d, exact, far)
            r["sources"].append(s)
            print(f"  shape {name} src={src}: {s['errors']}", file=sys.stderr, flush=True)
        raw.append(r)

    notes = Footnotes()
    labels = (
        ("circular", "ours, circular (default; points only)"),
        ("planar", "ours, planar (points only)"),
        ("pp3d_cloud", "potpourri3d PointCloudHeatSolver (points only)"),
        ("pp3d_mesh", "potpourri3d MeshHeatMethodDistanceSolver (the mesh)"),
    )
    rows, mean_rows = [], []
    for r in raw:
        if "missing" in r:
            rows.append([r["name"], "-", "missing: " + r["missing"], "", "", "", "", ""])
            continue
        for s in r["sources"]:
            if "exact" in s:
                rows.append([r["name"], s["source"], notes.ref(s["exact"]), "", "", "", "", ""])
                continue
            for key, label in labels:
                e = s["errors"][key]
                if isinstance(e, str):
                    rows.append([r["name"], s["source"], label, notes.ref(e), "", "", "", ""])
                    continue
                rows.append(
                    [
                        r["name"],
                        s["source"],
                        label,
                        base.pct(e["mean_rel_far"], 2),
                        base.pct(e["max_rel_far"], 1),
                        base.pct(e["mean_abs_over_mean"], 2),
                        f"{e['mean_signed_over_mean'] * 100:+.2f}%",
                        e["n_inf"],
                    ]
                )
        for key, label in labels:
            es = [
                s["errors"][key]
                for s in r["sources"]
                if isinstance(s.get("errors", {}).get(key), dict)
            ]
            if es:
                mean_rows.append(
                    [
                        r["name"],
                        label,
                        base.pct(float(np.mean([e["mean_rel_far"] for e in es])), 2),
                        base.pct(float(np.mean([e["mean_abs_over_mean"] for e in es])), 2),
                    ]
                )
    info = [
        f"{r['name']}: N = {r['n']} (`{r['where']}`), mean mesh edge {r['mean_edge']:.4g}, "
        f"rings: {r['rings'].get('boundary', '?')} open, "
        f"{r['rings'].get('uncertified', '?')} uncertified, exact geodesics "
        + ", ".join(
            f"{s['exact_s']:.1f} s (source {s['source']}, max distance "
            f"{s.get('exact_max', float('nan')):.3g})"
            for s in r["sources"]
        )
        for r in raw
        if "missing" not in r
    ]
    text = [
        head,
        "",
        "spot and cheburashka (`points`, `faces` of the npz files). Ours and potpourri3d's point "
        "cloud solver see only the points (the mesh vertices); the mesh heat method sees the "
        f"mesh. Reference: `{IGL_EXACT}`, exact polyhedral geodesic distances on the same "
        "mesh (so the mesh solver is judged on its own mesh, and the point-cloud solvers "
        "against a mesh they never saw). Sources: vertex 0 and vertex N // 2. Relative errors "
        f"|d - exact| / exact are averaged over the vertices more than {SHAPE_FAR_EDGES:g} "
        "mean mesh edges from the source (the rest are where a relative error is ill-"
        "conditioned); mean abs / mean exact is over all vertices; the signed column is the "
        f"bias, mean(d - exact) / mean(exact). potpourri3d: `{PP3D_CLOUD}`, `{PP3D_MESH}`.",
        "",
        md_table(
            [
                "shape",
                "source",
                "method",
                "mean rel err (far)",
                "max rel err (far)",
                "mean abs / mean exact",
                "bias",
                "inf",
            ],
            rows,
        ),
        "",
        "Averaged over the sources:",
        "",
        md_table(["shape", "method", "mean rel err (far)", "mean abs / mean exact"], mean_rows),
        "",
        "; ".join(info) + ".",
    ]
    if notes.items:
        text += [""] + notes.lines()
    return {"key": "real_shapes", "markdown": "\n".join(text), "raw": raw}


PATH_PAIRS = {"spot": 60, "cheburashka": 40}  # random (source, start) pairs of section 4b
PATH_SEED = 1


def section_shape_paths(data_dir: Path) -> dict:
    """Traced paths between random vertex pairs against exact polyhedral geodesics."""
    import igl

    import lmm_jax as lmm

    head = "### 4b. Real shapes: geodesic paths against exact polyhedral geodesics"
    loaded = {name: load_shape(name, data_dir) for name in SHAPES}
    if not any(loaded.values()):
        return base.missing_data("shape_paths", head, data_dir)
    raw, rows = [], []
    for name, shape in loaded.items():
        if shape is None:
            continue
        v, f, _ = shape
        rings = lmm.build_rings(v)
        pairs = np.random.default_rng(PATH_SEED).integers(0, len(v), (PATH_PAIRS[name], 2))
        r: dict = {"name": name, "pairs": []}
        for src, start in pairs.tolist():
            exact = float(
                igl.exact_geodesic(v, f, np.array([src]), np.array([], np.int64),
                                   np.array([start]), np.array([], np.int64))[0]
            )  # fmt: skip
            d = our_distance(v, rings, src)
            p: dict = {"source": src, "start": start, "exact": exact, "d_start": float(d[start])}
            path, p["seconds"] = timed(lmm.geodesic_path, v, rings, d, start)
            p["length"] = path if isinstance(path, str) else path_length(path)
            r["pairs"].append(p)
        ok = [p for p in r["pairs"] if not isinstance(p["length"], str)]
        err = np.abs([p["length"] / p["exact"] - 1 for p in ok])
        dmap = np.abs([p["d_start"] / p["exact"] - 1 for p in r["pairs"] if p["exact"] > 0])
        rows.append(
            [
                name,
                len(r["pairs"]),
                base.pct(float(np.median(dmap)), 2),
                base.pct(float(np.median(err)), 2),
                base.pct(float(np.mean(err)), 2),
                base.pct(float(np.max(err)), 1),
                int(np.sum(err > 0.02)),
                len(r["pairs"]) - len(ok),
            ]
        )
        raw.append(r)
        print(f"  paths {name}: {rows[-1]}", file=sys.stderr, flush=True)
    text = [
        head,
        "",
        f"Random vertex pairs (`np.random.default_rng({PATH_SEED}).integers(0, N, (P, 2))`): "
        "the distance map from the first (`lmm.distance`, defaults), then "
        "`lmm.geodesic_path(points, rings, d, start)` (defaults) from the second. Relative "
        f"errors |length - exact| / exact against `{IGL_EXACT}` on the shape's own mesh; the "
        "distance map's own error at the start for comparison.",
        "",
        md_table(
            [
                "shape",
                "pairs",
                "distance map, median",
                "path, median",
                "path, mean",
                "path, worst",
                "paths over 2%",
                "no path",
            ],
            rows,
        ),
    ]
    return {"key": "shape_paths", "markdown": "\n".join(text), "raw": raw}


# ------------------------------------------------------------------------------------------
# Workers (5 and 6): each measurement in a fresh subprocess


def worker(kind: str, points_file: str, repeat: int, method: str, grad: bool, save) -> dict:
    """Runs inside a fresh subprocess; returns timings, checks and peak RSS."""
    pts = np.asarray(np.load(points_file), dtype=np.float64)
    src, tgt = int(np.argmax(pts[:, 2])), int(np.argmin(pts[:, 2]))
    exact = np.arccos(np.clip(pts @ pts[src], -1.0, 1.0))
    load_start = os.getloadavg()[0]
    calls, extra = [], {}
    if kind in ("solve", "ours"):
        import jax

        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp

        import lmm_jax as lmm

        rss_setup, hwm_setup = maxrss_mib(), vm_hwm_mib()
        if kind == "solve":  # rings once, then the distance alone, `repeat` times
            t0 = time.perf_counter()
            rings = lmm.build_rings(pts)
            extra["build_rings_s"] = time.perf_counter() - t0
        for _ in range(repeat):
            c0, t0 = time.process_time(), time.perf_counter()
            if kind == "ours":
                rings = lmm.build_rings(pts)
            t1 = time.perf_counter()
            d = jax.block_until_ready(lmm.distance(pts, rings, src, method=method))
            t2, c2 = time.perf_counter(), time.process_time()
            call = {"distance_s": t2 - t1, "total_s": t2 - t0, "cpu_s": c2 - c0}
            if kind == "ours":
                call["build_rings_s"] = t1 - t0
            calls.append(call | {"load_after": os.getloadavg()[0]})
        d = np.asarray(d)
        extra["rings"] = rings.stats()
        if grad:
            x = jnp.asarray(pts)

            def f(x):
                return lmm.distance(x, rings, src, method=method)[tgt]

            g_fn = jax.grad(f)
            grads = []
            for _ in range(repeat):
                c0, t0 = time.process_time(), time.perf_counter()
                g = jax.block_until_ready(g_fn(x))
                grads.append(
                    {"grad_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
                )
            g = np.asarray(g)
            # Checks: d is invariant under translation (the gradient sums to 0 on each axis)
            # and homogeneous of degree 1 under scaling (sum_i x_i . g_i = d); a central
            # difference along a random direction.
            v = np.random.default_rng(1).standard_normal(pts.shape)
            fd = (float(f(x + FD_EPS * v)) - float(f(x - FD_EPS * v))) / (2 * FD_EPS)
            extra["grad"] = {
                "calls": grads,
                "target": tgt,
                "d_target": float(d[tgt]),
                "norm": float(np.linalg.norm(g)),
                "nonzero_rows": int(np.sum(np.any(g != 0, axis=1))),
                "column_sums": np.abs(g.sum(axis=0)).tolist(),
                "euler": float(np.sum(g * pts)),
                "directional": float(np.sum(g * v)),
                "central_difference": fd,
                "eps": FD_EPS,
            }
    elif kind == "pp3d":
        import potpourri3d as pp3d

        pts = np.ascontiguousarray(pts)
        rss_setup, hwm_setup = maxrss_mib(), vm_hwm_mib()
        for _ in range(repeat):
            c0, t0 = time.process_time(), time.perf_counter()
            solver = pp3d.PointCloudHeatSolver(pts)
            t1 = time.perf_counter()
            d = np.asarray(solver.compute_distance(src))
            t2, c2 = time.perf_counter(), time.process_time()
            calls.append(
                {
                    "setup_s": t1 - t0,
                    "solve_s": t2 - t1,
                    "total_s": t2 - t0,
                    "cpu_s": c2 - c0,
                    "load_after": os.getloadavg()[0],
                }
            )
            del solver
    else:
        raise ValueError(kind)
    if save:
        np.save(save, d)
    err = np.abs(d - exact)
    return {
        "kind": kind,
        "method": method if kind != "pp3d" else None,
        "n": len(pts),
        "load_start": load_start,
        "calls": calls,
        "mean_abs_err": float(np.mean(err)),
        "max_err": float(np.max(err)),
        "n_inf": int(np.sum(~np.isfinite(d))),
        "rss_setup_mib": rss_setup,
        "peak_rss_mib": maxrss_mib(),
        "vm_hwm_setup_mib": hwm_setup,
        "vm_hwm_mib": vm_hwm_mib(),
        **extra,
    }


def run_worker(kind, points_file, repeat, timeout, *, method="parallel", grad=False, save=None):
    """:func:`worker` in a fresh process started by ``/bin/sh`` (see ``run.run_worker``)."""
    extra = ["--method", method] + (["--grad"] if grad else []) + (["--save", save] if save else [])
    return base.run_worker(kind, points_file, repeat, timeout, script=__file__, extra=extra)


def mem_cells(res) -> list[str]:
    if "error" in res:
        return [res["error"], "-", "-", "-"]
    peak, b = res["peak_rss_mib"], res["rss_setup_mib"]
    hwm = res.get("vm_hwm_mib")
    return [f"{peak:.0f}", "-" if hwm is None else f"{hwm:.0f}", f"{b:.0f}", f"{peak - b:.0f}"]


def call_t(res, i, key="total_s"):
    calls = res.get("calls") or []
    return calls[i][key] if i < len(calls) and key in calls[i] else None


def warm_t(res, key="total_s"):
    """The best of the calls after the first (``None`` if there are none)."""
    vals = [c[key] for c in (res.get("calls") or [])[1:] if key in c]
    return min(vals) if vals else None


def load_range(results) -> str:
    ls = []
    for res in results:
        if "calls" in res:
            ls += [res["load_start"]] + [c["load_after"] for c in res["calls"]]
    return f"{min(ls):.1f} to {max(ls):.1f}" if ls else "-"


# ------------------------------------------------------------------------------------------
# 5. Methods


def section_methods(quick: bool, state: dict) -> dict:
    import lmm_jax as lmm

    sizes = QUICK_METHOD_SIZES if quick else METHOD_SIZES
    methods = lmm.DISTANCE_METHODS
    raw = []
    with tempfile.TemporaryDirectory(prefix="lmm_eik_") as tmp:
        for n in sizes:
            f = os.path.join(tmp, f"sphere_{n}.npy")
            np.save(f, lmm.random_sphere(n, seed=SPEED_SEED))
            r: dict = {"n": n, "workers": {}, "agreement": {}}
            maps = {}
            for m in methods:
                save = os.path.join(tmp, f"d_{m}_{n}.npy")
                res = run_worker(
                    "solve", f, 2, 300 + n * 5e-3, method=m, grad=(n == GRAD_N), save=save
                )
                r["workers"][m] = res
                if "error" not in res:
                    maps[m] = np.load(save)
                print(f"  methods n={n} {m}: {res.get('calls', res)}", file=sys.stderr, flush=True)
            for i, a in enumerate(methods):
                for b in methods[i + 1 :]:
                    if a in maps and b in maps:
                        r["agreement"][f"{a} vs {b}"] = float(np.max(np.abs(maps[a] - maps[b])))
            raw.append(r)
    # The fastest warm method at the largest size, for section 6.
    big = raw[-1]["workers"]
    timed_methods = {m: warm_t(res, "distance_s") for m, res in big.items() if "calls" in res}
    state["fastest"] = min(timed_methods, key=timed_methods.get) if timed_methods else "parallel"

    rows, mem_rows, grad_rows, checks = [], [], [], []
    for r in raw:
        for m in methods:
            res = r["workers"][m]
            if "error" in res:
                rows.append([r["n"], m, res["error"], "", "", "", "", ""])
                mem_rows.append([r["n"], m] + mem_cells(res))
                continue
            cold, warm = call_t(res, 0, "distance_s"), call_t(res, 1, "distance_s")
            rows.append(
                [
                    r["n"],
                    f"`{m}`" + (" (default)" if m == default_method() else ""),
                    fmt_s(res.get("build_rings_s")),
                    fmt_s(cold),
                    fmt_s(warm),
                    f"{warm / r['n'] * 1e6:.1f}",
                    ratio(call_t(res, 1, "cpu_s"), warm),
                    sci(res["mean_abs_err"]),
                ]
            )
            mem_rows.append([r["n"], m] + mem_cells(res))
            gr = res.get("grad")
            if gr:
                g_cold, g_warm = gr["calls"][0]["grad_s"], gr["calls"][-1]["grad_s"]
                grad_rows.append(
                    [
                        f"`{m}`",
                        fmt_s(cold),
                        fmt_s(g_cold),
                        fmt_s(warm),
                        fmt_s(g_warm),
                        ratio(g_warm, warm),
                    ]
                )
                checks.append(
                    f"`{m}`: |sum_i g_i| per axis <= {max(gr['column_sums']):.1e} (translation "
                    f"invariance; |g| = {gr['norm']:.3g}, {gr['nonzero_rows']} points with a "
                    f"non-zero gradient), sum_i x_i . g_i = {gr['euler']:.10f} against d = "
                    f"{gr['d_target']:.10f} (degree-1 homogeneity), g . v = "
                    f"{gr['directional']:.8f} against the central difference "
                    f"{gr['central_difference']:.8f} (eps = {gr['eps']:g}, random v)"
                )
    agree = [
        f"N = {r['n']}: " + ", ".join(f"{k} {v:.1e}" for k, v in r["agreement"].items())
        for r in raw
    ]
    scaling = []
    if len(raw) == 2:
        n0, n1 = raw[0]["n"], raw[1]["n"]
        for m in methods:
            a, b = raw[0]["workers"][m], raw[1]["workers"][m]
            ta, tb = call_t(a, 1, "distance_s"), call_t(b, 1, "distance_s")
            if ta and tb:
                scaling.append(f"`{m}` {(tb / n1) / (ta / n0):.2f}")
    loads = load_range([res for r in raw for res in r["workers"].values()])
    text = [
        "### 5. Methods: fast marching, ordered sweeps, parallel (FIM); the gradient",
        "",
        f"`lmm.random_sphere(N, seed={SPEED_SEED})`, source = the point of largest z. Each "
        "method and size runs in its own fresh subprocess: `rings = lmm.build_rings(points)` "
        "once, then `jax.block_until_ready(lmm.distance(points, rings, src, method=m))` twice "
        "(scheme circular): cold = the first call (JIT compilation included), warm = the second. "
        "The last column checks what was timed (against arccos).",
        "",
        md_table(
            [
                "N",
                "method",
                "build_rings (s)",
                "distance cold (s)",
                "distance warm (s)",
                "warm us/point",
                "CPU/wall (warm)",
                "mean abs err",
            ],
            rows,
        ),
        "",
        "Largest |difference| between the methods' distance maps: " + "; ".join(agree) + ".",
    ]
    if scaling:
        text += [
            "",
            f"Warm time per point at {raw[1]['n']:,} over that at {raw[0]['n']:,} (1.00 = "
            "linear cost): " + ", ".join(scaling) + ".",
        ]
    text += [
        "",
        f"Fastest warm method at N = {raw[-1]['n']:,}: `{state['fastest']}` (used in section "
        f"6). 1-minute load average around these calls: {loads} ({os.cpu_count()} cores).",
    ]
    if grad_rows:
        text += [
            "",
            f"The gradient at N = {GRAD_N:,}: `jax.grad(lambda x: lmm.distance(x, rings, src, "
            "method=m)[target])(points)` with target = the point of smallest z (same process, "
            "after the forward calls; the pullback is an implicit-differentiation solve and the "
            "same for every method). Cold = the first grad call (compiles the pullback).",
            "",
            md_table(
                [
                    "method",
                    "forward cold (s)",
                    "grad cold (s)",
                    "forward warm (s)",
                    "grad warm (s)",
                    "grad / forward (warm)",
                ],
                grad_rows,
            ),
            "",
            "Gradient checks: " + "; ".join(checks) + ".",
        ]
    text += [
        "",
        "Peak memory of each subprocess (MiB; `ru_maxrss`, VmHWM cross-check, baseline after "
        "imports and loading the points; the 16k rows include the gradient):",
        "",
        md_table(["N", "method", "peak RSS", "VmHWM", "baseline", "peak - baseline"], mem_rows),
    ]
    if quick:
        text += ["", f"`--quick`: N = {', '.join(f'{n:,}' for n in sizes)} only."]
    return {"key": "methods", "markdown": "\n".join(text), "raw": raw, "fastest": state["fastest"]}


# ------------------------------------------------------------------------------------------
# 6. Speed goal against potpourri3d


def section_speed(quick: bool, state: dict) -> dict:
    import lmm_jax as lmm

    n = QUICK_SPEED_N if quick else SPEED_N
    method = state.get("fastest", "parallel")
    repeat = 3
    with tempfile.TemporaryDirectory(prefix="lmm_eik_") as tmp:
        f = os.path.join(tmp, f"sphere_{n}.npy")
        np.save(f, lmm.random_sphere(n, seed=SPEED_SEED))
        timeout = 300 + n * 5e-3
        mine = run_worker("ours", f, repeat, timeout, method=method)
        print(f"  speed ours n={n}: {mine.get('calls', mine)}", file=sys.stderr, flush=True)
        theirs = run_worker("pp3d", f, repeat, timeout)
        print(f"  speed pp3d n={n}: {theirs.get('calls', theirs)}", file=sys.stderr, flush=True)
    raw = {"n": n, "method": method, "repeat": repeat, "ours": mine, "pp3d": theirs}

    def pick(res, label, key):
        return call_t(res, 0, key) if label == "cold" else warm_t(res, key)

    rows, ratios = [], {}
    for label in ("cold", "warm"):
        o_total, o_dist = pick(mine, label, "total_s"), pick(mine, label, "distance_s")
        p_total, p_solve = pick(theirs, label, "total_s"), pick(theirs, label, "solve_s")
        ratios[label] = (o_total / p_total) if o_total and p_total else None
        rows.append(
            [
                label,
                fmt_s(pick(mine, label, "build_rings_s")),
                fmt_s(o_dist),
                fmt_s(o_total),
                fmt_s(pick(theirs, label, "setup_s")),
                fmt_s(p_solve),
                fmt_s(p_total),
                ratio(o_total, p_total),
                ratio(o_dist, p_total),
                ratio(o_dist, p_solve),
            ]
        )
    mem_rows, check_rows = [], []
    for lib, res in (("lmm_jax", mine), ("potpourri3d", theirs)):
        mem_rows.append([lib] + mem_cells(res))
        if "error" not in res:
            c1 = (res.get("calls") or [{}])[min(1, len(res.get("calls", [])) - 1)]
            check_rows.append(
                [
                    lib,
                    sci(res["mean_abs_err"]),
                    sci(res["max_err"]),
                    res["n_inf"],
                    ratio(c1.get("cpu_s"), c1.get("total_s")),
                ]
            )
    goal = ratios.get("warm")
    share = ""
    b_w, t_w = warm_t(mine, "build_rings_s"), warm_t(mine, "total_s")
    d_w, p_w = warm_t(mine, "distance_s"), warm_t(theirs, "total_s")
    if b_w and t_w and d_w and p_w:
        share = (
            f" Warm, `build_rings` (host NumPy/SciPy) is {b_w / t_w:.0%} of our total; the "
            f"distance solve alone takes {d_w / p_w:.2f} of potpourri3d's setup + solve."
        )
    share += (
        " On a shared machine these ratios move with the load from run to run (the two "
        "libraries run one after the other, not at the same moment), so a ratio near 1 is a tie "
        "rather than a result."
    )
    met = [
        f"{label} {ratios[label]:.2f} ({'met' if ratios[label] <= 1 else 'missed'})"
        for label in ("cold", "warm")
        if ratios.get(label) is not None
    ]
    text = [
        f"### 6. Speed goal: one source on {n:,} i.i.d. random sphere points, against potpourri3d",
        "",
        f"`lmm.random_sphere({n}, seed={SPEED_SEED})`, source = the point of largest z. Ours: "
        f"`rings = lmm.build_rings(points); d = lmm.distance(points, rings, src, method="
        f'"{method}")` (the fastest warm method of section 5) with `jax.block_until_ready`. '
        f"Theirs: `solver = potpourri3d.PointCloudHeatSolver(points); d = "
        "solver.compute_distance(src)` (setup = building the solver: its local triangulation, "
        "Laplacian and factorisations; solve = the heat and Poisson solves). Each library runs "
        f"in its own fresh subprocess and calls {repeat} times: cold = the first call (ours "
        "includes JIT compilation; imports and point loading are not timed), warm = the best "
        "of the later calls. Ratios are ours / potpourri3d (above 1: we are slower).",
        "",
        md_table(
            [
                "call",
                "build_rings (s)",
                "distance (s)",
                "ours total (s)",
                "pp3d setup (s)",
                "pp3d solve (s)",
                "pp3d total (s)",
                "ours total / pp3d total",
                "ours distance / pp3d total",
                "ours distance / pp3d solve",
            ],
            rows,
        ),
        "",
        "Goal (ours, build_rings + distance, no slower than potpourri3d's setup + solve): "
        + (", ".join(met) if met else "not measured")
        + ". 1-minute load average around the "
        f"calls: {load_range([mine, theirs])} ({os.cpu_count()} cores)." + share,
        "",
        "What was timed (error against arccos over all points; CPU time over wall time of the "
        "second call):",
        "",
        md_table(["library", "mean abs err", "max err", "inf", "CPU/wall"], check_rows),
        "",
        "Peak memory of each subprocess (MiB), as in `run.py`:",
        "",
        md_table(["library", "peak RSS", "VmHWM", "baseline", "peak - baseline"], mem_rows),
    ]
    if quick:
        text += ["", f"`--quick`: {QUICK_SPEED_N:,} points instead of {SPEED_N:,}."]
    errors = [
        f"{lib}: {r['error']}" for lib, r in (("ours", mine), ("pp3d", theirs)) if "error" in r
    ]
    if errors:
        text += ["", "Failures: " + "; ".join(errors)]
    return {
        "key": "speed",
        "markdown": "\n".join(text),
        "raw": raw,
        "goal_ratio_warm": goal,
        "goal_ratio_cold": ratios.get("cold"),
    }


# ------------------------------------------------------------------------------------------


def goals_summary(sections: list[dict]) -> str:
    """One line per goal of the issue, from the sections' results."""
    by_key = {sec["key"]: sec for sec in sections}

    def verdict(ok: bool) -> str:
        return "**met**" if ok else "**missed**"

    lines = ["Goals:", ""]
    worst = by_key.get("t2_random", {}).get("goal_worst")
    if worst is not None:
        lines.append(
            f"- Table 2 non-uniform, path length within {T2_GOAL:.1%} at N = "
            f"{max(PAPER_T2_RANDOM)} (every seed, section 2): {verdict(worst < T2_GOAL)}, worst "
            f"seed {worst:.4%}."
        )
    g = by_key.get("accuracy_random_sphere", {}).get("goal_ratio")
    if g is not None:
        lines.append(
            f"- Distance map on 16k random sphere points at least {ACC_GOAL:.0f}x more accurate "
            f"than potpourri3d (mean abs error, section 3): {verdict(g >= ACC_GOAL)}, {g:.1f}x."
        )
    r = by_key.get("speed", {}).get("goal_ratio_warm")
    rc = by_key.get("speed", {}).get("goal_ratio_cold")
    raw = by_key.get("speed", {}).get("raw") or {}
    if r is not None:
        cold = (
            ""
            if rc is None
            else (f"; cold (our first call compiles): {verdict(rc <= 1)}, {rc:.2f}")
        )
        lines.append(
            f"- build_rings + distance on {raw.get('n', 0):,} points no slower than potpourri3d's "
            f"PointCloudHeatSolver setup + solve (section 6), ours / theirs: warm "
            f"{verdict(r <= 1)}, {r:.2f}{cold}."
        )
    if len(lines) == 2:
        lines.append("- not measured (quick run or failed sections).")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer sizes; 20k-point speed rows")
    ap.add_argument("--out", type=Path, default=HERE / "results", help="output folder")
    ap.add_argument("--data", type=Path, default=DATA, help="folder with spot/cheburashka.npz")
    ap.add_argument("--worker", choices=["solve", "ours", "pp3d"], help=argparse.SUPPRESS)
    ap.add_argument("--points", help=argparse.SUPPRESS)
    ap.add_argument("--repeat", type=int, default=2, help=argparse.SUPPRESS)
    ap.add_argument("--method", default="parallel", help=argparse.SUPPRESS)
    ap.add_argument("--grad", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--save", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.worker:
        res = worker(args.worker, args.points, args.repeat, args.method, args.grad, args.save)
        print(json.dumps(res))
        return 0

    import jax

    jax.config.update("jax_enable_x64", True)

    t_start = time.perf_counter()
    info = base.machine_info()
    info["versions"].update(versions())
    state: dict = {}
    steps = [
        ("t2_uniform", lambda: section_t2_uniform(args.quick)),
        ("t2_random", lambda: section_t2_random(args.quick)),
        ("accuracy_random_sphere", lambda: section_accuracy(args.quick, args.out)),
        ("real_shapes", lambda: section_shapes(args.data)),
        ("shape_paths", lambda: section_shape_paths(args.data)),
        ("methods", lambda: section_methods(args.quick, state)),
        ("speed", lambda: section_speed(args.quick, state)),
    ]
    sections = base.run_sections(steps)
    total = time.perf_counter() - t_start

    cmd = "python benchmarks/eikonal.py" + (" --quick" if args.quick else "")
    title = "lmm_jax benchmarks: Eikonal distance and geodesic paths (issue 4)"
    header = base.report_header(title, cmd, info, total, sections) + ["", goals_summary(sections)]
    meta = {"command": cmd, "quick": args.quick, "total_seconds": total, "machine": info}
    meta |= {"pp3d_cloud_call": PP3D_CLOUD, "pp3d_mesh_call": PP3D_MESH, "exact_call": IGL_EXACT}
    base.write_report(args.out, "issue4", header, sections, meta)
    return 0


if __name__ == "__main__":
    sys.exit(main())
