"""Procedural hair on the scalp of a head model (deterministic for a seed).

:func:`generate_groom` places roots area-uniformly on the scalp triangles (every vertex of the
triangle in ``scalp_mask``), grows each strand from its root along the surface normal, bending it
toward a comb direction (down, away from the parting, a little backwards) while keeping it a
layer above the scalp (signed-distance push-out), then adds waviness, curls and clumping, and
resamples every strand by arc length. All strands are grown together (vectorised NumPy).

``model`` is anything with ``v_template [V, 3]``, ``f [F, 3]`` and ``scalp_mask [V]`` (a
``FlameModel``, ``physhead_mi.sim.head.HeadGeometry``); the head's signed distance comes in as a
callable (``sdf``: the groom knows no colliders); units are metres, FLAME's frame (y up, face
along +z). A rest pose that has settled under gravity comes from the simulator
(``physhead_mi.sim.run.settle``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from ..xmlsyntax import meta as _m  # field metadata the scene reader checks

__all__ = ["GroomConfig", "generate_groom", "sample_scalp"]


@dataclass
class GroomConfig:
    """Parameters of the procedural groom (the ``<groom type="procedural">`` keys)."""
    count: int = field(default=2000, metadata=_m("number of strands", 1, 10**7))
    points: int = field(default=16, metadata=_m("points per strand", 2, 1024))
    length: float = field(default=0.15, metadata=_m("mean strand length, m", 1e-3, 2.0))
    length_jitter: float = field(default=0.2, metadata=_m("relative random spread of the length", 0.0, 0.9))
    parting: float = field(default=0.02, metadata=_m("x of the parting line, m (head frame)", -0.2, 0.2))
    sideways: float = field(default=0.6, metadata=_m("how strongly strands comb away from the parting", 0.0, 5.0))
    backwards: float = field(default=0.4, metadata=_m("how strongly strands comb backwards (-z)", 0.0, 5.0))
    stiffness: float = field(default=0.35, metadata=_m("fraction of the normal kept per step (0 = lie flat at once)", 0.0, 1.0))
    layer: float = field(default=0.004, metadata=_m("height of the hair layer above the scalp, m", 0.0, 0.1))
    waviness: float = field(default=0.0, metadata=_m("wave amplitude, m", 0.0, 0.1))
    wavelength: float = field(default=0.04, metadata=_m("wave length, m", 1e-3, 1.0))
    curl_radius: float = field(default=0.0, metadata=_m("curl (helix) radius, m", 0.0, 0.1))
    curl_pitch: float = field(default=0.02, metadata=_m("curl pitch (length per turn), m", 1e-3, 1.0))
    clumps: int = field(default=0, metadata=_m("number of clumps (0 = none)", 0, 10**6))
    clumping: float = field(default=0.0, metadata=_m("0..1: how far tips are drawn to the clump centre", 0.0, 1.0))


def _scalp_triangles(model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = np.asarray(model.v_template, np.float64)
    f = np.asarray(model.f, np.int64)
    mask = np.asarray(model.scalp_mask, bool)
    tri = f[mask[f].all(axis=1)]
    if len(tri) == 0:
        raise ValueError("generate_groom: the scalp mask covers no triangle")
    return v, f, tri


def sample_scalp(model, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(roots [count, 3], normals [count, 3])``: area-uniform samples on the scalp triangles."""
    import trimesh

    v, f, tri = _scalp_triangles(model)
    mesh = trimesh.Trimesh(v, f, process=False)
    vn = np.asarray(mesh.vertex_normals)
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    t = rng.choice(len(tri), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)  # uniform barycentric coordinates
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    roots = np.einsum("pk,pkc->pc", w, v[tri[t]])
    nrm = np.einsum("pk,pkc->pc", w, vn[tri[t]])
    return roots, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def _unit(x):
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def _sphere_sdf(model):
    """The exact signed distance of a sphere head (``analytic_sphere``), or None."""
    if not getattr(model, "analytic_sphere", False):
        return None
    c, r = np.asarray(model.center, float), float(model.radius)

    def sphere(p):
        d = p - c
        n = np.linalg.norm(d, axis=1)
        return n - r, d / np.maximum(n, 1e-12)[:, None]
    return sphere


