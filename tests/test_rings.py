"""Structure of the Rings: pattern, twins, orientation, boundary, tiling, pytree."""

import warnings
from collections import Counter

import jax
import numpy as np
import pytest

import lmm_jax as lmm


def _ring_lists(rings):
    tris = np.asarray(rings.triangles)
    mask = np.asarray(rings.triangle_mask)
    return tris, mask


@pytest.mark.parametrize("name", ["ico10", "ellipsoid", "plane"])
def test_pattern_twins_and_slots(request, name):
    points, rings = request.getfixturevalue(name)
    nbr = np.asarray(rings.neighbors)
    nmask = np.asarray(rings.neighbor_mask)
    twin = np.asarray(rings.twin)
    n, width = nbr.shape
    rows = np.broadcast_to(np.arange(n)[:, None], nbr.shape)
    # twin is an involution mapping (i, j) to (j, i); padding maps to itself.
    flat = twin.reshape(-1)
    assert np.all(flat[flat] == np.arange(n * width))
    tr, ts = np.divmod(twin[nmask], width)
    assert np.all(tr == nbr[nmask]) and np.all(nbr[tr, ts] == rows[nmask])
    assert np.all(nbr[~nmask] == rows[~nmask])
    # Triangle slots point at the triangle's own vertices; ring membership matches.
    tris, mask = _ring_lists(rings)
    slots = np.asarray(rings.triangle_slots)
    i = np.broadcast_to(np.arange(n)[:, None], mask.shape)
    assert np.all(tris[:, :, 0] == i)
    for c in (0, 1):
        assert np.all(nbr[i[mask], slots[:, :, c][mask]] == tris[:, :, c + 1][mask])
    # The entry opposite the centre of each ring triangle is (j, k).
    opp_row, opp_slot = np.divmod(np.asarray(rings.opposite)[mask], width)
    assert np.all(opp_row == tris[:, :, 1][mask]) and np.all(
        nbr[opp_row, opp_slot] == tris[:, :, 2][mask]
    )
    in_ring = np.asarray(rings.in_ring)
    assert np.all(in_ring[i[mask], slots[:, :, 0][mask]])
    assert in_ring[nmask].sum() == len(
        np.unique(np.concatenate([tris[:, :, 0][mask] * n + tris[:, :, c][mask] for c in (1, 2)]))
    )


def _noisy_hemisphere():
    points = lmm.random_hemisphere(2000, seed=5)
    return points * (1 + 0.01 * np.random.default_rng(5).standard_normal((len(points), 1)))


# Clouds whose rings take the repairs: open, in R^4, noisy, across a gap, a real shape.
CLOUDS_WITH_REPAIRS = {
    "hemisphere": lambda: lmm.random_hemisphere(2000, seed=1),
    "flat torus R^4": lambda: lmm.flat_torus(16),
    "noisy hemisphere": _noisy_hemisphere,
    "touching spheres": lambda: _sphere_pair(0.02)[0],
    "spot": lmm.spot,
}


@pytest.mark.parametrize("name", list(CLOUDS_WITH_REPAIRS))
def test_each_rows_triangles_are_a_fan(name):
    """The kernels gather each ring's vertices once (``Rings.fan``): that needs the real
    triangles of a row first, each one's k the next one's j, after every repair."""
    rings = lmm.build_rings(CLOUDS_WITH_REPAIRS[name](), allow_isolated=True)
    tris, mask = _ring_lists(rings)
    count = mask.sum(axis=1)
    assert np.array_equal(mask, np.arange(mask.shape[1]) < count[:, None])
    both = mask[:, :-1] & mask[:, 1:]
    assert np.all(tris[:, :-1, 2][both] == tris[:, 1:, 1][both])
    fan = np.asarray(rings.fan)
    assert np.all(fan[:, :-1][mask] == tris[:, :, 1][mask])
    assert np.all(fan[:, 1:][mask] == tris[:, :, 2][mask])
    padded = np.arange(fan.shape[1]) > count[:, None]
    assert np.all(fan[padded] == np.broadcast_to(np.arange(len(fan))[:, None], fan.shape)[padded])


