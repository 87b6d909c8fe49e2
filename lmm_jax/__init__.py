"""lmm-jax: the local mesh method of Lai, Liang and Zhao on point clouds, in JAX.

Connectivity is built once on the host (:func:`build_rings`); every geometric quantity is a
pure, differentiable JAX function of the points.
"""

from ._eikonal import DISTANCE_METHODS, distance
from ._examples import (
    embed,
    flat_torus,
    icosphere,
    planar_grid,
    random_ellipsoid,
    random_hemisphere,
    random_sphere,
    spot,
)
from ._geodesics import geodesic_path
from ._geometry import RingQuality, TriangleGeometry, ring_quality, triangle_geometry
from ._integrals import area, integrate, pca_normals, volume
from ._matrices import RingMatrix, mass_matrix, stiffness_matrix
from ._operators import divergence, gradient, laplacian
from ._pde import heat, poisson
from ._rings import (
    REPAIR_FACING,
    REPAIR_NEIGHBOR_FRAME,
    REPAIR_ON_NORMAL,
    REPAIR_ORIENTATION,
    REPAIR_PCA_FRAME,
    REPAIR_RAY_PARITY,
    REPAIR_TIE,
    REPAIR_UNCERTIFIED,
    Rings,
    build_rings,
)
from ._spectrum import eigs

__version__ = "0.1.0"

__all__ = [
    "Rings",
    "build_rings",
    "REPAIR_TIE",
    "REPAIR_UNCERTIFIED",
    "REPAIR_ORIENTATION",
    "REPAIR_ON_NORMAL",
    "REPAIR_PCA_FRAME",
    "REPAIR_FACING",
    "REPAIR_RAY_PARITY",
    "REPAIR_NEIGHBOR_FRAME",
    "TriangleGeometry",
    "triangle_geometry",
    "RingQuality",
    "ring_quality",
    "gradient",
    "divergence",
    "laplacian",
    "RingMatrix",
    "mass_matrix",
    "stiffness_matrix",
    "eigs",
    "poisson",
    "heat",
    "distance",
    "DISTANCE_METHODS",
    "geodesic_path",
    "integrate",
    "area",
    "volume",
    "pca_normals",
    "icosphere",
    "random_sphere",
    "flat_torus",
    "random_ellipsoid",
    "random_hemisphere",
    "planar_grid",
    "embed",
    "spot",
]
