"""The eigensolvers of ``lmm.eigs`` side by side on whatever device JAX runs on (issue 3).

Run from the repository root, on a machine with an accelerator (or on the CPU, to compare)::

    python benchmarks/device_eigs.py                # 100k random sphere points, k = 50
    python benchmarks/device_eigs.py --n 20000      # smaller
    PYTHONPATH=. python benchmarks/device_eigs.py   # uninstalled: lmm_jax needs only JAX,
                                                    # NumPy and SciPy (the device image has them)

The rings are built once on the host. Then, for ``method="sparse"`` (SciPy shift-invert on the
host, the matrices copied back and forth) and ``method="jax-lobpcg"`` (all on the device), each
solve runs twice (*cold* includes compilation), then once the gradient of the eigenvalues' sum
(the VJP), all with ``jax.block_until_ready``. The eigenvalues of the two paths are compared.
Prints one JSON object and writes it to ``$OUT/device_eigs.json`` when ``OUT`` is set, else to
``benchmarks/results/device_eigs.json``. float64 throughout.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)

import lmm_jax as lmm  # noqa: E402


def _timed(fn):
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000)
    parser.add_argument("--k", type=int, default=50)
    args = parser.parse_args()

    points = lmm.random_sphere(args.n, seed=0)
    rings, t_rings = _timed(lambda: lmm.build_rings(points))
    x = jnp.asarray(points)
    result = {
        "device": str(jax.devices()[0]),
        "n": args.n,
        "k": args.k,
        "build_rings_s": t_rings,
    }
    values = {}
    for method in ("sparse", "jax-lobpcg"):
        row = {}
        for call in ("cold", "warm"):
            (vals, _), row[call] = _timed(lambda m=method: lmm.eigs(x, rings, args.k, method=m))
        _, row["vjp_cold"] = _timed(
            lambda m=method: jax.grad(lambda p: jnp.sum(lmm.eigs(p, rings, args.k, method=m)[0]))(x)
        )
        values[method] = vals
        result[method] = row
    ref = values["sparse"]
    result["max_relative_difference"] = float(
        jnp.max(jnp.abs(values["jax-lobpcg"] - ref) / jnp.maximum(jnp.abs(ref), 1.0))
    )
    warm = result["jax-lobpcg"]["warm"], result["sparse"]["warm"]
    result["ratio_warm_lobpcg_over_sparse"] = warm[0] / warm[1]
    text = json.dumps(result, indent=2)
    print(text)
    out = Path(os.environ["OUT"]) if os.environ.get("OUT") else Path(__file__).parent / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "device_eigs.json").write_text(text + "\n")


if __name__ == "__main__":
    main()
