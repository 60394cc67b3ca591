"""The simulator's frame written in NVIDIA Warp: the second benchmark peer.

Optional (``pip install warp-lang``); nothing in the library imports it. The same port as
:mod:`numba_step` (same substeps, constraint order, follow-the-leader pass
with contacts on the length sphere, trilinear SDF, friction, damping, drag, wind with gusts and
turbulence), in **float32** (Warp's native precision), one strand per Warp thread with the whole
frame inside the kernel, on Warp's CPU device (``device="cpu"``) or a GPU (``"cuda"``). Warp's
CPU backend compiles the kernel with its bundled Clang (≈2 s forward only, 4.4 s with Warp's
default adjoint kernels, on first use; then cached in ``$HOME/.cache/warp``) and runs it on one
thread. Unsupported options (as in the Numba
port): ``every_iteration``, ``linear_rounds``.
"""

from __future__ import annotations

import math

import numpy as np

try:
    import warp as wp
except ImportError as e:  # pragma: no cover - the peer is optional
    raise ImportError("sim_peers.warp_step needs warp (pip install warp-lang)") from e

from .numba_step import (BENDING, BODY, COLLISION, DAMPING, DIRECT, DRAG, FTL, GRAVITY, LRA, SHAPE, SPHERE,
                         STRETCH, WIND, NumbaFrame)

from physhead_mi.sim.step import SIN_POLY  # noqa: E402

__all__ = ["WarpFrame"]

import logging  # noqa: E402

wp.config.log_level = logging.ERROR  # no start-up banner, no-CUDA warning, module-load lines (the benchmark table)
wp.config.enable_backward = False      # forward only: the adjoint kernels multiply the compile time

_GRAVITY, _DAMPING, _DRAG, _WIND = wp.constant(GRAVITY), wp.constant(DAMPING), wp.constant(DRAG), wp.constant(WIND)
_STRETCH, _BENDING, _SHAPE = wp.constant(STRETCH), wp.constant(BENDING), wp.constant(SHAPE)
_COLLISION, _BODY, _FTL, _LRA, _SPHERE = (wp.constant(COLLISION), wp.constant(BODY), wp.constant(FTL),
                                          wp.constant(LRA), wp.constant(SPHERE))
_DIRECT = wp.constant(DIRECT)


_S0, _S1, _S2, _S3, _S4 = (wp.constant(float(c)) for c in SIN_POLY)


@wp.func
def _sin(x: float):
    """step._sin: reduction by 2π, then the odd polynomial step.SIN_POLY."""
    r = x - 6.283185307179586 * wp.round(x * 0.15915494309189535)
    r2 = r * r
    return r * ((((_S4 * r2 + _S3) * r2 + _S2) * r2 + _S1) * r2 + _S0)


@wp.func
def _to_head(rows: wp.array2d(dtype=float), s: int, x: wp.vec3):
    a = x - wp.vec3(rows[s, 9], rows[s, 10], rows[s, 11])
    return wp.vec3(rows[s, 0] * a[0] + rows[s, 3] * a[1] + rows[s, 6] * a[2],
                   rows[s, 1] * a[0] + rows[s, 4] * a[1] + rows[s, 7] * a[2],
                   rows[s, 2] * a[0] + rows[s, 5] * a[1] + rows[s, 8] * a[2])


@wp.func
def _to_world(rows: wp.array2d(dtype=float), s: int, q: wp.vec3):
    return wp.vec3(rows[s, 0] * q[0] + rows[s, 1] * q[1] + rows[s, 2] * q[2] + rows[s, 9],
                   rows[s, 3] * q[0] + rows[s, 4] * q[1] + rows[s, 5] * q[2] + rows[s, 10],
                   rows[s, 6] * q[0] + rows[s, 7] * q[1] + rows[s, 8] * q[2] + rows[s, 11])


@wp.func
def _rsqrt(x: float):
    return 1.0 / wp.sqrt(x)


@wp.func
def _rescale(P: wp.vec3, x: wp.vec3, L: float):
    d = x - P
    return P + d * (L * _rsqrt(wp.max(wp.dot(d, d), 1e-24)))


@wp.func
def _on_sphere(q: wp.vec3, n: wp.vec3, depth: float, P: wp.vec3, L: float):
    u = q - P
    un = wp.dot(u, n)
    h = wp.min(un + depth, L)
    t = u - n * un
    r2 = wp.max(L * L - h * h, 0.0)
    radius = r2 * _rsqrt(wp.max(r2, 1e-24))
    return P + n * h + t * (radius * _rsqrt(wp.max(wp.dot(t, t), 1e-24)))


