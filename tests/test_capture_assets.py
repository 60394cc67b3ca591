"""Capture assets: the procedural envmap (Mitsuba's lat-long convention) and the skin texture."""

import numpy as np
import pytest

from physhead_mi.data.cameras import Camera, look_at, sensor_dict
from physhead_mi.data.lighting import (EnvLightConfig, area_light, envmap_directions, envmap_emitter,
                                       sky_envmap)
from physhead_mi.data.texture import SkinTextureConfig, paint_skin_albedo, triangle_regions


def test01_envmap_texel_direction_matches_mitsuba():
    """A one-texel envmap: Mitsuba samples the direction envmap_directions gives that texel."""
    import drjit as dr
    import mitsuba as mi

    H, W = 32, 64
    dirs = envmap_directions(W, H)
    for r, c in [(8, 40), (20, 5), (16, 32)]:
        img = np.full((H, W, 3), 1e-4, np.float32)
        img[r, c] = 1e3
        em = mi.load_dict(envmap_emitter(img))
        ds, _ = em.sample_direction(dr.zeros(mi.Interaction3f, 1), mi.Point2f(0.5, 0.5))
        d = np.array([ds.d.x[0], ds.d.y[0], ds.d.z[0]])
        # within one texel (2 pi / W rad) of the texel centre
        assert np.degrees(np.arccos(np.clip(d @ dirs[r, c], -1, 1))) < 360 / W


def test02_key_light_lights_the_side_it_comes_from():
    import mitsuba as mi

    cam = Camera(60.0, 60.0, 24.0, 24.0, 48, 48, look_at([0, 0, 1.0], [0, 0, 0]))
    env = sky_envmap(EnvLightConfig(width=64, height=32, key_direction=(1.0, 0.2, 0.4)))
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "path", "max_depth": 2},
                          "sensor": sensor_dict(cam, spp=16), "env": envmap_emitter(env),
                          "ball": {"type": "sphere", "radius": 0.3,
                                   "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}}}})
    img = np.array(mi.render(scene))[..., 0]
    left, right = img[:, 8:22].mean(), img[:, 26:40].mean()
    assert right > 1.5 * left  # world +x is image right for a camera on +z looking at -z
    # the envmap has its brightest texel at the key direction
    idx = np.unravel_index(np.argmax(env[..., 0]), env.shape[:2])
    k = np.array([1.0, 0.2, 0.4]) / np.linalg.norm([1.0, 0.2, 0.4])
    assert envmap_directions(64, 32)[idx] @ k > np.cos(np.radians(8))


def test03_area_light_faces_its_target():
    import mitsuba as mi

    shape = mi.load_dict(area_light([0, 0, 2.0], [0, 0, 0], size=0.5))
    bbox = shape.bbox()
    assert np.allclose([bbox.max.x - bbox.min.x, bbox.max.y - bbox.min.y], 0.5, atol=1e-5)
    ps = shape.sample_position(0.0, mi.Point2f(0.5, 0.5))
    assert abs(ps.n.z[0] + 1.0) < 1e-5  # normal points from z=2 towards the origin


def _grid_mesh(n=40):
    """A flat n x n grid in [0,1]^2 whose UVs equal its positions, with square regions."""
    xs = np.linspace(0, 1, n + 1)
    X, Y = np.meshgrid(xs, xs)
    uv = np.stack([X.ravel(), Y.ravel()], -1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)])

    def box(x0, x1, y0, y1):
        return (uv[:, 0] >= x0) & (uv[:, 0] <= x1) & (uv[:, 1] >= y0) & (uv[:, 1] <= y1)

    regions = {"face": box(0.0, 1.0, 0.0, 1.0), "lips": box(0.3, 0.7, 0.70, 0.85),
               "brows": box(0.1, 0.4, 0.15, 0.25), "eyes": box(0.55, 0.85, 0.2, 0.5)}
    return uv, faces, regions


