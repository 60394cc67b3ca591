"""The ``gaussian_splat`` integrator: exact, peak-ordered Gaussian splatting by ray tracing.

.. _integrator-gaussian_splat:

Gaussian splatting (:monosp:`gaussian_splat`)
---------------------------------------------

.. pluginparameters::

 * - max_hits
   - |int|
   - Tile lists: most hits composited per ray. BVH: most proxy crossings (loop iterations) per
     ray. (Default: 512)
 * - min_transmittance
   - |float|
   - A ray stops once its transmittance falls below this. (Default: 1e-3)
 * - buffer_size
   - |int|
   - K, the hits a ray keeps pending, sorted by peak t (1..16). (Default: 8)
 * - tile_size
   - |int|
   - Pixels per side of the candidate-list tiles used for the rays of a pinhole sensor; -1: 2 px
     per 256 px of the film's larger side (2 at 256², 4 at 512², at most 16); 0: always find hits
     through the BVH of the hull proxies. (Default: -1)
 * - tile_height
   - |int|
   - Tile height in pixels if not ``tile_size``. (Default: 0)
 * - background
   - |color|
   - Linear RGB behind the Gaussians when the scene has no environment emitter. (Default: 0)
 * - aovs
   - |bool|
   - Also output ``alpha``, ``depth`` (expected peak distance along the ray from its origin,
     normalised by alpha) and ``coverage_<shape id>`` per Gaussian shape. (Default: false)

Renders the scene's Gaussian shapes (``gaussians``, or Mitsuba's ``ellipsoidsmesh`` /
``ellipsoids``). Each candidate Gaussian is evaluated exactly at its peak response along the ray
from the shape's own parameters (``physhead_mi.gaussians.splat``), α = min(opacity·G, 0.99), and
composited front to back in the order of the peaks (ties: by index). Candidates come from

- **tile lists** (``render*()`` through a pinhole ``perspective`` sensor, scene of Gaussian shapes
  only): every Gaussian is binned into the screen tiles its exact projected silhouette touches,
  each list sorted by a lower bound of the distance from the camera centre
  (``physhead_mi.gaussians.tiles``). A sorted buffer of K pending hits composites the earliest
  once the next candidate's bound lies beyond its peak; when it is full, the latest hit is
  dropped and the ray later restarts its list at the first dropped entry, compositing only
  later peaks: the order is exact whatever K (restarts per ray: ``self.last_overflows``;
  candidates per ray: ``self.last_iterations``; the lists: ``self.last_tiles``). No BVH query.
- **the BVH** of the shapes' triangle hull proxies otherwise (arbitrary rays through
  ``sample()``, other sensors, scenes with other shapes, which are opaque black occluders): each
  hull entry gives one Gaussian, hits arrive in entry order and the same buffer sorts them; a
  full buffer drops its latest hit and the ray later restarts just before the earliest dropped
  hull entry (restarts: ``self.last_overflows``). Rays continue from a few ulps past the hit,
  skipping a re-hit of the Gaussian just entered and hull exits.

Colours: SH degree 0–3 (3DGS convention); shapes with ``srgb=true`` are composited in sRGB and
converted to linear (differentiated through). See docs/rendering.md.

Differentiable (forward and reverse) w.r.t. every ``<id>.data``, ``<id>.opacities`` and
``<id>.sh_coeffs``, radiative-backpropagation style: the primal pass counts each ray's
composited hits, a second primal pass records them (Gaussian, peak) in order, and the replay
re-evaluates only those with gradients, one loop iteration per hit.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from physhead_mi.gaussians import replay, splat, tiles
from physhead_mi.gaussians.composite import BvhHits, CompositeConfig, trace
from physhead_mi.plugins.integrators._splat_scene import (footprint_of, gaussian_shapes,
                                                          pinhole_origin, prepare_hulls,
                                                          shape_view)
from physhead_mi.props import Param, read_props

PLUGIN_NAME = "gaussian_splat"

PARAMS = (
    Param("max_hits", 512, "most hits per ray", low=1, high=1 << 20, convert=int),
    Param("min_transmittance", 1e-3, "stop below this transmittance", low=0.0, high=1.0,
          convert=float),
    Param("buffer_size", 8, "pending hits per ray", low=1, high=16, convert=int),
    Param("background", None, "linear RGB background"),
    Param("aovs", False, "alpha, depth, per-shape coverage AOVs", convert=bool),
    Param("tile_size", -1, "pixels per candidate-list tile (-1: by resolution, 0: always the BVH)",
          low=-1, high=256, convert=int),
    Param("tile_height", 0, "tile height in pixels (0: tile_size)", low=0, high=256, convert=int),
)


@dataclass(frozen=True)
class SensorPass:
    """The render pass in progress: Mitsuba's ``render*()`` call ``sample()`` without saying
    that its rays are the sensor's own, so they leave this note for it."""

    sensor: object
    camera: object        # tiles.PinholeCamera (tile lists on), or None
    cull_origin: tuple    # the sensor's centre (pinhole), or None
    record: bool          # a replay follows: the primal pass records its hits