def test_closed_rings_are_cycles_and_consistently_oriented(ico10):
    points, rings = ico10
    tris, mask = _ring_lists(rings)
    # Each closed ring is a cycle: the k of one triangle is the j of the next.
    for t in range(tris.shape[1]):
        nxt = (t + 1) % tris.shape[1]
        both = mask[:, t] & mask[:, nxt]
        assert np.all(tris[both, t, 2] == tris[both, nxt, 1])
    # On the uniform sphere the rings are one global mesh: each directed edge appears in
    # exactly one triangle (consistent orientation), and each triangle in three rings.
    counts = Counter(tuple(np.roll(t, -int(np.argmin(t)))) for t in tris[mask])
    assert set(counts.values()) == {3}
    directed = Counter((a, b) for a, b, c in counts for a, b in ((a, b), (b, c), (c, a)))
    assert set(directed.values()) == {1}
    # Outward: every triangle's normal points away from the centre.
    p = points[tris[mask]]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(np.einsum("ij,ij->i", normal, p.mean(axis=1)) > 0)


def test_orientation_of_a_flipped_cloud_is_outward(ico10, rng):
    points, _ = ico10
    mirrored = points * np.array([1.0, 1.0, -1.0])  # reverses handedness
    rings = lmm.build_rings(mirrored[rng.permutation(len(points))])
    assert float(lmm.volume(mirrored, lmm.build_rings(mirrored))) > 0
    assert rings.closed


def test_open_surface_orientation_is_deterministic(rng):
    # A cap encloses nothing; its rings are oriented to positive signed volume about the
    # centroid (away from the sphere's centre), whatever the point order or PCA signs.
    points = lmm.random_hemisphere(2000, seed=4)
    for perm in (np.arange(len(points)), rng.permutation(len(points))):
        cloud = points[perm]
        rings = lmm.build_rings(cloud)
        assert rings.n_boundary > 0
        tris, mask = np.asarray(rings.triangles), np.asarray(rings.triangle_mask)
        p = cloud[tris[mask]]
        normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        assert np.all(np.einsum("ij,ij->i", normal, p.mean(axis=1)) > 0)


def test_boundary_flags_on_plane(plane):
    points, rings = plane
    on_edge = (np.isclose(points[:, :2], 0.0) | np.isclose(points[:, :2], 1.0)).any(axis=1)
    np.testing.assert_array_equal(np.asarray(rings.boundary), on_edge)
    assert rings.n_boundary == on_edge.sum() and not rings.closed


def test_cocircular_ties_are_decided_globally():
    points = lmm.flat_torus(20)
    rings = lmm.build_rings(points)
    stats = rings.stats()
    assert stats["ties"] == len(points) and stats["one_sided_edges"] == 0.0
    assert np.all(np.asarray(rings.repairs) & lmm.REPAIR_TIE)


@pytest.mark.filterwarnings(r"ignore:k=\d+ leaves \d+ of \d+ rings uncertain")
def test_adaptive_k_grows_only_where_needed():
    points = lmm.random_sphere(3000, seed=8)
    rings = lmm.build_rings(points)
    k = np.asarray(rings.k)
    assert k.min() == 12 and 12 < k.mean() < 24
    assert rings.stats()["uncertified"] == 0
    fixed = lmm.build_rings(points, k=20)
    assert np.all(np.asarray(fixed.k) == 20)


def test_a_dense_cluster_stays_closed():
    """100 points within 0.03 on a unit sphere sampled every 0.056: at K = 96 the rings at the
    cluster's edge saw only cluster points and stayed open, unflagged, so the closed sphere had
    5 boundary points and no volume. With the default k_max they get one more doubling."""
    sphere = lmm.random_sphere(4000, seed=3)
    cluster = sphere[0] + 0.01 * np.random.default_rng(8).normal(size=(100, 3))
    points = np.concatenate([sphere, cluster / np.linalg.norm(cluster, axis=1, keepdims=True)])
    rings = lmm.build_rings(points)
    assert rings.n_boundary == 0 and int(np.asarray(rings.k).max()) == 192
    alone = float(lmm.area(sphere, lmm.build_rings(sphere)))
    assert abs(float(lmm.area(points, rings)) / alone - 1) < 1e-3
    assert abs(float(lmm.volume(points, rings)) / (4 * np.pi / 3) - 1) < 0.005
    assert int(np.asarray(lmm.build_rings(points, k_max=96).k).max()) == 96  # a given cap holds


