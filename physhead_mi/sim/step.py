"""One simulation frame, written once for two array backends (Dr.Jit and NumPy).

The frame is ``substeps`` semi-implicit Euler steps, each followed by ``iterations`` sweeps of
XPBD constraint projection (Macklin et al. 2016) and a follow-the-leader pass, one strand per
thread: every function below works on *columns* — particle ``j`` of all strands at once — so
the particle loop is unrolled in Python and Dr.Jit traces a substep into one kernel (the
solver runs the substeps in a symbolic loop, :func:`_sweeps` the constraint sweeps in a nested
one via ``B.loop``; ``dr.freeze`` replays the frame). The same
code with the :class:`NumpyBackend` (float64) is the NumPy peer of the benchmark and the
reference the Dr.Jit kernel is tested against.

A vector is ``B.vec(x, y, z)``: ``mi.Vector3f`` in Dr.Jit, an array ``[3, m]`` in NumPy, so that
``float [m] * vector`` broadcasts in both. Transforms are ``(R, t)`` with ``R`` a 3×3 nested list
of scalars (width-1 arrays in Dr.Jit) and ``t`` a vector: ``world = R·head + t``.

Only the terms listed in ``FrameConfig.terms`` are traced: a scene without wind runs no wind code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# ---------------------------------------------------------------- backends


class NumpyBackend:
    """float64 NumPy; a vector is ``[3, m]``."""
    name = "numpy"

    @staticmethod
    def vec(x, y, z):
        # scalars become [3, 1] so that they broadcast against [3, m]
        return np.stack(np.broadcast_arrays(*(np.atleast_1d(np.asarray(c, float)) for c in (x, y, z))))

    dot = staticmethod(lambda a, b: (a * b).sum(axis=0))
    select = staticmethod(np.where)
    maximum = staticmethod(np.maximum)
    minimum = staticmethod(np.minimum)
    sqrt = staticmethod(np.sqrt)
    sin = staticmethod(np.sin)

    @staticmethod
    def rsqrt(x):
        return 1.0 / np.sqrt(x)

    @staticmethod
    def fma(a, b, c):
        return a * b + c

    @staticmethod
    def gather(values, index):
        return values[index]

    @staticmethod
    def gather_packet(values, index, size: int) -> list:
        """``size`` consecutive values from ``values[size·index]``: a list of ``size`` arrays."""
        return list(values.reshape(-1, size)[index].T)

    @staticmethod
    def to_int(x):
        return x.astype(np.int64)

    floor = staticmethod(np.floor)
    round = staticmethod(np.rint)

    @staticmethod
    def copy(x):
        return np.array(x, copy=True)

    @staticmethod
    def loop(count: int, state: tuple, body) -> tuple:
        """``state = body(*state)`` ``count`` times."""
        for _ in range(count):
            state = body(*state)
        return state

    @staticmethod
    def false_like(x):
        return np.zeros(np.shape(x), bool)

    @staticmethod
    def cond(mask, state: tuple, body) -> tuple:
        """``body(*state)`` where ``mask``, ``state`` elsewhere; nothing runs where no lane is set
        (Dr.Jit skips the body per packet of lanes)."""
        if not np.any(mask):
            return tuple(state)
        new = body(*state)
        return tuple(np.where(mask, a, b) for a, b in zip(new, state))


class DrJitBackend:
    """Dr.Jit (the current Mitsuba variant); a vector is ``mi.Vector3f``."""
    name = "drjit"

    def __init__(self):
        import drjit as dr
        import mitsuba as mi

        self.dr, self.mi = dr, mi
        self.select, self.maximum, self.minimum = dr.select, dr.maximum, dr.minimum
        self.sqrt, self.sin, self.floor, self.dot, self.round = dr.sqrt, dr.sin, dr.floor, dr.dot, dr.round
        # rsqrt: one approximate reciprocal square root + a Newton step on AVX-512 (relative
        # error 1.3e-7), where sqrt then a division cost ≈5× more (both unpipelined)
        self.rsqrt = dr.rsqrt
        # explicit fused multiply-adds: Dr.Jit's LLVM IR carries no contraction flags, so a·b + c
        # stays two instructions (and two roundings) unless written as one
        self.fma = dr.fma

    def vec(self, x, y, z):
        return self.mi.Vector3f(x, y, z)

    def gather(self, values, index):
        return self.dr.gather(self.mi.Float, values, index)

    def gather_packet(self, values, index, size: int) -> list:
        """One packet load of ``size`` consecutive floats per lane (``JitFlag.PacketOps``)."""
        out = self.dr.gather(self.mi.ArrayXf, values, index, shape=(size, self.dr.width(index)))
        return [out[k] for k in range(size)]

    def to_int(self, x):
        return self.mi.UInt32(x)

    @staticmethod
    def copy(x):
        return x

    def loop(self, count: int, state: tuple, body) -> tuple:
        """``state = body(*state)`` ``count`` times: unrolled up to ``UNROLL_LOOPS`` passes
        (``UNROLL_LOOPS_WIDE`` in a kernel traced for wide packets), else a symbolic
        ``dr.while_loop`` (the body traced once: the kernel does not grow with count)."""
        from ..llvm import native_packet_width, packet_width

        wide = (packet_width() or 0) > (native_packet_width() or 0)
        if count <= (UNROLL_LOOPS_WIDE if wide else UNROLL_LOOPS):
            for _ in range(count):
                state = body(*state)
            return state
        mi = self.mi

        def step(i, *rest):
            return (i + 1, *body(*rest))

        out = self.dr.while_loop(state=(mi.UInt32(0), *state), cond=lambda i, *rest: i < count, body=step)
        return tuple(out[1:])

    def false_like(self, x):
        return self.dr.zeros(self.mi.Bool, self.dr.width(x))

    def cond(self, mask, state: tuple, body) -> tuple:
        """``body(*state)`` where ``mask``, ``state`` elsewhere: a symbolic ``dr.if_stmt``, whose
        body the LLVM backend skips for a packet of lanes none of which is set."""
        return tuple(self.dr.if_stmt(args=tuple(state), cond=mask, true_fn=body,
                                     false_fn=lambda *a: tuple(a)))


#: Dr.Jit: loops of at most this many passes (constraint sweeps) are unrolled, longer ones
#: symbolic. In a kernel for wide packets (``SolverConfig.packet_width``, the 60k-strand frame)
#: up to ``UNROLL_LOOPS_WIDE``: the loop's state (positions and multipliers, several registers
#: each) no longer passes through memory at every sweep — 60k strands, 4 × 4: ≈36 → 34 ms a
#: frame, the first call ≈2 → 3 s.
UNROLL_LOOPS = 1
UNROLL_LOOPS_WIDE = 4


def _norm(B, v):
    return B.sqrt(B.dot(v, v))


def _norm_inv(B, v):
    """(|v|, 1/max(|v|, 1e-12)) from one reciprocal square root (no sqrt, no division)."""
    l2 = B.dot(v, v)
    inv = B.rsqrt(B.maximum(l2, 1e-24))
    return l2 * inv, inv


def _rot(B, R, v):
    return B.vec(*(B.fma(R[i][2], v[2], B.fma(R[i][1], v[1], R[i][0] * v[0])) for i in range(3)))


def _rot_t(B, R, v):
    return B.vec(*(B.fma(R[2][i], v[2], B.fma(R[1][i], v[1], R[0][i] * v[0])) for i in range(3)))


def to_world(B, T, q):
    return _rot(B, T[0], q) + T[1]


def to_head(B, T, x):
    return _rot_t(B, T[0], x - T[1])


def _is_const(w, value) -> bool:
    return isinstance(w, (int, float)) and w == value


# ---------------------------------------------------------------- static configuration


class TraceLog:
    """Names of the terms traced into a frame (shows the step holds only declared terms).

    A plain class on purpose: ``dr.freeze`` traverses dataclasses and lists in the closure and
    would re-record the frame every time this log grows; an opaque object is left alone.
    """

    def __init__(self):
        self.names: list[str] = []

    def append(self, name: str) -> None:
        self.names.append(name)

    def extend(self, names) -> None:
        self.names.extend(names)

    def __iter__(self):
        return iter(self.names)

    def __len__(self):
        return len(self.names)



@dataclass
class FrameConfig:
    """Everything static about a frame (Python scalars: baked into the traced kernel)."""
    n: int                       # particles per strand
    substeps: int
    iterations: int
    terms: tuple                 # declared terms, in execution order
    relaxation: float = 1.0      # over-relaxation ω of the distance constraints in the sweeps
    gravity: tuple = (0.0, -9.81, 0.0)
    stretch_compliance: float = 0.0
    lra: bool = True
    ftl: bool = True
    ftl_damping: float = 1.0
    ftl_contact_rounds: int = 2
    contact_every_iteration: bool = False
    sdf_linear_rounds: bool = False
    contact_on_sphere: bool = True  # FTL contacts projected onto the parent's length sphere
    bend_compliance: float = 1e-3
    shape_compliance: tuple = ()  # per column (inf = no attraction)
    damping_rate: float = 0.0
    drag: float = 0.0
    wind_coupling: float = 0.0
    turbulence: float = 0.0
    turbulence_modes: tuple = ()  # ((k [3], e [3], omega, phase), ...)
    thickness: float = 1e-3
    friction: float = 0.0
    spheres: tuple = ()           # ((center, radius), ...)
    capsules: tuple = ()          # ((a, b, radius), ...)
    grid: tuple | None = None     # (origin [3], spacing, shape [3])
    grid_packed: bool = True      # SDF values as grid_corners (8 per cell, one packet load)
    grid_lower_offset: int = 0    # where the cells' lower bounds start in the grid array
    contact_skip: bool = True     # FTL contact rounds only for packets that may have a contact
    body: tuple | None = None     # (normal [3], offset, friction)
    max_speed: float = 0.0
    trace_log: "TraceLog" = field(default_factory=lambda: TraceLog(), compare=False)


@dataclass
class Arrays:
    """Per-strand static arrays, by column (a PyTree for ``dr.freeze``).

    ``rest[j]`` vector (head frame, m); ``seg[j]`` rest length of segment j (m, j < n-1);
    ``bend[j]`` rest distance of particles j, j+2 (m); ``arc[j]`` rest arc length root → j (m);
    ``w[j]`` inverse mass: 0.0 / 1.0 when the whole column is pinned / free, else an array;
    ``grid`` the flat SDF values (or None).
    """
    rest: list
    seg: list
    bend: list
    arc: list
    w: list
    grid: object = None


# ---------------------------------------------------------------- velocity terms


def _air_velocity(B, cfg, x, wind, time):
    """Wind at ``x``: the mean wind (with gusts, from the control) plus divergence-free turbulence."""
    v = wind
    if cfg.turbulence > 0.0:
        speed = _norm(B, wind)
        for k, e, omega, phase in cfg.turbulence_modes:
            s = _sin(B, B.fma(k[2], x[2], B.fma(k[1], x[1], B.fma(k[0], x[0], omega * time + phase))))
            v = v + B.vec(e[0], e[1], e[2]) * (cfg.turbulence * speed * s)
    return v


#: odd polynomial r·P(r²) for sin on [−π, π] (least squares on Chebyshev nodes; error 6e-6)
_SIN_POLY = (9.99979111e-01, -1.66624009e-01, 8.30884741e-03, -1.92631310e-04, 2.14702990e-06)


def _sin(B, x):
    """sin x to 6e-6 in 8 operations (reduction by 2π, then :data:`_SIN_POLY`), where the
    library sine takes ≈30 (three per particle and substep with turbulence). Any periodic
    profile keeps the turbulence divergence free (its modes are transverse plane waves)."""
    r = B.fma(B.round(x * (0.5 / math.pi)), -2.0 * math.pi, x)
    r2 = r * r
    c = _SIN_POLY
    return r * B.fma(B.fma(B.fma(B.fma(c[4], r2, c[3]), r2, c[2]), r2, c[1]), r2, c[0])


def _head_velocity_map(B, Tp, Tc, h):
    """``(A, c)``: the velocity the head's motion from Tp to Tc over h gives the point x of the
    world, ``A·x + c`` — ((to_world(Tc, to_head(Tp, x)) − x) / h as one affine map: with
    M = R_c R_pᵀ, A = (M − I) / h, c = (t_c − M t_p) / h; uniform, once per substep)."""
    (Rp, tp), (Rc, tc) = Tp, Tc
    M = [[B.fma(Rc[i][2], Rp[k][2], B.fma(Rc[i][1], Rp[k][1], Rc[i][0] * Rp[k][0])) for k in range(3)]
         for i in range(3)]
    Mt = _rot(B, M, tp)
    inv_h = 1.0 / h
    A = [[(M[i][k] - (1.0 if i == k else 0.0)) * inv_h for k in range(3)] for i in range(3)]
    return A, (tc - Mt) * inv_h


def _predict_velocity(B, cfg, arr, j, x, v, wind, time, h, head_motion):
    """Velocity of free particle ``j`` after the explicit forces and the implicit drag
    (``head_motion``: :func:`_head_velocity_map` of the substep, with damping)."""
    t = cfg.terms
    if "gravity" in t:
        cfg.trace_log.append("gravity")
        v = v + B.vec(*[h * g for g in cfg.gravity])
    if "damping" in t:  # relative to the head's own velocity at x: rigid motion is not damped
        cfg.trace_log.append("damping")
        A, c = head_motion
        v_head = _rot(B, A, x) + c
        v = v_head + (v - v_head) * math.exp(-cfg.damping_rate * h)
    k_air = (cfg.drag if "drag" in t else 0.0) + (cfg.wind_coupling if "wind" in t else 0.0)
    if k_air > 0.0:  # implicit: v' = (v + h·k_w·v_air) / (1 + h·(k_w + k_d)), stable for any h
        if "drag" in t:
            cfg.trace_log.append("drag")
        if "wind" in t:
            cfg.trace_log.append("wind")
            v = v + _air_velocity(B, cfg, x, wind, time) * (h * cfg.wind_coupling)
        v = v * (1.0 / (1.0 + h * k_air))
    return v


# ---------------------------------------------------------------- constraints


def _distance(B, p, i, j, rest, wi, wj, alpha, lam, omega=1.0):
    """XPBD distance constraint |p_j − p_i| = rest; returns the updated multiplier.

    ``omega``: successive over-relaxation — the multiplier's step (and the positions') times ω,
    so that the fixed point (C + α̃λ = 0) is unchanged and a sweep moves further towards it."""
    if _is_const(wi, 0.0) and _is_const(wj, 0.0):
        return lam
    d = p[j] - p[i]
    length, inv = _norm_inv(B, d)
    c = length - rest
    wsum = wi + wj
    # divisions by Python constants become multiplications (a vector division is unpipelined)
    if lam is None:  # compliance 0: plain PBD projection, no multiplier needed
        dl = c * (-omega / wsum) if isinstance(wsum, float) else \
            B.select(wsum > 0, c * -omega / B.maximum(wsum, 1e-30), 0.0)
    else:
        denom = wsum + alpha
        dl = (-c - alpha * lam) * (omega / denom) if isinstance(denom, float) else (-c - alpha * lam) * omega / denom
        lam = lam + dl
    n = d * inv
    if not _is_const(wi, 0.0):
        p[i] = p[i] - n * (wi * dl)
    if not _is_const(wj, 0.0):
        p[j] = p[j] + n * (wj * dl)
    return lam


def stretch_order(n: int) -> list:
    """Order of the n − 1 segment constraints in a sweep: even segments, then odd ones (two
    colours: the constraints of a colour share no particle). Each colour is a set of independent
    projections, so the CPU overlaps them; root → tip order made one dependency chain of the whole
    strand (a frame of 60k strands: 53.6 → 48.8 ms with bending coloured too). For a chain both
    orders are consistent orderings, with the same asymptotic Gauss-Seidel rate (Young) in the
    linear case; every physics test holds unchanged."""
    return list(range(0, n - 1, 2)) + list(range(1, n - 1, 2))


def bend_order(n: int) -> list:
    """Order of the n − 2 bending constraints (particles j, j + 2) in a sweep, two colours:
    ⌊j / 2⌋ even, then odd (constraints j, j + 1 share no particle, nor do j, j + 4)."""
    return [j for j in range(n - 2) if (j // 2) % 2 == 0] + [j for j in range(n - 2) if (j // 2) % 2 == 1]


def _project_stretch(B, cfg, arr, p, lam, h):
    cfg.trace_log.append("stretch")
    alpha = cfg.stretch_compliance / (h * h)
    for j in stretch_order(cfg.n):
        lam[j] = _distance(B, p, j, j + 1, arr.seg[j], arr.w[j], arr.w[j + 1], alpha, lam[j], cfg.relaxation)


def _project_lra(B, cfg, arr, p):
    """Long-range attachment: |p_j − p_0| ≤ arc_j (only where the root is pinned)."""
    cfg.trace_log.append("lra")
    root_pinned = arr.w[0]
    for j in range(1, cfg.n):
        if _is_const(arr.w[j], 0.0) or _is_const(root_pinned, 1.0):
            continue
        d = p[j] - p[0]
        length, inv = _norm_inv(B, d)
        too_far = length > arr.arc[j]
        if not _is_const(root_pinned, 0.0):
            too_far = too_far & (root_pinned == 0)
        p[j] = B.select(too_far, p[0] + d * (arr.arc[j] * inv), p[j])


def _project_bending(B, cfg, arr, p, lam, h):
    cfg.trace_log.append("bending")
    alpha = cfg.bend_compliance / (h * h)
    for j in bend_order(cfg.n):
        lam[j] = _distance(B, p, j, j + 2, arr.bend[j], arr.w[j], arr.w[j + 2], alpha, lam[j], cfg.relaxation)


def _shape_targets(B, cfg, arr, Tc) -> list:
    """Rest positions carried by the head (world) of the particles the shape term attracts:
    fixed within a substep, so computed once, outside the constraint-sweep loop."""
    return [to_world(B, Tc, arr.rest[j]) if math.isfinite(comp) and not _is_const(arr.w[j], 0.0) else None
            for j, comp in enumerate(cfg.shape_compliance)]


def _project_shape(B, cfg, arr, p, lam, targets, h):
    """Attraction of particle j to ``targets[j]`` (:func:`_shape_targets`; vector XPBD)."""
    cfg.trace_log.append("shape")
    for j, comp in enumerate(cfg.shape_compliance):
        if targets[j] is None:
            continue
        alpha = comp / (h * h)
        c = p[j] - targets[j]
        dl = (c * -1.0 - lam[j] * alpha) * (1.0 / (arr.w[j] + alpha))
        lam[j] = lam[j] + dl
        p[j] = p[j] + dl * arr.w[j]


def _on_sphere(B, q, n, depth, sphere):
    """Closest point to q on the circle {|y − P| = L} ∩ {n·y = n·q + depth} (unit n).

    The contact surface linearised at q (its tangent plane, moved out by ``depth``) meets the
    sphere of the segment's length around the parent P: one projection resolves a planar
    contact with the segment length exact, where push-out then rescale (the length undoing part
    of the push) needed several rounds. Out of reach (the plane above the sphere): P + L·n.
    """
    P, L = sphere
    u = q - P
    un = B.dot(u, n)
    h = B.minimum(un + depth, L)            # height of the plane above the parent, ≤ L
    ut = u - n * un                          # tangential part of the segment
    r2 = B.maximum(L * L - h * h, 0.0)
    radius = r2 * B.rsqrt(B.maximum(r2, 1e-24))
    return P + n * h + ut * (radius * B.rsqrt(B.maximum(B.dot(ut, ut), 1e-24)))


def _push_out(B, q, normal, depth, hit, new_depth, new_normal, sphere=None):
    """Move point q out by new_depth along new_normal where positive; track the contact.

    With ``sphere = (parent, L)`` the point is moved onto that sphere instead (:func:`_on_sphere`).
    """
    inside = new_depth > 0.0
    moved = q + new_normal * new_depth if sphere is None else _on_sphere(B, q, new_normal, new_depth, sphere)
    q = B.select(inside, moved, q)
    hit = inside if hit is None else (hit | inside)
    depth = B.select(inside, new_depth, depth)
    normal = B.select(inside, new_normal, normal)
    return q, normal, depth, hit


def grid_corners(values: np.ndarray) -> np.ndarray:
    """SDF nodes ``[nx, ny, nz]`` → per cell its 8 corners ``[nx·ny·nz, 8]`` (corner a·4 + b·2 + e
    at node offset (a, b, e)), flat: one packet load per sample instead of 8 gathers. The last
    layer of cells on each axis (never sampled: clamping keeps i < n − 1) repeats its nodes."""
    v = np.asarray(values)
    pad = np.pad(v, ((0, 1), (0, 1), (0, 1)), mode="edge")
    nx, ny, nz = v.shape
    corners = [pad[a:a + nx, b:b + ny, e:e + nz] for a in (0, 1) for b in (0, 1) for e in (0, 1)]
    return np.stack(corners, axis=-1).reshape(-1)


def grid_lower_bounds(values: np.ndarray) -> np.ndarray:
    """Per cell ``[nx·ny·nz]`` the smallest of its 8 corner values: the trilinear interpolant is a
    convex combination of the corners, so no point of the cell has a smaller signed distance — the
    follow-the-leader pass skips the contact work of a packet whose cells all lie farther away than
    the contact thickness (:func:`_contact_mask`), with unchanged results."""
    return grid_corners(values).reshape(-1, 8).min(axis=1)


def grid_array(values: np.ndarray, packed: bool) -> np.ndarray:
    """The flat SDF array the step reads: the cells' corners (:func:`grid_corners`; ``packed``) or
    the nodes, then the cells' lower bounds (:func:`grid_lower_bounds`) at ``grid_lower_offset``."""
    v = np.asarray(values)
    main = grid_corners(v) if packed else v.reshape(-1)
    return np.concatenate([main, grid_lower_bounds(v)])


