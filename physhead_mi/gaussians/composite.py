"""Peak-ordered compositing of Gaussians along rays: the algorithm of ``gaussian_splat``.

Each ray keeps a buffer of K pending hits sorted by peak ``(t, index)`` and composites the
earliest once no candidate still to come can peak before it. Candidates come from a **hit
source**, passed in:

- :class:`TileHits` — the ray's tile list (``physhead_mi.gaussians.tiles``), sorted by a lower
  bound of the distance from the camera centre: the earliest pending hit is composited once the
  next candidate's key lies beyond its peak;
- :class:`BvhHits` — hull-proxy crossings from a Mitsuba scene's BVH (``ray_intersect_
  preliminary``), in entry order.

When the buffer is full the **latest** of (buffer, new hit) is dropped instead of compositing out
of order; the pass then composites only peaks before the dropped one and, once its buffer is
empty, the ray restarts (at the first dropped list entry / just before the earliest dropped hull
entry), accepting only peaks after the last composited ``(peak, index)``. The order is exact for
every K. A :class:`Recorder` makes the primal pass write each ray's composited hits for the
reverse-mode replay (``physhead_mi.gaussians.replay``).

Channels composited per ray (weighted by T·α): rgb, alpha, depth and, with several layers or
AOVs, a coverage per layer. All loop state is a PyTree (:class:`LoopState`); nothing is kept on
an object between calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from . import splat

INF = float("inf")
NUDGE = 2.0 ** -22  # relative: a few ulps of the coordinates, not a metric offset
NONE = 0xFFFFFFFF


@dataclass(frozen=True)
class CompositeConfig:
    max_hits: int = 512               # tiles: hits per ray; BVH: proxy crossings per ray
    min_transmittance: float = 1e-3   # a ray stops below this transmittance
    buffer_size: int = 8              # K pending hits (1..16)
    aovs: bool = False                # composite a coverage channel per layer even for one
    coherent: bool = False            # BVH queries (measured: coherent ones are slower here)

    def channels(self, n_shapes: int) -> int:
        """rgb, alpha, depth (+ coverage per layer)."""
        return 5 + (n_shapes if (n_shapes > 1 or self.aovs) else 0)


@dataclass
class LoopState:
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



@dataclass
class TileHits:
    """Candidates from tile lists (see ``tiles.upload``): a ray walks its tile's list."""

    camera: object      # tiles.PinholeCamera
    grid: tuple         # (nx, ny, tile_w, tile_h)
    start: mi.UInt32    # [nx·ny + 1]
    gaussian: mi.UInt32  # [P + 1] (one sentinel)
    key: mi.Float       # [P + 1] (sentinel +inf)
    records: mi.Float   # splat.eval_records of the pack
    blocks: int


@dataclass
class BvhHits:
    """Candidates from the BVH of a Mitsuba scene's hull proxies (other shapes: occluders)."""

    scene: object
    ptrs: list          # mi.ShapePtr of each layer's shape, in pack order
    views: list         # the layers' splat.ShapeView (faces per Gaussian, two-sided)
    records: mi.Float
    blocks: int


@dataclass
class Recorder:
    """Where the primal pass writes the composited hits: ray r's k-th hit (k < count[r]) goes
    to ``offsets[r] + k`` of ``gaussian`` / ``peak``."""

    offsets: mi.UInt32
    count: mi.UInt32
    gaussian: mi.UInt32
    peak: mi.Float


def before(t_a, g_a, t_b, g_b):
    """(t_a, g_a) < (t_b, g_b): hits are ordered by peak, then by Gaussian (float32 peaks of
    different Gaussians can be equal; a restart must neither skip nor repeat one)."""
    return (t_a < t_b) | ((t_a == t_b) & (g_a < g_b))


def hit_values(cfg: CompositeConfig, pack, g, t, colour, n_shapes):
    """Channels a hit adds (weighted by T·α): rgb, alpha, depth, coverage per layer."""
    vals = [colour.x, colour.y, colour.z, mi.Float(1.0), t]
    if n_shapes > 1 or cfg.aovs:
        k = splat.shape_index(pack, g)
        vals += [dr.select(k == i, 1.0, 0.0) for i in range(n_shapes)]
    return vals


