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

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from physhead_mi.gaussians import splat, tiles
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


@dataclass
class SplatLoopState:
    """What flows through the primal traversal loop (one lane per ray)."""

    t_off: mi.Float = None      # BVH: distance of the traversal origin from the ray origin
    cur: mi.UInt32 = None       # tile lists: next candidate entry
    end: mi.UInt32 = None       # tile lists: one past the tile's last entry
    prev_g: mi.UInt32 = None    # BVH: Gaussian entered last (a re-hit of it is skipped)
    T: mi.Float = None          # transmittance
    acc: list = None            # channel accumulators
    slot_t: list = None         # K pending peaks (t from the ray origin, +inf = empty), sorted
    slot_g: list = None         # K pending Gaussians
    slot_a: list = None         # K pending alphas
    slot_i: list = None         # K restart points: list entry (tiles) / hull entry bits (BVH)
    t_last: mi.Float = None     # peak composited last: a restarted pass accepts only later ones
    g_last: mi.UInt32 = None    # ... and its Gaussian: hits are ordered by (peak, index)
    t_drop: mi.Float = None     # earliest peak dropped from a full buffer in this pass
    g_drop: mi.UInt32 = None    # ... and its Gaussian
    i_min: mi.UInt32 = None     # earliest restart point dropped in this pass (NONE: none)
    n_iter: mi.UInt32 = None    # candidates (tiles) / proxy crossings (BVH): the cost
    n_overflow: mi.UInt32 = None  # restarts
    n_hits: mi.UInt32 = None    # hits composited (what max_hits bounds with tile lists)
    n_comp: mi.UInt32 = None    # hits that changed the result (T above the threshold): recorded
    flush: mi.Bool = None       # BVH: this pass found its last candidate, the buffer empties
    active: mi.Bool = None

    DRJIT_STRUCT = {"t_off": mi.Float, "cur": mi.UInt32, "end": mi.UInt32, "prev_g": mi.UInt32,
                    "T": mi.Float, "acc": list, "slot_t": list, "slot_g": list, "slot_a": list,
                    "slot_i": list, "t_last": mi.Float, "g_last": mi.UInt32,
                    "t_drop": mi.Float, "g_drop": mi.UInt32, "i_min": mi.UInt32,
                    "n_iter": mi.UInt32, "n_overflow": mi.UInt32, "n_hits": mi.UInt32,
                    "n_comp": mi.UInt32, "flush": mi.Bool, "active": mi.Bool}


@dataclass
class ReplayPack:
    """What the replay reads, as differentiable per-Gaussian records (see splat.eval_records)."""

    rec: mi.Float
    blocks: int
    sh: mi.Float
    stride: int
    sh_degree: int
    offsets: list


def _replay_reduce():
    """Reduction mode of the replay's gradient scatter-adds: on the CPU, Expand (per-thread
    copies, no atomics) whatever the record size; Dr.Jit's Auto falls back to atomics above
    its 1M-entry threshold."""
    return dr.ReduceMode.Expand if dr.backend_v(mi.Float) == dr.JitBackend.LLVM else \
        dr.ReduceMode.Auto


@dataclass
class ReplayState:
    """The replay loop (one lane per ray) over the hits its primal pass recorded."""

    k: mi.UInt32 = None
    T: mi.Float = None
    acc: list = None            # remaining radiance per channel
    dacc: list = None           # forward-mode tangents
    active: mi.Bool = None

    DRJIT_STRUCT = {"k": mi.UInt32, "T": mi.Float, "acc": list, "dacc": list, "active": mi.Bool}


INF = float("inf")
NUDGE = 2.0 ** -22  # relative: a few ulps of the coordinates, not a metric offset
NONE = 0xFFFFFFFF
TILE_CACHE = 8  # cameras whose tile lists are kept while the Gaussians do not change ...
TILE_CACHE_PAIRS = 32_000_000  # ... within this many list entries (~8 bytes each)
RECORD_CAP = 64  # hits per ray the primal pass of a derivative render records (8 bytes each)
RECORD_BYTES = 256 << 20  # ... within this memory (fewer per ray for very many rays)


def _before(t_a, g_a, t_b, g_b):
    """(t_a, g_a) < (t_b, g_b): hits are ordered by peak, then by Gaussian (float32 peaks of
    different Gaussians can be equal; a restart must neither skip nor repeat one)."""
    return (t_a < t_b) | ((t_a == t_b) & (g_a < g_b))


