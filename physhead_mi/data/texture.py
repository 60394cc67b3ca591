"""A procedural skin albedo UV texture with structure a fit can get wrong.

Painted from a mesh's UV layout and region masks (vertex masks such as ``face``, ``lips``,
``eyes``, ``brows``, ``nose``, ``scalp``, ``neck``; any subset): low-frequency colour variation,
blotchy redness, lips, eyebrows with hair-like streaks, eye whites with irises and pupils, a few
moles, fine pore noise. Everything is deterministic for a seed.

Texture space is Mitsuba's: texel row ``t * R`` for a mesh texcoord ``(s, t)``; a mesh read from an
OBJ (v up) has ``t = 1 - v`` (Mitsuba's OBJ loader flips it the same way), see
:func:`mitsuba_texcoords`. Colours are linear RGB albedo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_SHIFT = 4  # cv2.fillPoly sub-pixel bits


@dataclass
class SkinTextureConfig:
    resolution: int = 512
    skin_srgb: tuple = (0.80, 0.60, 0.50)        # base tone, sRGB
    lips_srgb: tuple = (0.66, 0.34, 0.35)
    brows_srgb: tuple = (0.22, 0.15, 0.11)
    sclera_srgb: tuple = (0.88, 0.85, 0.82)
    iris_srgb: tuple = (0.30, 0.42, 0.55)
    scalp_srgb: tuple = (0.76, 0.60, 0.52)
    mole_srgb: tuple = (0.30, 0.19, 0.14)
    variation: float = 0.10                      # relative amplitude of the low-frequency noise
    redness: float = 0.12
    pores: float = 0.03
    n_moles: int = 6
    seed: int = 0


def mitsuba_texcoords(uv: np.ndarray) -> np.ndarray:
    """OBJ-style ``uv`` (v up) -> Mitsuba mesh texcoords ``(u, 1 - v)``."""
    uv = np.asarray(uv, dtype=np.float32)
    return np.stack([uv[:, 0], 1.0 - uv[:, 1]], -1)


def triangle_regions(faces: np.ndarray, regions: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-triangle region membership ``[F]`` bool: at least 2 of its 3 vertices in the mask."""
    faces = np.asarray(faces)
    return {k: np.asarray(m, dtype=bool)[faces].sum(1) >= 2 for k, m in regions.items()}


def _to_linear(srgb) -> np.ndarray:
    import colour

    return np.asarray(colour.cctf_decoding(np.asarray(srgb, dtype=np.float64), "sRGB"))


def _raster(tex_uv: np.ndarray, f_uv: np.ndarray, tri_mask: np.ndarray, res: int) -> np.ndarray:
    """Rasterise the UV triangles selected by ``tri_mask`` -> float32 ``[R, R]`` in {0, 1}."""
    import cv2

    out = np.zeros((res, res), np.uint8)
    if np.any(tri_mask):
        pts = np.round(tex_uv[f_uv[tri_mask]] * res * (1 << _SHIFT)).astype(np.int32)
        cv2.fillPoly(out, list(pts), 1, lineType=cv2.LINE_8, shift=_SHIFT)
    return out.astype(np.float32)


def _noise(rng, res: int, sigma: float, channels: int = 1) -> np.ndarray:
    """Smooth zero-mean unit-std noise ``[R, R, C]`` with correlation length ``sigma`` texels."""
    import cv2

    n = rng.standard_normal((res, res, channels)).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    n = n.reshape(res, res, channels)
    return (n - n.mean((0, 1))) / (n.std((0, 1)) + 1e-12)


def _soft(mask: np.ndarray, sigma: float) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(mask, (0, 0), max(sigma, 0.3))[..., None]


def _blend(img, mask, colour):
    return img * (1.0 - mask) + mask * colour


def _paint_irises(img, eyes: np.ndarray, cfg: SkinTextureConfig, rng) -> np.ndarray:
    """A disc iris (radial streaks, limbal ring) and a pupil at the centre of each eye island."""
    import cv2

    res = cfg.resolution
    n, labels, stats, cents = cv2.connectedComponentsWithStats(eyes.astype(np.uint8))
    ys, xs = np.mgrid[0:res, 0:res].astype(np.float32) + 0.5
    iris = _to_linear(cfg.iris_srgb)
    for k in range(1, n):
        if stats[k, cv2.CC_STAT_AREA] < 12:
            continue
        r = 0.3 * min(stats[k, cv2.CC_STAT_WIDTH], stats[k, cv2.CC_STAT_HEIGHT])
        d = np.hypot(xs - cents[k, 0], ys - cents[k, 1]) / max(r, 1.0)
        ang = np.arctan2(ys - cents[k, 1], xs - cents[k, 0])
        streak = 1.0 + 0.25 * np.sin(ang * 37.0 + rng.uniform(0, 6.3)) * np.clip(d, 0, 1)
        ring = np.clip((d - 0.8) / 0.2, 0, 1)[..., None]
        col = iris[None, None] * streak[..., None] * (1.0 - 0.6 * ring)
        a = np.clip((1.0 - d) * r / 1.5, 0, 1)[..., None]      # anti-aliased disc edge
        img = _blend(img, a, col)
        p = np.clip((0.35 - d) * r / 1.5, 0, 1)[..., None]
        img = _blend(img, p, np.full(3, 0.01))
    return img


