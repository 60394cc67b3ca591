"""Cleaning report counts, and choosing / densifying strands in root space."""

import numpy as np
import pytest

from physhead_mi.hair.clean import CleanConfig, clean_strands
from physhead_mi.hair.roots import choose_strands, densify_strands, root_density
from physhead_mi.hair.strands import Strands


def _line(n, start=(0.0, 0.0, 0.0), step=(0.0, -0.01, 0.0)):
    return np.asarray(start) + np.arange(n)[:, None] * np.asarray(step)


def test01_clean_report_counts_every_kind():
    good = _line(5)                                              # 4 cm: kept untouched
    nan = _line(5, start=(1, 0, 0)); nan[2] = np.nan            # one NaN point → dropped point
    rep = _line(4, start=(2, 0, 0)); rep = np.insert(rep, 2, rep[1], axis=0)   # exact repeat
    near = _line(4, start=(3, 0, 0)); near = np.insert(near, 3, near[2] + 1e-9, axis=0)  # 1e-9 m
    single = _line(1, start=(4, 0, 0))
    short = _line(3, start=(5, 0, 0), step=(0, -1e-4, 0))       # 0.2 mm < min_length 1 mm
    same = np.repeat(_line(1, start=(6, 0, 0)), 4, axis=0)     # all one point → 1 point left
    s = Strands.from_list([good, nan, rep, near, single, short, same], colors=None)
    out, r = clean_strands(s, CleanConfig(min_length=1e-3, merge_distance=1e-7))
    assert (r.strands_in, r.points_in) == (7, 5 + 5 + 5 + 5 + 1 + 3 + 4)
    assert r.nonfinite_points == 1 and r.nonfinite_strands == 1
    assert r.repeated_points == 1 + 3           # the inserted repeat, the three copies in `same`
    assert r.zero_length_segments == 1          # the 1e-9 m segment
    assert r.dropped_few_points == 2            # `single`, and `same` after merging
    assert r.dropped_short == 1
    np.testing.assert_array_equal(r.kept, [0, 1, 2, 3])
    assert list(out.counts) == [5, 4, 4, 4]
    assert (r.strands_out, r.points_out) == (4, 17)
    np.testing.assert_array_equal(out.as_list()[0], good.astype(np.float32))   # kept points untouched
    np.testing.assert_array_equal(out.as_list()[1], np.delete(nan, 2, axis=0).astype(np.float32))
    assert np.isfinite(out.points).all()
    assert "strands in / out" in str(r) and r.changed


def test02_drop_strands_mode_and_extras_follow(rng):
    a, b = _line(4), _line(4, start=(1, 0, 0))
    b[1] = np.inf
    s = Strands.from_list([a, b], colors=None)
    s = Strands(s.points, s.counts, colors=np.arange(24).reshape(8, 3) / 24)
    out, r = clean_strands(s, CleanConfig(nonfinite="drop_strands"))
    assert list(r.kept) == [0] and r.nonfinite_strands == 1 and r.dropped_few_points == 0
    np.testing.assert_allclose(out.colors, np.arange(12).reshape(4, 3) / 24, rtol=1e-6)
    with pytest.raises(ValueError, match="nonfinite='x'"):
        CleanConfig(nonfinite="x")
    with pytest.raises(ValueError, match="min_points=1"):
        CleanConfig(min_points=1)


def test03_clean_chain_of_near_repeats():
    """Ten points 1e-8 m apart then a real segment: the chain collapses to one point, tip kept."""
    chain = np.concatenate([np.arange(10)[:, None] * [0, 1e-8, 0], [[0, 0.01, 0]]])
    out, r = clean_strands(Strands.from_list([chain]), CleanConfig(min_length=0, merge_distance=1e-7))
    assert list(out.counts) == [2] and r.zero_length_segments == 9
    seg = np.linalg.norm(np.diff(out.points, axis=0), axis=1)
    assert (seg > 1e-7).all()


def _plane_roots(rng, n):
    """Roots on the plane y = 0, three times denser for x < 0 than for x > 0."""
    n_left = 3 * n // 4
    left = rng.uniform([-1, 0, -1], [0, 0, 1], size=(n_left, 3))
    right = rng.uniform([0, 0, -1], [1, 0, 1], size=(n - n_left, 3))
    return np.concatenate([left, right])


def test04_root_density_and_uniform_choice(rng):
    roots = _plane_roots(rng, 4000)
    dens = root_density(roots)
    # analytic densities: 3000 / 2 m² = 1500, 1000 / 2 m² = 500 (interior points)
    inner = (np.abs(roots[:, 2]) < 0.8) & (np.abs(np.abs(roots[:, 0]) - 0.5) < 0.3)
    left = roots[:, 0] < 0
    assert abs(np.median(dens[inner & left]) / 1500 - 1) < 0.15
    assert abs(np.median(dens[inner & ~left]) / 500 - 1) < 0.15
    pick = choose_strands(roots, 800, seed=1)
    assert len(np.unique(pick)) == 800
    frac_left = np.mean(roots[pick, 0] < 0)
    # uniform per area would give 0.5; a plain random choice 0.75
    assert abs(frac_left - 0.5) < 0.06, frac_left
    plain = np.random.default_rng(1).choice(4000, 800, replace=False)
    assert np.mean(roots[plain, 0] < 0) > 0.7   # the comparison is not vacuous
    with pytest.raises(ValueError, match="m=5000 must be in"):
        choose_strands(roots, 5000)


