"""Segment frames: orthonormal and right-handed everywhere, analytic Frenet/RMF on circles and helices."""

import numpy as np
import pytest

from physhead_mi.hair.frames import segment_frames, segment_tangents


def _degenerate_set(rng):
    """Strands of 6 points: random, straight, with zero-length segments, 180° kinks, no length."""
    s = [np.cumsum(rng.normal(size=(6, 3)), axis=0),
         np.outer(np.arange(6), [0.0, -0.01, 0.0]),                       # straight
         np.outer(np.arange(6), [0.3, 0.4, 0.5])]
    z = np.cumsum(rng.normal(size=(6, 3)), axis=0); z[2] = z[1]; z[3] = z[1]  # zero-length segments
    s.append(z)
    k = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)  # fold backs
    s.append(k)
    s.append(np.zeros((6, 3)))                                              # no length at all
    lead = np.outer(np.arange(6), [0, 0, 1.0]); lead[1] = lead[0]           # leading zero segment
    s.append(lead)
    return np.stack(s)


@pytest.mark.parametrize("mode", ["rmf", "tnb"])
def test01_orthonormal_right_handed_never_nan(rng, mode):
    strands = _degenerate_set(rng)
    f = segment_frames(strands, mode)
    assert f.shape == (7, 5, 3, 3) and np.isfinite(f).all()
    eye = np.einsum("msji,msjk->msik", f, f)
    np.testing.assert_allclose(eye, np.broadcast_to(np.eye(3), eye.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(f), 1.0, atol=1e-12)
    # T is the segment direction wherever the segment has a length
    d = np.diff(strands, axis=1)
    length = np.linalg.norm(d, axis=2)
    ok = length > 0
    np.testing.assert_allclose(f[..., 0][ok], (d / np.where(ok, length, 1)[..., None])[ok], atol=1e-12)
    # a zero-length segment inherits the previous direction, a leading one the next
    np.testing.assert_allclose(f[3, 2, :, 0], f[3, 1, :, 0])
    np.testing.assert_allclose(f[6, 0, :, 0], [0, 0, 1])
    np.testing.assert_allclose(f[5, :, :, 0], np.tile([0, 1, 0], (5, 1)))   # no length: +y


def test02_rmf_of_a_planar_curve_keeps_the_plane_normal():
    t = np.linspace(0, 3, 40)
    curve = np.stack([np.cos(t), np.sin(2 * t), 0 * t], axis=1)[None]   # in the xy-plane
    f = segment_frames(curve, "rmf")
    np.testing.assert_allclose(np.abs(f[0, :, 2, 1]), 1.0, atol=1e-12)    # N = ±z all along
    assert np.all(np.sign(f[0, :, 2, 1]) == np.sign(f[0, 0, 2, 1]))       # and never flips


def _helix(n, r=0.02, c=0.01, turns=1.5):
    th = np.linspace(0, 2 * np.pi * turns, n)
    return np.stack([r * np.cos(th), r * np.sin(th), c * th], axis=1), th


def test03_frenet_normal_of_a_helix_points_at_its_axis():
    pts, _ = _helix(400)
    f = segment_frames(pts[None], "tnb")[0]
    mid = 0.5 * (pts[1:] + pts[:-1])
    to_axis = -mid[:, :2] / np.linalg.norm(mid[:, :2], axis=1, keepdims=True)
    # interior segments average the turns on both sides (second order); the two end segments see
    # one turn only, half a segment away (first order)
    np.testing.assert_allclose(f[1:-1, :2, 1], to_axis[1:-1], atol=1e-4)
    np.testing.assert_allclose(f[[0, -1], :2, 1], to_axis[[0, -1]], atol=3e-3)
    np.testing.assert_allclose(f[1:-1, 2, 1], 0.0, atol=1e-12)


def test04_rmf_twists_against_frenet_by_the_torsion():
    """On a helix the RMF normal turns relative to the Frenet normal at rate −τ per arc length."""
    r, c = 0.02, 0.01
    pts, th = _helix(2000, r, c)
    f_rmf = segment_frames(pts[None], "rmf")[0]
    f_tnb = segment_frames(pts[None], "tnb")[0]
    t = f_rmf[:, :, 0]
    angle = np.arctan2(np.einsum("ij,ij->i", np.cross(f_tnb[:, :, 1], f_rmf[:, :, 1]), t),
                       np.einsum("ij,ij->i", f_tnb[:, :, 1], f_rmf[:, :, 1]))
    angle = np.unwrap(angle)
    s = np.sqrt(r * r + c * c) * 0.5 * (th[1:] + th[:-1])          # arc length of the midpoints
    tau = c / (r * r + c * c)
    expected = angle[1] - tau * (s - s[1])       # from segment 1: the end Frenet frames lag
    assert abs(expected[-1] - expected[0]) > 3.0                     # a real twist, not ~0
    np.testing.assert_allclose(angle[1:-1], expected[1:-1], atol=2e-5)   # end segments: see test03


def test05_tnb_falls_back_to_transport_on_straight_runs():
    straight = np.outer(np.arange(8), [0.0, 0.0, -1.0])[None]
    np.testing.assert_allclose(segment_frames(straight, "tnb"), segment_frames(straight, "rmf"), atol=1e-15)
    with pytest.raises(ValueError, match="mode='frenet'"):
        segment_frames(straight, "frenet")
    with pytest.raises(ValueError, match="NaN/inf"):
        segment_tangents(np.full((1, 3, 3), np.nan))
