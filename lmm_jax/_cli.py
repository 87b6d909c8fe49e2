"""The ``lmm-jax`` command."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _demo(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import lmm_jax as lmm

    print(f"lmm-jax {lmm.__version__} demo: the paper's geodesic sphere (nu={args.nu})")
    points = lmm.icosphere(args.nu)
    rings = lmm.build_rings(points)
    area = float(lmm.area(points, rings))
    vol = float(lmm.volume(points, rings))
    vol_pca = float(lmm.volume(points, rings, method="pca"))
    exact_a, exact_v = 4 * np.pi, 4 * np.pi / 3
    print(f"points        {points.shape[0]} in R^{points.shape[1]}")
    print(f"area          {area:.6f}   exact {exact_a:.6f}   error {abs(area / exact_a - 1):.3%}")
    print(f"volume        {vol:.6f}   exact {exact_v:.6f}   error {abs(vol / exact_v - 1):.3%}")
    print(
        f"volume (PCA)  {vol_pca:.6f}   (eq. 20)               error {abs(vol_pca / exact_v - 1):.3%}"
    )
    print(
        "rings         "
        + ", ".join(
            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in rings.stats().items()
        )
    )
    grad = np.asarray(jax.grad(lmm.area)(jax.numpy.asarray(points), rings))
    radial = np.einsum("ij,ij->i", grad, points)
    print(
        f"d area/d p    mean radial component {radial.mean():.6f} (exact 8 pi / N = {8 * np.pi / len(points):.6f})"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lmm-jax", description="The local mesh method on point clouds, in JAX."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run the built-in example and print area, volume, rings")
    demo.add_argument(
        "--nu", type=int, default=10, help="geodesic sphere subdivision (10 nu^2 + 2 points)"
    )
    demo.set_defaults(run=_demo)
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, TypeError) as err:
        print(f"lmm-jax: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