def test05_densify_in_root_space(rng):
    # guides on a 10 × 10 grid, each strand = root + a shape that varies linearly with the root
    g = np.stack(np.meshgrid(np.linspace(0, 0.1, 10), np.linspace(0, 0.1, 10)), -1).reshape(-1, 2)
    roots = np.stack([g[:, 0], np.zeros(100), g[:, 1]], axis=1)
    t = np.linspace(0, 1, 8)
    def shape(r):                              # straight strand pointing down, tilted by x
        return np.stack([0.2 * r[:, :1] * t, -0.1 * np.ones((len(r), 1)) * t, 0 * t + 0 * r[:, 2:]], -1)
    strands = roots[:, None] + shape(roots)
    out = densify_strands(strands, 1000, seed=3)
    assert out.shape == (1000, 8, 3)
    np.testing.assert_array_equal(out[:100], strands)          # the inputs come first, unchanged
    new = out[100:]
    r = new[:, 0]
    assert r.min(0)[0] >= -1e-12 and r.max(0)[0] <= 0.1 + 1e-12 and np.allclose(r[:, 1], 0)
    # the new roots spread over the grid, not onto the guide roots
    d_to_guides = np.min(np.linalg.norm(r[:, None] - roots[None], axis=2), axis=1)
    assert np.median(d_to_guides) > 1e-3
    # IDW of shapes linear in the root: error bounded by the shape's variation over a cell
    err = np.abs(new - (r[:, None] + shape(r))).max()
    assert err < 0.2 * 0.1 / 9 + 1e-12, err
    # given roots exactly at guide roots copy the guide's shape
    same = densify_strands(strands, 102, new_roots=roots[[5, 17]])
    np.testing.assert_allclose(same[100:], strands[[5, 17]], atol=1e-12)


# ------------------------------------------------------------------------------ neighbours
from physhead_mi.hair.neighbours import knn_edges, strand_features, strand_knn  # noqa: E402


def test06_knn_matches_brute_force(rng):
    s = np.cumsum(rng.normal(size=(200, 8, 3)) * 0.01, axis=1)
    nb, dist = strand_knn(s, k=5, shape_weight=0.5)
    f = strand_features(s, 0.5)
    d = np.linalg.norm(f[:, None] - f[None], axis=2)
    np.fill_diagonal(d, np.inf)
    ref = np.argsort(d, axis=1)[:, :5]
    np.testing.assert_array_equal(nb, ref)
    np.testing.assert_allclose(dist, np.take_along_axis(d, ref, axis=1), rtol=1e-12)
    assert not (nb == np.arange(200)[:, None]).any()


def test07_shape_changes_the_neighbours():
    """Same roots, two strand directions: with shape_weight the neighbours share the direction."""
    roots = np.stack([np.arange(40) * 1e-3, np.zeros(40), np.zeros(40)], 1)
    direction = np.where((np.arange(40) % 2 == 0)[:, None], [0, -1.0, 0], [0, 0, 1.0])
    s = roots[:, None] + np.linspace(0, 0.1, 6)[None, :, None] * direction[:, None]
    same = lambda nb: np.mean(np.arange(40)[:, None] % 2 == nb % 2)  # noqa: E731
    assert same(strand_knn(s, 2, shape_weight=0.0)[0]) < 0.6    # roots only: both kinds mix
    assert same(strand_knn(s, 2, shape_weight=1.0)[0]) == 1.0   # roots + shape: by direction


def test08_edges_symmetric_union_and_mutual(rng):
    s = np.cumsum(rng.normal(size=(300, 6, 3)), axis=1)
    nb, _ = strand_knn(s, k=4)
    union, mutual, directed = knn_edges(nb), knn_edges(nb, "mutual"), knn_edges(nb, "directed")
    assert directed.shape == (1200, 2)
    listed = {(int(a), int(b)) for a, b in directed}
    sym = {(int(a), int(b)) for a, b in union} | {(int(b), int(a)) for a, b in union}
    assert listed <= sym                                          # every listed pair is an edge
    assert all((b, a) in sym for a, b in sym)                     # and the graph is symmetric
    assert (union[:, 0] < union[:, 1]).all() and len(np.unique(union, axis=0)) == len(union)
    mut = {(int(a), int(b)) for a, b in mutual}
    assert mut == {(a, b) for a, b in listed if a < b and (b, a) in listed}
    assert 0 < len(mutual) < len(union)                           # both differ on random data
    with pytest.raises(ValueError, match="k=300 must be in"):
        strand_knn(s, k=300)


def test09_scalp_sampling_is_uniform_per_area():
    """A 2 × 1 m rectangle split into a large and a small triangle fan: samples follow area."""
    from physhead_mi.hair.roots import sample_scalp

    v = np.array([[0, 0, 0], [2, 0, 0], [2, 0, 1], [0, 0, 1], [0.2, 0, 0]], float)
    f = np.array([[0, 4, 3], [4, 1, 2], [4, 2, 3]])         # areas 0.1, 0.9, 1.0
    p = sample_scalp(v, f, 40000, seed=2)
    assert np.allclose(p[:, 1], 0) and p[:, 0].min() >= 0 and p[:, 0].max() <= 2
    # uniform over the rectangle: x uniform on [0, 2], z uniform on [0, 1]
    hist_x = np.histogram(p[:, 0], bins=10, range=(0, 2))[0] / len(p)
    hist_z = np.histogram(p[:, 2], bins=10, range=(0, 1))[0] / len(p)
    np.testing.assert_allclose(hist_x, 0.1, atol=0.01)
    np.testing.assert_allclose(hist_z, 0.1, atol=0.01)
    with pytest.raises(ValueError, match="faces must index the 5 vertices"):
        sample_scalp(v, f + 3, 10)
