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
    exact_a, exact_v = 4 * np.pi, 4 * np.pi / 3
    rows = [
        ("area", float(lmm.area(points, rings)), exact_a),
        ("volume", float(lmm.volume(points, rings)), exact_v),
        ("volume, eq. 20", float(lmm.volume(points, rings, method="pca")), exact_v),
    ]
    print(f"points          {points.shape[0]} in R^{points.shape[1]}")
    for name, value, exact in rows:
        print(f"{name:15s} {value:.6f}  exact {exact:.6f}  error {abs(value / exact - 1):.3%}")
    stats = rings.stats()
    print("rings           " + ", ".join(f"{k}={v:.4g}" for k, v in stats.items()))
    values, _ = lmm.eigs(points, rings, 16)
    exact = np.repeat([0, 2, 6, 12], [1, 3, 5, 7])
    print("eigenvalues     " + " ".join(f"{v:.4f}" for v in np.asarray(values)))
    print("exact l(l+1)    " + " ".join(f"{v:.4f}" for v in exact))
    grad = np.asarray(jax.grad(lmm.area)(jax.numpy.asarray(points), rings))
    radial = np.einsum("ij,ij->i", grad, points).mean()
    ideal = 8 * np.pi / len(points)  # d area = 8 pi r dr spread over N points
    print(f"d area / d p    mean radial part {radial:.6f}  (8 pi / N = {ideal:.6f})")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lmm-jax", description="The local mesh method on point clouds, in JAX."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser(
        "demo", help="the built-in example: area, volume, rings, eigenvalues, an area gradient"
    )
    demo.add_argument(
        "--nu", type=int, default=10, help="geodesic sphere subdivision: 10 nu^2 + 2 points"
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