@pytest.mark.filterwarnings(r"ignore:k=\d+ leaves \d+ of \d+ rings uncertain")
@pytest.mark.parametrize("name", ["spot", "noisy sheet", "pancake", "hemisphere"])
def test_adaptive_rings_equal_those_from_all_neighbours_at_once(name):
    # A certified ring cannot change with more neighbours, and the rounds that grow K offer
    # again every earlier candidate that could matter, so the adaptive rings (K up to 96) must
    # be the rings of one round over the 96 nearest neighbours, certified or not. On spot (a
    # mesh's vertices, mirror symmetric) neighbours are equidistant at the K = 12 cut, and a
    # second query ranks them differently: picked by rank, one was repeated and one skipped.
    # The noisy sheet and the pancake have many open and uncertified rings.
    rng = np.random.default_rng(0)
    points = {
        "spot": lmm.spot,
        "noisy sheet": lambda: np.c_[rng.random((3000, 2)), 0.01 * rng.normal(size=3000)],
        "pancake": lambda: lmm.random_ellipsoid(4000, axes=(1, 0.7, 0.05), seed=3),
        "hemisphere": lambda: lmm.random_hemisphere(3000, seed=0),
    }[name]()
    adaptive = lmm.build_rings(points, k_max=96)
    at_once = lmm.build_rings(points, k=96, k_pca=12)
    assert adaptive.stats()["k_max"] == 96 and adaptive.stats()["k_mean"] < 40

    def ring_sets(rings):
        tris, mask = _ring_lists(rings)
        return [{frozenset(t) for t in row[m]} for row, m in zip(tris, mask, strict=True)]

    mismatched = [
        i
        for i, (a, b) in enumerate(zip(ring_sets(adaptive), ring_sets(at_once), strict=True))
        if a != b
    ]
    assert mismatched == []
    np.testing.assert_array_equal(adaptive.boundary, at_once.boundary)


def test_two_components_each_outward():
    a = lmm.icosphere(6)
    points = np.concatenate([a, 0.5 * a + np.array([5.0, 0, 0])])
    rings = lmm.build_rings(points)
    assert rings.closed and rings.stats()["ray_parity"] == 0
    expected = (1 + 0.125) * float(lmm.volume(a, lmm.build_rings(a)))
    assert float(lmm.volume(points, rings)) == pytest.approx(expected, rel=1e-9)


def _sphere_pair(gap):
    a, b = lmm.random_sphere(3000, seed=1), lmm.random_sphere(3000, seed=2)
    return np.concatenate([a, b + np.array([2.0 + gap, 0, 0])]), np.array([2.0 + gap, 0, 0])


def _inward(points, rings, offset):
    tris, mask = np.asarray(rings.triangles), np.asarray(rings.triangle_mask)
    p = points[tris]
    normal = (np.cross(p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0]) * mask[..., None]).sum(1)
    centre = np.where(np.arange(len(points))[:, None] < 3000, 0.0, offset)
    return np.einsum("ij,ij->i", normal, points - centre) < 0


def test_touching_spheres_both_outward():
    # Two spheres a third of a spacing apart: rings across the gap tie them into one
    # component, and relative orientation alone turned one whole sphere inward (volume -100%).
    # Ray parity votes keep both outward; only rings at the contact can stay wrong.
    points, offset = _sphere_pair(0.02)
    rings = lmm.build_rings(points)
    assert rings.n_components == 1 and rings.closed
    inward = _inward(points, rings, offset)
    assert inward[:3000].sum() <= 40 and inward[3000:].sum() <= 40
    assert float(lmm.volume(points, rings)) == pytest.approx(8 * np.pi / 3, rel=0.01)
    # The propagation had settled one sphere inward: the votes turned it (and say so).
    turned = (np.asarray(rings.repairs) & lmm.REPAIR_RAY_PARITY) != 0
    assert max(turned[:3000].sum(), turned[3000:].sum()) > 2900 and turned.sum() < 3100
    # The second pass rebuilt rings at the contact without the facing points, and fewer
    # rings disagree than without it.
    first = lmm.build_rings(points, separate_gaps=False)
    assert rings.stats()["facing"] > 10 and first.stats()["facing"] == 0
    conflicts = rings.stats()["orientation_conflicts"]
    assert conflicts < first.stats()["orientation_conflicts"]
    inward = _inward(points, first, offset)
    assert inward[:3000].sum() <= 40 and inward[3000:].sum() <= 40
    # The rays run along the coordinate axes, but the outcome does not depend on the pose.
    q, _ = np.linalg.qr(np.random.default_rng(5).normal(size=(3, 3)))
    moved = 3.0 * points @ q.T + np.array([1e3, -5.0, 7.0])
    volume = float(lmm.volume(moved, lmm.build_rings(moved)))
    assert volume == pytest.approx(27 * 8 * np.pi / 3, rel=0.01)