@wp.func
def _grid_sample(grid: wp.array3d(dtype=float), gi: wp.array(dtype=int), gf: wp.array(dtype=float), q: wp.vec3):
    inv = 1.0 / gf[3]
    u0 = wp.min(wp.max((q[0] - gf[0]) * inv, 0.0), float(gi[0]) - 1.000001)
    u1 = wp.min(wp.max((q[1] - gf[1]) * inv, 0.0), float(gi[1]) - 1.000001)
    u2 = wp.min(wp.max((q[2] - gf[2]) * inv, 0.0), float(gi[2]) - 1.000001)
    f0, f1, f2 = wp.floor(u0), wp.floor(u1), wp.floor(u2)
    fx, fy, fz = u0 - f0, u1 - f1, u2 - f2
    a, b, e = int(f0), int(f1), int(f2)
    c000, c001 = grid[a, b, e], grid[a, b, e + 1]
    c010, c011 = grid[a, b + 1, e], grid[a, b + 1, e + 1]
    c100, c101 = grid[a + 1, b, e], grid[a + 1, b, e + 1]
    c110, c111 = grid[a + 1, b + 1, e], grid[a + 1, b + 1, e + 1]
    dx00, dx01, dx10, dx11 = c100 - c000, c101 - c001, c110 - c010, c111 - c011
    cx00, cx01, cx10, cx11 = c000 + fx * dx00, c001 + fx * dx01, c010 + fx * dx10, c011 + fx * dx11
    dy0, dy1 = cx10 - cx00, cx11 - cx01
    cxy0, cxy1 = cx00 + fy * dy0, cx01 + fy * dy1
    gz = cxy1 - cxy0
    dist = cxy0 + fz * gz
    gy = dy0 + fz * (dy1 - dy0)
    gx0, gx1 = dx00 + fy * (dx10 - dx00), dx01 + fy * (dx11 - dx01)
    return wp.vec4(dist, gx0 + fz * (gx1 - gx0), gy, gz)


@wp.func
def _push(q: wp.vec3, nrm: wp.vec3, hit: int, depth: float, nd: float, nk: wp.vec3, sphere: int,
          P: wp.vec3, L: float):
    """numba_step._push: a contact of depth ``nd`` along unit ``nk`` moves q out (onto the
    length sphere around P if ``sphere``); returns (q, normal, hit, depth)."""
    if nd > 0.0:
        if sphere != 0:
            return _on_sphere(q, nk, nd, P, L), nk, 1, nd
        return q + nk * nd, nk, 1, nd
    return q, nrm, hit, depth


@wp.func
def _contacts(x: wp.vec3, xp: wp.vec3, rows: wp.array2d(dtype=float), s: int, friction_pass: int, flags: int,
              sc: wp.array(dtype=float), spheres: wp.array2d(dtype=float), capsules: wp.array2d(dtype=float),
              grid: wp.array3d(dtype=float), gi: wp.array(dtype=int), gf: wp.array(dtype=float),
              body: wp.array(dtype=float), sphere: int, P: wp.vec3, L: float):
    """numba_step._contacts: head colliders (head frame at substep boundary s), then the body."""
    th = sc[0]
    mu = sc[1]
    y = x
    if (flags & _COLLISION) != 0:
        q = _to_head(rows, s, x)
        nrm = wp.vec3(0.0, 0.0, 0.0)
        hit = int(0)
        depth = float(0.0)
        for k in range(spheres.shape[0]):
            d = q - wp.vec3(spheres[k, 0], spheres[k, 1], spheres[k, 2])
            l2 = wp.dot(d, d)
            inv = _rsqrt(wp.max(l2, 1e-24))
            q, nrm, hit, depth = _push(q, nrm, hit, depth, spheres[k, 3] + th - l2 * inv, d * inv,
                                       sphere, P, L)
        for k in range(capsules.shape[0]):
            a = wp.vec3(capsules[k, 0], capsules[k, 1], capsules[k, 2])
            ab = wp.vec3(capsules[k, 3], capsules[k, 4], capsules[k, 5]) - a
            ab2 = wp.max(wp.dot(ab, ab), 1e-30)
            t = wp.min(wp.max(wp.dot(q - a, ab) * (1.0 / ab2), 0.0), 1.0)
            d = q - (a + ab * t)
            l2 = wp.dot(d, d)
            inv = _rsqrt(wp.max(l2, 1e-24))
            q, nrm, hit, depth = _push(q, nrm, hit, depth, capsules[k, 6] + th - l2 * inv, d * inv,
                                       sphere, P, L)
        if gi[3] != 0:
            g = _grid_sample(grid, gi, gf, q)
            gv = wp.vec3(g[1], g[2], g[3])
            q, nrm, hit, depth = _push(q, nrm, hit, depth, th - g[0],
                                       gv * _rsqrt(wp.max(wp.dot(gv, gv), 1e-24)), sphere, P, L)
        if friction_pass != 0 and mu > 0.0 and hit != 0:
            disp = q - _to_head(rows, s - 1, xp)
            tang = disp - nrm * wp.dot(disp, nrm)
            scale = wp.min(mu * depth * _rsqrt(wp.max(wp.dot(tang, tang), 1e-24)), 1.0)
            q = q - tang * scale
        y = _to_world(rows, s, q)
    if (flags & _BODY) != 0:
        bn = wp.vec3(body[0], body[1], body[2])
        bdepth = th + body[3] - wp.dot(y, bn)
        if bdepth > 0.0:
            y = y + bn * bdepth
            if friction_pass != 0 and body[4] > 0.0:
                disp = y - xp
                tang = disp - bn * wp.dot(disp, bn)
                scale = wp.min(body[4] * bdepth * _rsqrt(wp.max(wp.dot(tang, tang), 1e-24)), 1.0)
                y = y - tang * scale
    return y


