"""The simulator's frame written in Numba: the benchmark peer a simulation user would pick instead.

Optional (``pip install physhead-mi[bench]``); nothing in the library imports it. It is a port
of :mod:`physhead_mi.sim.step` — the same substeps, constraint sweeps in the same order, the
same follow-the-leader pass with contacts projected onto the segment-length sphere, the same
trilinear SDF, friction, damping relative to the head, implicit drag and wind with gusts and
turbulence — in **float64**, one strand per ``prange`` iteration with the whole frame (every
substep) inside it, ``@njit(parallel=True, fastmath=False)``. It matches the NumPy float64
backend to rounding (``tests/test_sim_peers.py``).

.. list-table::
   :header-rows: 1

   * - supported
     - not supported (``NotImplementedError``: use the Dr.Jit / NumPy solver)
   * - every effect; SDF grid, sphere and capsule colliders; contacts in the follow-the-leader
       pass (the default) or without it in the last sweep; the stretch constraints by sweeps (the
       default) or by the direct tridiagonal solve (``StretchConfig.direct``)
     - ``every_iteration`` contacts, ``linear_rounds``, stretch compliance > 0 together with
       ``ftl`` (never assembled: ``ftl`` needs compliance 0)

Usage::

    peer = NumbaFrame(solver)            # a SolverStrandXPBD (its model, config and colliders)
    x, v = peer.state()                  # [m, n, 3] float64, the rest pose at rest
    x, v = peer.step(x, v, control, dt)  # one frame, in place
"""

from __future__ import annotations

import math

import numpy as np

try:
    import numba
    from numba import njit, prange
except ImportError as e:  # pragma: no cover - the peer is optional
    raise ImportError("sim_peers.numba_step needs numba (pip install 'physhead-mi[bench]')") from e

from physhead_mi.sim.contacts import steep_move2
from physhead_mi.sim.step import SIN_POLY

__all__ = ["NumbaFrame"]

# flags (bit mask) of the declared terms
GRAVITY, DAMPING, DRAG, WIND, STRETCH, BENDING, SHAPE, COLLISION, BODY, FTL, LRA, SPHERE, DIRECT = (1 << k for k in range(13))


@njit(inline="always")
def _rsqrt(x):
    return 1.0 / math.sqrt(x)


_S0, _S1, _S2, _S3, _S4 = SIN_POLY


@njit(inline="always")
def _sin(x):
    """step._sin: reduction by 2π, then the odd polynomial step.SIN_POLY."""
    r = x - 2.0 * math.pi * np.rint(x * (0.5 / math.pi))
    r2 = r * r
    return r * ((((_S4 * r2 + _S3) * r2 + _S2) * r2 + _S1) * r2 + _S0)


@njit(inline="always")
def _to_head(T, x0, x1, x2):
    """R^T (x − t), T a row of the control table (R row-major, then t)."""
    a, b, c = x0 - T[9], x1 - T[10], x2 - T[11]
    return (T[0] * a + T[3] * b + T[6] * c, T[1] * a + T[4] * b + T[7] * c, T[2] * a + T[5] * b + T[8] * c)


@njit(inline="always")
def _to_world(T, q0, q1, q2):
    return (T[0] * q0 + T[1] * q1 + T[2] * q2 + T[9], T[3] * q0 + T[4] * q1 + T[5] * q2 + T[10],
            T[6] * q0 + T[7] * q1 + T[8] * q2 + T[11])


@njit(inline="always")
def _rescale(P, x, L):
    d0, d1, d2 = x[0] - P[0], x[1] - P[1], x[2] - P[2]
    s = L * _rsqrt(max(d0 * d0 + d1 * d1 + d2 * d2, 1e-24))
    x[0], x[1], x[2] = P[0] + d0 * s, P[1] + d1 * s, P[2] + d2 * s


@njit(inline="always")
def _on_sphere(q, n0, n1, n2, depth, P, L):
    """Closest point on {|y − P| = L} ∩ {n·y = n·q + depth}, in place on q (see step._on_sphere)."""
    u0, u1, u2 = q[0] - P[0], q[1] - P[1], q[2] - P[2]
    un = u0 * n0 + u1 * n1 + u2 * n2
    h = min(un + depth, L)
    t0, t1, t2 = u0 - n0 * un, u1 - n1 * un, u2 - n2 * un
    r2 = max(L * L - h * h, 0.0)
    radius = r2 * _rsqrt(max(r2, 1e-24))
    s = radius * _rsqrt(max(t0 * t0 + t1 * t1 + t2 * t2, 1e-24))
    q[0], q[1], q[2] = P[0] + n0 * h + t0 * s, P[1] + n1 * h + t1 * s, P[2] + n2 * h + t2 * s