@pytest.mark.parametrize(
    ("radius", "gap", "seed"), [(0.3, 0.02, 0), (0.3, 0.05, 1), (0.5, 0.02, 2)]
)
def test_a_small_sphere_bridged_to_a_large_one_comes_out_outward(radius, gap, seed):
    """A small sphere a third to four fifths of the large one's spacing (0.065) from it: the
    rings across the gap agree on the small one turned inside out (no ring disagrees, so no
    vote was cast), which took its volume off the total (-5.8% and -22.7%, unflagged). In
    the first two the sampled votes of the first pass now call for all votes; in the third
    the first pass had it right and the gap pass turned it over, which the signs of the
    rings it kept now show."""
    small = lmm.random_sphere(int(1000 * (radius / 0.3) ** 2), seed=20 + seed) * radius
    offset = np.array([1 + gap + radius, 0, 0])
    points = np.concatenate([lmm.random_sphere(3000, seed=10 + seed), small + offset])
    rings = lmm.build_rings(points)
    assert rings.closed
    inward = _inward(points, rings, offset)
    assert inward[:3000].sum() <= 10 and inward[3000:].sum() <= 10
    expected = 4 * np.pi / 3 * (1 + radius**3)
    assert float(lmm.volume(points, rings)) == pytest.approx(expected, rel=0.01)


@pytest.mark.parametrize("noise_seed", [5, 7, 8])
def test_a_noisy_open_surface_keeps_its_orientation(noise_seed):
    """A random hemisphere (2000 points) with noise of a fifth of its spacing: thick PCA
    neighbourhoods, so the orientation is checked by ray votes, which say nothing on an open
    surface. They had turned patches over (seeds 5 and 8: 35 and 55 rings inward, 60 and 69
    flagged as disagreeing, where all rings had agreed); the check now skips components with
    open rings. With seed 7 the gap pass left a ring no candidate, and the ring kernel
    raised "attempt to get argmax of an empty sequence"."""
    clean = lmm.random_hemisphere(2000, seed=1)
    points = clean + 0.01 * np.random.default_rng(noise_seed).standard_normal(clean.shape)
    rings = lmm.build_rings(points)
    tris, mask = np.asarray(rings.triangles), np.asarray(rings.triangle_mask)
    p = points[tris]
    normal = (np.cross(p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0]) * mask[..., None]).sum(1)
    up = np.einsum("ij,ij->i", normal, points) > 0
    assert min(up.sum(), (~up).sum()) <= 5  # measured 1-4
    assert rings.stats()["orientation_conflicts"] <= 3 and rings.stats()["ray_parity"] == 0


def test_facing_rings_weaken_a_bridge_across_a_narrow_gap():
    """Two unit spheres 0.1 apart (about two thirds of the spacing of their 3000 points each):
    the first rings bridge the gap and give a spurious low mode; rebuilding the rings that
    reach a point facing them across the outside at least halves it (now it cuts the bridge:
    two components, lambda_1 = 0), and the rest of the spectrum is that of two unit spheres."""
    points, _ = _sphere_pair(0.1)
    bridged = lmm.build_rings(points, separate_gaps=False)
    assert bridged.n_components == 1
    spurious = float(lmm.eigs(points, bridged, 2)[0][1])
    assert spurious > 0.08  # measured 0.115
    rings = lmm.build_rings(points)
    assert rings.stats()["facing"] > 0
    with warnings.catch_warnings():  # the expected one, once the bridge is cut
        warnings.filterwarnings("ignore", "the cloud's rings form 2 connected components")
        values = np.asarray(lmm.eigs(points, rings, 8)[0])
    assert values[1] < 0.5 * spurious  # measured 0.048, then 0 once the bridge was cut
    np.testing.assert_allclose(values[2:7], 2.0, rtol=0.01)


