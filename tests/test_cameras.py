"""Cameras: OpenCV intrinsics/extrinsics against Mitsuba's perspective sensor, rigs, JSON axes."""

import math

import numpy as np
import pytest

from physhead_mi.data.cameras import (CV_TO_GL, Camera, CameraError, RigConfig, camera_to_sensor,
                                      look_at, ring_rig, sensor_dict, sphere_cap_rig)


def _off_centre_camera(width=96, height=64, fx=120.0, fy=None, cx=55.3, cy=27.9):
    c2w = look_at([0.3, 0.2, 0.9], [0.0, 0.02, 0.0])
    return Camera(fx, fy or fx, cx, cy, width, height, c2w, "test")


def _points_in_view(cam, rng, n=64):
    """World points at random pixels and depths in front of ``cam`` (NumPy float64)."""
    uv = rng.uniform([2, 2], [cam.width - 2, cam.height - 2], (n, 2))
    z = rng.uniform(0.5, 1.5, n)
    pc = np.stack([(uv[:, 0] - cam.cx) / cam.fx * z, (uv[:, 1] - cam.cy) / cam.fy * z, z], -1)
    return pc @ cam.c2w[:3, :3].T + cam.c2w[:3, 3], uv


def _mitsuba_pixels(sensor, points):
    import drjit as dr
    import mitsuba as mi

    it = dr.zeros(mi.Interaction3f, len(points))
    it.p = mi.Point3f(*[mi.Float(points[:, k].astype(np.float32)) for k in range(3)])
    ds, _ = sensor.sample_direction(it, mi.Point2f(0.5, 0.5))
    return np.stack([np.array(ds.uv.x), np.array(ds.uv.y)], -1), np.array(ds.pdf)


def test01_look_at_axes_and_principal_point():
    c2w = look_at([0, 0, 1], [0, 0, 0])
    # camera in front of the face looking at -z: image right = world +x, image down = world -y
    assert np.allclose(c2w[:3, 0], [1, 0, 0]) and np.allclose(c2w[:3, 1], [0, -1, 0])
    assert np.allclose(c2w[:3, 2], [0, 0, -1])
    cam = Camera(100.0, 100.0, 40.0, 30.0, 80, 60, c2w)
    uv, z = cam.project([[0, 0, 0], [0.1, 0.05, 0.0]])
    assert np.allclose(uv[0], [40, 30]) and np.isclose(z[0], 1.0)
    assert np.allclose(uv[1], [40 + 10, 30 - 5])  # +x right, +y (up) is a smaller row


def test02_projection_matches_mitsuba_sample_direction(rng):
    """A point projected with K [R|t] and by Mitsuba's sensor lands on the same pixel."""
    cam = _off_centre_camera()
    sensor = camera_to_sensor(cam)
    points, uv_true = _points_in_view(cam, rng)
    uv_cv, _ = cam.project(points)
    assert np.abs(uv_cv - uv_true).max() < 1e-9
    uv_mi, pdf = _mitsuba_pixels(sensor, points)
    assert np.all(pdf > 0)
    assert np.abs(uv_mi - uv_cv).max() < 0.01  # float32: far below the 0.5 px requirement


def test03_sample_ray_through_pixel_hits_the_unprojected_point(rng):
    import mitsuba as mi

    cam = _off_centre_camera(width=50, height=90, fx=80.0, cx=20.0, cy=60.5)
    sensor = camera_to_sensor(cam)
    points, uv = _points_in_view(cam, rng, 32)
    rays, _ = sensor.sample_ray(mi.Float(0.0), mi.Float(0.5),
                                mi.Point2f(mi.Float((uv[:, 0] / cam.width).astype(np.float32)),
                                           mi.Float((uv[:, 1] / cam.height).astype(np.float32))),
                                mi.Point2f(0.5, 0.5))
    o = np.stack([np.array(rays.o[k]) for k in range(3)], -1)
    d = np.stack([np.array(rays.d[k]) for k in range(3)], -1)
    to_p = points - o
    # distance of the point from the ray, in pixels at its depth
    off = np.linalg.norm(to_p - (to_p * d).sum(-1, keepdims=True) * d, axis=-1)
    depth = np.linalg.norm(points - cam.position, axis=-1)
    assert np.max(off / depth * cam.fx) < 0.01


def test04_rendered_sphere_centroid_on_projected_centre():
    """A small emitting sphere rendered by Mitsuba sits where K [R|t] puts its centre."""
    import mitsuba as mi

    cam = Camera(420.0, 420.0, 41.7, 22.2, 72, 48, look_at([0.2, -0.1, 1.0], [0, 0, 0]), "sph")
    centre = np.array([0.02, 0.01, 0.05])
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": sensor_dict(cam, spp=64),
        "ball": {"type": "sphere", "center": centre.tolist(), "radius": 0.008,
                 "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}}},
    })
    img = np.array(mi.render(scene))[..., 0]
    assert img.sum() > 20  # the sphere (radius ~3 px) is in view: the centroid means something
    ys, xs = np.mgrid[0:cam.height, 0:cam.width] + 0.5
    centroid = np.array([(img * xs).sum(), (img * ys).sum()]) / img.sum()
    uv, _ = cam.project(centre)
    assert np.abs(centroid - uv[0]).max() < 0.25