def _grid_cell(B, cfg, q):
    """(flat cell index, fractions [3]) of head-frame point q in the SDF grid (clamped to it)."""
    origin, spacing, shape = cfg.grid
    u = [B.minimum(B.maximum((q[a] - origin[a]) * (1.0 / spacing), 0.0), shape[a] - 1.000001) for a in range(3)]
    i0 = [B.floor(u[a]) for a in range(3)]
    f = [u[a] - i0[a] for a in range(3)]
    ii = [B.to_int(i0[a]) for a in range(3)]
    base = ii[0] * (shape[1] * shape[2]) + ii[1] * shape[2] + ii[2]
    return base, f


def _grid_sample(B, cfg, values, q, cell=None):
    """Trilinear SDF value and gradient at head-frame point q (clamped to the grid).

    ``values``: :func:`grid_array` — the packed corners of :func:`grid_corners` (``cfg.grid_packed``)
    or the nodes ``[nx·ny·nz]`` (8 gathers: grids too large to store 8× over). ``cell``: q's
    :func:`_grid_cell`, when already computed."""
    origin, spacing, shape = cfg.grid
    base, f = _grid_cell(B, cfg, q) if cell is None else cell
    sy, sx = shape[2], shape[1] * shape[2]
    if cfg.grid_packed:
        corner = B.gather_packet(values, base, 8)
        c = {(a, b, e): corner[4 * a + 2 * b + e] for a in (0, 1) for b in (0, 1) for e in (0, 1)}
    else:
        c = {(a, b, e): B.gather(values, base + (a * sx + b * sy + e)) for a in (0, 1) for b in (0, 1) for e in (0, 1)}
    fx, fy, fz = f
    # lerp(a, b, t) = a + t·(b − a): one FMA, and the differences are the gradient's terms
    dx = {(b, e): c[1, b, e] - c[0, b, e] for b in (0, 1) for e in (0, 1)}
    cx = {(b, e): B.fma(fx, dx[b, e], c[0, b, e]) for b in (0, 1) for e in (0, 1)}
    dy = [cx[1, e] - cx[0, e] for e in (0, 1)]
    cxy = [B.fma(fy, dy[e], cx[0, e]) for e in (0, 1)]
    gz = cxy[1] - cxy[0]
    dist = B.fma(fz, gz, cxy[0])
    gy = B.fma(fz, dy[1] - dy[0], dy[0])
    gxe = [B.fma(fy, dx[1, e] - dx[0, e], dx[0, e]) for e in (0, 1)]
    gx = B.fma(fz, gxe[1] - gxe[0], gxe[0])
    return dist, B.vec(gx, gy, gz)