def composite_hit(cfg, st, pack, o, d, t_slot, g, a_slot, mask, n_shapes, recorder=None):
    """Composite one pending hit (peak ``t_slot``, alpha ``a_slot``) into ``st`` where ``mask``;
    with a ``recorder``, every hit that changes the result is written to its ray's slice."""
    mask = mask & (st.T >= cfg.min_transmittance)
    if recorder is not None:
        put = mask & (st.n_comp < recorder.count)
        dr.scatter(recorder.gaussian, g, recorder.offsets + st.n_comp, put)
        dr.scatter(recorder.peak, t_slot, recorder.offsets + st.n_comp, put)
    st.n_comp += dr.select(mask, 1, 0)
    colour = splat.sh_colour(pack, g, d, mask)
    w = st.T * a_slot
    vals = hit_values(cfg, pack, g, t_slot, colour, n_shapes)
    st.acc = [dr.select(mask, a + w * v, a) for a, v in zip(st.acc, vals)]
    st.T = dr.select(mask, st.T * (1.0 - a_slot), st.T)


class _Buffer:
    """The sorted K-buffer's operations on a :class:`LoopState` (no state of its own)."""

    def __init__(self, cfg: CompositeConfig, pack, o, d, n_shapes, recorder):
        self.cfg, self.pack, self.o, self.d = cfg, pack, o, d
        self.n_shapes, self.recorder = n_shapes, recorder
        self.k = cfg.buffer_size

    def shift(self, st, mask):
        """Drop slot 0 where ``mask`` (slots move one forward, the last becomes empty)."""
        k_buf = self.k
        nxt = lambda xs, empty, i: xs[i + 1] if i + 1 < k_buf else empty  # noqa: E731
        st.slot_t = [dr.select(mask, nxt(st.slot_t, INF, i), st.slot_t[i]) for i in range(k_buf)]
        st.slot_g = [dr.select(mask, nxt(st.slot_g, 0, i), st.slot_g[i]) for i in range(k_buf)]
        st.slot_a = [dr.select(mask, nxt(st.slot_a, 0.0, i), st.slot_a[i]) for i in range(k_buf)]
        st.slot_i = [dr.select(mask, nxt(st.slot_i, 0, i), st.slot_i[i]) for i in range(k_buf)]

    def pop(self, st, ready):
        """Composite the buffer's earliest hit where ``ready`` and drop it from the buffer."""
        st.t_last = dr.select(ready, st.slot_t[0], st.t_last)
        st.g_last = dr.select(ready, st.slot_g[0], st.g_last)
        st.n_hits += dr.select(ready, 1, 0)
        composite_hit(self.cfg, st, self.pack, self.o, self.d, st.slot_t[0], st.slot_g[0],
                      st.slot_a[0], ready, self.n_shapes, self.recorder)
        self.shift(st, ready)

    def pop_ready(self, st, limit):
        """Composite the earliest pending hit if it peaks before ``limit`` (the next candidate's
        bound: no later candidate can peak earlier; +inf empties the buffer)."""
        self.pop(st, st.active & (st.slot_t[0] < INF) & (st.slot_t[0] <= limit))

    def flush_all(self, st):
        """After the loop (max_hits reached): composite every pending hit, in order."""
        for _ in range(self.k):
            self.pop(st, st.slot_t[0] < INF)  # the loop has ended: st.active is False

    def insert_or_drop(self, st, t_new, g_new, a_new, i_new, accept):
        """Insert a hit (restart point ``i_new``) into the sorted buffer where ``accept`` and it
        lies in this pass's window: after the last composited hit, before the earliest dropped
        one. When the buffer is full, drop the latest of (buffer, new hit) instead of
        compositing out of order, and remember it: this pass then composites only peaks before
        it, and the next pass restarts at the earliest dropped restart point."""
        accept = accept & before(st.t_last, st.g_last, t_new, g_new) & \
            before(t_new, g_new, st.t_drop, st.g_drop)
        k_buf = self.k
        last = k_buf - 1
        full = accept & (st.slot_t[last] < INF)
        drop_new = full & before(st.slot_t[last], st.slot_g[last], t_new, g_new)
        drop_last = full & ~drop_new
        t_dropped = dr.select(drop_new, t_new, st.slot_t[last])
        g_dropped = dr.select(drop_new, g_new, st.slot_g[last])
        i_dropped = dr.select(drop_new, i_new, st.slot_i[last])
        lower = full & before(t_dropped, g_dropped, st.t_drop, st.g_drop)  # never equal
        st.t_drop = dr.select(lower, t_dropped, st.t_drop)
        st.g_drop = dr.select(lower, g_dropped, st.g_drop)
        st.i_min = dr.select(full, dr.minimum(st.i_min, i_dropped), st.i_min)
        ins = accept & ~drop_new
        st.slot_t[last] = dr.select(drop_last, INF, st.slot_t[last])  # the dropped one leaves
        pos = mi.UInt32(0)
        for i in range(k_buf):
            pos += dr.select(before(st.slot_t[i], st.slot_g[i], t_new, g_new), 1, 0)
        old = (st.slot_t, st.slot_g, st.slot_a, st.slot_i)
        new = (t_new, g_new, a_new, i_new)
        empty = (INF, 0, 0.0, 0)
        out = ([], [], [], [])
        for i in range(k_buf):
            here, after = ins & (pos == i), ins & (pos < i)
            for arr, o_, n_, e_ in zip(out, old, new, empty):
                arr.append(dr.select(here, n_, dr.select(after, o_[i - 1] if i else e_, o_[i])))
        st.slot_t, st.slot_g, st.slot_a, st.slot_i = (list(a) for a in out)

    @staticmethod
    def restart(st, idle):
        """Where a pass is over and its buffer empty (``idle``), lanes that dropped a hit start
        a new pass: returns (those lanes, their restart point); the drop window is reset."""
        restart = idle & (st.i_min != NONE)
        point = st.i_min
        st.n_overflow += dr.select(restart, 1, 0)
        st.t_drop = dr.select(restart, INF, st.t_drop)
        st.i_min = dr.select(restart, NONE, st.i_min)
        return restart, point