@wp.func
def _distance(p: wp.array2d(dtype=wp.vec3), i: int, a: int, b: int, rest: float, wa: float, wb: float,
              alpha: float, lam: wp.array3d(dtype=float), row: int, k: int, xpbd: int, omega: float):
    if wa == 0.0 and wb == 0.0:
        return
    d = p[i, b] - p[i, a]
    l2 = wp.dot(d, d)
    inv = _rsqrt(wp.max(l2, 1e-24))
    c = l2 * inv - rest
    wsum = wa + wb
    dl = float(0.0)
    if xpbd == 0:
        if wsum > 0.0:
            dl = c * (-omega / wsum)
    else:
        dl = (-c - alpha * lam[i, row, k]) * (omega / (wsum + alpha))
        lam[i, row, k] = lam[i, row, k] + dl
    p[i, a] = p[i, a] - d * (wa * dl * inv)
    p[i, b] = p[i, b] + d * (wb * dl * inv)


@wp.func
def _stretch_direct(p: wp.array2d(dtype=wp.vec3), i: int, seg: wp.array2d(dtype=float), w: wp.array2d(dtype=float),
                    alpha: float, lam: wp.array3d(dtype=float), xpbd: int, tri: wp.array3d(dtype=float),
                    nrm: wp.array2d(dtype=wp.vec3)):
    """numba_step._stretch_direct (Thomas on the strand's tridiagonal XPBD system); scratch
    ``tri [m, 5, n]`` (diagonal, off-diagonal, rhs, c', b' → Δλ), ``nrm [m, n]``."""
    n = p.shape[1]
    for j in range(n - 1):
        d = p[i, j + 1] - p[i, j]
        l2 = wp.dot(d, d)
        inv = _rsqrt(wp.max(l2, 1e-24))
        nrm[i, j] = d * inv
        r = seg[i, j] - l2 * inv
        if xpbd != 0:
            r = r - alpha * lam[i, 0, j]
        wsum = w[i, j] + w[i, j + 1]
        if wsum > 0.0:
            tri[i, 0, j] = wsum + alpha
            tri[i, 2, j] = r
        else:
            tri[i, 0, j] = 1.0
            tri[i, 2, j] = 0.0
    for j in range(n - 2):
        tri[i, 1, j] = -w[i, j + 1] * wp.dot(nrm[i, j], nrm[i, j + 1])
    for j in range(n - 1):
        mm = tri[i, 0, j]
        bb = tri[i, 2, j]
        if j > 0:
            mm = mm - tri[i, 1, j - 1] * tri[i, 3, j - 1]
            bb = bb - tri[i, 1, j - 1] * tri[i, 4, j - 1]
        inv_m = 1.0 / mm
        tri[i, 3, j] = 0.0
        if j < n - 2:
            tri[i, 3, j] = tri[i, 1, j] * inv_m
        tri[i, 4, j] = bb * inv_m
    for k in range(n - 2):
        j = n - 3 - k
        tri[i, 4, j] = tri[i, 4, j] - tri[i, 3, j] * tri[i, 4, j + 1]
    for j in range(n):
        if w[i, j] != 0.0:
            dp = wp.vec3(0.0, 0.0, 0.0)
            if j > 0:
                dp = dp + nrm[i, j - 1] * tri[i, 4, j - 1]
            if j < n - 1:
                dp = dp - nrm[i, j] * tri[i, 4, j]
            p[i, j] = p[i, j] + dp * w[i, j]
    if xpbd != 0:
        for j in range(n - 1):
            lam[i, 0, j] = lam[i, 0, j] + tri[i, 4, j]