def _paint_moles(img, face: np.ndarray, cfg: SkinTextureConfig, rng) -> np.ndarray:
    res = cfg.resolution
    where = np.argwhere(face > 0.5)
    if len(where) == 0 or cfg.n_moles <= 0:
        return img
    ys, xs = np.mgrid[0:res, 0:res].astype(np.float32) + 0.5
    mole = _to_linear(cfg.mole_srgb)
    for y, x in where[rng.choice(len(where), size=min(cfg.n_moles, len(where)), replace=False)]:
        r = rng.uniform(2.0, 3.5) * res / 512.0
        a = np.clip((r - np.hypot(xs - x - 0.5, ys - y - 0.5)) / 0.7, 0, 1)[..., None]
        img = _blend(img, 0.85 * a, mole)
    return img


def paint_skin_albedo(tex_uv: np.ndarray, f_uv: np.ndarray, faces: np.ndarray,
                      regions: dict[str, np.ndarray], cfg: SkinTextureConfig | None = None) -> np.ndarray:
    """Skin albedo texture ``[R, R, 3]`` float32, linear RGB in (0, 1).

    ``tex_uv [V_uv, 2]`` Mitsuba texcoords in [0, 1]; ``f_uv [F, 3]`` its triangles;
    ``faces [F, 3]`` the same triangles on the geometry, indexing the vertex masks of
    ``regions`` (``{name: [V] bool}``).
    """
    cfg = cfg or SkinTextureConfig()
    res, rng = cfg.resolution, np.random.default_rng(cfg.seed)
    tex_uv, f_uv = np.asarray(tex_uv, np.float64), np.asarray(f_uv)
    if tex_uv.ndim != 2 or tex_uv.shape[1] != 2 or not np.all(np.isfinite(tex_uv)):
        raise ValueError(f"tex_uv must be a finite [V_uv, 2] array, got shape {tex_uv.shape}")
    if f_uv.shape != np.shape(faces):
        raise ValueError(f"f_uv {f_uv.shape} and faces {np.shape(faces)} must have the same shape")
    tri = triangle_regions(faces, regions)
    r = {k: _raster(tex_uv, f_uv, m, res) for k, m in tri.items()}
    s = res / 512.0
    # base tone with low-frequency variation, mid-frequency blotchy redness, fine pores
    img = np.broadcast_to(_to_linear(cfg.skin_srgb), (res, res, 3)).astype(np.float32)
    img = img * (1.0 + cfg.variation * (0.6 * _noise(rng, res, 40 * s) + 0.4 * _noise(rng, res, 12 * s, 3)))
    red = np.clip(_noise(rng, res, 6 * s)[..., 0], 0, None) * cfg.redness
    if "face" in r:
        red = red * (0.4 + 0.6 * _soft(r["face"], 8 * s)[..., 0])
    img = img * (1.0 + red[..., None] * np.array([0.6, -0.5, -0.4], np.float32))
    for key, sigma, tint in (("nose", 10, (1.06, 0.94, 0.94)), ("neck", 12, (1.04, 1.02, 1.0))):
        if key in r:
            img = img * (1.0 + _soft(r[key], sigma * s) * (np.array(tint, np.float32) - 1.0))
    if "scalp" in r:
        img = _blend(img, 0.6 * _soft(r["scalp"], 6 * s), _to_linear(cfg.scalp_srgb))
    if "lips" in r:
        img = _blend(img, 0.9 * _soft(r["lips"], 3.0 * s), _to_linear(cfg.lips_srgb)
                     * (1.0 + 0.08 * _noise(rng, res, 2 * s)))
    if "brows" in r:
        import cv2

        streaks = cv2.GaussianBlur(rng.standard_normal((res, res)).astype(np.float32), (0, 0),
                                   sigmaX=3.0 * s, sigmaY=0.4 * s)
        density = np.clip(0.75 + 2.5 * streaks / (streaks.std() + 1e-12) * 0.25, 0, 1)[..., None]
        img = _blend(img, _soft(r["brows"], 1.5 * s) * density, _to_linear(cfg.brows_srgb))
    if "eyes" in r:
        img = _blend(img, _soft(r["eyes"], 0.8 * s), _to_linear(cfg.sclera_srgb))
        img = _paint_irises(img, r["eyes"], cfg, rng)
    if "face" in r:
        img = _paint_moles(img, r["face"] * (1 - r.get("lips", 0) - r.get("eyes", 0)), cfg, rng)
    img = img * (1.0 + cfg.pores * _noise(rng, res, 0.7 * s))
    return np.clip(img, 0.01, 0.95).astype(np.float32)