def _head_contacts(B, cfg, arr, q, x_prev, Tp, friction_pass, lin=None, sphere=None, cell=None):
    """Head-frame point ``q`` pushed out of every head collider; Coulomb friction if asked.
    Returns ``(q, hit)`` (``hit``: a contact was found).

    ``x_prev`` is the particle's world position at the start of the substep (friction acts on the
    motion relative to the head over the substep, so it is carried to the head frame of ``Tp``).
    ``lin``: a dict; empty, it receives the SDF sample (point, distance, normal) taken here;
    filled, the SDF is not sampled again but linearised about that sample (d ≈ d₀ + n₀·(q − q₀):
    one SDF load saved per later round). ``sphere = (parent, L)`` in the head frame: contacts land
    on that length sphere. ``cell``: q's :func:`_grid_cell`, when already computed.
    """
    hit, normal, depth = None, B.vec(0.0, 0.0, 0.0), 0.0 * q[0]
    th = cfg.thickness
    for c, r in cfg.spheres:
        d = q - B.vec(*c)
        dist, inv = _norm_inv(B, d)
        q, normal, depth, hit = _push_out(B, q, normal, depth, hit, r + th - dist, d * inv, sphere)
    for a, b, r in cfg.capsules:
        ab = tuple(float(bi - ai) for ai, bi in zip(a, b))  # Python floats: literals in the kernel
        ab2 = max(sum(c * c for c in ab), 1e-30)
        t = B.minimum(B.maximum(B.dot(q - B.vec(*a), B.vec(*ab)) * (1.0 / ab2), 0.0), 1.0)
        d = q - (B.vec(*a) + B.vec(*ab) * t)
        dist, inv = _norm_inv(B, d)
        q, normal, depth, hit = _push_out(B, q, normal, depth, hit, r + th - dist, d * inv, sphere)
    if cfg.grid is not None:
        if lin:
            g = lin["g"]
            dist = lin["d"] + B.dot(g, q - lin["q"])
        else:
            dist, g = _grid_sample(B, cfg, arr.grid, q, cell)
            g = g * _norm_inv(B, g)[1]
            if lin is not None:
                lin.update(q=q, d=dist, g=g)
        q, normal, depth, hit = _push_out(B, q, normal, depth, hit, th - dist, g, sphere)
    if friction_pass and cfg.friction > 0.0:
        disp = q - to_head(B, Tp, x_prev)
        tang = disp - normal * B.dot(disp, normal)
        scale = B.minimum(cfg.friction * depth * _norm_inv(B, tang)[1], 1.0)
        q = B.select(hit, q - tang * scale, q)
    return q, hit