@njit(inline="always")
def _grid_sample(grid, gi, gf, q0, q1, q2):
    """Trilinear distance and (unnormalised) gradient, exactly as step._grid_sample."""
    nx, ny, nz = gi[0], gi[1], gi[2]
    inv = 1.0 / gf[3]
    u0 = min(max((q0 - gf[0]) * inv, 0.0), nx - 1.000001)
    u1 = min(max((q1 - gf[1]) * inv, 0.0), ny - 1.000001)
    u2 = min(max((q2 - gf[2]) * inv, 0.0), nz - 1.000001)
    i0, i1, i2 = math.floor(u0), math.floor(u1), math.floor(u2)
    fx, fy, fz = u0 - i0, u1 - i1, u2 - i2
    a, b, e = int(i0), int(i1), int(i2)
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
    gx = gx0 + fz * (gx1 - gx0)
    return dist, gx, gy, gz


@njit(inline="always")
def _push(q, nrm, state, new_depth, n0, n1, n2, sphere, P, L):
    """step._push_out: move q out where new_depth > 0 (onto the length sphere if asked)."""
    if new_depth > 0.0:
        if sphere:
            _on_sphere(q, n0, n1, n2, new_depth, P, L)
        else:
            q[0] += n0 * new_depth
            q[1] += n1 * new_depth
            q[2] += n2 * new_depth
        nrm[0], nrm[1], nrm[2] = n0, n1, n2
        state[0] = 1.0           # hit
        state[1] = new_depth     # depth of the last contact


@njit(cache=True)  # a call, not inlined: inlined in its three call sites it tripled the compile time
def _contacts(x, xp, Tp, Tc, friction_pass, flags, sc, spheres, capsules, grid, gi, gf, body,
              sphere, P, L, q, nrm, state, tmp):
    """step._contacts on the point x (world, in place): head colliders, then the body plane."""
    th, mu = sc[0], sc[1]
    if flags & COLLISION:
        q[0], q[1], q[2] = _to_head(Tc, x[0], x[1], x[2])
        nrm[0] = nrm[1] = nrm[2] = 0.0
        state[0] = 0.0
        state[1] = 0.0
        for k in range(spheres.shape[0]):
            d0, d1, d2 = q[0] - spheres[k, 0], q[1] - spheres[k, 1], q[2] - spheres[k, 2]
            l2 = d0 * d0 + d1 * d1 + d2 * d2
            inv = _rsqrt(max(l2, 1e-24))
            _push(q, nrm, state, spheres[k, 3] + th - l2 * inv, d0 * inv, d1 * inv, d2 * inv, sphere, P, L)
        for k in range(capsules.shape[0]):
            a0, a1, a2 = capsules[k, 0], capsules[k, 1], capsules[k, 2]
            b0, b1, b2 = capsules[k, 3] - a0, capsules[k, 4] - a1, capsules[k, 5] - a2
            ab2 = max(b0 * b0 + b1 * b1 + b2 * b2, 1e-30)
            t = min(max(((q[0] - a0) * b0 + (q[1] - a1) * b1 + (q[2] - a2) * b2) * (1.0 / ab2), 0.0), 1.0)
            d0, d1, d2 = q[0] - (a0 + b0 * t), q[1] - (a1 + b1 * t), q[2] - (a2 + b2 * t)
            l2 = d0 * d0 + d1 * d1 + d2 * d2
            inv = _rsqrt(max(l2, 1e-24))
            _push(q, nrm, state, capsules[k, 6] + th - l2 * inv, d0 * inv, d1 * inv, d2 * inv, sphere, P, L)
        if gi[3]:
            dist, gx, gy, gz = _grid_sample(grid, gi, gf, q[0], q[1], q[2])
            inv = _rsqrt(max(gx * gx + gy * gy + gz * gz, 1e-24))
            _push(q, nrm, state, th - dist, gx * inv, gy * inv, gz * inv, sphere, P, L)
        if friction_pass and mu > 0.0 and state[0] > 0.0:
            h0, h1, h2 = _to_head(Tp, xp[0], xp[1], xp[2])
            d0, d1, d2 = q[0] - h0, q[1] - h1, q[2] - h2
            dn = d0 * nrm[0] + d1 * nrm[1] + d2 * nrm[2]
            t0, t1, t2 = d0 - nrm[0] * dn, d1 - nrm[1] * dn, d2 - nrm[2] * dn
            s = min(mu * state[1] * _rsqrt(max(t0 * t0 + t1 * t1 + t2 * t2, 1e-24)), 1.0)
            q[0] -= t0 * s
            q[1] -= t1 * s
            q[2] -= t2 * s
        x[0], x[1], x[2] = _to_world(Tc, q[0], q[1], q[2])
    if flags & BODY:
        n0, n1, n2, offset, bmu = body[0], body[1], body[2], body[3], body[4]
        depth = th + offset - (x[0] * n0 + x[1] * n1 + x[2] * n2)
        if depth > 0.0:
            x[0] += n0 * depth
            x[1] += n1 * depth
            x[2] += n2 * depth
            if friction_pass and bmu > 0.0:
                d0, d1, d2 = x[0] - xp[0], x[1] - xp[1], x[2] - xp[2]
                dn = d0 * n0 + d1 * n1 + d2 * n2
                t0, t1, t2 = d0 - n0 * dn, d1 - n1 * dn, d2 - n2 * dn
                s = min(bmu * depth * _rsqrt(max(t0 * t0 + t1 * t1 + t2 * t2, 1e-24)), 1.0)
                x[0] -= t0 * s
                x[1] -= t1 * s
                x[2] -= t2 * s


