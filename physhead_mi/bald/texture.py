"""The shared FLAME UV radiance texture: fitted by differentiable rendering (``mi.ad.Adam`` on
the ``bitmap`` of the proxy's emitter, Mitsuba's ``prb``), and its closed-form peer (each texel
the weighted mean of the pixels whose ray hits it, one ray per pixel, bilinear splat).

:func:`texture_loss` is the one loss and :func:`fit_texture` the one Adam loop, so that the fit
can move onto a shared fitting loop later.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .proxy import TEXTURE_KEY, HeadProxy, cast


@dataclass
class FitView:
    """One view the texture is fitted on."""

    name: str                      # TTTTT_CC (static views: static/TTTTT_CC)
    camera: object                 # data.cameras.Camera at the fit resolution
    image: np.ndarray              # [H, W, 3] linear RGB
    weight: np.ndarray             # [H, W] in [0, 1]: which pixels to fit (skin)
    flame: dict                    # FLAME parameters of the view's timestep
    pose_key: str = ""             # views with the same key share a pose


@dataclass
class FitResult:
    texture: np.ndarray            # [R, R, 3] linear radiance
    seen: np.ndarray               # [R, R] bool: texels some fitted pixel reaches
    seconds: float
    losses: list = field(default_factory=list)


# ---- closed form -----------------------------------------------------------------------------

def splat(uv: np.ndarray, values: np.ndarray, weights: np.ndarray, resolution: int):
    """Bilinear splat of per-ray ``values [N, C]`` with ``weights [N]`` at Mitsuba texcoords
    ``uv [N, 2]`` (repeat wrap, as the bitmap's lookup): ``(Σ w·b·v [R·R, C], Σ w·b [R·R])``."""
    R = resolution
    x, y = uv[:, 0] * R - 0.5, uv[:, 1] * R - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    S = np.zeros((R * R, values.shape[1]))
    W = np.zeros(R * R)
    for dx, dy, b in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                      (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        idx = ((y0 + dy) % R) * R + (x0 + dx) % R
        wb = weights * b
        W += np.bincount(idx, wb, R * R)
        for c in range(values.shape[1]):
            S[:, c] += np.bincount(idx, wb * values[:, c], R * R)
    return S, W


def view_sums(proxy: HeadProxy, view: FitView, resolution: int):
    """One view's splat sums ``(S [R·R, 3], W [R·R])`` (one ray per pixel centre)."""
    proxy.pose(view.flame)
    hit, uv = cast(proxy, view.camera, 1)
    w = view.weight.reshape(-1) * hit
    keep = w > 0
    return splat(uv[keep], view.image.reshape(-1, 3)[keep], w[keep], resolution)


def closed_form(sums: list, resolution: int, eps: float = 1e-6, sigma: float = 0.0):
    """``(texture [R, R, 3], seen [R, R])`` from per-view sums: the weighted mean per texel; with
    ``sigma`` > 0 (texels) the sums are Gaussian-filtered first (normalised convolution), which
    averages the capture's noise over neighbouring texels."""
    R = resolution
    S = sum(s for s, _ in sums).reshape(R, R, -1)
    W = sum(w for _, w in sums).reshape(R, R)
    seen = W > eps
    if sigma > 0:
        from scipy.ndimage import gaussian_filter

        S = np.stack([gaussian_filter(S[..., c], sigma, mode="wrap") for c in range(S.shape[-1])], -1)
        W = gaussian_filter(W, sigma, mode="wrap")
    T = np.zeros_like(S)
    T[seen] = S[seen] / np.maximum(W[seen], 1e-12)[:, None]
    return T.astype(np.float32), seen


# ---- differentiable fit ----------------------------------------------------------------------

def texture_loss(image, target, weight, texture, kind: str = "l2", smoothness: float = 0.0,
                 weight_sum: float = 1.0):
    """Data term (weighted L1/L2 over pixels, normalised by ``weight_sum``) + ``smoothness`` ×
    mean squared difference of neighbouring texels. Dr.Jit tensors ``[H, W, 3]``, ``[H, W, 1]``,
    ``[R, R, 3]``."""
    import drjit as dr

    d = image - target
    data = dr.sum((dr.abs(d) if kind == "l1" else dr.square(d)) * weight, axis=None) / weight_sum
    if smoothness > 0:
        gx = texture[:, 1:, :] - texture[:, :-1, :]
        gy = texture[1:, :, :] - texture[:-1, :, :]
        data = data + smoothness * (dr.mean(dr.square(gx), axis=None) + dr.mean(dr.square(gy), axis=None))
    return data


def fit_texture(proxy: HeadProxy, views: list, init: np.ndarray, cfg, log=None) -> tuple[np.ndarray, list]:
    """Adam on the texture (``cfg``: :class:`~physhead_mi.bald.config.TextureConfig`); returns
    ``(texture [R, R, 3], losses)``. Each step renders ``cfg.views_per_step`` views (a seeded
    random subset; 0 = all), accumulates their gradients, then steps; texels stay >= 0."""
    import drjit as dr
    import mitsuba as mi

    from ..data.cameras import camera_to_sensor

    rng = np.random.default_rng(cfg.seed)
    sensors = [camera_to_sensor(v.camera, spp=cfg.spp, sampler="independent") for v in views]
    targets = [mi.TensorXf(np.asarray(v.image, np.float32)) for v in views]
    weights = [mi.TensorXf(np.asarray(v.weight, np.float32)[..., None]) for v in views]
    opt = mi.ad.Adam(lr=cfg.lr, mask_updates=True)
    opt["texture"] = mi.TensorXf(np.asarray(init, np.float32))
    per_step = cfg.views_per_step or len(views)
    losses, current = [], None
    for it in range(cfg.iterations):
        chosen = sorted((int(i) for i in rng.choice(len(views), size=min(per_step, len(views)),
                                                    replace=False)),
                        key=lambda i: views[i].pose_key)
        wsum = max(sum(float(views[i].weight.sum()) for i in chosen), 1e-9)
        total = 0.0
        for j, i in enumerate(chosen):
            if views[i].pose_key != current:
                proxy.pose(views[i].flame)
                current = views[i].pose_key
            proxy.params[TEXTURE_KEY] = opt["texture"]
            proxy.params.update()
            img = mi.render(proxy.scene, proxy.params, sensor=sensors[i], spp=cfg.spp,
                            seed=dr.opaque(mi.UInt32, it * 7919 + i))  # opaque: no recompile
            loss = texture_loss(img, targets[i], weights[i], opt["texture"], cfg.loss,
                                cfg.smoothness if j == 0 else 0.0, wsum)
            dr.backward(loss)
            total += float(loss.array[0])
        opt.step()
        opt["texture"] = dr.maximum(opt["texture"], 0.0)
        losses.append(total)
        if log is not None and (it % 25 == 0 or it == cfg.iterations - 1):
            log(f"texture fit step {it + 1}/{cfg.iterations}: loss {total:.3e}")
    return np.array(opt["texture"]), losses


def fit(proxy: HeadProxy, views: list, cfg, fill, log=None) -> FitResult:
    """The texture of ``views``: closed form (and Adam from it, ``cfg.method == 'adam'``), unseen
    texels filled by ``fill(texture, seen)`` (seam-aware UV diffusion)."""
    t0 = time.perf_counter()
    R = cfg.resolution
    sums = [view_sums(proxy, v, R) for v in views]
    T, seen = closed_form(sums, R, sigma=cfg.sigma)
    if not seen.any():
        from .config import BaldError

        raise BaldError("texture fit: no fitted pixel hits the head (empty skin masks?)")
    T = fill(T, seen)
    losses = []
    if cfg.method == "adam" and cfg.iterations > 0:
        if cfg.init == "grey":
            T = np.full_like(T, float(np.mean(T[seen])))
        T, losses = fit_texture(proxy, views, T, cfg, log)
        T = fill(T, seen)
    return FitResult(T, seen, time.perf_counter() - t0, losses)