def _grow(roots, normals, lengths, cfg: GroomConfig, sdf, steps: int) -> np.ndarray:
    """Strands ``[m, steps+1, 3]``: normal → comb direction, kept ``layer`` above the scalp."""
    side = np.sign(roots[:, 0] - cfg.parting)
    side[side == 0] = 1.0
    comb = _unit(np.stack([cfg.sideways * side, -np.ones(len(roots)), -cfg.backwards * np.ones(len(roots))], 1))
    h = (lengths / steps)[:, None]
    pts = [roots]
    d = normals.copy()
    p = roots.copy()
    for k in range(steps):
        p = p + d * h
        dist, g = sdf(p)
        lift = cfg.layer * (k + 1) / steps + 0.5 * cfg.layer
        push = np.maximum(lift - dist, 0.0)[:, None]
        p = p + g * push
        d = _unit(cfg.stiffness * d + (1 - cfg.stiffness) * comb)
        d = _unit(d + g * np.maximum(0.0, -(d * g).sum(1))[:, None])  # never aim into the head
        pts.append(p.copy())
    return np.stack(pts, axis=1)


def _frames(strands):
    t = _unit(np.gradient(strands, axis=1))
    ref = np.where(np.abs(t[..., 1:2]) < 0.9, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    b = _unit(np.cross(t, ref))
    return t, b, np.cross(t, b)


def _style(strands, lengths, cfg: GroomConfig, rng) -> np.ndarray:
    """Waves (in the plane of the frame) and curls (helix), growing in from the root."""
    m, n, _ = strands.shape
    s = np.linspace(0, 1, n)[None, :] * lengths[:, None]          # arc length, m
    ramp = np.clip(s / 0.02, 0, 1)[..., None]
    _, b, nn = _frames(strands)
    out = strands.copy()
    if cfg.waviness > 0:
        phase = rng.uniform(0, 2 * np.pi, size=(m, 1))
        out += ramp * b * (cfg.waviness * np.sin(2 * np.pi * s / cfg.wavelength + phase))[..., None]
    if cfg.curl_radius > 0:
        phase = rng.uniform(0, 2 * np.pi, size=(m, 1))
        ang = 2 * np.pi * s / cfg.curl_pitch + phase
        out += ramp * cfg.curl_radius * (np.cos(ang)[..., None] * b + np.sin(ang)[..., None] * nn)
    return out


def _clump(strands, roots, cfg: GroomConfig) -> np.ndarray:
    if cfg.clumps <= 0 or cfg.clumping <= 0:
        return strands
    from scipy.spatial import cKDTree

    from .guides import farthest_point_sampling

    centers = farthest_point_sampling(roots, min(cfg.clumps, len(roots)))
    _, owner = cKDTree(roots[centers]).query(roots)
    c = strands[centers[owner]]
    u = np.linspace(0, 1, strands.shape[1])[None, :, None]
    # the centre's shape moved to this strand's root, then the tips drawn to the centre itself
    shifted = c - c[:, :1] + strands[:, :1]
    target = shifted + (c - shifted) * u
    return strands + cfg.clumping * u * (target - strands)


def generate_groom(model, config: GroomConfig | None = None, seed: int = 0, sdf=None) -> np.ndarray:
    """Procedural strands ``[count, points, 3]`` (m, head frame) on ``model``'s scalp.

    ``sdf``: the head's signed distance, a callable ``points [N, 3] -> (distance [N] m, unit
    outward gradient [N, 3])`` that keeps the strands above the scalp (e.g.
    ``physhead_mi.sim.colliders.groom_sdf(model)``, a baked grid); a sphere head
    (``analytic_sphere``) needs none.
    """
    cfg = config or GroomConfig()
    for f in fields(GroomConfig):
        val, meta = getattr(cfg, f.name), f.metadata
        if not np.isfinite(val) or (meta["low"] is not None and val < meta["low"]) or \
                (meta["high"] is not None and val > meta["high"]):
            raise ValueError(f"GroomConfig.{f.name}={val!r} is out of range [{meta['low']}, {meta['high']}] ({meta['doc']})")
    rng = np.random.default_rng(seed)
    roots, normals = sample_scalp(model, cfg.count, rng)
    lengths = cfg.length * (1 + cfg.length_jitter * rng.uniform(-1, 1, cfg.count))
    sdf = _sphere_sdf(model) if sdf is None else sdf
    if sdf is None:
        raise TypeError("generate_groom: pass sdf=, the head's signed distance (e.g. "
                        "physhead_mi.sim.colliders.groom_sdf(model)); only a sphere head needs none")
    steps = max(cfg.points - 1, 2) * 2
    strands = _grow(roots, normals, lengths, cfg, sdf, steps)
    strands = _style(strands, lengths, cfg, rng)
    strands = _clump(strands, roots, cfg)
    # styling may dip into the scalp: push out once more (roots stay)
    flat = strands[:, 1:].reshape(-1, 3)
    dist, g = sdf(flat)
    flat = flat + g * np.maximum(0.5 * cfg.layer - dist, 0.0)[:, None]
    strands[:, 1:] = flat.reshape(strands[:, 1:].shape)
    from .resample import resample_arclength

    return np.asarray(resample_arclength(strands, cfg.points), np.float64)