@njit(inline="always")
def _distance(p, i, j, rest, wi, wj, alpha, lam, k, xpbd, omega):
    """XPBD distance constraint (step._distance, over-relaxed by omega); lam[k] the multiplier when ``xpbd``."""
    if wi == 0.0 and wj == 0.0:  # both pinned: nothing moves
        return
    d0, d1, d2 = p[j, 0] - p[i, 0], p[j, 1] - p[i, 1], p[j, 2] - p[i, 2]
    l2 = d0 * d0 + d1 * d1 + d2 * d2
    inv = _rsqrt(max(l2, 1e-24))
    c = l2 * inv - rest
    wsum = wi + wj
    if not xpbd:
        dl = c * (-omega / wsum) if wsum > 0 else 0.0
    else:
        dl = (-c - alpha * lam[k]) * (omega / (wsum + alpha))
        lam[k] += dl
    s_i, s_j = wi * dl * inv, wj * dl * inv
    p[i, 0] -= d0 * s_i
    p[i, 1] -= d1 * s_i
    p[i, 2] -= d2 * s_i
    p[j, 0] += d0 * s_j
    p[j, 1] += d1 * s_j
    p[j, 2] += d2 * s_j


@njit(inline="always")
def _stretch_direct(p, seg, w, alpha, lam, xpbd, nrm, tri):
    """constraints.project_stretch_direct: the strand's segment constraints as one tridiagonal
    XPBD system (Thomas); ``nrm [n, 3]``, ``tri [5, n]`` (diagonal, off-diagonal, rhs, c', b') scratch."""
    n = p.shape[0]
    for j in range(n - 1):
        d0, d1, d2 = p[j + 1, 0] - p[j, 0], p[j + 1, 1] - p[j, 1], p[j + 1, 2] - p[j, 2]
        l2 = d0 * d0 + d1 * d1 + d2 * d2
        inv = _rsqrt(max(l2, 1e-24))
        nrm[j, 0], nrm[j, 1], nrm[j, 2] = d0 * inv, d1 * inv, d2 * inv
        r = seg[j] - l2 * inv - (alpha * lam[j] if xpbd else 0.0)
        wsum = w[j] + w[j + 1]
        tri[0, j] = wsum + alpha if wsum > 0 else 1.0
        tri[2, j] = r if wsum > 0 else 0.0
    for j in range(n - 2):
        tri[1, j] = -w[j + 1] * (nrm[j, 0] * nrm[j + 1, 0] + nrm[j, 1] * nrm[j + 1, 1] + nrm[j, 2] * nrm[j + 1, 2])
    for j in range(n - 1):  # forward elimination
        mm = tri[0, j] if j == 0 else tri[0, j] - tri[1, j - 1] * tri[3, j - 1]
        inv_m = 1.0 / mm
        tri[3, j] = tri[1, j] * inv_m if j < n - 2 else 0.0
        tri[4, j] = tri[2, j] * inv_m if j == 0 else (tri[2, j] - tri[1, j - 1] * tri[4, j - 1]) * inv_m
    for j in range(n - 3, -1, -1):  # back substitution (tri[4] becomes Δλ)
        tri[4, j] -= tri[3, j] * tri[4, j + 1]
    for j in range(n):
        if w[j] == 0.0:
            continue
        for a in range(3):
            dp = 0.0
            if j > 0:
                dp += nrm[j - 1, a] * tri[4, j - 1]
            if j < n - 1:
                dp -= nrm[j, a] * tri[4, j]
            p[j, a] += w[j] * dp
    if xpbd:
        for j in range(n - 1):
            lam[j] += tri[4, j]