def test_facing_rings_leave_a_thin_part_alone():
    """A 0.05-thin ellipsoid: its two faces are back to back, not across a gap, so the pass
    leaves its rings as they are (it used to drop genuine rim neighbours: area -1.1%)."""
    axes = (1.0, 0.7, 0.05)
    points = lmm.random_ellipsoid(3000, axes=axes, seed=3)
    rings = lmm.build_rings(points)
    plain = lmm.build_rings(points, separate_gaps=False)
    area, plain_area = float(lmm.area(points, rings)), float(lmm.area(points, plain))
    assert abs(area / plain_area - 1) < 2e-3


def test_closed_form_pca_matches_eigh():
    """The closed-form 3x3 eigen solver behind the PCA planes (eq. 1) against LAPACK, on
    generic, round (two equal large eigenvalues, where the cubic's two larger roots lose half
    their digits), flat (a zero eigenvalue) and far-translated neighbourhoods."""
    from lmm_jax._rings import _eigen_3x3

    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    shapes = {
        "generic": rng.normal(size=(500, 13, 3)) * [1.0, 0.5, 0.05],
        "round": np.c_[
            np.cos(t := np.linspace(0, 2 * np.pi, 13, endpoint=False)),
            np.sin(t),
            1e-3 * rng.normal(size=13),
        ][None].repeat(50, 0)
        @ q.T,
        "flat": np.c_[rng.normal(size=(50 * 13, 2)), np.zeros(50 * 13)].reshape(50, 13, 3) @ q.T,
        "far": 1e3 + rng.normal(size=(50, 13, 3)) * [1.0, 0.7, 0.01],
    }
    for name, nb in shapes.items():
        c = nb - nb.mean(axis=1, keepdims=True)
        cov = np.einsum("mki,mkj->mij", c, c)
        pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
        evals, frames = _eigen_3x3(*(cov[:, a, b] for a, b in pairs))
        ref_vals, ref_vecs = np.linalg.eigh(cov)
        scale = ref_vals[:, -1:]
        np.testing.assert_allclose(evals / scale, ref_vals / scale, atol=1e-13, err_msg=name)
        # Orthonormal tangent frames, perpendicular to LAPACK's normal.
        gram = np.swapaxes(frames, 1, 2) @ frames
        np.testing.assert_allclose(gram, np.broadcast_to(np.eye(2), gram.shape), atol=1e-14)
        normal_error = np.einsum("mdk,md->mk", frames, ref_vecs[:, :, 0])
        assert np.abs(normal_error).max() < 1e-10, name


def test_ray_votes_tell_outside_from_inside(ico10):
    """The ray-parity votes alone: +1 for outward rings of a closed surface, -1 once reversed,
    never a wrong side on an open cap (rays may leave through the hole: no vote), none on a
    plane (every ray leaves both ways)."""
    from lmm_jax._rings import _ray_votes

    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 2 * np.pi, (2, 6000))
    torus = np.stack(
        [(1 + 0.4 * np.cos(v)) * np.cos(u), (1 + 0.4 * np.cos(v)) * np.sin(u), 0.4 * np.sin(v)], 1
    )
    clouds = [ico10[0], torus, lmm.random_hemisphere(2000, seed=4), lmm.planar_grid(30)]
    votes = {}
    for name, points in zip(("ico", "torus", "cap", "plane"), clouds, strict=True):
        rings = lmm.build_rings(points)
        tris, mask = np.asarray(rings.triangles), np.asarray(rings.triangle_mask)
        vote = _ray_votes(points, tris, mask)
        np.testing.assert_array_equal(_ray_votes(points, tris[:, :, [0, 2, 1]], mask), -vote)
        votes[name] = vote
    assert np.all(votes["ico"] == 1)
    assert np.all(votes["torus"] >= 0) and np.mean(votes["torus"] == 1) > 0.99  # measured 5994/6000
    assert np.all(votes["cap"] >= 0) and np.mean(votes["cap"] == 1) > 0.7  # measured 0.83
    assert np.all(votes["plane"] == 0)


