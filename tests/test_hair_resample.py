"""Arc-length resampling: against a per-strand np.interp reference, analytic lengths, edge cases."""

import numpy as np
import pytest

from physhead_mi.hair.resample import resample_arclength, strand_lengths


def _reference(strand: np.ndarray, n: int) -> np.ndarray:
    """The obvious per-strand float64 implementation (loop, np.interp per axis)."""
    strand = np.asarray(strand, dtype=np.float64)
    if len(strand) == 1:
        return np.repeat(strand, n, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(strand, axis=0), axis=1))])
    if s[-1] == 0:
        return np.repeat(strand[:1], n, axis=0)
    keep = np.concatenate([[True], np.diff(s) > 0])  # np.interp needs increasing abscissae
    s, strand = s[keep], strand[keep]
    target = np.linspace(0, s[-1], n)
    return np.stack([np.interp(target, s, strand[:, a]) for a in range(3)], axis=1)


def _helix(n_pts, radius=0.01, pitch=0.02, turns=2.0):
    t = np.linspace(0, 2 * np.pi * turns, n_pts)
    return np.stack([radius * np.cos(t), radius * np.sin(t), pitch * t / (2 * np.pi)], axis=1)


def test01_matches_reference_ragged(rng):
    strands = [np.cumsum(rng.normal(size=(k, 3)), axis=0) for k in rng.integers(2, 40, size=50)]
    out = resample_arclength(strands, 17)
    assert out.shape == (50, 17, 3) and out.dtype == np.float64
    for i, s in enumerate(strands):
        np.testing.assert_allclose(out[i], _reference(s, 17), rtol=0, atol=1e-12)


def test02_dense_equal_spacing_and_endpoints(rng):
    dense = np.cumsum(rng.normal(size=(20, 33, 3)), axis=1).astype(np.float32)
    out = resample_arclength(dense, 9)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out[:, 0], dense[:, 0])
    np.testing.assert_array_equal(out[:, -1], dense[:, -1])
    for i in range(20):
        np.testing.assert_allclose(out[i], _reference(dense[i], 9), rtol=0, atol=1e-4)


def test03_length_preserved_on_smooth_curve():
    """A helix sampled densely keeps its analytic length to 1e-4 relative after resampling."""
    radius, pitch, turns = 0.01, 0.02, 2.0
    exact = turns * np.sqrt((2 * np.pi * radius) ** 2 + pitch ** 2)
    helix = _helix(4000, radius, pitch, turns)
    out = resample_arclength(helix[None], 400)
    rel = abs(strand_lengths(out)[0] - exact) / exact
    assert rel < 1e-4, rel
    # the exact length of 399 equal-arc chords of the helix (Δθ = 2π·turns/399)
    dth = 2 * np.pi * turns / 399
    chords = 399 * np.hypot(2 * radius * np.sin(dth / 2), pitch / (2 * np.pi) * dth)
    assert abs(strand_lengths(out)[0] - chords) / chords < 2e-6
    assert exact - chords > 1e-5 * exact  # the two checks above are not the same check
    # points equally spaced along the arc: segment lengths agree to 1e-6 relative
    seg = np.linalg.norm(np.diff(out[0], axis=0), axis=1)
    assert np.ptp(seg) / seg.mean() < 1e-5


def test04_straight_line_is_exact():
    line = np.array([[0, 0, 0], [0.3, 0, 0], [0.3, 0, 0], [1.0, 0, 0]])  # with a repeated point
    out = resample_arclength([line], 11)
    np.testing.assert_allclose(out[0, :, 0], np.linspace(0, 1, 11), atol=1e-15)
    np.testing.assert_allclose(out[0, :, 1:], 0)


def test05_degenerate_strands():
    single = np.array([[1.0, 2.0, 3.0]])
    still = np.array([[4.0, 5.0, 6.0]] * 5)
    normal = np.array([[0.0, 0, 0], [0, 1, 0]])
    out = resample_arclength([single, still, normal], 4)
    np.testing.assert_array_equal(out[0], np.repeat(single, 4, axis=0))
    np.testing.assert_array_equal(out[1], np.repeat(still[:1], 4, axis=0))
    np.testing.assert_allclose(out[2, :, 1], [0, 1 / 3, 2 / 3, 1])
    assert np.isfinite(out).all()


@pytest.mark.parametrize("bad, match", [
    ([np.zeros((0, 3)), np.zeros((2, 3))], r"strand\(s\) \[0\] have no points"),
    ([np.zeros((2, 3)), np.array([[0, 0, 0], [np.nan, 0, 0]])], r"NaN/inf points in strand\(s\) \[1\]"),
    ([np.zeros((3, 2))], r"strand 0 has shape \(3, 2\)"),
])
def test06_bad_input_is_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        resample_arclength(bad, 5)
    with pytest.raises(ValueError, match="n must be >= 2"):
        resample_arclength([np.zeros((2, 3))], 1)


def test07_upsampling_a_polyline_stays_on_it(rng):
    """Upsampling a 3-point polyline: every output point lies on one of its two segments."""
    p = rng.normal(size=(3, 3))
    out = resample_arclength(p[None], 50)[0]
    d = []
    for a, b in ((p[0], p[1]), (p[1], p[2])):
        t = np.clip(((out - a) @ (b - a)) / np.dot(b - a, b - a), 0, 1)
        d.append(np.linalg.norm(a + t[:, None] * (b - a) - out, axis=1))
    assert np.min(d, axis=0).max() < 1e-12
    # the corner is cut by at most one chord: length within (1 - 1/49) of the polyline's
    total = strand_lengths(p[None])[0]
    assert total * (1 - 1 / 49) <= strand_lengths(out[None])[0] <= total * (1 + 1e-12)


def test08_per_point_attributes_follow_the_points(rng):
    """An attribute linear in arc length (here: the normalized arc length itself) resamples exactly."""
    from physhead_mi.hair.strands import Strands

    parts = [np.cumsum(rng.normal(size=(k, 3)), axis=0) for k in (5, 9, 1, 3)]
    t = []
    for p in parts:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        t.append(s / s[-1] if s[-1] > 0 else np.zeros(len(p)))
    flat_t = np.concatenate(t)
    strands = Strands(np.concatenate(parts), [5, 9, 1, 3], thickness=1e-4 * (1 + flat_t),
                      colors=np.stack([flat_t, 1 - flat_t, 0 * flat_t], 1))
    out = strands.resampled(6)
    u = np.linspace(0, 1, 6)
    expect = np.tile(u, 4)
    expect[12:18] = 0.0                                   # the one-point strand: constant
    np.testing.assert_allclose(out.colors[:, 0], expect, atol=1e-6)
    np.testing.assert_allclose(out.colors[:, 1], 1 - expect, atol=1e-6)
    np.testing.assert_allclose(out.thickness, 1e-4 * (1 + expect), rtol=1e-6)
    np.testing.assert_allclose(out.dense(), resample_arclength(parts, 6), atol=1e-6)