def test05_opengl_transform_matrix_round_trip():
    cam = _off_centre_camera()
    gl = cam.c2w_opengl()
    # GaussianAvatars' reader: c2w[:3, 1:3] *= -1 turns transform_matrix into OpenCV axes
    back = gl.copy()
    back[:3, 1:3] *= -1
    assert np.allclose(back, cam.c2w)
    cam2 = Camera.from_opengl(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, gl)
    assert np.allclose(cam2.c2w, cam.c2w)
    # an identity transform_matrix (OpenGL) looks along world -z with y up
    ident = Camera.from_opengl(10, 10, 5, 5, 10, 10, np.eye(4))
    uv, z = ident.project([[0, 0.1, -1.0]])
    assert z[0] > 0 and uv[0, 1] < 5  # in front, above the centre
    assert np.allclose(CV_TO_GL @ CV_TO_GL, np.eye(4))


def test06_non_square_pixels_error_bound_and_refusal(rng):
    # 0.2 % non-square: accepted; the vertical error stays inside the documented bound
    cam = _off_centre_camera(fx=120.0, fy=120.24)
    bound = abs(1 - cam.fx / cam.fy) * max(cam.cy, cam.height - cam.cy)
    assert 0.01 < bound <= 0.5
    points, _ = _points_in_view(cam, rng)
    uv_mi, _ = _mitsuba_pixels(camera_to_sensor(cam), points)
    uv_cv, _ = cam.project(points)
    assert np.abs(uv_mi[:, 0] - uv_cv[:, 0]).max() < 0.01
    assert np.abs(uv_mi[:, 1] - uv_cv[:, 1]).max() <= bound + 0.01
    with pytest.raises(CameraError, match="non-square pixels"):
        camera_to_sensor(_off_centre_camera(fx=120.0, fy=130.0))


@pytest.mark.parametrize("kw, match", [
    (dict(fx=-1.0), "focal lengths"),
    (dict(cx=float("nan")), "NaN/inf"),
    (dict(width=0), "image size"),
    (dict(c2w=np.diag([2.0, 1, 1, 1])), "not a rigid"),
    (dict(c2w=np.diag([-1.0, 1, 1, 1])), "not a rigid"),
])
def test07_invalid_camera_is_refused(kw, match):
    args = dict(fx=10.0, fy=10.0, cx=5.0, cy=5.0, width=10, height=10, c2w=np.eye(4))
    args.update(kw)
    with pytest.raises(CameraError, match=match):
        Camera(**args)


def test08_sphere_cap_rig_looks_at_target_within_the_cap():
    cfg = RigConfig(n_views=16, radius=1.2, target=(0.0, 0.03, 0.01), width=64, height=48,
                    principal_jitter=0.05, seed=3)
    cams = sphere_cap_rig(cfg)
    assert len(cams) == 16 and len({c.camera_id for c in cams}) == 16
    target = np.array(cfg.target)
    for c in cams:
        d = c.position - target
        assert np.isclose(np.linalg.norm(d), 1.2)
        el = math.degrees(math.asin(d[1] / 1.2))
        az = math.degrees(math.atan2(d[0], d[2]))
        assert -15 - 1e-9 <= el <= 30 + 1e-9 and -75 - 1e-9 <= az <= 75 + 1e-9
        # the optical axis goes through the target: it projects to the principal point
        uv, z = c.project(target)
        assert np.allclose(uv[0], [c.cx, c.cy], atol=1e-9) and z[0] > 0
        assert abs(c.cx / c.width - 0.5) <= 0.05 and abs(c.cy / c.height - 0.5) <= 0.05
    assert len({round(c.cx, 6) for c in cams}) > 1  # jitter really moved principal points
    again = sphere_cap_rig(cfg)
    assert all(np.array_equal(a.c2w, b.c2w) and a.cx == b.cx for a, b in zip(cams, again))
    # cameras spread over the cap, not clumped: azimuths span most of the range
    az = [math.degrees(math.atan2(c.position[0], c.position[2] - 0.01)) for c in cams]
    assert max(az) - min(az) > 100


def test09_ring_rig_covers_360_degrees():
    cams = ring_rig(RigConfig(n_views=12, radius=1.0, width=32, height=32), elevations_deg=(0.0, 20.0))
    assert len(cams) == 24
    dirs = np.array([c.position / np.linalg.norm(c.position) for c in cams])
    horiz = dirs[:, [0, 2]] / np.linalg.norm(dirs[:, [0, 2]], axis=1, keepdims=True)
    assert np.linalg.norm(horiz[:12].mean(0)) < 1e-9  # evenly spaced around the head
    az = np.sort(np.degrees(np.arctan2(horiz[:12, 0], horiz[:12, 1])) % 360)
    assert np.allclose(np.diff(az), 30.0)
