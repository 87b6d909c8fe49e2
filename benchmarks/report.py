"""The results report in one command: every benchmark of lmm_jax, then one document.

Run from the repository root::

    python benchmarks/report.py            # all benchmarks (about 20 minutes on 2 idle cores)
    python benchmarks/report.py --quick    # their quick variants (a few minutes)
    python benchmarks/report.py --assemble # only rebuild report.md from the existing results

Runs ``run.py`` (issue 2: the paper's Table 1, integrals, speed and memory against
robust-laplacian), ``spectrum.py`` (issue 3: the paper's Fig. 4, random-sampling convergence
and its plot, against robust-laplacian and libigl FEM, eigensolver speed) and ``eikonal.py``
(issue 4: the paper's Table 2, distance maps against potpourri3d and exact polyhedral
geodesics, solver speed), each in its own process one after the other so that their timings
do not compete, and writes ``results/report.md``: a table of contents and the three reports,
each with its machine, versions and command.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
PARTS = [
    ("run.py", "issue2.md", "Foundation: Table 1, integrals, rings, speed and memory"),
    ("spectrum.py", "issue3.md", "Spectrum: Fig. 4, random-sampling convergence, speed"),
    ("eikonal.py", "issue4.md", "Distances and paths: Table 2, accuracy against peers, speed"),
]


def assemble(out: Path, timings: dict[str, float]) -> Path:
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    lines = [
        "# lmm_jax results report",
        "",
        f"Command: `python benchmarks/report.py`; assembled {stamp}.",
        "Each part below was produced by its own script, in its own process, in this order; each",
        "records its machine, versions, commit and command. Peers are measured in the same run.",
        "",
    ]
    for script, md, title in PARTS:
        took = f" ({timings[script] / 60:.1f} min)" if script in timings else ""
        lines.append(f"- [{title}](#{md[:-3]}): `benchmarks/{script}`{took}")
    lines.append("")
    for script, md, title in PARTS:
        path = out / md
        lines += [f'<a id="{md[:-3]}"></a>', ""]
        if path.exists():
            text = path.read_text().strip()
            # Demote the part's headings one level under this document's title.
            lines += ["#" + row if row.startswith("#") else row for row in text.splitlines()]
        else:
            lines.append(f"## {title}\n\n(not produced: run `python benchmarks/{script}`)")
        lines.append("")
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="run each benchmark's quick variant")
    ap.add_argument("--assemble", action="store_true", help="only rebuild report.md")
    ap.add_argument("--out", type=Path, default=HERE / "results", help="output folder")
    args = ap.parse_args(argv)
    timings: dict[str, float] = {}
    failed = []
    if not args.assemble:
        for script, _, title in PARTS:
            cmd = [sys.executable, str(HERE / script), "--out", str(args.out)]
            cmd += ["--quick"] if args.quick else []
            print(f"== {title}: {' '.join(cmd)}", flush=True)
            start = time.perf_counter()
            if subprocess.run(cmd).returncode != 0:
                failed.append(script)
            timings[script] = time.perf_counter() - start
    report = assemble(args.out, timings)
    print(f"wrote {report}")
    if failed:
        print(f"missed a target or failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
