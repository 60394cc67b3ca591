"""``render_gaussians``: the splatting renderer as a function of arrays and a camera.

No scene, no registered plugin: a fitting loop or a test calls it with a
:class:`~physhead_mi.gaussians.gaussian_set.GaussianSet` (Dr.Jit tensors with gradients enabled, or
NumPy) and a :class:`~physhead_mi.data.cameras.Camera`, and differentiates the image with
``dr.backward`` / ``dr.forward`` like any Dr.Jit expression. It runs the same core as the
``gaussian_splat`` integrator (tile lists of ``tiles``, compositing of ``composite``, the
record/replay derivative of ``replay``); the camera's rays come from the one conversion to a
Mitsuba ``perspective`` sensor (:func:`physhead_mi.data.cameras.camera_to_sensor`), so an image
matches ``mi.render`` of the same Gaussians through ``gaussian_splat`` with a ``box`` filter.

    img = render_gaussians(g, cam, spp=1).image            # mi.TensorXf [H, W, 3], linear
    dr.backward(dr.mean(dr.abs(img - target), axis=None))
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from . import replay, splat, tiles
from .composite import CompositeConfig, trace
from .gaussian_set import GaussianSet, sh_degree_from_count
from .splat import Footprint, ShapeView


@dataclass
class RenderOutput:
    image: mi.TensorXf          # [H, W, 3] linear RGB
    alpha: mi.TensorXf = None   # [H, W] (aovs=True)
    depth: mi.TensorXf = None   # [H, W] expected peak distance along the ray, by alpha
    coverage: list = None       # [H, W] per layer (they sum to alpha)
    stats: dict = None          # candidates / restarts per ray of the primal pass


def _flat(x):
    """A flat ``mi.Float`` of a tensor or array (row-major), differentiable for Dr.Jit input."""
    if isinstance(x, mi.TensorXf):
        return x.array
    if isinstance(x, mi.Float):
        return x
    return mi.Float(np.ascontiguousarray(np.asarray(x, np.float32)).reshape(-1))


def gaussian_layer(g: GaussianSet, *, extent: float = 3.0, srgb: bool = False,
                   footprint_filter: bool = False, footprint_scale: float = 0.5) -> ShapeView:
    """One layer of Gaussians for :func:`render_gaussians` (the arrays stay differentiable):
    ``g`` in the 3DGS conventions (means ``[N, 3]``, scales ``[N, 3]`` σ in metres, w-first
    quaternions ``[N, 4]``, opacities ``[N]``, sh ``[N, K, 3]``)."""
    n = int(g.means.shape[0])
    means, scales, quats = _flat(g.means), _flat(g.scales), _flat(g.quats)
    idx = dr.arange(mi.UInt32, n)
    cols = [dr.gather(mi.Float, means, idx * 3 + j) for j in range(3)] + \
        [dr.gather(mi.Float, scales, idx * 3 + j) for j in range(3)] + \
        [dr.gather(mi.Float, quats, idx * 4 + j) for j in (1, 2, 3, 0)]  # xyzw, as ellipsoids
    data = dr.zeros(mi.Float, 10 * n)
    for j, c in enumerate(cols):
        dr.scatter(data, c, idx * 10 + j)
    return ShapeView(None, n, data, _flat(g.opacities), _flat(g.sh),
                     sh_degree_from_count(int(g.sh.shape[1])), float(extent), bool(srgb),
                     bool(footprint_filter), float(footprint_scale))


def _with_arrays(views, arrays):
    it = iter(arrays)
    return [ShapeView(v.shape, v.count, next(it), next(it), next(it), v.sh_degree, v.extent,
                      v.srgb, v.footprint_filter, v.footprint_scale) for v in views]


def _sensor_of(camera, spp, seed):
    if isinstance(camera, mi.Sensor):
        return camera
    from physhead_mi.data.cameras import camera_to_sensor

    return camera_to_sensor(camera, spp=spp, seed=seed)


def _pixel_rays(sensor, spp: int, seed: int, jitter: bool):
    """``spp`` rays per pixel, pixel-major (ray ``(y·W + x)·spp + s``), uniformly jittered in
    the pixel (or through its centre), weight 1: a ``box`` filter averages them."""
    w, h = (int(v) for v in sensor.film().crop_size())
    idx = dr.arange(mi.UInt32, w * h * spp)
    pix = idx // spp
    x, y = mi.Float(pix % w), mi.Float(pix // w)
    if jitter:
        # the seed as an opaque value: a literal would compile a new kernel for every seed
        rng = mi.PCG32(w * h * spp, dr.opaque(mi.UInt64, seed), mi.UInt64(idx))  # a stream per ray
        x, y = x + rng.next_float32(), y + rng.next_float32()
    else:
        x, y = x + 0.5, y + 0.5
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(x / w, y / h), mi.Point2f(0.5, 0.5))
    return mi.Point3f(ray.o), mi.Vector3f(ray.d), (h, w)


class _SplatOp(dr.CustomOp):
    """The renderer as one differentiable operation on the layers' flat arrays."""

    def eval(self, arrays, job):
        self.job, self.arrays = job, arrays
        views = _with_arrays(job.views, arrays)
        pack = splat.build_pack(views, job.footprint)
        self.hits = job.cache.lists(job.camera, job.tile, pack, views)
        recorder, rec = replay.start_record(dr.width(job.o.x))
        st = trace(job.config, pack, job.o, job.d, True, self.hits, recorder)
        acc = list(st.acc)
        for i in range(3):
            acc[i] = acc[i] + st.T * job.background[i]
        dr.schedule(acc, st.n_comp, st.n_iter, st.n_overflow)
        self.state = (acc, st.n_comp, rec)
        job.stats.values = {"candidates": st.n_iter, "restarts": st.n_overflow}
        rgb = replay.outputs(acc, job.srgb)
        extra = replay.aovs(acc, len(views)) if job.config.aovs else []
        return [rgb.x, rgb.y, rgb.z] + extra

    def _pack_with_grad(self, tangents=None):
        leaves = [mi.Float(dr.detach(a)) for a in self.arrays]
        with dr.resume_grad():
            dr.enable_grad(leaves)
            if tangents is not None:
                for lf, t in zip(leaves, tangents):
                    dr.set_grad(lf, t)
            pack = splat.build_pack(_with_arrays(self.job.views, leaves), self.job.footprint)
        return leaves, pack

    def backward(self):
        job = self.job
        δ = self.grad_out()
        leaves, pack = self._pack_with_grad()
        δaovs = δ[3:] if job.config.aovs else None
        replay.differentiate(dr.ADMode.Backward, job.config, pack, job.o, job.d, True,
                             self.hits, self.state, job.srgb, mi.Color3f(*δ[:3]), δaovs)
        with dr.resume_grad():
            self.set_grad_in("arrays", [dr.grad(lf) for lf in leaves])

    def forward(self):
        job = self.job
        _, pack = self._pack_with_grad(self.grad_in("arrays"))
        (rgb, extra), _ = replay.differentiate(dr.ADMode.Forward, job.config, pack, job.o, job.d,
                                               True, self.hits, self.state, job.srgb,
                                               with_aovs=job.config.aovs)
        self.set_grad_out(list(rgb) + list(extra))

    def name(self):
        return "render_gaussians"