def _collide_head(B, cfg, arr, x, x_prev, Tp, Tc, friction_pass, lin=None, sphere=None):
    """World point ``x`` pushed out of every head collider (:func:`_head_contacts` in the head
    frame of ``Tc``)."""
    q, _ = _head_contacts(B, cfg, arr, to_head(B, Tc, x), x_prev, Tp, friction_pass, lin, sphere)
    return to_world(B, Tc, q)


def _body_plane(B, cfg, T=None):
    """The body half-space ``(n, offset, friction)``, n·x ≥ offset: in the world, or in the head
    frame of ``T`` (n' = Rᵀn, offset' = offset − n·t: uniform values, once per substep)."""
    nrm, offset, mu = cfg.body
    if T is None:
        return B.vec(*nrm), offset, mu
    R, t = T
    n = B.vec(*nrm)
    return _rot_t(B, R, n), offset - B.dot(n, t), mu


def _collide_body(B, cfg, x, x_prev, friction_pass, plane=None):
    """Point ``x`` pushed above the body plane, with friction if asked; returns ``(x, inside)``.

    ``plane``: :func:`_body_plane` (default: the world frame); ``x_prev`` in the same frame."""
    n, offset, mu = _body_plane(B, cfg) if plane is None else plane
    depth = cfg.thickness + offset - B.dot(x, n)
    inside = depth > 0.0
    # a plane: push-out then the rescale converge in the rounds (a projection onto the length
    # sphere here cost 6 % more kernel and changed no shipped-scene number)
    q = B.select(inside, x + n * depth, x)
    if friction_pass and mu > 0.0:
        disp = q - x_prev
        tang = disp - n * B.dot(disp, n)
        scale = B.minimum(mu * depth * _norm_inv(B, tang)[1], 1.0)
        q = B.select(inside, q - tang * scale, q)
    return q, inside