class GaussianSplatIntegrator(mi.ad.integrators.common.RBIntegrator):
    __doc__ = __doc__

    def __init__(self, props):
        cfg = read_props(props, PLUGIN_NAME, PARAMS)
        super().__init__(props)
        self.max_hits = cfg["max_hits"]
        self.min_transmittance = cfg["min_transmittance"]
        self.buffer_size = cfg["buffer_size"]
        bg = cfg["background"]
        self.background = [0.0, 0.0, 0.0] if bg is None else [float(bg[i]) for i in range(3)]
        self.use_aovs = cfg["aovs"]
        self.tile_size = cfg["tile_size"]
        self.tile_height = cfg["tile_height"]
        self.coherent = False  # measured: coherent Embree queries are slower here
        self._scene = None
        self._sensor = None
        self._cull_origin = None  # set only while render*() traces the sensor's own rays
        self._tile_camera = None  # likewise: the pinhole camera the tile lists are built for
        self._tile_cache = {}     # key -> (arrays kept alive so that the key stays unique, lists)
        self.lists_built = 0      # tile-list builds so far (the cache keeps TILE_CACHE cameras)
        self.last_tiles = None    # the TileLists of the last render through tile lists
        self.last_overflows = None
        self.last_iterations = None
        self._record = None       # set while a primal pass records hits for the replay
        self._record_cap = 0      # > 0 inside render_forward/backward: the primal pass records
        self.last_retraced = None  # rays of the last replay with more hits than were recorded

    # ------------------------------------------------------- render entry
    def _remember(self, scene, sensor):
        self._scene = scene
        self._sensor = scene.sensors()[sensor] if isinstance(sensor, int) else sensor

    def _sensor_rays(self, fn, *args):
        """Run a render pass whose rays all come from ``self._sensor``: hull proxies may then be
        culled for its centre (pinhole sensors). ``sample()`` called directly (arbitrary rays)
        sees no cull origin and un-culls them."""
        outer = self._cull_origin, self._tile_camera
        self._cull_origin = splat.pinhole_origin(self._sensor)
        self._tile_camera = tiles.pinhole_camera(self._sensor) if self.tile_size else None
        try:
            return fn(*args)
        finally:
            self._cull_origin, self._tile_camera = outer

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        self._remember(scene, sensor)
        return self._sensor_rays(super().render, scene, sensor, seed, spp, develop, evaluate)

    def render_forward(self, scene, params, sensor=0, seed=0, spp=0):
        self._remember(scene, sensor)
        return self._recording(self._sensor_rays, super().render_forward, scene, params, sensor,
                               seed, spp)

    def render_backward(self, scene, params, grad_in, sensor=0, seed=0, spp=0):
        self._remember(scene, sensor)
        return self._recording(self._sensor_rays, super().render_backward, scene, params,
                               grad_in, sensor, seed, spp)

    def _recording(self, fn, *args):
        """Run a derivative pass: its primal pass records up to RECORD_CAP hits per ray for the
        replay (rays with more are traced once more, alone, before it)."""
        outer, self._record_cap = self._record_cap, RECORD_CAP
        try:
            return fn(*args)
        finally:
            self._record_cap = outer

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
        shapes = splat.gaussian_shapes(self._scene) if self._scene is not None else []
        return ["alpha", "depth"] + [f"coverage_{s.id()}" for s in shapes]

    # ------------------------------------------------------------- helpers
    def _srgb(self, views) -> bool:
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

    def _values(self, pack, g, t, colour, n_shapes):
        """Channels a hit adds (weighted by T·α): rgb, alpha, depth, coverage per shape."""
        vals = [colour.x, colour.y, colour.z, mi.Float(1.0), t]
        if n_shapes > 1 or self.use_aovs:
            k = splat.shape_index(pack, g)
            vals += [dr.select(k == i, 1.0, 0.0) for i in range(n_shapes)]
        return vals

    # ------------------------------------------------------------ composite
    def _composite(self, st, pack, o, d, t_slot, g, a_slot, mask, mode, lo_sum, n_shapes):
        """Composite one hit into ``st`` where ``mask``.

        Primal: a pending hit (peak ``t_slot``, alpha ``a_slot``); while ``self._record`` holds
        ``(offsets, count, buf_g, buf_t)`` (a primal pass before a replay), every hit that
        changes the result is written to its ray's slice of the buffers, in compositing order.
        Replay modes: a recorded hit, re-evaluated with gradients (``pack``: a ReplayPack);
        its differentiable contribution is added to ``lo_sum``.
        """
        primal = mode == dr.ADMode.Primal
        if primal:
            mask = mask & (st.T >= self.min_transmittance)
            if self._record is not None:
                offsets, count, buf_g, buf_t = self._record
                put = mask & (st.n_comp < count)
                dr.scatter(buf_g, g, offsets + st.n_comp, put)
                dr.scatter(buf_t, t_slot, offsets + st.n_comp, put)
            st.n_comp += dr.select(mask, 1, 0)
        with dr.resume_grad(when=not primal):
            if primal:
                alpha, t = a_slot, t_slot
                colour = splat.sh_colour(pack, g, d, mask)
            else:  # a recorded hit, re-evaluated with gradients from the records
                red = _replay_reduce()
                t, _, alpha, _ = splat.peak_eval_record(pack.rec, pack.blocks, g, o, d, mask,
                                                        red)
                colour = splat.sh_colour_record(pack.sh, pack.stride, pack.sh_degree, g, d,
                                                mask, red)
            w = dr.detach(st.T) * alpha
            vals = self._values(pack, g, t, colour, n_shapes)
            le = [w * v for v in vals]
            if primal:
                st.acc = [dr.select(mask, a + e, a) for a, e in zip(st.acc, le)]
            else:
                trans = 1.0 - alpha
                rem = [dr.select(mask, a - dr.detach(e), a) for a, e in zip(st.acc, le)]
                st.acc = rem
                ratio = trans / dr.detach(trans)
                for i, (e, r) in enumerate(zip(le, rem)):
                    lo_sum[i] = lo_sum[i] + dr.select(mask, e + r * ratio, 0.0)
        st.T = dr.select(mask, st.T * (1.0 - dr.detach(alpha)), st.T)

    def _shift(self, st, mask):
        """Drop slot 0 where ``mask`` (slots move one forward, the last becomes empty)."""
        k_buf = self.buffer_size
        nxt = lambda xs, empty, i: xs[i + 1] if i + 1 < k_buf else empty  # noqa: E731
        st.slot_t = [dr.select(mask, nxt(st.slot_t, INF, i), st.slot_t[i]) for i in range(k_buf)]
        st.slot_g = [dr.select(mask, nxt(st.slot_g, 0, i), st.slot_g[i]) for i in range(k_buf)]
        st.slot_a = [dr.select(mask, nxt(st.slot_a, 0.0, i), st.slot_a[i]) for i in range(k_buf)]
        st.slot_i = [dr.select(mask, nxt(st.slot_i, 0, i), st.slot_i[i]) for i in range(k_buf)]

    def _flush_all(self, st, pack, o, d, lo_sum, n_shapes):
        """After the loop (max_hits reached): composite every pending hit, in order."""
        for _ in range(self.buffer_size):
            # the loop has ended: st.active is False everywhere
            self._pop(st, pack, o, d, st.slot_t[0] < INF, lo_sum, n_shapes)

    def _pop_ready(self, st, pack, o, d, limit, lo_sum, n_shapes):
        """Composite the earliest pending hit if it peaks before ``limit`` (the next candidate's
        bound: no later candidate can peak earlier; +inf empties the buffer)."""
        ready = st.active & (st.slot_t[0] < INF) & (st.slot_t[0] <= limit)
        self._pop(st, pack, o, d, ready, lo_sum, n_shapes)

    def _pop(self, st, pack, o, d, ready, lo_sum, n_shapes):
        """Composite the buffer's earliest hit where ``ready`` and drop it from the buffer."""
        st.t_last = dr.select(ready, st.slot_t[0], st.t_last)
        st.g_last = dr.select(ready, st.slot_g[0], st.g_last)
        st.n_hits += dr.select(ready, 1, 0)
        self._composite(st, pack, o, d, st.slot_t[0], st.slot_g[0], st.slot_a[0], ready,
                        dr.ADMode.Primal, lo_sum, n_shapes)
        self._shift(st, ready)

    def _insert_or_drop(self, st, t_new, g_new, a_new, i_new, accept):
        """Insert a hit (restart point ``i_new``) into the sorted buffer where ``accept`` and it
        lies in this pass's window: after the last composited hit, before the earliest dropped
        one. When the buffer is full, drop the latest of (buffer, new hit) instead of compositing
        out of order, and remember it: this pass then composites only peaks before it, and the
        next pass restarts at the earliest dropped restart point."""
        accept = accept & _before(st.t_last, st.g_last, t_new, g_new) & \
            _before(t_new, g_new, st.t_drop, st.g_drop)
        k_buf = self.buffer_size
        last = k_buf - 1
        full = accept & (st.slot_t[last] < INF)
        drop_new = full & _before(st.slot_t[last], st.slot_g[last], t_new, g_new)
        drop_last = full & ~drop_new
        t_dropped = dr.select(drop_new, t_new, st.slot_t[last])
        g_dropped = dr.select(drop_new, g_new, st.slot_g[last])
        i_dropped = dr.select(drop_new, i_new, st.slot_i[last])
        lower = full & _before(t_dropped, g_dropped, st.t_drop, st.g_drop)  # accept: never equal
        st.t_drop = dr.select(lower, t_dropped, st.t_drop)
        st.g_drop = dr.select(lower, g_dropped, st.g_drop)
        st.i_min = dr.select(full, dr.minimum(st.i_min, i_dropped), st.i_min)
        ins = accept & ~drop_new
        st.slot_t[last] = dr.select(drop_last, INF, st.slot_t[last])  # the dropped one leaves
        pos = mi.UInt32(0)
        for i in range(k_buf):
            pos += dr.select(_before(st.slot_t[i], st.slot_g[i], t_new, g_new), 1, 0)
        old = (st.slot_t, st.slot_g, st.slot_a, st.slot_i)
        new = (t_new, g_new, a_new, i_new)
        empty = (INF, 0, 0.0, 0)
        out = ([], [], [], [])
        for i in range(k_buf):
            here, after = ins & (pos == i), ins & (pos < i)
            for arr, o_, n_, e_ in zip(out, old, new, empty):
                arr.append(dr.select(here, n_, dr.select(after, o_[i - 1] if i else e_, o_[i])))
        st.slot_t, st.slot_g, st.slot_a, st.slot_i = (list(a) for a in out)

    def _restart(self, st, idle):
        """Where a pass is over and its buffer empty (``idle``), lanes that dropped a hit start
        a new pass: returns (those lanes, their restart point); the drop window is reset."""
        restart = idle & (st.i_min != NONE)
        point = st.i_min
        st.n_overflow += dr.select(restart, 1, 0)
        st.t_drop = dr.select(restart, INF, st.t_drop)
        st.i_min = dr.select(restart, NONE, st.i_min)
        return restart, point

    def _emit(self, mode, lo_sum, dvec):
        """Replay: push one iteration's differentiable contributions."""
        if mode == dr.ADMode.Backward:
            obj = mi.Float(0.0)
            for lo, dv in zip(lo_sum, dvec):
                obj += dv * lo
            dr.backward_from(obj, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
            return None
        out = [mi.Float(0.0) for _ in lo_sum]
        live = [i for i, lo in enumerate(lo_sum) if dr.grad_enabled(lo)]
        if live:  # one traversal: edges are cleared after it
            res = dr.forward_to(*[lo_sum[i] for i in live])
            res = res if isinstance(res, (tuple, list)) else (res,)
            for i, r in zip(live, res):
                out[i] = mi.Float(r)
        return out

    # ---------------------------------------------------------------- loop
    def _classify(self, pack, shapes, ptrs, pi, hit, o, d, t_hit):
        """Map a hull hit to its Gaussian (global index), tell entries from exits, and evaluate
        the Gaussian's peak along the ray from the hit point."""
        is_g, e2 = mi.Bool(False), mi.Float(0.0)
        g, face, two_sided = mi.UInt32(0), mi.UInt32(0), mi.Bool(False)
        for v, ptr, base, extent in zip(shapes, ptrs, pack.offsets, pack.extents):
            sel = pi.shape == ptr
            is_g, e2 = is_g | sel, dr.select(sel, extent * extent, e2)
            fpg = v.faces_per_gaussian
            g = dr.select(sel, base + (pi.prim_index // fpg if fpg > 1 else pi.prim_index), g)
            if v.two_sided:
                face = dr.select(sel, pi.prim_index % fpg, face)
                two_sided |= sel
        is_g = is_g & hit
        p_hit = o + d * t_hit
        t_rel, m2, alpha, rt_d = splat.peak_eval(pack, g, dr.select(is_g, p_hit, o), d, is_g)
        entry = is_g
        if any(v.two_sided for v in shapes):  # our hulls: skip exits (n · d > 0)
            # (never `&=` here: Dr.Jit's in-place operators would also change is_g)
            entry = is_g & (~two_sided | splat.is_entry(pack, g, face, rt_d, is_g & two_sided))
        return g, is_g, entry, e2, t_rel, m2, alpha

    def _tile_start(self, tl, o, d, active):
        """First and one-past-last list entries of each ray's tile, and the distance ``t0`` of
        the ray origin from the camera centre (keys are distances from the centre)."""
        cam, (nx, ny, tw, th) = tl["camera"], tl["grid"]
        r = cam.rows
        comp = [r[i][0] * d.x + r[i][1] * d.y + r[i][2] * d.z for i in range(3)]
        front = active & (comp[2] > 0)
        inv_z = dr.rcp(dr.select(front, comp[2], 1.0))
        tx = mi.Int32(dr.floor((comp[0] * inv_z + cam.margin) * (1.0 / tw)))
        ty = mi.Int32(dr.floor((comp[1] * inv_z + cam.margin) * (1.0 / th)))
        tx = mi.UInt32(dr.clip(tx, 0, nx - 1))
        ty = mi.UInt32(dr.clip(ty, 0, ny - 1))
        tile = ty * nx + tx
        cur = dr.gather(mi.UInt32, tl["start"], tile, front)
        end = dr.select(front, dr.gather(mi.UInt32, tl["start"], tile + 1, front), cur)
        t0 = dr.dot(o - mi.Point3f(*cam.centre), d)
        return cur, end, t0

    def _trace(self, scene, pack, shapes, ray, active, tl=None):
        """The primal traversal: candidates from the BVH of the hit proxies, or (``tl``) from
        the ray's tile list; both feed the same sorted buffer."""
        mode = dr.ADMode.Primal
        k_buf = self.buffer_size
        n_shapes = len(shapes)
        n_ch = 5 + (n_shapes if (n_shapes > 1 or self.use_aovs) else 0)
        o, d = mi.Point3f(ray.o), mi.Vector3f(ray.d)
        omax = dr.max(dr.abs(o))
        ptrs = [mi.ShapePtr(v.shape) for v in shapes]
        active = mi.Bool(active)
        cur, end, t0 = mi.UInt32(0), mi.UInt32(0), mi.Float(0.0)
        if tl is not None:
            cur, end, t0 = self._tile_start(tl, o, d, active)
            active &= cur < end
        st = SplatLoopState(
            t_off=mi.Float(0.0), cur=cur, end=end, prev_g=mi.UInt32(NONE), T=mi.Float(1.0),
            acc=[mi.Float(0.0) for _ in range(n_ch)],
            slot_t=[mi.Float(INF) for _ in range(k_buf)],
            slot_g=[mi.UInt32(0) for _ in range(k_buf)],
            slot_a=[mi.Float(0.0) for _ in range(k_buf)],
            slot_i=[mi.UInt32(0) for _ in range(k_buf)],
            t_last=mi.Float(-INF), g_last=mi.UInt32(0), t_drop=mi.Float(INF),
            g_drop=mi.UInt32(0), i_min=mi.UInt32(NONE),
            n_iter=mi.UInt32(0), n_overflow=mi.UInt32(0), n_hits=mi.UInt32(0),
            n_comp=mi.UInt32(0), flush=mi.Bool(False), active=active)

        def cond(st):
            return st.active

        def body_tiles(st):
            lo_sum = [mi.Float(0.0) for _ in range(n_ch)]
            left = st.active & (st.cur < st.end)
            t_lim = dr.gather(mi.Float, tl["key"], st.cur, left) - t0
            # a pass scans the list while a candidate can still peak before what was dropped
            scan = left & (t_lim < st.t_drop)
            # ----------------------------- composite the earliest pending hit if it peaks
            # before the candidate's key (no later candidate can peak earlier); flush otherwise
            self._pop_ready(st, pack, o, d, dr.select(scan, t_lim, INF), lo_sum, n_shapes)
            # ----------------------------- the candidate's peak, evaluated near its centre
            g = dr.gather(mi.UInt32, tl["gaussian"], st.cur, scan)
            t_peak, m2, alpha, e2 = splat.peak_eval_record(tl["records"], tl["blocks"], g, o, d,
                                                           scan)
            accept = scan & (m2 <= e2) & (alpha > 0) & (t_peak >= 0)
            self._insert_or_drop(st, t_peak, g, alpha, st.cur, accept)
            st.cur = dr.select(scan, st.cur + 1, st.cur)
            # ----------------------------- pass over, buffer empty: restart where it dropped
            idle = st.active & ~scan & (st.slot_t[0] == INF)
            restart, point = self._restart(st, idle)
            st.cur = dr.select(restart, point, st.cur)
            st.n_iter += 1
            st.active = st.active & ~(idle & ~restart) & (st.T >= self.min_transmittance) & \
                (st.n_hits < self.max_hits)
            return (st,)

        def body(st):
            lo_sum = [mi.Float(0.0) for _ in range(n_ch)]
            # ----------------------------- next hull crossing (none while the buffer empties)
            r = mi.Ray3f(o + d * st.t_off, d)
            query = st.active & ~st.flush
            pi = scene.ray_intersect_preliminary(r, coherent=self.coherent, active=query)
            hit = query & pi.is_valid()
            t_hit = dr.select(hit, st.t_off + pi.t, INF)
            # a pass goes on while an entry can still peak before what was dropped
            scan = hit & (t_hit < st.t_drop)
            st.flush |= st.active & ~scan
            # ----------------------------- composite the earliest pending hit if it peaks before
            self._pop_ready(st, pack, o, d, dr.select(scan, t_hit, INF), lo_sum, n_shapes)
            # ----------------------------- which Gaussian, entry or exit, its peak
            g, is_g, entry, e2, t_rel, m2, alpha = self._classify(pack, shapes, ptrs, pi, scan,
                                                                  o, d, t_hit)
            t_peak = t_hit + dr.maximum(t_rel, 0.0)
            accept = entry & (g != st.prev_g) & (m2 <= e2) & (alpha > 0)
            st.prev_g = dr.select(entry, g, st.prev_g)
            # the restart point of a dropped hit is its hull entry (float bits of a positive t
            # order as unsigned integers: i_min is the earliest dropped entry)
            self._insert_or_drop(st, t_peak, g, alpha, dr.reinterpret_array(mi.UInt32, t_hit),
                                 accept)
            # ----------------------------- other shapes are opaque occluders
            st.T = dr.select(scan & ~is_g, 0.0, st.T)
            # ----------------------------- continue just past the hit
            st.t_off = dr.select(scan, t_hit + NUDGE * (omax + t_hit), st.t_off)
            # ----------------------------- pass over, buffer empty: restart just before the
            # earliest entry dropped (every hull entered before it was composited or missed)
            idle = st.active & st.flush & (st.slot_t[0] == INF)
            restart, point = self._restart(st, idle)
            t_r = dr.reinterpret_array(mi.Float, point)
            st.t_off = dr.select(restart, dr.maximum(t_r - NUDGE * (omax + t_r), 0.0), st.t_off)
            st.prev_g = dr.select(restart, NONE, st.prev_g)
            st.flush &= ~restart
            st.n_iter += dr.select(query, 1, 0)  # proxy crossings (BVH queries)
            st.active = st.active & ~(idle & ~restart) & (st.T >= self.min_transmittance) & \
                (st.n_iter < self.max_hits)
            return (st,)

        (st,) = dr.while_loop(state=(st,), cond=cond, body=body if tl is None else body_tiles,
                              label="gaussian_splat (primal)")
        if tl is not None:
            return st  # the tile loop flushes its buffer itself; max_hits ends it for good
        # ----------------------------- flush what is left, in order
        if self._record is not None:
            dr.eval(st)  # the flush scatters records: do not re-run the loop for each of them
        lo_sum = [mi.Float(0.0) for _ in range(n_ch)]
        self._flush_all(st, pack, o, d, lo_sum, n_shapes)
        return st

    # -------------------------------------------------------------- replay
    def _record_hits(self, scene, pack, shapes, ray, active, tl, count):
        """Trace again (primal, detached) and write each ray's composited hits, in order, to
        its slice ``offsets[ray] .. + count[ray]`` of two flat buffers."""
        offsets = dr.prefix_sum(count)
        total = max(int(dr.sum(count)[0]), 1)
        buf_g, buf_t = dr.empty(mi.UInt32, total), dr.empty(mi.Float, total)  # all written
        dpack = pack.with_leaves([dr.detach(a) for a in pack.leaves()])
        self._record = (offsets, count, buf_g, buf_t)
        try:
            st = self._trace(scene, dpack, shapes, ray, active, tl)
            dr.eval(st.n_comp, buf_g, buf_t)
        finally:
            self._record = None
        return offsets, buf_g, buf_t

    def _complete_record(self, scene, pack, shapes, ray, active, tl, count, rec):
        """The primal pass recorded up to ``cap`` hits per ray at ``ray·cap``; trace the rays
        with more once again, alone, into a buffer appended to it, and point them there."""
        base, buf_g, buf_t = rec
        n = dr.width(count)
        cap = dr.width(buf_g) // max(n, 1)
        over = count > cap
        if not bool(dr.any(over)):
            self.last_retraced = 0
            return base, buf_g, buf_t
        idx = dr.compress(over)
        self.last_retraced = dr.width(idx)  # rays traced again for the replay
        sub = mi.Ray3f(mi.Point3f(*[dr.gather(mi.Float, ray.o[k], idx) for k in range(3)]),
                       mi.Vector3f(*[dr.gather(mi.Float, ray.d[k], idx) for k in range(3)]))
        sub_active = dr.gather(mi.Bool, mi.Bool(active), idx) if dr.width(mi.Bool(active)) > 1 \
            else mi.Bool(True)
        off2, g2, t2 = self._record_hits(scene, pack, shapes, sub, sub_active, tl,
                                         dr.gather(mi.UInt32, count, idx))
        base = mi.UInt32(base)
        dr.scatter(base, off2 + n * cap, idx)
        return base, dr.concat([buf_g, g2]), dr.concat([buf_t, t2])

    def _replay(self, pack, shapes, ray, mode, acc0, dvec, count, rec, active):
        """Radiative-backpropagation replay over the recorded hits only: one loop iteration per
        composited hit (no candidate search, no restarts), each re-evaluated with gradients."""
        offsets, buf_g, buf_t = rec
        n_shapes = len(shapes)
        o, d = mi.Point3f(ray.o), mi.Vector3f(ray.d)
        st = ReplayState(k=mi.UInt32(0), T=mi.Float(1.0), acc=[mi.Float(a) for a in acc0],
                         dacc=[mi.Float(0.0) for _ in acc0] if mode == dr.ADMode.Forward else [],
                         active=mi.Bool(active) & (count > 0))

        def body(st):
            lo_sum = [mi.Float(0.0) for _ in acc0]
            j = offsets + st.k
            g = dr.gather(mi.UInt32, buf_g, j, st.active)
            t = dr.gather(mi.Float, buf_t, j, st.active)
            self._composite(st, pack, o, d, t, g, None, st.active, mode, lo_sum, n_shapes)
            with dr.resume_grad():
                res = self._emit(mode, lo_sum, dvec)
            if res is not None:
                st.dacc = [a + r_ for a, r_ in zip(st.dacc, res)]
            st.k += 1
            st.active = st.active & (st.k < count)
            return (st,)

        (st,) = dr.while_loop(state=(st,), cond=lambda st: st.active, body=body,
                              max_iterations=-1,  # the loop state carries no AD
                              label=f"gaussian_splat ({mode.name} replay)")
        return st

    # -------------------------------------------------------------- sample
    def sample(self, mode, scene, sampler, ray, δL=None, state_in=None, active=True,
               δaovs=None, **kwargs):
        primal = mode == dr.ADMode.Primal
        ray = mi.Ray3f(dr.detach(ray))
        active = mi.Bool(active)
        shapes = [splat.shape_view(s) for s in splat.gaussian_shapes(scene)]
        srgb = self._srgb(shapes)
        use_tiles = self._tile_camera is not None and \
            len(scene.shapes()) == len(shapes)  # other shapes (occluders) need the BVH
        with dr.resume_grad(when=not primal):
            pack = splat.build_pack(scene, self._sensor, shapes, self._cull_origin,
                                    proxies=not use_tiles)
        tl = self._tile_lists(pack, shapes) if use_tiles else None
        n_shapes = len(shapes)
        n_ch = 5 + (n_shapes if (n_shapes > 1 or self.use_aovs) else 0)
        bg = self._background(scene, ray, srgb)

        if primal:
            rec = None
            if self._record_cap:  # a replay follows: record the first hits of every ray
                n = dr.width(ray)
                cap = max(1, min(self._record_cap, RECORD_BYTES // (8 * max(n, 1))))
                base = dr.arange(mi.UInt32, n) * cap
                # never read beyond each ray's count: no need to clear them
                rec = (base, dr.empty(mi.UInt32, n * cap), dr.empty(mi.Float, n * cap))
                self._record = (base, mi.UInt32(cap), rec[1], rec[2])
            try:
                st = self._trace(scene, pack, shapes, ray, active, tl)
            finally:
                self._record = None
            self.last_overflows = st.n_overflow  # per ray; dr.sum() for the total
            self.last_iterations = st.n_iter     # hull crossings per ray (the cost)
            acc = list(st.acc)
            for i in range(3):
                acc[i] = acc[i] + st.T * bg[i]
            # what the replay needs: the totals, the hits per ray (and those recorded)
            state = (acc, st.n_comp, rec)
            # computed by the same kernel as the image: evaluated one by one later, each would
            # run the whole traversal again
            dr.schedule(acc, st.n_comp, st.n_iter, st.n_overflow)
            return self._outputs(acc, srgb, n_shapes), acc[3] > 0, self._aovs(acc, n_shapes), state

        # ------------------------------- record the hits, then replay them with the pack as a leaf
        acc0 = [mi.Float(a) for a in state_in[0]]
        count = mi.UInt32(state_in[1])
        if len(state_in) > 2 and state_in[2] is not None:
            rec = self._complete_record(scene, pack, shapes, ray, active, tl, count, state_in[2])
        else:  # a primal pass that recorded nothing: record every hit now
            rec = self._record_hits(scene, pack, shapes, ray, active, tl, count)
        # the replay differentiates through per-Gaussian records (their gradients accumulate
        # in one 64-byte block per Gaussian, not in 20+ separate arrays); their gradients then
        # go through the records' columns to the pack in one elementwise pass
        with dr.resume_grad():
            rcols, blocks = splat.record_columns(pack)
            scols, stride = splat.sh_columns(pack)
            groups = [rcols, scols]
            live = [any(c is not None and dr.grad_enabled(c) for c in cols) for cols in groups]
        leaf = [splat.flatten_columns(cols) for cols in groups]
        with dr.resume_grad():  # enable_grad is a no-op while gradients are suspended
            dr.enable_grad([lf for lf, on in zip(leaf, live) if on])
        if mode == dr.ADMode.Forward:
            with dr.resume_grad():  # grad_enabled() reads False while suspended
                for lf, cols, on in zip(leaf, groups, live):
                    if on:  # the tangent of each record column, flattened like the records
                        on_cols = [c for c in cols if c is not None and dr.grad_enabled(c)]
                        res = dr.forward_to(*on_cols)
                        res = iter(res if isinstance(res, (tuple, list)) else [res])
                        tang = [next(res) if c is not None and dr.grad_enabled(c) else None
                                for c in cols]
                        dr.set_grad(lf, splat.flatten_columns(tang))
        lpack = ReplayPack(leaf[0], blocks, leaf[1], stride, pack.sh_degree, pack.offsets)
        dvec = None
        if mode == dr.ADMode.Backward:
            dvec = self._adjoint(δL, δaovs, acc0, srgb, n_ch, n_shapes)
        st = self._replay(lpack, shapes, ray, mode, acc0, dvec, count, rec, active)
        if mode == dr.ADMode.Backward:
            dr.eval()
            with dr.resume_grad():  # dr.grad reads zero while gradients are suspended
                obj = None
                for lf, cols, on in zip(leaf, groups, live):
                    if not on:
                        continue
                    grad = dr.grad(lf)
                    n = dr.width(pack.opacity)
                    for k, c in enumerate(cols):
                        if c is not None and dr.grad_enabled(c):
                            term = c * splat.column_of(grad, len(cols), k, n)
                            obj = term if obj is None else obj + term
                if obj is not None:
                    dr.backward_from(obj)
            return mi.Spectrum(0.0), True, [mi.Float(0.0)] * len(self.aov_names()), None
        δ = self._tangent_outputs(st.dacc, acc0, srgb, n_shapes)
        return δ[0], True, δ[1], None

    def _tile_shape(self, cam) -> tuple:
        """(width, height) of the tiles in pixels: ``tile_size``, or for -1 two pixels per 256 of
        the film's larger side (measured: at 512², 4-px tiles render faster than 2-px ones and
        halve the list building; at 256² 2 px is the faster)."""
        ts = self.tile_size
        if ts < 0:
            ts = int(min(16, max(2, 2 ** round(np.log2(max(cam.width, cam.height) / 128)))))
        return ts, self.tile_height or ts

    def _tile_lists(self, pack, shapes):
        """The candidate lists for ``self._tile_camera``, cached per camera (the last TILE_CACHE
        cameras: views rendered in turn) while no shape's parameters change. The key holds the
        Dr.Jit variable ids of the parameter arrays, kept alive by the cache so that an id
        cannot be reused."""
        cam = self._tile_camera
        alive = [a for v in shapes for a in (v.data, v.opacities)]
        shape = self._tile_shape(cam)
        key = (cam.key(), shape,
               tuple((a.index, dr.width(a)) for a in alive),
               tuple((v.extent, v.footprint_filter, v.footprint_scale) for v in shapes))
        hit = self._tile_cache.pop(key, None)
        if hit is not None:
            self._tile_cache[key] = hit  # most recently used last
            self.last_tiles = hit[1]["lists"]
            return hit[1]
        if any(k[2] != key[2] for k in self._tile_cache):
            self._tile_cache.clear()  # the Gaussians changed: every camera's lists are stale
        records, blocks = splat.eval_records(pack)

        mu = np.stack([np.asarray(dr.detach(a), np.float64) for a in pack.mu], 1)
        q = np.stack([np.asarray(dr.detach(a), np.float64) for a in pack.q], 1)  # x y z w
        sig = np.stack([1.0 / np.asarray(dr.detach(a), np.float64) for a in pack.inv_sf], 1)
        ext = np.repeat(np.asarray(pack.extents, np.float64), pack.counts)
        from physhead_mi.gaussians.quaternion import quat_to_matrix_numpy

        rot = quat_to_matrix_numpy(q[:, [3, 0, 1, 2]])
        lists = tiles.build_tile_lists(cam, mu, rot, sig * ext[:, None], shape)
        tl = {"camera": cam, "grid": (lists.nx, lists.ny, lists.tile_w, lists.tile_h),
              "start": mi.UInt32(lists.start),
              # one sentinel entry: gathers never read from an empty array
              "gaussian": mi.UInt32(np.append(lists.gaussian, np.uint32(0))),
              "key": mi.Float(np.append(lists.key, np.float32(np.inf))), "lists": lists,
              "records": records, "blocks": blocks}
        self._tile_cache[key] = (alive, tl)
        while len(self._tile_cache) > 1 and (len(self._tile_cache) > TILE_CACHE or sum(
                e[1]["lists"].pairs for e in self._tile_cache.values()) > TILE_CACHE_PAIRS):
            self._tile_cache.pop(next(iter(self._tile_cache)))  # least recently used first
        self.lists_built += 1
        self.last_tiles = lists
        return tl

    # ----------------------------------------------------- output channels
    def _outputs(self, acc, srgb, n_shapes):
        rgb = mi.Color3f(acc[0], acc[1], acc[2])
        return mi.Spectrum(mi.math.srgb_to_linear(rgb) if srgb else rgb)

    def _aovs(self, acc, n_shapes):
        if not self.use_aovs:
            return []
        a = acc[3]
        depth = dr.select(a > 0, acc[4] / dr.maximum(a, 1e-12), 0.0)
        return [a, depth] + list(acc[5:5 + n_shapes])

    def _srgb_jacobian(self, acc):
        """Diagonal of d srgb_to_linear / dx at the composited colour (AD of Mitsuba's own)."""
        x = dr.detach(mi.Color3f(acc[0], acc[1], acc[2]))
        with dr.resume_grad():
            dr.enable_grad(x)
            y = mi.math.srgb_to_linear(x)
            dr.backward_from(y.x + y.y + y.z)  # the conversion is per channel
            g = dr.grad(x)
        return [dr.detach(g[c]) for c in range(3)]

    def _adjoint(self, δL, δaovs, acc, srgb, n_ch, n_shapes):
        """Per-channel weights δ of the composited channels (rgb in compositing space)."""
        δ = [mi.Float(0.0) for _ in range(n_ch)]
        dl = mi.Color3f(δL) if δL is not None else mi.Color3f(0.0)
        jac = self._srgb_jacobian(acc) if srgb else [mi.Float(1.0)] * 3
        for c in range(3):
            δ[c] = dl[c] * jac[c]
        if self.use_aovs and δaovs is not None:
            a, dsum = acc[3], acc[4]
            ainv = dr.select(a > 0, dr.rcp(dr.maximum(a, 1e-12)), 0.0)
            δ[3] = δaovs[0] - δaovs[1] * dsum * ainv * ainv
            δ[4] = δaovs[1] * ainv
            for i in range(n_shapes):
                δ[5 + i] = δaovs[2 + i]
        return δ

    def _tangent_outputs(self, dacc, acc, srgb, n_shapes):
        jac = self._srgb_jacobian(acc) if srgb else [mi.Float(1.0)] * 3
        rgb = mi.Spectrum(*[dacc[c] * jac[c] for c in range(3)])
        aovs = []
        if self.use_aovs:
            a, dsum = acc[3], acc[4]
            ainv = dr.select(a > 0, dr.rcp(dr.maximum(a, 1e-12)), 0.0)
            aovs = [dacc[3], dacc[4] * ainv - dsum * dacc[3] * ainv * ainv] + \
                list(dacc[5:5 + n_shapes])
        return rgb, aovs

    def to_string(self):
        return (f"GaussianSplatIntegrator[max_hits={self.max_hits}, "
                f"min_transmittance={self.min_transmittance}, buffer_size={self.buffer_size}, "
                f"background={self.background}, aovs={self.use_aovs}]")


mi.register_integrator(PLUGIN_NAME, lambda props: GaussianSplatIntegrator(props))