class _Stats:
    """Filled by the operation (a plain object: Dr.Jit copies the PyTree fields of its
    arguments, not this)."""

    values: dict = None


@dataclass
class _Job:
    views: list
    footprint: object
    camera: object
    tile: tuple
    cache: object
    config: CompositeConfig
    o: object
    d: object
    background: tuple
    srgb: bool
    stats: _Stats = None


def render_gaussians(gaussians, camera, *, spp: int = 1, seed: int = 0, jitter: bool = True,
                     extent: float = 3.0, srgb: bool = False, footprint_filter: bool = False,
                     footprint_scale: float = 0.5, background=(0.0, 0.0, 0.0),
                     config: CompositeConfig | None = None, aovs: bool = False,
                     tile_size: int = -1, cache: tiles.TileListCache | None = None
                     ) -> RenderOutput:
    """Render Gaussians through a pinhole camera, differentiably.

    ``gaussians``: a :class:`GaussianSet` (one layer, drawn with ``extent`` / ``srgb`` /
    ``footprint_*``) or a list of layers from :func:`gaussian_layer` (all with the same
    ``srgb``). ``camera``: a :class:`physhead_mi.data.cameras.Camera` (OpenCV intrinsics +
    camera-to-world) or a Mitsuba ``perspective`` sensor. ``spp`` rays per pixel (uniform in
    the pixel, seeded; ``jitter=False``: through its centre), averaged (a box filter).
    ``background``: linear RGB. ``config``: buffer size, transmittance threshold, max hits.
    ``cache``: keep one :class:`tiles.TileListCache` across calls (views rendered in turn
    reuse their lists while the Gaussians do not change). Returns a :class:`RenderOutput`.
    """
    views = [gaussian_layer(gaussians, extent=extent, srgb=srgb,
                            footprint_filter=footprint_filter, footprint_scale=footprint_scale)] \
        if isinstance(gaussians, GaussianSet) else list(gaussians)
    flags = {v.srgb for v in views}
    if len(flags) != 1:
        raise splat.SplatSceneError("render_gaussians: all layers must agree on 'srgb'")
    srgb = flags.pop()
    config = CompositeConfig() if config is None else config
    if aovs != config.aovs:
        config = CompositeConfig(config.max_hits, config.min_transmittance, config.buffer_size,
                                 aovs, config.coherent)
    sensor = _sensor_of(camera, spp, seed)
    cam = tiles.pinhole_camera(sensor)
    if cam is None:
        raise splat.SplatSceneError("render_gaussians: needs a pinhole (perspective) camera")
    footprint = None
    if any(v.footprint_filter for v in views):
        footprint = Footprint(cam.centre, float(2.0 * np.tan(np.radians(
            float(mi.traverse(sensor)["x_fov"][0])) / 2.0) / cam.width))
    o, d, (h, w) = _pixel_rays(sensor, spp, seed, jitter)
    bg = mi.Color3f(*[float(c) for c in background])
    job = _Job(views, footprint, cam, tiles.tile_shape(tile_size, 0, cam),
               cache if cache is not None else tiles.TileListCache(), config, o, d,
               mi.math.linear_to_srgb(bg) if srgb else bg, srgb, _Stats())
    arrays = [a for v in views for a in (v.data, v.opacities, v.sh_coeffs)]
    chans = dr.custom(_SplatOp, arrays, job)
    per_pixel = [dr.block_sum(c, spp) * (1.0 / spp) if spp > 1 else c for c in chans]

    def image(cs):
        n = len(cs)
        flat = dr.zeros(mi.Float, h * w * n)
        idx = dr.arange(mi.UInt32, h * w) * n
        for k, c in enumerate(cs):
            dr.scatter(flat, c, idx + k)
        return mi.TensorXf(flat, (h, w, n)) if n > 1 else mi.TensorXf(flat, (h, w))

    out = RenderOutput(image(per_pixel[:3]), stats=job.stats.values)
    if aovs:
        out.alpha, out.depth = image(per_pixel[3:4]), image(per_pixel[4:5])
        out.coverage = [image(per_pixel[5 + i:6 + i]) for i in range(len(views))]
    return out
