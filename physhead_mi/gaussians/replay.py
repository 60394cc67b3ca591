"""Reverse- and forward-mode derivatives of :func:`composite.trace`, radiative-backpropagation
style (Mitsuba's ``RBIntegrator``): record the composited hits, replay them with gradients.

1. the primal pass of a derivative render writes each ray's first ``RECORD_CAP`` composited
   hits (Gaussian, peak t), in order, to a flat buffer (:func:`start_record`: a slice per ray,
   within ``RECORD_BYTES``; uninitialised beyond each count);
2. rays with more hits (or a primal pass that recorded nothing) are traced once more, alone,
   into a buffer appended to it (:func:`complete_record`);
3. :func:`replay` runs one loop iteration per recorded hit — no candidate search, no restarts —
   re-evaluating it from differentiable copies of the **per-Gaussian records** (the 64-byte
   block of the primal evaluation, :func:`splat.record_columns`, and an SH block) and pushes
   ``δ · (L_e + L_rem · (1−α)/detach(1−α))``, so no AD graph is kept across the loop;
4. :func:`differentiate` carries the records' gradients to the pack (reverse) or the pack's
   tangents to the records (forward) in one elementwise pass.

``δ`` comes from :func:`adjoint` (the derivative of the outputs w.r.t. the composited channels,
through the sRGB → linear conversion of :func:`outputs`).
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from . import composite, splat

RECORD_CAP = 64  # hits per ray the primal pass of a derivative render records (8 bytes each)
RECORD_BYTES = 256 << 20  # ... within this memory (fewer per ray for very many rays)


# ----------------------------------------------------------------------- outputs and adjoints
def outputs(acc, srgb):
    """Linear RGB of the composited channels (composited in sRGB where ``srgb``)."""
    rgb = mi.Color3f(acc[0], acc[1], acc[2])
    return mi.math.srgb_to_linear(rgb) if srgb else rgb


def aovs(acc, n_shapes):
    """alpha, depth (normalised by alpha), coverage per layer."""
    a = acc[3]
    depth = dr.select(a > 0, acc[4] / dr.maximum(a, 1e-12), 0.0)
    return [a, depth] + list(acc[5:5 + n_shapes])


def srgb_jacobian(acc):
    """Diagonal of d srgb_to_linear / dx at the composited colour (AD of Mitsuba's own)."""
    x = dr.detach(mi.Color3f(acc[0], acc[1], acc[2]))
    with dr.resume_grad():
        dr.enable_grad(x)
        y = mi.math.srgb_to_linear(x)
        dr.backward_from(y.x + y.y + y.z)  # the conversion is per channel
        g = dr.grad(x)
    return [dr.detach(g[c]) for c in range(3)]


def adjoint(δL, δaovs, acc, srgb, n_ch, n_shapes):
    """Per-channel weights δ of the composited channels (rgb in compositing space) for output
    gradients ``δL`` (linear RGB) and ``δaovs`` (alpha, depth, coverage; or None)."""
    δ = [mi.Float(0.0) for _ in range(n_ch)]
    dl = mi.Color3f(δL) if δL is not None else mi.Color3f(0.0)
    jac = srgb_jacobian(acc) if srgb else [mi.Float(1.0)] * 3
    for c in range(3):
        δ[c] = dl[c] * jac[c]
    if δaovs is not None and len(δaovs):
        a, dsum = acc[3], acc[4]
        ainv = dr.select(a > 0, dr.rcp(dr.maximum(a, 1e-12)), 0.0)
        δ[3] = δaovs[0] - δaovs[1] * dsum * ainv * ainv
        δ[4] = δaovs[1] * ainv
        for i in range(n_shapes):
            δ[5 + i] = δaovs[2 + i]
    return δ


def tangent_outputs(dacc, acc, srgb, n_shapes, with_aovs):
    """Forward mode: tangents of (linear RGB, AOVs) from those of the channels."""
    jac = srgb_jacobian(acc) if srgb else [mi.Float(1.0)] * 3
    rgb = [dacc[c] * jac[c] for c in range(3)]
    out = []
    if with_aovs:
        a, dsum = acc[3], acc[4]
        ainv = dr.select(a > 0, dr.rcp(dr.maximum(a, 1e-12)), 0.0)
        out = [dacc[3], dacc[4] * ainv - dsum * dacc[3] * ainv * ainv] + \
            list(dacc[5:5 + n_shapes])
    return rgb, out


# -------------------------------------------------------------------------------- recording
def start_record(n: int):
    """Buffers for the primal pass of a derivative render of ``n`` rays: returns
    ``(recorder, record)``; pass the recorder to :func:`composite.trace`, keep ``record`` (for
    :func:`complete_record`)."""
    cap = max(1, min(RECORD_CAP, RECORD_BYTES // (8 * max(n, 1))))
    base = dr.arange(mi.UInt32, n) * cap
    # never read beyond each ray's count: no need to clear them
    rec = (base, dr.empty(mi.UInt32, n * cap), dr.empty(mi.Float, n * cap))
    return composite.Recorder(base, mi.UInt32(cap), rec[1], rec[2]), rec


def record_hits(cfg, pack, o, d, active, hits, count):
    """Trace again (primal, detached) and write each ray's composited hits, in order, to its
    slice ``offsets[ray] .. + count[ray]`` of two flat buffers."""
    offsets = dr.prefix_sum(count)
    total = max(int(dr.sum(count)[0]), 1)
    buf_g, buf_t = dr.empty(mi.UInt32, total), dr.empty(mi.Float, total)  # all written
    st = composite.trace(cfg, pack.detached(), o, d, active, hits,
                         composite.Recorder(offsets, count, buf_g, buf_t))
    dr.eval(st.n_comp, buf_g, buf_t)
    return offsets, buf_g, buf_t


def complete_record(cfg, pack, o, d, active, hits, count, rec):
    """The primal pass recorded up to ``cap`` hits per ray at ``ray·cap``; trace the rays with
    more once again, alone, into a buffer appended to it, and point them there. Returns
    ``(offsets, gaussians, peaks, rays traced again)``."""
    if rec is None:  # a primal pass that recorded nothing: record every hit now
        return (*record_hits(cfg, pack, o, d, active, hits, count), dr.width(count))
    base, buf_g, buf_t = rec
    n = dr.width(count)
    cap = dr.width(buf_g) // max(n, 1)
    over = count > cap
    if not bool(dr.any(over)):
        return base, buf_g, buf_t, 0
    idx = dr.compress(over)
    take = lambda v: type(v)(*[dr.gather(mi.Float, v[k], idx) for k in range(3)])  # noqa: E731
    sub_active = dr.gather(mi.Bool, mi.Bool(active), idx) if dr.width(mi.Bool(active)) > 1 \
        else mi.Bool(True)
    off2, g2, t2 = record_hits(cfg, pack, take(o), take(d), sub_active, hits,
                               dr.gather(mi.UInt32, count, idx))
    base = mi.UInt32(base)
    dr.scatter(base, off2 + n * cap, idx)
    return base, dr.concat([buf_g, g2]), dr.concat([buf_t, t2]), dr.width(idx)


# ----------------------------------------------------------------------------------- replay
@dataclass
class ReplayPack:
    """What the replay reads, as differentiable per-Gaussian records (splat.record_columns)."""

    rec: mi.Float
    blocks: int
    sh: mi.Float
    stride: int
    sh_degree: int
    pack: object        # the SplatPack (offsets of the layers)


@dataclass
class ReplayState:
    """The replay loop (one lane per ray) over the hits its primal pass recorded."""

    k: mi.UInt32 = None
    T: mi.Float = None
    acc: list = None            # remaining radiance per channel
    dacc: list = None           # forward-mode tangents
    active: mi.Bool = None



def _reduce_mode():
    """Reduction mode of the replay's gradient scatter-adds: on the CPU, Expand (per-thread
    copies, no atomics) whatever the record size; Dr.Jit's Auto falls back to atomics above
    its 1M-entry threshold."""
    return dr.ReduceMode.Expand if dr.backend_v(mi.Float) == dr.JitBackend.LLVM else \
        dr.ReduceMode.Auto


def _replay_hit(cfg, st, rp: ReplayPack, o, d, t, g, mask, lo_sum, n_shapes):
    """A recorded hit, re-evaluated with gradients from the records; its differentiable
    contribution is added to ``lo_sum``, the remaining radiance to ``st.acc``."""
    with dr.resume_grad():
        red = _reduce_mode()
        t, _, alpha, _ = splat.peak_eval(rp.rec, rp.blocks, g, o, d, mask, red)
        colour = splat.sh_colour_record(rp.sh, rp.stride, rp.sh_degree, g, d, mask, red)
        w = dr.detach(st.T) * alpha
        vals = composite.hit_values(cfg, rp.pack, g, t, colour, n_shapes)
        le = [w * v for v in vals]
        trans = 1.0 - alpha
        rem = [dr.select(mask, a - dr.detach(e), a) for a, e in zip(st.acc, le)]
        st.acc = rem
        ratio = trans / dr.detach(trans)
        for i, (e, r) in enumerate(zip(le, rem)):
            lo_sum[i] = lo_sum[i] + dr.select(mask, e + r * ratio, 0.0)
    st.T = dr.select(mask, st.T * (1.0 - dr.detach(alpha)), st.T)


def _emit(mode, lo_sum, dvec):
    """Push one iteration's differentiable contributions."""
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


def replay(cfg, rp: ReplayPack, o, d, mode, acc0, dvec, count, rec, active):
    """One loop iteration per composited hit (no candidate search, no restarts), each
    re-evaluated with gradients; ``rec`` = (offsets, gaussians, peaks) of the recorded hits."""
    offsets, buf_g, buf_t = rec
    n_shapes = len(rp.pack.counts)
    st = ReplayState(k=mi.UInt32(0), T=mi.Float(1.0), acc=[mi.Float(a) for a in acc0],
                     dacc=[mi.Float(0.0) for _ in acc0] if mode == dr.ADMode.Forward else [],
                     active=mi.Bool(active) & (count > 0))

    def body(st):
        lo_sum = [mi.Float(0.0) for _ in acc0]
        j = offsets + st.k
        g = dr.gather(mi.UInt32, buf_g, j, st.active)
        t = dr.gather(mi.Float, buf_t, j, st.active)
        _replay_hit(cfg, st, rp, o, d, t, g, st.active, lo_sum, n_shapes)
        with dr.resume_grad():
            res = _emit(mode, lo_sum, dvec)
        if res is not None:
            st.dacc = [a + r_ for a, r_ in zip(st.dacc, res)]
        st.k += 1
        st.active = st.active & (st.k < count)
        return (st,)

    (st,) = dr.while_loop(state=(st,), cond=lambda st: st.active, body=body,
                          max_iterations=-1,  # the loop state carries no AD
                          label=f"gaussian_splat ({mode.name} replay)")
    return st


def differentiate(mode, cfg, pack, o, d, active, hits, primal_state, srgb, δL=None,
                  δaovs=None, with_aovs=False):
    """The derivative pass after a primal :func:`composite.trace` of the same rays.

    ``pack``: built with gradients enabled on its inputs (not suspended); ``primal_state``:
    ``(acc, count, record)`` of the primal pass (``record`` from :func:`start_record`, or None).
    Backward: accumulates the gradients of ``δL`` / ``δaovs`` (per ray) into the pack's inputs;
    returns ``(None, rays traced again)``. Forward: returns ``((rgb tangents, AOV tangents),
    rays traced again)`` per ray."""
    acc0 = [mi.Float(a) for a in primal_state[0]]
    count = mi.UInt32(primal_state[1])
    n_shapes = len(pack.counts)
    n_ch = cfg.channels(n_shapes)
    *rec, retraced = complete_record(cfg, pack, o, d, active, hits, count, primal_state[2])
    # the replay differentiates through per-Gaussian records (their gradients accumulate in
    # one 64-byte block per Gaussian, not in 20+ separate arrays); their gradients then go
    # through the records' columns to the pack in one elementwise pass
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
    rp = ReplayPack(leaf[0], blocks, leaf[1], stride, pack.sh_degree, pack)
    dvec = adjoint(δL, δaovs, acc0, srgb, n_ch, n_shapes) if mode == dr.ADMode.Backward \
        else None
    st = replay(cfg, rp, o, d, mode, acc0, dvec, count, rec, active)
    if mode == dr.ADMode.Forward:
        return tangent_outputs(st.dacc, acc0, srgb, n_shapes, with_aovs), retraced
    dr.eval()
    with dr.resume_grad():  # dr.grad reads zero while gradients are suspended
        obj = None
        n = dr.width(pack.opacity)
        for lf, cols, on in zip(leaf, groups, live):
            if not on:
                continue
            grad = dr.grad(lf)
            for k, c in enumerate(cols):
                if c is not None and dr.grad_enabled(c):
                    term = c * splat.column_of(grad, len(cols), k, n)
                    obj = term if obj is None else obj + term
        if obj is not None:
            dr.backward_from(obj)
    return None, retraced
