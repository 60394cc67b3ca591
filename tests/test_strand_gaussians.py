"""Strand-bound Gaussians: Dr.Jit kernel vs the float64 NumPy reference, axes, coverage, freezing."""

import numpy as np
import pytest

from physhead_mi.gaussians.quaternion import matrix_to_quat_numpy, quat_to_matrix_numpy
from physhead_mi.gaussians.strands import (
    SH_C0, segment_colors, strand_gaussians, strand_geometry, strand_geometry_numpy,
    _frozen_geometry)


def _strands(rng, m=40, n=16):
    s = np.cumsum(rng.normal(size=(m, n, 3)) * 0.01, axis=1)
    s[1] = np.outer(np.arange(n), [0.0, -0.01, 0.0])              # straight
    s[2, 4] = s[2, 3]; s[2, 5] = s[2, 3]                           # zero-length segments
    s[3] = 0.0                                                     # no length at all
    s[4, 1] = s[4, 0]                                              # leading zero-length
    s[5, :4] = [[0, 0, 0], [0.01, 0, 0], [0, 0, 0], [0.01, 0, 0]]  # 180° fold backs
    return s.astype(np.float32)


@pytest.mark.parametrize("frame", ["rmf", "tnb"])
def test01_matches_numpy_reference(variant, rng, frame):
    s = _strands(rng)
    g = strand_gaussians(s, frame=frame).validate("strand_gaussians")
    mean_ref, scale_ref, quat_ref = strand_geometry_numpy(s, frame)
    np.testing.assert_allclose(g.means.numpy(), mean_ref, atol=1e-7)
    np.testing.assert_allclose(g.scales.numpy(), scale_ref, rtol=1e-5, atol=1e-9)
    r = quat_to_matrix_numpy(g.quats.numpy())
    r_ref = quat_to_matrix_numpy(quat_ref)
    np.testing.assert_allclose(r, r_ref, atol=2e-4)   # float32 frames transported over 15 steps
    np.testing.assert_allclose(np.linalg.norm(g.quats.numpy(), axis=1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(g.opacities.numpy(), 1.0)
    assert g.count == 40 * 15 and tuple(g.sh.shape) == (600, 1, 3)


def test02_long_axis_along_the_segment_strand_major(rng):
    s = _strands(rng)
    g = strand_gaussians(s, thickness=2e-4)
    r = quat_to_matrix_numpy(g.quats.numpy())
    d = np.diff(s.astype(np.float64), axis=1).reshape(-1, 3)
    length = np.linalg.norm(d, axis=1)
    ok = length > 0
    cos = np.einsum("ij,ij->i", r[ok, :, 0], d[ok] / length[ok, None])
    np.testing.assert_allclose(cos, 1.0, atol=1e-5)                # parallel, same direction
    # Gaussian i·(n−1)+j sits at the midpoint of segment j of strand i
    i, j = 7, 11
    np.testing.assert_allclose(g.means.numpy()[i * 15 + j], 0.5 * (s[i, j] + s[i, j + 1]), atol=1e-7)
    sc = g.scales.numpy()
    np.testing.assert_allclose(sc[ok, 0], np.maximum(0.5 * length[ok], 2e-4), rtol=1e-5)
    np.testing.assert_allclose(sc[~ok], 2e-4)                      # zero-length → a small sphere
    np.testing.assert_allclose(sc[:, 1:], 2e-4)


def test03_quaternion_conversion_round_trip(rng):
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    np.testing.assert_allclose(matrix_to_quat_numpy(quat_to_matrix_numpy(q)), q, atol=1e-12)
    # the branch-free Dr.Jit version on frames near each of the four Shepperd cases
    import mitsuba as mi
    from physhead_mi.gaussians.quaternion import quat_from_columns_drjit as _quat_from_columns
    r = quat_to_matrix_numpy(q).astype(np.float32)
    cols = [mi.Vector3f(*[mi.Float(r[:, k, c]) for k in range(3)]) for c in range(3)]
    qd = np.stack([np.asarray(v) for v in _quat_from_columns(*cols)], axis=1)
    np.testing.assert_allclose(quat_to_matrix_numpy(qd), r, atol=2e-6)


def _density_on_axis(g, x, axis_point, axis_dir):
    """Σ_k exp(−½ (p−μ_k)ᵀ Σ_k⁻¹ (p−μ_k)) at points p = axis_point + x·axis_dir (local frames)."""
    mu, sc, r = g.means.numpy().astype(np.float64), g.scales.numpy().astype(np.float64), \
        quat_to_matrix_numpy(g.quats.numpy())
    p = axis_point[None] + x[:, None] * axis_dir[None]
    local = np.einsum("kji,pkj->pki", r, p[:, None] - mu[None])   # Rᵀ (p − μ), never Σ⁻¹ in world
    return np.exp(-0.5 * np.sum((local / sc[None]) ** 2, axis=2)).sum(axis=1)


@pytest.mark.parametrize("c, ripple_expected, level_expected", [
    (0.25, 2 * np.exp(-2 * np.pi ** 2 * 0.25 ** 2), 0.25 * np.sqrt(2 * np.pi)),
    (0.4, 2 * np.exp(-2 * np.pi ** 2 * 0.4 ** 2), 0.4 * np.sqrt(2 * np.pi)),
    (0.5, 2 * np.exp(-2 * np.pi ** 2 * 0.5 ** 2), 0.5 * np.sqrt(2 * np.pi)),
    (1.0, 2 * np.exp(-2 * np.pi ** 2), np.sqrt(2 * np.pi)),
])
def test04_even_coverage_of_a_straight_strand(c, ripple_expected, level_expected):
    """Density along a straight strand: level s√(2π)/L, ripple ±2·exp(−2π²c²) (Poisson summation).

    c = ½ (the default): ±1.44 %, level 1.25; c = ¼ leaves gaps (±58 %); c = 1 doubles the level.
    """
    seg, n = 0.005, 41
    direction = np.array([0.6, -0.8, 0.0])
    strand = (np.arange(n)[:, None] * seg * direction)[None].astype(np.float32)
    g = strand_gaussians(strand, long_axis_factor=c)
    x = np.linspace(15 * seg, 25 * seg, 401)                        # interior, far from the ends
    f = _density_on_axis(g, x, np.zeros(3), direction)
    level = f.mean()
    ripple = (f.max() - f.min()) / (2 * level)
    assert abs(level / level_expected - 1) < 2e-3
    assert abs(ripple - ripple_expected) < 2e-3 + 0.02 * ripple_expected
    if c == 0.5:
        assert ripple < 0.015                                        # even: no gaps
        assert level < 1.3                                           # not doubled (c = 1: 2.51)


def test05_colors_and_sh(rng):
    m, n = 3, 5
    s = np.cumsum(rng.normal(size=(m, n, 3)), axis=1).astype(np.float32) * 0.01
    per_strand = np.array([[0.1, 0.2, 0.3], [0.5, 0.5, 0.5], [0.9, 0.8, 0.7]])
    g = strand_gaussians(s, colors=per_strand, sh_degree=2)
    sh = g.sh.numpy()
    assert sh.shape == (12, 9, 3) and np.all(sh[:, 1:] == 0)
    np.testing.assert_allclose(0.5 + SH_C0 * sh[:, 0], np.repeat(per_strand, 4, axis=0), atol=1e-6)
    per_seg = rng.uniform(size=(m, n - 1, 3))
    np.testing.assert_allclose(segment_colors(per_seg, m, n - 1), per_seg.reshape(-1, 3), rtol=1e-6)
    with pytest.raises(ValueError, match=r"colors has shape \(2, 3\)"):
        strand_gaussians(s, colors=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="NaN/inf"):
        strand_gaussians(np.full((1, 3, 3), np.nan, np.float32))
    with pytest.raises(ValueError, match="frame='frenet'"):
        strand_gaussians(s, frame="frenet")
    with pytest.raises(ValueError, match=r"expected \[m, n >= 2, 3\]"):
        strand_gaussians(np.zeros((4, 3), np.float32))


def _aligned(shape, offset_floats):
    """A float32 NumPy array whose data starts ``offset_floats`` floats past a 64-byte boundary."""
    n = int(np.prod(shape))
    raw = np.empty(n + 64, np.float32)
    start = ((-raw.ctypes.data) % 64) // 4 + offset_floats
    return raw[start:start + n].reshape(shape)


def test06_frozen_rebuild_follows_moved_strands(rng):
    """The frozen kernel replays with new strand positions: no stale output, no re-tracing, also
    when NumPy hands out 64-byte aligned (zero-copy mapped) and unaligned buffers in turn."""
    import mitsuba as mi

    from physhead_mi.gaussians.strands import owned_float

    m, n = 300, 16
    base = np.cumsum(rng.normal(size=(m, n, 3)) * 0.01, axis=1).astype(np.float32)
    frozen = _frozen_geometry()
    strand_geometry(base, m, n)
    before = frozen.n_recordings
    for step, offset in enumerate([0, 0, 1, 1, 0, 3]):   # both paths see both alignments
        moved = _aligned(base.shape, offset)
        moved[:] = base + np.float32(0.002 * (step + 1)) * rng.normal(size=base.shape)
        source = moved if step % 2 else owned_float(moved.reshape(-1))   # NumPy or mi.Float
        means, scales, quats = strand_geometry(source, m, n)
        if step < 3:
            ref_m, ref_s, ref_q = strand_geometry_numpy(moved)
            np.testing.assert_allclose(means.numpy(), ref_m, atol=1e-7)
            np.testing.assert_allclose(quat_to_matrix_numpy(quats.numpy()),
                                       quat_to_matrix_numpy(ref_q), atol=2e-4)
    assert frozen.n_recordings == before                         # replayed, not re-traced
    assert isinstance(means, mi.TensorXf)


def _fd_check(f, x0: np.ndarray, rng, eps=1e-3):
    """Central FD of scalar f at x0 along a random direction vs Dr.Jit forward and reverse mode."""
    import drjit as dr
    import mitsuba as mi

    v = rng.normal(size=x0.shape)
    fp = float(f(mi.Float((x0 + eps * v).astype(np.float32)))[0])
    fm = float(f(mi.Float((x0 - eps * v).astype(np.float32)))[0])
    fd = (fp - fm) / (2 * eps)
    x = mi.Float(x0.astype(np.float32))
    dr.enable_grad(x)
    y = f(x)
    dr.backward(y)
    rev = float(np.dot(dr.grad(x).numpy(), v))
    x = mi.Float(x0.astype(np.float32))
    dr.enable_grad(x)
    dr.set_grad(x, mi.Float(v.astype(np.float32)))
    y = f(x)
    dr.forward_to(y)
    fwd = float(dr.grad(y)[0])
    return fd, fwd, rev


def test07_per_strand_colours_and_consistency_loss_gradients(rng):
    """Per-strand expansion and the neighbour colour loss: values vs NumPy, gradients vs FD."""
    import drjit as dr
    import mitsuba as mi

    from physhead_mi.gaussians.strands import expand_per_strand, neighbour_colour_loss

    m, s, w = 6, 4, 3
    per = rng.uniform(size=m * w)
    out = expand_per_strand(mi.Float(per.astype(np.float32)), m, s, w).numpy()
    np.testing.assert_allclose(out, np.repeat(per.reshape(m, w), s, axis=0).ravel(), rtol=1e-6)
    edges = np.array([[0, 1], [1, 2], [0, 5], [3, 4]])
    c = per.reshape(m, w)
    ref = sum(np.sum((c[a] - c[b]) ** 2) for a, b in edges)
    np.testing.assert_allclose(neighbour_colour_loss(mi.Float(per.astype(np.float32)), edges)[0],
                               ref, rtol=1e-5)
    weights = rng.normal(size=m * s * w).astype(np.float32)

    def f_expand(x):
        return dr.sum(expand_per_strand(x, m, s, w) * mi.Float(weights))

    for f in (f_expand, lambda x: neighbour_colour_loss(x, edges)):
        fd, fwd, rev = _fd_check(f, per, rng)
        assert abs(fd) > 0.5                           # a real signal (measured 3.9, 7.7), FD noise ~1e-4
        np.testing.assert_allclose([fwd, rev], [fd, fd], rtol=2e-3)
    with pytest.raises(ValueError, match="edges index strands outside"):
        neighbour_colour_loss(mi.Float(per.astype(np.float32)), np.array([[0, 6]]))


@pytest.mark.parametrize("frame", ["rmf", "tnb"])
def test08_fuzz_near_degenerate_strands_stay_finite(rng, frame):
    """Float32 strands full of near-repeats (1e-9 m), exact repeats and fold-backs: every frame
    finite, orthonormal, right-handed, its long axis along every segment longer than 1e-6 m."""
    m, n = 400, 16
    step = rng.normal(size=(m, n - 1, 3)) * 0.005
    kind = rng.integers(0, 4, size=(m, n - 1))
    step[kind == 1] *= 1e-7                                         # ~1e-9 m
    step[kind == 2] = 0.0                                           # exact repeat
    fold = np.flatnonzero((kind == 3).ravel())
    flat = step.reshape(-1, 3)
    flat[fold[1:]] = -flat[fold[1:] - 1]                            # 180° back over the last step
    s = (0.3 + np.concatenate([np.zeros((m, 1, 3)), np.cumsum(step, axis=1)], axis=1)).astype(np.float32)
    g = strand_gaussians(s, frame=frame)
    q = g.quats.numpy()
    assert np.isfinite(q).all() and np.isfinite(g.means.numpy()).all()
    r = quat_to_matrix_numpy(q)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-4)
    d = np.diff(s.astype(np.float64), axis=1).reshape(-1, 3)
    length = np.linalg.norm(d, axis=1)
    ok = length > 1e-6
    assert ok.sum() > 1000 and (~ok).sum() > 1000                   # both kinds well represented
    cos = np.einsum("ij,ij->i", r[ok, :, 0], d[ok] / length[ok, None])
    np.testing.assert_allclose(cos, 1.0, atol=1e-4)
    assert (g.scales.numpy() > 0).all()


def test09_frame_choice_only_rolls_the_symmetric_gaussian(rng):
    """Equal thin axes: RMF and TNB Gaussians have the same covariance R S² Rᵀ (the frames differ)."""
    s = np.cumsum(rng.normal(size=(30, 16, 3)) * 0.01, axis=1).astype(np.float32)
    cov = {}
    for frame in ("rmf", "tnb"):
        g = strand_gaussians(s, thickness=2e-4, frame=frame)
        r = quat_to_matrix_numpy(g.quats.numpy())
        sc = g.scales.numpy().astype(np.float64)
        cov[frame] = np.einsum("nij,nj,nkj->nik", r, sc ** 2, r)
        cov[frame + "_n"] = r[:, :, 1]
    scale = np.abs(cov["rmf"]).max()
    np.testing.assert_allclose(cov["tnb"], cov["rmf"], atol=1e-5 * scale)
    # ... while the normals themselves do differ (so the check above is not vacuous)
    assert np.mean(np.abs(np.einsum("ij,ij->i", cov["rmf_n"], cov["tnb_n"])) < 0.9) > 0.3