def _contacts(B, cfg, arr, x, x_prev, Tp, Tc, friction_pass, lin=None, sphere=None):
    """Contacts of point x (world): head colliders, then the body plane (the constraint sweeps
    and a free first particle; the follow-the-leader pass uses :func:`_ftl_contacts`)."""
    if _has_head_colliders(cfg):
        cfg.trace_log.append("collision")
        x = _collide_head(B, cfg, arr, x, x_prev, Tp, Tc, friction_pass, lin, sphere)
    if "body" in cfg.terms:
        cfg.trace_log.append("body")
        x = _collide_body(B, cfg, x, x_prev, friction_pass)[0]
    return x


def _has_head_colliders(cfg) -> bool:
    return "collision" in cfg.terms and bool(cfg.spheres or cfg.capsules or cfg.grid is not None)


#: follow-the-leader contacts: a last contact round's move longer than this many SDF cells is
#: checked once more (:func:`_ftl_contacts`); 0 turns the check off
STEEP_MOVE = 0.5


def steep_move2(cfg) -> float:
    """The squared move (m²) beyond which a last contact round is checked once more
    (:data:`STEEP_MOVE` SDF cells), or 0.0 where there is no such check: it needs the SDF grid
    and contacts projected onto the length sphere. Read at trace time (the ports read it too)."""
    on = cfg.grid is not None and cfg.contact_on_sphere and _has_head_colliders(cfg) and STEEP_MOVE > 0.0
    return float((STEEP_MOVE * cfg.grid[1]) ** 2) if on else 0.0