def test04_skin_texture_has_the_structure_it_promises():
    uv, faces, regions = _grid_mesh()
    R = 128
    cfg = SkinTextureConfig(resolution=R, n_moles=5, seed=3)
    tex = paint_skin_albedo(uv, faces, faces, regions, cfg)
    assert tex.shape == (R, R, 3) and tex.dtype == np.float32
    assert np.all(np.isfinite(tex)) and tex.min() >= 0.01 and tex.max() <= 0.95

    def px(x0, x1, y0, y1):  # texel block inside a UV box (rows = v * R)
        return tex[int(y0 * R) + 3:int(y1 * R) - 3, int(x0 * R) + 3:int(x1 * R) - 3].reshape(-1, 3)

    skin = px(0.05, 0.25, 0.55, 0.65)
    lips, brows = px(0.3, 0.7, 0.70, 0.85), px(0.1, 0.4, 0.15, 0.25)
    assert (lips[:, 0] / lips[:, 1]).mean() > 1.3 * (skin[:, 0] / skin[:, 1]).mean()
    assert brows.mean() < 0.5 * skin.mean()
    # eye island: a white sclera around, a dark pupil at its centre
    eye_corner = tex[int(0.22 * R):int(0.27 * R), int(0.565 * R):int(0.60 * R)]
    assert eye_corner.mean() > 1.1 * skin.mean()
    cy, cx = int(0.35 * R), int(0.70 * R)
    assert tex[cy - 1:cy + 2, cx - 1:cx + 2].mean() < 0.05
    # the skin itself varies (not a flat colour) and moles make a few dark spots
    assert skin.std(0).mean() > 0.005
    # same seed -> same texture; another seed -> another one
    assert np.array_equal(tex, paint_skin_albedo(uv, faces, faces, regions, cfg))
    other = paint_skin_albedo(uv, faces, faces, regions, SkinTextureConfig(resolution=R, seed=4))
    assert np.abs(other - tex).mean() > 1e-3


def test05_moles_are_dark_spots_in_the_face():
    uv, faces, regions = _grid_mesh()
    regions = {"face": regions["face"]}
    base = paint_skin_albedo(uv, faces, faces, regions, SkinTextureConfig(resolution=128, n_moles=0))
    moles = paint_skin_albedo(uv, faces, faces, regions, SkinTextureConfig(resolution=128, n_moles=4))
    darker = (moles.mean(-1) < 0.6 * base.mean(-1))
    import cv2

    n, _ = cv2.connectedComponents(darker.astype(np.uint8))
    assert 1 <= n - 1 <= 4


def test06_triangle_regions_majority_rule():
    faces = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]])
    mask = np.array([True, True, False, False, False])
    assert triangle_regions(faces, {"m": mask})["m"].tolist() == [True, False, False]


def test07_mitsuba_bitmap_row_is_texcoord_t():
    """Mitsuba's bitmap texture reads row t*R for texcoord (s, t): the convention we paint in."""
    import drjit as dr
    import mitsuba as mi

    img = np.zeros((16, 16, 3), np.float32)
    img[2, 12] = [1, 0, 0]
    tex = mi.load_dict({"type": "bitmap", "bitmap": mi.Bitmap(img), "filter_type": "nearest",
                        "raw": True})
    si = dr.zeros(mi.SurfaceInteraction3f, 2)
    si.uv = mi.Point2f(mi.Float([12.5 / 16, 2.5 / 16]), mi.Float([2.5 / 16, 12.5 / 16]))
    val = np.array(tex.eval(si))
    assert val[0, 0] == pytest.approx(1.0) and val[1, 0] == pytest.approx(0.0)


def test08_metrics_against_numpy_formulas(rng):
    from physhead_mi.eval.metrics import psnr, rmse

    a = rng.random((16, 12, 3))
    b = np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1)
    ref = np.sqrt(np.mean((a - b) ** 2))
    assert rmse(a, b) == pytest.approx(ref, rel=1e-12)
    assert psnr(a, b) == pytest.approx(10 * np.log10(1 / ref ** 2), rel=1e-9)
    w = np.zeros((16, 12))
    w[:8] = 1.0  # top half only
    assert rmse(a, b, w) == pytest.approx(np.sqrt(np.mean((a[:8] - b[:8]) ** 2)), rel=1e-12)
    assert psnr(a, a, mask=w) == float("inf")
    with pytest.raises(ValueError, match="mask is empty"):
        rmse(a, b, np.zeros((16, 12)))
    with pytest.raises(ValueError, match="differ in shape"):
        rmse(a, b[:, :5])


def test09_vertex_normals_match_mitsubas_and_are_deterministic():
    """Our fixed-order normals equal Mitsuba's angle-weighted ones (whose parallel sums vary in
    the last bits; bit-exactness itself is test_capture.py::test05)."""
    import mitsuba as mi

    from physhead_mi.data.subject import head_mesh, load_head, split_corners, vertex_normals

    head = load_head()
    mesh = head_mesh(head, head.v_rest, {"type": "diffuse"})
    ours = vertex_normals(head.v_rest, head.faces)[split_corners(head.faces, head.f_uv).vertex_of]
    assert np.allclose(np.linalg.norm(ours, axis=1), 1.0)
    mesh.recompute_vertex_normals()
    theirs = np.array(mi.traverse(mesh)["vertex_normals"]).reshape(-1, 3)
    # UV-seam copies of a vertex get Mitsuba normals from their own (split) triangles only;
    # compare where the corner split did not cut the vertex's fan
    counts = np.bincount(split_corners(head.faces, head.f_uv).vertex_of)
    whole = counts[split_corners(head.faces, head.f_uv).vertex_of] == 1
    assert whole.mean() > 0.9
    assert np.abs(ours[whole] - theirs[whole]).max() < 1e-4
