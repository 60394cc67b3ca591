"""Procedural groom: deterministic, roots area-uniform on the scalp, strands outside the head."""

import numpy as np
import pytest

from physhead_mi.hair.groom import GroomConfig, generate_groom, sample_scalp
from physhead_mi.sim.head import sphere_head


@pytest.fixture(scope="module")
def head():
    return sphere_head(radius=0.09, subdivisions=4)


def test01_deterministic_for_a_seed(head):
    cfg = GroomConfig(count=200, points=12, waviness=0.003, clumps=10, clumping=0.3)
    a = generate_groom(head, cfg, seed=3)
    b = generate_groom(head, cfg, seed=3)
    c = generate_groom(head, cfg, seed=4)
    assert a.shape == (200, 12, 3) and np.isfinite(a).all()
    assert np.array_equal(a, b) and np.abs(a - c).max() > 1e-3


def test02_roots_are_area_uniform_on_the_scalp(head):
    roots, normals = sample_scalp(head, 20000, np.random.default_rng(0))
    r = np.linalg.norm(roots, axis=1)
    assert np.abs(r - 0.09).max() < 2e-3  # on the (faceted) sphere
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    assert np.all((roots[:, 1] > -0.1 * 0.09 - 5e-3))  # only the scalp part (y > -0.1 R)
    # area uniform: the cap y > 0.5 R holds (1 - 0.5) / (1 + 0.1) of the scalp's area
    frac = np.mean(roots[:, 1] > 0.045)
    assert abs(frac - 0.5 / 1.1) < 0.02


def test03_lengths_and_outside_the_head(head):
    cfg = GroomConfig(count=300, points=16, length=0.12, length_jitter=0.2)
    s = generate_groom(head, cfg, seed=0)
    L = np.linalg.norm(np.diff(s, axis=1), axis=2).sum(1)
    assert L.min() > 0.12 * 0.75 and L.max() < 0.12 * 1.25 and L.std() > 0.005
    assert (np.linalg.norm(s[:, 1:], axis=2) > 0.09).all()  # nothing inside the head


def test04_curls_and_waves_bend_the_strands(head):
    def turning(s):
        t = np.diff(s, axis=1)
        t /= np.linalg.norm(t, axis=2, keepdims=True)
        return np.arccos(np.clip((t[:, 1:] * t[:, :-1]).sum(2), -1, 1)).mean()

    base = generate_groom(head, GroomConfig(count=100, points=32), seed=1)
    curly = generate_groom(head, GroomConfig(count=100, points=32, curl_radius=0.004, curl_pitch=0.02), seed=1)
    assert turning(curly) > 2 * turning(base)


def test05_bad_config_is_rejected(head):
    with pytest.raises(ValueError, match=r"GroomConfig.length=-1.0 is out of range"):
        generate_groom(head, GroomConfig(length=-1.0))


def test06_on_the_bundled_head():
    from physhead_mi.sim.head import load_head
    from physhead_mi.sim.colliders import groom_sdf
    from physhead_mi.sim.scene_file import HeadConfig

    h = load_head(HeadConfig())
    s = generate_groom(h, GroomConfig(count=100, points=8), seed=0, sdf=groom_sdf(h))
    assert s.shape == (100, 8, 3) and np.isfinite(s).all()
    assert h.scalp_mask.any()
    # roots lie on scalp vertices' triangles: near the scalp vertices, above the eyes
    scalp = h.v_template[h.scalp_mask]
    d = np.min(np.linalg.norm(s[:, 0, None] - scalp[None], axis=2), axis=1)
    assert d.max() < 0.02


def test_groom_without_a_signed_distance_is_refused_on_a_mesh_head():
    """The groom knows no colliders: a mesh head needs ``sdf=``; only a sphere head has its own."""
    from physhead_mi.sim.colliders import groom_sdf
    from physhead_mi.sim.head import load_head
    from physhead_mi.sim.scene_file import HeadConfig

    h = load_head(HeadConfig())
    with pytest.raises(TypeError, match="sdf="):
        generate_groom(h, GroomConfig(count=10, points=4), seed=0)
    assert groom_sdf(sphere_head(radius=0.09)) is None


def test_hair_imports_nothing_from_the_simulator():
    """Formats and grooms know no physics: no module of physhead_mi/hair imports physhead_mi.sim
    (read with ast, every import statement, also inside functions)."""
    import ast
    from pathlib import Path

    hair = Path(__file__).resolve().parents[1] / "physhead_mi" / "hair"
    offenders = []
    for f in sorted(hair.glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                mod = ("." * node.level) + (node.module or "")
                if mod.startswith("..sim") or (node.module or "").startswith("physhead_mi.sim"):
                    offenders.append(f"{f.name}: from {mod} import ...")
            elif isinstance(node, ast.Import):
                offenders += [f"{f.name}: import {a.name}" for a in node.names if a.name.startswith("physhead_mi.sim")]
    assert len(list(hair.glob("*.py"))) > 5 and not offenders, offenders