#: margin (m) on the cells' lower bounds in :func:`_contact_mask`: the float32 rounding of a
#: trilinear interpolation of values below 1 m stays orders of magnitude below it
LOWER_BOUND_MARGIN = 1e-6


def _contact_mask(B, cfg, arr, q):
    """``(mask, cell)``: the lanes whose head-frame point ``q`` may touch a head collider (None:
    every lane) — its SDF cell's lower bound (:func:`grid_lower_bounds`) within the contact
    thickness — and q's :func:`_grid_cell`. Spheres and capsules (cheap, and no bound is kept for
    them) and linearised rounds (whose first sample must reach the later rounds) turn the test
    off, as does ``contact_skip = False``."""
    if not cfg.contact_skip or cfg.spheres or cfg.capsules or cfg.sdf_linear_rounds:
        return None, None
    cell = _grid_cell(B, cfg, q)
    lower = B.gather(arr.grid, cell[0] + cfg.grid_lower_offset)
    return lower < cfg.thickness + LOWER_BOUND_MARGIN, cell


def _ftl_contacts(B, cfg, arr, q, parent, L, x_prev, Tp, Tc, body, reach=None):
    """The contact rounds of one particle of the follow-the-leader pass (head frame of Tc).

    ``q`` (on the length sphere ``(parent, L)``) is pushed out of the head colliders — to the
    closest point of the sphere inside the contact plane (:func:`_on_sphere`; ``contact_on_sphere``)
    — and above the body plane ``body`` (:func:`_body_plane` in the head frame), with friction in
    the first round, and put back onto the sphere where it left it; ``ftl_contact_rounds`` times.
    The head colliders and the body plane are each a conditional (``B.cond``) over the lanes that
    may have a contact: in the first round those whose SDF cell lies within the contact thickness
    (:func:`_contact_mask`), in a later one those that had a head contact in the round before (the
    others have not moved); the body over the lanes below its plane, inside one over the strands
    that can reach it at all (``reach``, :func:`_follow_the_leader`). Dr.Jit skips a conditional
    for a packet of strands (16 at the native width) none of which needs it; the results are those
    of every round on every lane (to rounding). A last round that moved the particle more than
    ``STEEP_MOVE`` SDF cells — a plane used far from its sample, as when a segment points into the
    surface — samples the SDF once more (a conditional too), and a particle still inside the
    surface goes straight out from its parent along the SDF normal there.
    """
    heads = _has_head_colliders(cfg)
    sphere = (parent, L) if cfg.contact_on_sphere and heads else None
    lin = {} if cfg.sdf_linear_rounds else None  # later rounds reuse the first SDF sample
    mask, cell = _contact_mask(B, cfg, arr, q) if heads else (None, None)
    # the last round's move longer than STEEP_MOVE SDF cells: its contact plane was used far from
    # its sample (a segment pointing into the surface), so the point is checked once more
    steep2 = steep_move2(cfg)
    last = cfg.ftl_contact_rounds - 1

    def recheck(q_):
        # still inside the surface: the point straight out from the parent along the SDF normal
        # there (outside wherever the parent is and the surface is flat over the segment)
        cfg.trace_log.append("collision")
        dist, g = _grid_sample(B, cfg, arr.grid, q_)
        return (B.select(dist < 0.0, parent + g * (L * _norm_inv(B, g)[1]), q_),)

    hit = None
    for r in range(cfg.ftl_contact_rounds):
        if heads:
            def head_round(q_, hit_, r=r):
                cfg.trace_log.append("collision")
                q0 = q_
                q_, h = _head_contacts(B, cfg, arr, q_, x_prev, Tp, r == 0, lin, sphere,
                                       cell if r == 0 else None)
                # on the length sphere already, unless friction moved it (or push-out was asked)
                if sphere is None or (r == 0 and cfg.friction > 0.0):
                    q_ = _rescale(B, parent, q_, L)
                if steep2 > 0.0 and r == last:
                    dq = q_ - q0
                    far = B.dot(dq, dq) > steep2  # (no contact: no move)
                    q_, = B.cond(far, (q_,), recheck)
                return q_, h

            if mask is None:  # every lane, every round
                q, hit = head_round(q, hit)
            else:
                q, hit = B.cond(mask, (q, B.false_like(q[0]) if hit is None else hit), head_round)
                mask = hit
        if body is not None:
            n, offset, mu = body

            def body_round(q_, r=r):
                cfg.trace_log.append("body")
                xp = to_head(B, Tc, x_prev) if r == 0 and mu > 0.0 else None
                return (_rescale(B, parent, _collide_body(B, cfg, q_, xp, r == 0, body)[0], L),)

            def body_test(q_, moved_, body_round=body_round):
                below = cfg.thickness + offset - B.dot(q_, n) > 0.0
                q_, = B.cond(below, (q_,), body_round)
                return q_, below

            if reach is None:  # contact_skip off: every lane, every round
                q, = body_round(q)
            else:
                q, moved = B.cond(reach, (q, B.false_like(q[0])), body_test)
                if mask is not None:  # the next round also where the body moved the point
                    mask = mask | moved
    return q