@pytest.mark.filterwarnings(r"ignore:k=\d+ leaves \d+ of \d+ rings uncertain")
def test_ray_votes_of_changed_rings_are_those_cast_in_full():
    """:class:`_RayVotes` casts again only the rays that changed rings can reach, against the
    triangles of the first call less those gone plus those added; each call must equal the
    votes cast in full on the same rings, and both ways of listing and matching the
    triangles (by one integer key below 2**21 points, by three above) must agree."""
    from lmm_jax._rings import (
        _ray_votes,
        _RayVotes,
        _rows_in,
        _triangle_groups,
        _unique_triangles,
    )

    a = lmm.random_sphere(1500, seed=6)
    points = np.r_[a, lmm.random_sphere(1500, seed=7) * 0.6 + np.array([1.62, 0, 0])]
    first, other = (lmm.build_rings(points, **kw) for kw in ({}, {"k": 7}))
    width = max(first.triangles.shape[1], other.triangles.shape[1])

    def padded(rings):
        tris, mask = np.asarray(rings.triangles), np.asarray(rings.triangle_mask)
        fill = np.broadcast_to(np.arange(len(points))[:, None, None], (len(points), width, 3))
        out, m = fill.copy(), np.zeros((len(points), width), bool)
        out[:, : tris.shape[1]], m[:, : mask.shape[1]] = (
            np.where(mask[..., None], tris, fill[:, : tris.shape[1]]),
            mask,
        )
        return out, m

    (t1, m1), (t2, m2) = padded(first), padded(other)
    rng = np.random.default_rng(0)
    steps = [(t1, m1)]
    for share in (0.02, 0.3):  # rows taken from the other rings, then some turned around
        rows = rng.random(len(points)) < share
        t, m = (
            np.where(rows[:, None, None], t2, steps[-1][0]),
            np.where(rows[:, None], m2, steps[-1][1]),
        )
        steps.append((t, m))
    turned = steps[-1][0].copy()
    turned[:40] = turned[:40, :, [0, 2, 1]]
    steps += [(turned, steps[-1][1]), steps[0]]
    votes = _RayVotes(points)
    # First with every ring normal along x: the axes across it get no rays, so their first
    # votes are cast on a later call.
    along_x = np.broadcast_to([1.0, 0.0, 0.0], points.shape)
    np.testing.assert_array_equal(votes(t1, m1, along_x), _ray_votes(points, t1, m1, along_x))
    for t, m in steps:
        np.testing.assert_array_equal(votes(t, m), _ray_votes(points, t, m))
    assert np.array_equal(_unique_triangles(t1, m1, len(points)), _unique_triangles(t1, m1, 2**21))
    u1, u2 = (_unique_triangles(*steps[i], len(points)) for i in (0, 2))
    by_key, by_three = (_rows_in(u1, u2, n) for n in (len(points), 2**21))
    assert all(np.array_equal(a, b) for a, b in zip(by_key, by_three, strict=True))
    assert 0 < by_key[0].sum() < len(u1) and 0 < by_key[1].sum() < len(u2)
    # The same order for the orientation's grouping, by one key or by three.
    by_key, by_three = (_triangle_groups(t1, m1, n)[2:] for n in (len(points), 2**21))
    assert all(np.array_equal(a, b) for a, b in zip(by_key, by_three, strict=True))


def test_rings_is_a_pytree(ico10):
    points, rings = ico10
    leaves, treedef = jax.tree_util.tree_flatten(rings)
    assert all(hasattr(leaf, "shape") for leaf in leaves)
    again = jax.tree_util.tree_unflatten(treedef, leaves)
    assert again.n_points == rings.n_points and again.dim == 3
    assert float(jax.jit(lmm.area)(points, again)) == pytest.approx(float(lmm.area(points, rings)))