@njit(parallel=True, fastmath=False, error_model="numpy", cache=True)
def _frame(x, v, rest, seg, bend, arc, w, colpin, rows, dt, substeps, iterations, flags, sc, gravity,
           shape_comp, modes, spheres, capsules, grid, gi, gf, body, p_all, ps_all, lam_all, scr_all, nrm_all,
           tri_all):
    """One frame of ``substeps`` substeps for every strand (in place on x, v [m, n, 3])."""
    m, n = x.shape[0], x.shape[1]
    h = dt / substeps
    inv_h = 1.0 / h
    # sc: thickness, friction, stretch compliance, bend compliance, damping rate, drag, wind coupling,
    #     turbulence, max speed, ftl damping, rounds, relaxation, squared steep move (m², 0: no check)
    s_comp, b_comp, rate, drag, kw, turb, vmax, ftl_d = sc[2], sc[3], sc[4], sc[5], sc[6], sc[7], sc[8], sc[9]
    rounds, omega, steep2 = int(sc[10]), sc[11], sc[12]
    contacts = (flags & (COLLISION | BODY)) != 0
    ftl = (flags & FTL) != 0
    xpbd_s = s_comp != 0.0
    for i in prange(m):
        p, ps, lam = p_all[i], ps_all[i], lam_all[i]
        scr = scr_all[i]  # per-strand scratch (no allocation inside the parallel loop)
        q, nrm, state, tmp, xnew, P, Ph = scr[0], scr[1], scr[2], scr[3], scr[4], scr[5], scr[6]
        for s in range(1, substeps + 1):
            Tp, Tc = rows[s - 1], rows[s]
            time = Tc[15]
            # ---- predict
            for j in range(n):
                if w[i, j] == 0.0:
                    p[j, 0], p[j, 1], p[j, 2] = _to_world(Tc, rest[i, j, 0], rest[i, j, 1], rest[i, j, 2])
                    continue
                x0, x1, x2 = x[i, j, 0], x[i, j, 1], x[i, j, 2]
                v0, v1, v2 = v[i, j, 0], v[i, j, 1], v[i, j, 2]
                if flags & GRAVITY:
                    v0, v1, v2 = v0 + h * gravity[0], v1 + h * gravity[1], v2 + h * gravity[2]
                if flags & DAMPING:
                    a0, a1, a2 = _to_head(Tp, x0, x1, x2)
                    b0, b1, b2 = _to_world(Tc, a0, a1, a2)
                    vh0, vh1, vh2 = (b0 - x0) * inv_h, (b1 - x1) * inv_h, (b2 - x2) * inv_h
                    e = math.exp(-rate * h)
                    v0, v1, v2 = vh0 + (v0 - vh0) * e, vh1 + (v1 - vh1) * e, vh2 + (v2 - vh2) * e
                k_air = (drag if flags & DRAG else 0.0) + (kw if flags & WIND else 0.0)
                if k_air > 0.0:
                    if flags & WIND:
                        a0, a1, a2 = Tc[12], Tc[13], Tc[14]
                        if turb > 0.0:
                            speed = math.sqrt(Tc[12] * Tc[12] + Tc[13] * Tc[13] + Tc[14] * Tc[14])
                            for k in range(modes.shape[0]):
                                sn = _sin(modes[k, 0] * x0 + modes[k, 1] * x1 + modes[k, 2] * x2
                                              + modes[k, 6] * time + modes[k, 7])
                                f = turb * speed * sn
                                a0, a1, a2 = a0 + modes[k, 3] * f, a1 + modes[k, 4] * f, a2 + modes[k, 5] * f
                        v0, v1, v2 = v0 + a0 * (h * kw), v1 + a1 * (h * kw), v2 + a2 * (h * kw)
                    f = 1.0 / (1.0 + h * k_air)
                    v0, v1, v2 = v0 * f, v1 * f, v2 * f
                p[j, 0], p[j, 1], p[j, 2] = x0 + v0 * h, x1 + v1 * h, x2 + v2 * h
            # ---- constraint sweeps (Gauss-Seidel; multipliers reset every substep)
            lam[:] = 0.0
            for it in range(iterations):
                last = it == iterations - 1
                if (flags & STRETCH) and (flags & DIRECT):
                    _stretch_direct(p, seg[i], w[i], s_comp / (h * h), lam[0], xpbd_s, nrm_all[i], tri_all[i])
                elif flags & STRETCH:
                    alpha = s_comp / (h * h)
                    for k in range(n - 1):  # step.stretch_order: even segments, then odd
                        j = 2 * k if 2 * k < n - 1 else 2 * (k - n // 2) + 1
                        _distance(p, j, j + 1, seg[i, j], w[i, j], w[i, j + 1], alpha, lam[0], j, xpbd_s, omega)
                if flags & BENDING:
                    alpha = b_comp / (h * h)
                    for colour in range(2):  # step.bend_order
                        for j in range(n - 2):
                            if (j // 2) % 2 == colour:
                                _distance(p, j, j + 2, bend[i, j], w[i, j], w[i, j + 2], alpha, lam[1], j, True, omega)
                if flags & SHAPE:
                    for j in range(n):
                        comp = shape_comp[j]
                        if not math.isfinite(comp) or colpin[j]:
                            continue
                        alpha = comp / (h * h)
                        wj = w[i, j]
                        g0, g1, g2 = _to_world(Tc, rest[i, j, 0], rest[i, j, 1], rest[i, j, 2])
                        cc = (p[j, 0] - g0, p[j, 1] - g1, p[j, 2] - g2)
                        f = 1.0 / (wj + alpha)
                        for a in range(3):
                            dl = (-cc[a] - lam[2 + a, j] * alpha) * f
                            lam[2 + a, j] += dl
                            p[j, a] += dl * wj
                if (flags & STRETCH) and (flags & LRA) and not ftl:
                    for j in range(1, n):
                        if colpin[j] or w[i, 0] != 0.0:
                            continue
                        d0, d1, d2 = p[j, 0] - p[0, 0], p[j, 1] - p[0, 1], p[j, 2] - p[0, 2]
                        l2 = d0 * d0 + d1 * d1 + d2 * d2
                        inv = _rsqrt(max(l2, 1e-24))
                        if l2 * inv > arc[i, j]:
                            f = arc[i, j] * inv
                            p[j, 0], p[j, 1], p[j, 2] = p[0, 0] + d0 * f, p[0, 1] + d1 * f, p[0, 2] + d2 * f
                if contacts and last and not ftl:
                    for j in range(n):
                        if colpin[j]:  # as step._sweep: every particle of a column not all pinned
                            continue
                        _contacts(p[j], x[i, j], Tp, Tc, True, flags, sc, spheres, capsules, grid, gi, gf,
                                  body, False, P, 0.0, q, nrm, state, tmp)
            # ---- follow-the-leader pass, contacts on the length sphere
            if ftl:
                ps[:, :] = p
                if contacts and w[i, 0] != 0.0:
                    for r in range(rounds):
                        _contacts(p[0], x[i, 0], Tp, Tc, r == 0, flags, sc, spheres, capsules, grid, gi, gf,
                                  body, False, P, 0.0, q, nrm, state, tmp)
                for j in range(1, n):
                    if colpin[j] or w[i, j] == 0.0:
                        continue
                    L = seg[i, j - 1]
                    P[0], P[1], P[2] = p[j - 1, 0], p[j - 1, 1], p[j - 1, 2]
                    xnew[0], xnew[1], xnew[2] = p[j, 0], p[j, 1], p[j, 2]
                    _rescale(P, xnew, L)
                    sphere = (flags & SPHERE) != 0 and (flags & COLLISION) != 0
                    if sphere:
                        Ph[0], Ph[1], Ph[2] = _to_head(Tc, P[0], P[1], P[2])
                    for r in range(rounds if contacts else 0):
                        # as step._ftl_contacts: the head colliders, back onto the sphere, then the
                        # body plane, back onto the sphere (a rescale of a point on it changes nothing)
                        if flags & COLLISION:
                            b0, b1, b2 = xnew[0], xnew[1], xnew[2]
                            _contacts(xnew, x[i, j], Tp, Tc, r == 0, flags & ~BODY, sc, spheres, capsules, grid,
                                      gi, gf, body, sphere, Ph, L, q, nrm, state, tmp)
                            _rescale(P, xnew, L)
                            m0, m1, m2 = xnew[0] - b0, xnew[1] - b1, xnew[2] - b2
                            if r == rounds - 1 and steep2 > 0.0 and m0 * m0 + m1 * m1 + m2 * m2 > steep2:
                                # step.STEEP_MOVE: a long last move checked once more
                                h0, h1, h2 = _to_head(Tc, xnew[0], xnew[1], xnew[2])
                                dist, gx, gy, gz = _grid_sample(grid, gi, gf, h0, h1, h2)
                                if dist < 0.0:
                                    f = L * _rsqrt(max(gx * gx + gy * gy + gz * gz, 1e-24))
                                    xnew[0], xnew[1], xnew[2] = _to_world(Tc, Ph[0] + gx * f, Ph[1] + gy * f,
                                                                          Ph[2] + gz * f)
                        if flags & BODY:
                            _contacts(xnew, x[i, j], Tp, Tc, r == 0, flags & ~COLLISION, sc, spheres, capsules,
                                      grid, gi, gf, body, sphere, Ph, L, q, nrm, state, tmp)
                            _rescale(P, xnew, L)
                    p[j, 0], p[j, 1], p[j, 2] = xnew[0], xnew[1], xnew[2]
            # ---- velocities (DFTL correction), speed clamp, x = p
            for j in range(n):
                v0 = (p[j, 0] - x[i, j, 0]) * inv_h
                v1 = (p[j, 1] - x[i, j, 1]) * inv_h
                v2 = (p[j, 2] - x[i, j, 2]) * inv_h
                if ftl and j + 1 < n and not colpin[j + 1] and not colpin[j]:
                    f = ftl_d * inv_h
                    v0 -= (p[j + 1, 0] - ps[j + 1, 0]) * f
                    v1 -= (p[j + 1, 1] - ps[j + 1, 1]) * f
                    v2 -= (p[j + 1, 2] - ps[j + 1, 2]) * f
                if vmax > 0.0:
                    l2 = v0 * v0 + v1 * v1 + v2 * v2
                    inv = _rsqrt(max(l2, 1e-24))
                    if l2 * inv > vmax:
                        f = vmax * inv
                        v0, v1, v2 = v0 * f, v1 * f, v2 * f
                v[i, j, 0], v[i, j, 1], v[i, j, 2] = v0, v1, v2
            for j in range(n):
                x[i, j, 0], x[i, j, 1], x[i, j, 2] = p[j, 0], p[j, 1], p[j, 2]


class NumbaFrame:
    """The frame of a :class:`~physhead_mi.sim.solver.SolverStrandXPBD` in Numba (float64).

    ``solver``: any backend (its model, assembled :class:`~physhead_mi.sim.step.FrameConfig` and
    colliders are read); ``colliders``: the :class:`~physhead_mi.sim.colliders.Colliders` the
    solver was built with (its SDF grid values).
    """

    def __init__(self, solver, colliders=None):
        cfg, model = solver.config, solver.model
        col = cfg.collision
        if col.every_iteration or col.linear_rounds:
            raise NotImplementedError("NumbaFrame: every_iteration / linear_rounds contacts are not ported")
        names = {"gravity": GRAVITY, "damping": DAMPING, "drag": DRAG, "wind": WIND, "stretch": STRETCH,
                 "bending": BENDING, "shape": SHAPE, "collision": COLLISION, "body": BODY}
        flags = 0
        for t in cfg.terms:
            flags |= names[t]
        has_head = "collision" in cfg.terms and bool(cfg.spheres or cfg.capsules or cfg.grid is not None)
        if "collision" in cfg.terms and not has_head:
            flags &= ~COLLISION
        if cfg.follow_the_leader:
            flags |= FTL
        if "stretch" in cfg.terms and cfg.stretch.direct:
            flags |= DIRECT
        if "stretch" in cfg.terms and cfg.stretch.lra:
            flags |= LRA
        if cfg.contact_on_sphere:
            flags |= SPHERE
        self.flags, self.cfg, self.model = flags, cfg, model
        m, n = model.strand_count, model.point_count
        self.rest = np.ascontiguousarray(model.rest, np.float64)
        self.seg = np.ascontiguousarray(model.seg_length, np.float64)
        self.bend = np.ascontiguousarray(model.bend_length if n > 2 else np.zeros((m, 1)), np.float64)
        self.arc = np.ascontiguousarray(model.arc_length, np.float64)
        self.w = np.ascontiguousarray(~model.pinned, np.float64)       # inverse mass 0 / 1
        self.colpin = np.ascontiguousarray(model.pinned.all(axis=0))   # whole column pinned
        def declared(name, value):  # an effect's parameter, 0 where it is not declared
            return float(value) if name in cfg.terms else 0.0

        self.sc = np.array([col.thickness, declared("collision", col.friction), cfg.stretch.compliance,
                            cfg.bending.compliance, declared("damping", cfg.damping.rate),
                            declared("drag", cfg.drag.coefficient), declared("wind", cfg.wind.coupling),
                            declared("wind", cfg.wind.turbulence), cfg.max_speed, cfg.ftl_damping, col.rounds,
                            cfg.relaxation, steep_move2(cfg)], np.float64)
        self.gravity = np.array(cfg.gravity.acceleration, np.float64)
        shape = list(cfg.shape_compliance) + [math.inf] * (n - len(cfg.shape_compliance))
        self.shape_comp = np.array(shape, np.float64)
        self.modes = np.array([[*k, *e, om, ph] for k, e, om, ph in cfg.turbulence_modes], np.float64).reshape(-1, 8)
        self.spheres = np.array([[*c, r] for c, r in cfg.spheres], np.float64).reshape(-1, 4)
        self.capsules = np.array([[*a, *b, r] for a, b, r in cfg.capsules], np.float64).reshape(-1, 7)
        if cfg.grid is not None:
            if colliders is None or colliders.grid is None:
                raise ValueError("NumbaFrame: the solver has an SDF collider: pass its colliders")
            origin, spacing, gshape = cfg.grid
            self.grid = np.ascontiguousarray(colliders.grid.values, np.float64)
            self.gi = np.array([*gshape, 1], np.int64)
            self.gf = np.array([*origin, spacing], np.float64)
        else:
            self.grid, self.gi, self.gf = np.zeros((2, 2, 2)), np.zeros(4, np.int64), np.ones(4)
        bp = cfg.body_plane
        self.body = np.array([*bp[0], bp[1], bp[2]] if bp else [0, 1, 0, -1e9, 0], np.float64)
        self._p = np.zeros((m, n, 3))
        self._ps = np.zeros((m, n, 3))
        self._lam = np.zeros((m, 5, n))   # stretch, bending, shape x / y / z multipliers
        self._scr = np.zeros((m, 7, 3))
        self._nrm = np.zeros((m, n, 3))   # direct stretch solve: segment directions, tridiagonal rows
        self._tri = np.zeros((m, 5, n))

    def state(self, positions=None, velocities=None):
        """``(x, v)`` ``[m, n, 3]`` float64 (default: the rest pose, at rest)."""
        x = np.array(self.model.rest if positions is None else positions, np.float64, order="C")
        v = np.zeros_like(x) if velocities is None else np.array(velocities, np.float64, order="C")
        return x, v

    def step(self, x, v, control, dt: float):
        """Advance ``(x, v)`` by one frame of ``dt`` s (in place; returned)."""
        rows = np.ascontiguousarray(control.rows(self.cfg.substeps, dt), np.float64)
        _frame(x, v, self.rest, self.seg, self.bend, self.arc, self.w, self.colpin, rows, float(dt),
               self.cfg.substeps, self.cfg.iterations, self.flags, self.sc, self.gravity, self.shape_comp,
               self.modes, self.spheres, self.capsules, self.grid, self.gi, self.gf, self.body,
               self._p, self._ps, self._lam, self._scr, self._nrm, self._tri)
        return x, v

    @staticmethod
    def threads() -> int:
        return numba.get_num_threads()