def _follow_the_leader(B, cfg, arr, p, xs, Tp, Tc):
    """Final root → tip pass: each particle at exactly its rest distance from its parent.

    Contacts are resolved per particle inside the pass (:func:`_ftl_contacts`, in the head frame
    of Tc: every particle is carried there once and back once), ``ftl_contact_rounds`` times:
    sample the colliders, move the particle to the closest point of its parent's length sphere
    inside the contact plane (:func:`_on_sphere`; ``contact_on_sphere``), friction, back onto the
    sphere — segment lengths stay exact and a second round corrects the surface's curvature
    (Müller et al. 2012; the DFTL velocity correction is applied in :func:`substep`). Measured on
    the shipped scenes: 2 rounds leave no penetration, where 3 rounds of push-out along the
    normal then rescale (which undoes part of the push) left up to 1.5 mm.
    """
    cfg.trace_log.append("ftl")
    contacts = _has_head_colliders(cfg) or "body" in cfg.terms
    if contacts and not _is_const(arr.w[0], 0.0):  # a free first particle (a strand not pinned)
        new = p[0]
        for r in range(cfg.ftl_contact_rounds):  # no parent: push-out rounds (curved surfaces)
            new = _contacts(B, cfg, arr, new, xs[0], Tp, Tc, r == 0)
        p[0] = new if _is_const(arr.w[0], 1.0) else B.select(arr.w[0] == 0, p[0], new)
    if not contacts:
        for j in range(1, cfg.n):
            if not _is_const(arr.w[j], 0.0):
                new = _rescale(B, p[j - 1], p[j], arr.seg[j - 1])
                p[j] = new if _is_const(arr.w[j], 1.0) else B.select(arr.w[j] == 0, p[j], new)
        return
    body = _body_plane(B, cfg, Tc) if "body" in cfg.terms else None
    parent = to_head(B, Tc, p[0])
    reach = None
    if body is not None and cfg.contact_skip:
        # every candidate lies on its parent's length sphere, so within the rest arc length of the
        # root: a strand whose root is farther from the body plane than that never touches it
        n, offset, _ = body
        # (the rest length as the sum of the segments': the arc lengths stay unloaded, and float32
        # rounding of the sum, ≈1e-8 m, is far inside the margin)
        length = sum(arr.seg[1:], arr.seg[0]) if cfg.n > 1 else 0.0
        reach = B.dot(parent, n) - offset - length < cfg.thickness + LOWER_BOUND_MARGIN
    for j in range(1, cfg.n):
        q = to_head(B, Tc, p[j])
        if _is_const(arr.w[j], 0.0):
            parent = q
            continue
        L = arr.seg[j - 1]
        new = _ftl_contacts(B, cfg, arr, _rescale(B, parent, q, L), parent, L, xs[j], Tp, Tc, body, reach)
        if _is_const(arr.w[j], 1.0):
            p[j], parent = to_world(B, Tc, new), new
        else:
            pinned = arr.w[j] == 0
            p[j], parent = B.select(pinned, p[j], to_world(B, Tc, new)), B.select(pinned, q, new)


def _rescale(B, parent, x, L):
    d = x - parent
    return parent + d * (L * _norm_inv(B, d)[1])


# ---------------------------------------------------------------- the frame


def _predict(B, cfg, arr, xs, vs, Tp, Tc, wind, time, h):
    """Predicted positions ``p`` and velocities after the forces; pinned particles on the head."""
    p, new_v = list(xs), list(vs)
    head_motion = _head_velocity_map(B, Tp, Tc, h) if "damping" in cfg.terms else None
    for j in range(cfg.n):
        target = None if _is_const(arr.w[j], 1.0) else to_world(B, Tc, arr.rest[j])  # pinned
        if _is_const(arr.w[j], 0.0):
            p[j] = target
            continue
        new_v[j] = _predict_velocity(B, cfg, arr, j, xs[j], vs[j], wind, time, h, head_motion)
        p[j] = xs[j] + new_v[j] * h
        if target is not None:
            p[j] = B.select(arr.w[j] == 0, target, p[j])
    return p, new_v