def test_repr_shows_shapes_not_entries(ico10):
    points, rings = ico10
    t = rings.triangles.shape[1]
    text = repr(rings)
    assert text.startswith("Rings(triangles=int32[1002,") and "Array" not in text
    assert f"triangle_mask=bool[1002,{t}]" in text and "n_points=1002, dim=3" in text
    assert len(text) < 600
    mass = lmm.mass_matrix(points, rings, lumped=True)
    j = rings.neighbors.shape[1]
    assert (
        repr(mass) == f"RingMatrix(diagonal=float64[1002], offdiag=None, columns=int32[1002,{j}], "
        "zero_row_sums=False)"
    )
    seen = []  # traced (under jit) the arrays are tracers, with a shape and dtype all the same
    jax.jit(lambda r: seen.append(repr(r)) or r.k.sum())(rings)
    assert seen == [text]


def test_non_orientable_surface_is_flagged():
    """A Mobius strip has no consistent orientation: some rings must report the conflict."""
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 2 * np.pi, 5000), rng.uniform(-0.25, 0.25, 5000)
    r = 1 + v * np.cos(u / 2)
    points = np.stack([r * np.cos(u), r * np.sin(u), v * np.sin(u / 2)], axis=1)
    rings = lmm.build_rings(points)
    assert rings.n_components == 1 and rings.n_boundary > 0
    assert rings.stats()["orientation_conflicts"] > 0
    orientable = np.stack([np.cos(u), np.sin(u), v], axis=1)  # a cylinder, same parameters
    assert lmm.build_rings(orientable).stats()["orientation_conflicts"] == 0


def test_padded_rings_give_the_same_results_and_compile_once(ellipsoid):
    points, rings = ellipsoid
    other = lmm.random_ellipsoid(600, seed=12)
    widths = (rings.triangles.shape[1] + 3, rings.neighbors.shape[1] + 5)
    padded = rings.pad(*widths)
    assert padded.triangles.shape[1:] == (widths[0], 3) and padded.twin.shape[1] == widths[1]
    for fun in (
        lmm.area,
        lmm.volume,
        lambda p, r: lmm.mass_matrix(p, r).todense(),
        lambda p, r: lmm.stiffness_matrix(p, r).todense(),
        lambda p, r: lmm.stiffness_matrix(p, r, "elements").todense(),
        lambda p, r: lmm.distance(p, r, [0, 9]),
    ):
        np.testing.assert_allclose(fun(points, padded), fun(points, rings), rtol=1e-12, atol=1e-15)
    traces = []

    @jax.jit
    def energy(p, r):
        traces.append(1)
        return lmm.area(p, r)

    energy(points, padded)
    energy(other, lmm.build_rings(other).pad(*widths))
    assert len(traces) == 1
    with pytest.raises(ValueError, match="triangles"):
        rings.pad(1, widths[1])


def test_blocks_and_threads_do_not_change_the_rings(monkeypatch):
    # The host step works on row blocks in threads; tiny blocks (many threads, ragged ring
    # widths to merge) must give the very same rings as one block.
    from lmm_jax import _rings

    points = lmm.random_sphere(3000, seed=6)
    whole = lmm.build_rings(points)
    monkeypatch.setattr(_rings, "_BLOCK", 97)
    blocks = lmm.build_rings(points)
    fields = ("triangles", "triangle_slots", "neighbors", "twin", "opposite", "repairs", "k", "knn")
    for name in fields:
        np.testing.assert_array_equal(getattr(blocks, name), getattr(whole, name), err_msg=name)


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs os.fork")
def test_row_blocks_run_in_a_forked_child():
    # The block threads are kept for the process; a child forked after they ran has none of
    # them and must start its own (before that was handled, the child hung). The child runs
    # the host block machinery only: JAX itself is not fork-safe.
    import multiprocessing
    import warnings

    from lmm_jax import _rings

    rows = np.arange(4 * _rings._BLOCK)
    assert len(_rings._in_blocks(lambda r: r.sum(), rows.size, rows)) > 1  # threads used
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    with warnings.catch_warnings():  # JAX warns about fork
        warnings.simplefilter("ignore", RuntimeWarning)
        child = ctx.Process(target=_block_sum_into, args=(rows, queue))
        child.start()
    child.join(60)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive and child.exitcode == 0
    assert queue.get(timeout=10) == rows.sum()


def _block_sum_into(rows, queue):
    from lmm_jax import _rings

    queue.put(int(sum(_rings._in_blocks(lambda r: r.sum(), rows.size, rows))))