class GaussianSplatIntegrator(mi.ad.integrators.common.RBIntegrator):
    __doc__ = __doc__

    def __init__(self, props):
        cfg = read_props(props, PLUGIN_NAME, PARAMS)
        super().__init__(props)
        self.config = CompositeConfig(max_hits=cfg["max_hits"],
                                      min_transmittance=cfg["min_transmittance"],
                                      buffer_size=cfg["buffer_size"], aovs=cfg["aovs"])
        bg = cfg["background"]
        self.background = [0.0, 0.0, 0.0] if bg is None else [float(bg[i]) for i in range(3)]
        self.use_aovs = cfg["aovs"]
        self.tile_size = cfg["tile_size"]
        self.tile_height = cfg["tile_height"]
        self.tile_cache = tiles.TileListCache()  # per camera, while the Gaussians do not change
        self._scene = None   # the scene rendered last (aov_names() is asked without it)
        self._pass = None    # set only while render*() traces the sensor's own rays
        self.last_overflows = None   # restarts per ray of the last primal pass
        self.last_iterations = None  # candidates (tiles) / proxy crossings (BVH) per ray
        self.last_retraced = None    # rays of the last replay with more hits than recorded

    @property
    def max_hits(self) -> int:
        return self.config.max_hits

    @property
    def lists_built(self) -> int:
        return self.tile_cache.built

    @property
    def last_tiles(self):
        return self.tile_cache.last

    # ------------------------------------------------------- render entry
    @contextmanager
    def sensor_pass(self, scene, sensor=0, record=False):
        """Within: ``sample()`` traces the rays of ``sensor`` (hull proxies may be culled for
        its centre, pinhole sensors use tile lists). ``sample()`` called directly (arbitrary
        rays) sees no pass and un-culls them."""
        self._scene = scene
        sensor = scene.sensors()[sensor] if isinstance(sensor, int) else sensor
        cam = tiles.pinhole_camera(sensor) if self.tile_size else None
        outer, self._pass = self._pass, SensorPass(sensor, cam, pinhole_origin(sensor), record)
        try:
            yield
        finally:
            self._pass = outer

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        with self.sensor_pass(scene, sensor):
            return super().render(scene, sensor, seed, spp, develop, evaluate)

    def render_forward(self, scene, params, sensor=0, seed=0, spp=0):
        with self.sensor_pass(scene, sensor, record=True):
            return super().render_forward(scene, params, sensor, seed, spp)

    def render_backward(self, scene, params, grad_in, sensor=0, seed=0, spp=0):
        with self.sensor_pass(scene, sensor, record=True):
            return super().render_backward(scene, params, grad_in, sensor, seed, spp)

    def sample_rays(self, scene, sensor, sampler):
        """Mitsuba's, with the ray weight as one Float: Mitsuba 3.9.1's ``render_backward``
        multiplies the AOV seeds by it, and a Color3f weight there raises a TypeError in
        ``ImageBlock.put`` (so reverse-mode gradients of AOVs fail in every integrator). In RGB
        variants the three channels of a camera ray's weight are equal."""
        ray, weight, pos = super().sample_rays(scene, sensor, sampler)
        if mi.is_rgb:
            weight = mi.Float(weight[0])
        return ray, weight, pos

    def aov_names(self):
        if not self.use_aovs:
            return []
        shapes = gaussian_shapes(self._scene) if self._scene is not None else []
        return ["alpha", "depth"] + [f"coverage_{s.id()}" for s in shapes]

    # ------------------------------------------------------------- helpers
    @staticmethod
    def _srgb(views) -> bool:
        flags = {bool(v.srgb) for v in views}
        if not flags:
            raise splat.SplatSceneError("gaussian_splat: the scene holds no Gaussian shape "
                                        "('gaussians', 'ellipsoidsmesh' or 'ellipsoids')")
        if len(flags) > 1:
            raise splat.SplatSceneError("gaussian_splat: all Gaussian shapes of a scene must "
                                        "agree on 'srgb' (composited in one colour space)")
        return flags.pop()

    def _background(self, scene, ray, srgb):
        env = scene.environment()
        if env is not None:
            si = dr.zeros(mi.SurfaceInteraction3f)
            si.wi = -ray.d
            bg = mi.Color3f(env.eval(si))
        else:
            bg = mi.Color3f(*self.background)
        return mi.math.linear_to_srgb(bg) if srgb else bg

    def _hits(self, scene, views, pack, camera):
        """The hit source: tile lists of ``camera``, or the scene's BVH."""
        if camera is not None:
            shape = tiles.tile_shape(self.tile_size, self.tile_height, camera)
            return self.tile_cache.lists(camera, shape, pack, views)
        return BvhHits(scene, [mi.ShapePtr(v.shape) for v in views], views,
                       *splat.eval_records(pack))

    # -------------------------------------------------------------- sample
    def sample(self, mode, scene, sampler, ray, δL=None, state_in=None, active=True,
               δaovs=None, **kwargs):
        primal = mode == dr.ADMode.Primal
        ray = mi.Ray3f(dr.detach(ray))
        o, d = mi.Point3f(ray.o), mi.Vector3f(ray.d)
        active = mi.Bool(active)
        views = [shape_view(s) for s in gaussian_shapes(scene)]
        srgb = self._srgb(views)
        pas = self._pass
        sensor = pas.sensor if pas is not None else \
            (scene.sensors()[0] if scene.sensors() else None)
        camera = pas.camera if pas is not None and \
            len(scene.shapes()) == len(views) else None  # other shapes (occluders): the BVH
        footprint = footprint_of(sensor, views)
        if camera is None:
            views = prepare_hulls(scene, views, footprint,
                                  pas.cull_origin if pas is not None else None)
        with dr.resume_grad(when=not primal):
            pack = splat.build_pack(views, footprint)
        hits = self._hits(scene, views, pack, camera)
        cfg = self.config

        if primal:
            recorder, rec = (None, None)
            if pas is not None and pas.record:  # a replay follows: record every ray's hits
                recorder, rec = replay.start_record(dr.width(ray))
            st = trace(cfg, pack, o, d, active, hits, recorder)
            self.last_overflows = st.n_overflow  # per ray; dr.sum() for the total
            self.last_iterations = st.n_iter
            acc = list(st.acc)
            bg = self._background(scene, ray, srgb)
            for i in range(3):
                acc[i] = acc[i] + st.T * bg[i]
            # computed by the same kernel as the image: evaluated one by one later, each would
            # run the whole traversal again
            dr.schedule(acc, st.n_comp, st.n_iter, st.n_overflow)
            aovs = replay.aovs(acc, len(views)) if self.use_aovs else []
            return (mi.Spectrum(replay.outputs(acc, srgb)), acc[3] > 0, aovs,
                    (acc, st.n_comp, rec))

        # ------------------------------- record the hits, then replay them with gradients
        out, self.last_retraced = replay.differentiate(
            mode, cfg, pack, o, d, active, hits, state_in, srgb, δL,
            δaovs if self.use_aovs else None, self.use_aovs)
        if mode == dr.ADMode.Backward:
            return mi.Spectrum(0.0), True, [mi.Float(0.0)] * len(self.aov_names()), None
        rgb, aovs = out
        return mi.Spectrum(*rgb), True, aovs, None

    def to_string(self):
        c = self.config
        return (f"GaussianSplatIntegrator[max_hits={c.max_hits}, "
                f"min_transmittance={c.min_transmittance}, buffer_size={c.buffer_size}, "
                f"background={self.background}, aovs={self.use_aovs}]")


mi.register_integrator(PLUGIN_NAME, lambda props: GaussianSplatIntegrator(props))