def _sweep(B, cfg, arr, p, lam_s, lam_b, lam_g, xs, Tp, Tc, h, ftl: bool, last: bool, targets=None):
    """One Gauss-Seidel sweep over the declared constraints (in place on p and the multipliers)."""
    t = cfg.terms
    if "stretch" in t:
        _project_stretch(B, cfg, arr, p, lam_s, h)
    if "bending" in t:
        _project_bending(B, cfg, arr, p, lam_b, h)
    if "shape" in t:
        _project_shape(B, cfg, arr, p, lam_g, targets, h)
    if "stretch" in t and cfg.lra and not ftl:  # the FTL pass implies the LRA bound
        _project_lra(B, cfg, arr, p)
    # contacts in every sweep, or only where nothing resolves them later: the last sweep
    # without a follow-the-leader pass (that pass resolves every particle's contacts)
    contacts = _has_head_colliders(cfg) or "body" in t
    if contacts and (cfg.contact_every_iteration or (last and not ftl)):
        for j in range(cfg.n):
            if not _is_const(arr.w[j], 0.0):
                p[j] = _contacts(B, cfg, arr, p[j], xs[j], Tp, Tc, last and not ftl)


def _sweeps(B, cfg, arr, p, xs, Tp, Tc, h, ftl: bool):
    """``cfg.iterations`` Gauss-Seidel sweeps over the declared constraints (in place on p).

    The sweeps that are alike run in ``B.loop`` (a symbolic loop in Dr.Jit: one sweep traced
    whatever the iteration count, so the kernel and its compile time do not grow with it); a
    last sweep that differs (its contacts with friction, without a follow-the-leader pass) is
    traced after the loop.
    """
    n = cfg.n
    zero = 0.0 * xs[0][0]
    # multipliers: None for compliance 0 (plain PBD) — kept out of the loop state
    lam_s = [None if cfg.stretch_compliance == 0.0 else zero for _ in range(n - 1)]
    lam_b = [zero for _ in range(max(n - 2, 0))]
    lam_g = [B.vec(zero, zero, zero) for _ in range(len(cfg.shape_compliance))]
    contacts = _has_head_colliders(cfg) or "body" in cfg.terms
    peel = contacts and not ftl  # the last sweep differs: its contacts apply friction
    looped = cfg.iterations - 1 if peel else cfg.iterations
    live = [j for j in range(n - 1) if lam_s[j] is not None]
    targets = _shape_targets(B, cfg, arr, Tc) if "shape" in cfg.terms else None

    def body(p_, ls, lb, lg):
        p_, lb, lg = list(p_), list(lb), list(lg)
        full = list(lam_s)
        for k, j in enumerate(live):
            full[j] = ls[k]
        _sweep(B, cfg, arr, p_, full, lb, lg, xs, Tp, Tc, h, ftl, False, targets)
        return p_, [full[j] for j in live], lb, lg

    p_new, ls, lam_b, lam_g = B.loop(looped, (list(p), [lam_s[j] for j in live], lam_b, lam_g), body)
    p[:] = p_new
    for k, j in enumerate(live):
        lam_s[j] = ls[k]
    if peel:
        _sweep(B, cfg, arr, p, lam_s, lam_b, lam_g, xs, Tp, Tc, h, ftl, True, targets)


def _velocities(B, cfg, arr, p, xs, corr, h) -> list:
    """v = (p − x)/h, minus DFTL's correction d_{j+1}/h, clamped to ``max_speed``."""
    inv_h = 1.0 / h
    out = []
    for j in range(cfg.n):
        v = (p[j] - xs[j]) * inv_h
        if corr[j + 1] is not None and not _is_const(arr.w[j], 0.0):
            v = v - corr[j + 1] * (cfg.ftl_damping * inv_h)
        if cfg.max_speed > 0.0:
            speed, inv = _norm_inv(B, v)
            v = B.select(speed > cfg.max_speed, v * (cfg.max_speed * inv), v)
        out.append(v)
    return out


def substep(B, cfg: FrameConfig, arr: Arrays, xs: list, vs: list, Tp, Tc, wind, time, h):
    """One semi-implicit Euler step of length h (s) from transform Tp to Tc; returns (xs, vs)."""
    p, _ = _predict(B, cfg, arr, xs, vs, Tp, Tc, wind, time, h)
    ftl = "stretch" in cfg.terms and cfg.ftl
    _sweeps(B, cfg, arr, p, xs, Tp, Tc, h, ftl)
    corr = [None] * (cfg.n + 1)
    if ftl:  # DFTL velocity correction: v_j -= d_{j+1} / h, d = this pass's displacement
        p_solved = list(p)
        _follow_the_leader(B, cfg, arr, p, xs, Tp, Tc)
        for j in range(1, cfg.n):
            if not _is_const(arr.w[j], 0.0):
                corr[j] = p[j] - p_solved[j]
    return p, _velocities(B, cfg, arr, p, xs, corr, h)


def frame(B, cfg: FrameConfig, arr: Arrays, xs: list, vs: list, rows: list, dt: float):
    """``cfg.substeps`` substeps over one frame of ``dt`` s; ``rows[s] = (T, wind, time)``, s = 0…S."""
    h = dt / cfg.substeps
    for s in range(1, cfg.substeps + 1):
        Tp, Tc = rows[s - 1][0], rows[s][0]
        xs, vs = substep(B, cfg, arr, xs, vs, Tp, Tc, rows[s][1], rows[s][2], h)
    return xs, vs