def _tile_start(hits: TileHits, o, d, active):
    """First and one-past-last list entries of each ray's tile, and the distance ``t0`` of
    the ray origin from the camera centre (keys are distances from the centre)."""
    cam, (nx, ny, tw, th) = hits.camera, hits.grid
    r = cam.rows
    comp = [r[i][0] * d.x + r[i][1] * d.y + r[i][2] * d.z for i in range(3)]
    front = active & (comp[2] > 0)
    inv_z = dr.rcp(dr.select(front, comp[2], 1.0))
    tx = mi.Int32(dr.floor((comp[0] * inv_z + cam.margin) * (1.0 / tw)))
    ty = mi.Int32(dr.floor((comp[1] * inv_z + cam.margin) * (1.0 / th)))
    tx = mi.UInt32(dr.clip(tx, 0, nx - 1))
    ty = mi.UInt32(dr.clip(ty, 0, ny - 1))
    tile = ty * nx + tx
    cur = dr.gather(mi.UInt32, hits.start, tile, front)
    end = dr.select(front, dr.gather(mi.UInt32, hits.start, tile + 1, front), cur)
    t0 = dr.dot(o - mi.Point3f(*cam.centre), d)
    return cur, end, t0


def _classify(pack, hits: BvhHits, pi, hit, o, d, t_hit):
    """Map a hull hit to its Gaussian (global index), tell entries from exits, and evaluate
    the Gaussian's peak along the ray from the hit point."""
    is_g = mi.Bool(False)
    g, face, two_sided = mi.UInt32(0), mi.UInt32(0), mi.Bool(False)
    for v, ptr, base in zip(hits.views, hits.ptrs, pack.offsets):
        sel = pi.shape == ptr
        is_g = is_g | sel
        fpg = v.faces_per_gaussian
        g = dr.select(sel, base + (pi.prim_index // fpg if fpg > 1 else pi.prim_index), g)
        if v.two_sided:
            face = dr.select(sel, pi.prim_index % fpg, face)
            two_sided |= sel
    is_g = is_g & hit
    p_hit = o + d * t_hit
    t_rel, m2, alpha, e2 = splat.peak_eval(hits.records, hits.blocks, g,
                                           dr.select(is_g, p_hit, o), d, is_g)
    entry = is_g
    if any(v.two_sided for v in hits.views):  # our hulls: skip exits (n · d > 0)
        # (never `&=` here: Dr.Jit's in-place operators would also change is_g)
        entry = is_g & (~two_sided | splat.is_entry(pack, g, face, d, is_g & two_sided))
    return g, is_g, entry, e2, t_rel, m2, alpha


def trace(cfg: CompositeConfig, pack, o, d, active, hits, recorder: Recorder | None = None):
    """Composite rays ``o + t d`` (``mi.Point3f`` / unit ``mi.Vector3f``, one lane per ray)
    through the Gaussians of ``pack``, candidates from ``hits`` (:class:`TileHits` or
    :class:`BvhHits`). Primal (detached). Returns the final :class:`LoopState`: ``acc`` holds
    the channels (without the background), ``T`` the remaining transmittance."""
    k_buf = cfg.buffer_size
    n_shapes = len(pack.counts)
    n_ch = cfg.channels(n_shapes)
    active = mi.Bool(active)
    tiles = isinstance(hits, TileHits)
    cur, end, t0 = mi.UInt32(0), mi.UInt32(0), mi.Float(0.0)
    if tiles:
        cur, end, t0 = _tile_start(hits, o, d, active)
        active &= cur < end
    st = LoopState(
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
    buf = _Buffer(cfg, pack, o, d, n_shapes, recorder)
    body = _tile_body(cfg, buf, hits, o, d, t0) if tiles else _bvh_body(cfg, buf, pack, hits,
                                                                        o, d)
    (st,) = dr.while_loop(state=(st,), cond=lambda st: st.active, body=body,
                          label="gaussian_splat (primal)")
    if tiles:
        return st  # the tile loop flushes its buffer itself; max_hits ends it for good
    if recorder is not None:
        dr.eval(st)  # the flush scatters records: do not re-run the loop for each of them
    buf.flush_all(st)
    return st


def _tile_body(cfg, buf, hits: TileHits, o, d, t0):
    def body(st):
        left = st.active & (st.cur < st.end)
        t_lim = dr.gather(mi.Float, hits.key, st.cur, left) - t0
        # a pass scans the list while a candidate can still peak before what was dropped
        scan = left & (t_lim < st.t_drop)
        # ----------------------------- composite the earliest pending hit if it peaks
        # before the candidate's key (no later candidate can peak earlier); flush otherwise
        buf.pop_ready(st, dr.select(scan, t_lim, INF))
        # ----------------------------- the candidate's peak, evaluated near its centre
        g = dr.gather(mi.UInt32, hits.gaussian, st.cur, scan)
        t_peak, m2, alpha, e2 = splat.peak_eval(hits.records, hits.blocks, g, o, d, scan)
        accept = scan & (m2 <= e2) & (alpha > 0) & (t_peak >= 0)
        buf.insert_or_drop(st, t_peak, g, alpha, st.cur, accept)
        st.cur = dr.select(scan, st.cur + 1, st.cur)
        # ----------------------------- pass over, buffer empty: restart where it dropped
        idle = st.active & ~scan & (st.slot_t[0] == INF)
        restart, point = buf.restart(st, idle)
        st.cur = dr.select(restart, point, st.cur)
        st.n_iter += 1
        st.active = st.active & ~(idle & ~restart) & (st.T >= cfg.min_transmittance) & \
            (st.n_hits < cfg.max_hits)
        return (st,)

    return body


def _bvh_body(cfg, buf, pack, hits: BvhHits, o, d):
    omax = dr.max(dr.abs(o))

    def body(st):
        # ----------------------------- next hull crossing (none while the buffer empties)
        r = mi.Ray3f(o + d * st.t_off, d)
        query = st.active & ~st.flush
        pi = hits.scene.ray_intersect_preliminary(r, coherent=cfg.coherent, active=query)
        hit = query & pi.is_valid()
        t_hit = dr.select(hit, st.t_off + pi.t, INF)
        # a pass goes on while an entry can still peak before what was dropped
        scan = hit & (t_hit < st.t_drop)
        st.flush |= st.active & ~scan
        # ----------------------------- composite the earliest pending hit if it peaks before
        buf.pop_ready(st, dr.select(scan, t_hit, INF))
        # ----------------------------- which Gaussian, entry or exit, its peak
        g, is_g, entry, e2, t_rel, m2, alpha = _classify(pack, hits, pi, scan, o, d, t_hit)
        t_peak = t_hit + dr.maximum(t_rel, 0.0)
        accept = entry & (g != st.prev_g) & (m2 <= e2) & (alpha > 0)
        st.prev_g = dr.select(entry, g, st.prev_g)
        # the restart point of a dropped hit is its hull entry (float bits of a positive t
        # order as unsigned integers: i_min is the earliest dropped entry)
        buf.insert_or_drop(st, t_peak, g, alpha, dr.reinterpret_array(mi.UInt32, t_hit), accept)
        # ----------------------------- other shapes are opaque occluders
        st.T = dr.select(scan & ~is_g, 0.0, st.T)
        # ----------------------------- continue just past the hit
        st.t_off = dr.select(scan, t_hit + NUDGE * (omax + t_hit), st.t_off)
        # ----------------------------- pass over, buffer empty: restart just before the
        # earliest entry dropped (every hull entered before it was composited or missed)
        idle = st.active & st.flush & (st.slot_t[0] == INF)
        restart, point = buf.restart(st, idle)
        t_r = dr.reinterpret_array(mi.Float, point)
        st.t_off = dr.select(restart, dr.maximum(t_r - NUDGE * (omax + t_r), 0.0), st.t_off)
        st.prev_g = dr.select(restart, NONE, st.prev_g)
        st.flush &= ~restart
        st.n_iter += dr.select(query, 1, 0)  # proxy crossings (BVH queries)
        st.active = st.active & ~(idle & ~restart) & (st.T >= cfg.min_transmittance) & \
            (st.n_iter < cfg.max_hits)
        return (st,)

    return body