@wp.kernel
def _frame(x: wp.array2d(dtype=wp.vec3), v: wp.array2d(dtype=wp.vec3), rest: wp.array2d(dtype=wp.vec3),
           seg: wp.array2d(dtype=float), bend: wp.array2d(dtype=float), arc: wp.array2d(dtype=float),
           w: wp.array2d(dtype=float), colpin: wp.array(dtype=int), rows: wp.array2d(dtype=float), dt: float,
           substeps: int, iterations: int, flags: int, sc: wp.array(dtype=float), gravity: wp.vec3,
           shape_comp: wp.array(dtype=float), modes: wp.array2d(dtype=float), spheres: wp.array2d(dtype=float),
           capsules: wp.array2d(dtype=float), grid: wp.array3d(dtype=float), gi: wp.array(dtype=int),
           gf: wp.array(dtype=float), body: wp.array(dtype=float), p: wp.array2d(dtype=wp.vec3),
           ps: wp.array2d(dtype=wp.vec3), lam: wp.array3d(dtype=float), tri: wp.array3d(dtype=float),
           nrm: wp.array2d(dtype=wp.vec3)):
    i = wp.tid()
    n = x.shape[1]
    h = dt / float(substeps)
    inv_h = 1.0 / h
    s_comp, b_comp, rate, drag, kw, turb, vmax, ftl_d = sc[2], sc[3], sc[4], sc[5], sc[6], sc[7], sc[8], sc[9]
    rounds = int(sc[10])
    omega = sc[11]
    steep2 = sc[12]
    contacts = int(0)
    if (flags & (_COLLISION | _BODY)) != 0:
        contacts = 1
    ftl = int(0)
    if (flags & _FTL) != 0:
        ftl = 1
    xpbd_s = int(0)
    if s_comp != 0.0:
        xpbd_s = 1
    for s in range(1, substeps + 1):
        time = rows[s, 15]
        # ---- predict
        for j in range(n):
            if w[i, j] == 0.0:
                p[i, j] = _to_world(rows, s, rest[i, j])
                continue
            xj = x[i, j]
            vj = v[i, j]
            if (flags & _GRAVITY) != 0:
                vj = vj + gravity * h
            if (flags & _DAMPING) != 0:
                vh = (_to_world(rows, s, _to_head(rows, s - 1, xj)) - xj) * inv_h
                vj = vh + (vj - vh) * wp.exp(-rate * h)
            k_air = float(0.0)
            if (flags & _DRAG) != 0:
                k_air = k_air + drag
            if (flags & _WIND) != 0:
                k_air = k_air + kw
            if k_air > 0.0:
                if (flags & _WIND) != 0:
                    wind = wp.vec3(rows[s, 12], rows[s, 13], rows[s, 14])
                    air = wind
                    if turb > 0.0:
                        speed = wp.length(wind)
                        for k in range(modes.shape[0]):
                            sn = _sin(modes[k, 0] * xj[0] + modes[k, 1] * xj[1] + modes[k, 2] * xj[2]
                                        + modes[k, 6] * time + modes[k, 7])
                            air = air + wp.vec3(modes[k, 3], modes[k, 4], modes[k, 5]) * (turb * speed * sn)
                    vj = vj + air * (h * kw)
                vj = vj * (1.0 / (1.0 + h * k_air))
            p[i, j] = xj + vj * h
        # ---- constraint sweeps
        for r in range(5):
            for j in range(n):
                lam[i, r, j] = 0.0
        for it in range(iterations):
            if (flags & _STRETCH) != 0 and (flags & _DIRECT) != 0:
                _stretch_direct(p, i, seg, w, s_comp / (h * h), lam, xpbd_s, tri, nrm)
            elif (flags & _STRETCH) != 0:
                alpha = s_comp / (h * h)
                for parity in range(2):  # step.stretch_order: even segments, then odd
                    for j in range(n - 1):
                        if j % 2 == parity:
                            _distance(p, i, j, j + 1, seg[i, j], w[i, j], w[i, j + 1], alpha, lam, 0, j, xpbd_s, omega)
            if (flags & _BENDING) != 0:
                alpha = b_comp / (h * h)
                for colour in range(2):  # step.bend_order
                    for j in range(n - 2):
                        if (j // 2) % 2 == colour:
                            _distance(p, i, j, j + 2, bend[i, j], w[i, j], w[i, j + 2], alpha, lam, 1, j, 1, omega)
            if (flags & _SHAPE) != 0:
                for j in range(n):
                    comp = shape_comp[j]
                    if comp < 0.0 or colpin[j] != 0:
                        continue
                    alpha = comp / (h * h)
                    wj = w[i, j]
                    c = p[i, j] - _to_world(rows, s, rest[i, j])
                    f = 1.0 / (wj + alpha)
                    lv = wp.vec3(lam[i, 2, j], lam[i, 3, j], lam[i, 4, j])
                    dl = (-c - lv * alpha) * f
                    lam[i, 2, j] = lv[0] + dl[0]
                    lam[i, 3, j] = lv[1] + dl[1]
                    lam[i, 4, j] = lv[2] + dl[2]
                    p[i, j] = p[i, j] + dl * wj
            if (flags & _STRETCH) != 0 and (flags & _LRA) != 0 and ftl == 0:
                for j in range(1, n):
                    if colpin[j] != 0 or w[i, 0] != 0.0:
                        continue
                    d = p[i, j] - p[i, 0]
                    l2 = wp.dot(d, d)
                    inv = _rsqrt(wp.max(l2, 1e-24))
                    if l2 * inv > arc[i, j]:
                        p[i, j] = p[i, 0] + d * (arc[i, j] * inv)
            if contacts != 0 and it == iterations - 1 and ftl == 0:
                for j in range(n):
                    if colpin[j] != 0:
                        continue
                    p[i, j] = _contacts(p[i, j], x[i, j], rows, s, 1, flags, sc, spheres, capsules, grid, gi, gf,
                                        body, 0, wp.vec3(0.0, 0.0, 0.0), 0.0)
        # ---- follow-the-leader pass
        if ftl != 0:
            for j in range(n):
                ps[i, j] = p[i, j]
            if contacts != 0 and w[i, 0] != 0.0:
                y0 = p[i, 0]
                for r in range(rounds):
                    fp = int(0)
                    if r == 0:
                        fp = 1
                    y0 = _contacts(y0, x[i, 0], rows, s, fp, flags, sc, spheres, capsules, grid, gi, gf, body,
                                   0, wp.vec3(0.0, 0.0, 0.0), 0.0)
                p[i, 0] = y0
            for j in range(1, n):
                if colpin[j] != 0 or w[i, j] == 0.0:
                    continue
                L = seg[i, j - 1]
                P = p[i, j - 1]
                y = _rescale(P, p[i, j], L)
                sph = int(0)
                if (flags & _SPHERE) != 0 and (flags & _COLLISION) != 0:
                    sph = 1
                Ph = _to_head(rows, s, P)
                nr = int(0)
                if contacts != 0:
                    nr = rounds
                for r in range(nr):
                    fp = int(0)
                    if r == 0:
                        fp = 1
                    # as step._ftl_contacts: the head colliders, then the body plane, each back onto the sphere
                    if (flags & _COLLISION) != 0:
                        y0 = y
                        y = _rescale(P, _contacts(y, x[i, j], rows, s, fp, flags & ~_BODY, sc, spheres, capsules,
                                                  grid, gi, gf, body, sph, Ph, L), L)
                        mv = y - y0
                        if r == nr - 1 and steep2 > 0.0 and wp.dot(mv, mv) > steep2:  # step.STEEP_MOVE
                            g = _grid_sample(grid, gi, gf, _to_head(rows, s, y))
                            if g[0] < 0.0:
                                gv = wp.vec3(g[1], g[2], g[3])
                                y = _to_world(rows, s, Ph + gv * (L * _rsqrt(wp.max(wp.dot(gv, gv), 1e-24))))
                    if (flags & _BODY) != 0:
                        y = _rescale(P, _contacts(y, x[i, j], rows, s, fp, flags & ~_COLLISION, sc, spheres,
                                                  capsules, grid, gi, gf, body, sph, Ph, L), L)
                p[i, j] = y
        # ---- velocities, x = p
        for j in range(n):
            vj = (p[i, j] - x[i, j]) * inv_h
            if ftl != 0 and j + 1 < n:
                if colpin[j + 1] == 0 and colpin[j] == 0:
                    vj = vj - (p[i, j + 1] - ps[i, j + 1]) * (ftl_d * inv_h)
            if vmax > 0.0:
                l2 = wp.dot(vj, vj)
                inv = _rsqrt(wp.max(l2, 1e-24))
                if l2 * inv > vmax:
                    vj = vj * (vmax * inv)
            v[i, j] = vj
        for j in range(n):
            x[i, j] = p[i, j]


class WarpFrame:
    """The frame of a :class:`~physhead_mi.sim.solver.SolverStrandXPBD` in Warp (float32).

    ``solver``, ``colliders``: as :class:`~sim_peers.numba_step.NumbaFrame` (whose
    configuration reading it reuses); ``device``: ``"cpu"`` or ``"cuda"``.
    """

    def __init__(self, solver, colliders=None, device: str = "cpu"):
        wp.init()
        ref = NumbaFrame(solver, colliders)  # validated flags and packed parameters (NumPy)
        self.cfg, self.model, self.flags, self.device = ref.cfg, ref.model, ref.flags, device
        f32 = np.float32

        def arr(a, dtype=float, **kw):
            return wp.array(np.ascontiguousarray(a), dtype=dtype, device=device, **kw)

        self.rest = arr(ref.rest.astype(f32), wp.vec3)
        self.seg, self.bend, self.arc, self.w = (arr(a.astype(f32)) for a in (ref.seg, ref.bend, ref.arc, ref.w))
        self.colpin = arr(ref.colpin.astype(np.int32), int)
        self.sc = arr(ref.sc.astype(f32))
        self.gravity = wp.vec3(*map(float, ref.gravity))
        self.shape_comp = arr(np.where(np.isfinite(ref.shape_comp), ref.shape_comp, -1.0).astype(f32))
        self.modes, self.spheres, self.capsules = (arr(a.astype(f32)) for a in (ref.modes, ref.spheres, ref.capsules))
        self.grid = arr(ref.grid.astype(f32))
        self.gi, self.gf, self.body = arr(ref.gi.astype(np.int32), int), arr(ref.gf.astype(f32)), arr(ref.body.astype(f32))
        m, n = self.model.strand_count, self.model.point_count
        self._p = wp.zeros((m, n), dtype=wp.vec3, device=device)
        self._ps = wp.zeros((m, n), dtype=wp.vec3, device=device)
        self._lam = wp.zeros((m, 5, n), dtype=float, device=device)
        self._tri = wp.zeros((m, 5, n), dtype=float, device=device)  # the direct stretch solve's scratch
        self._nrm = wp.zeros((m, n), dtype=wp.vec3, device=device)

    def state(self, positions=None, velocities=None):
        """``(x, v)`` Warp arrays ``[m, n]`` of vec3 (default: the rest pose, at rest)."""
        x = np.asarray(self.model.rest if positions is None else positions, np.float32)
        v = np.zeros_like(x) if velocities is None else np.asarray(velocities, np.float32)
        return (wp.array(np.ascontiguousarray(x), dtype=wp.vec3, device=self.device),
                wp.array(np.ascontiguousarray(v), dtype=wp.vec3, device=self.device))

    def step(self, x, v, control, dt: float):
        """Advance ``(x, v)`` by one frame of ``dt`` s (in place; returned); synchronises."""
        rows = wp.array(control.rows(self.cfg.substeps, dt).astype(np.float32), dtype=float, device=self.device)
        wp.launch(_frame, dim=self.model.strand_count, device=self.device,
                  inputs=[x, v, self.rest, self.seg, self.bend, self.arc, self.w, self.colpin, rows, float(dt),
                          self.cfg.substeps, self.cfg.iterations, self.flags, self.sc, self.gravity, self.shape_comp,
                          self.modes, self.spheres, self.capsules, self.grid, self.gi, self.gf, self.body,
                          self._p, self._ps, self._lam, self._tri, self._nrm])
        wp.synchronize_device(self.device)
        return x, v

    @staticmethod
    def positions(x) -> np.ndarray:
        return x.numpy().astype(np.float64)
