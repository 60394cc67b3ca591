"""View selection for removers that edit views independently.

Each edited view is reprojected into UV (its own closed-form texture) and scored against the
other views: per texel the median of the other views' reprojections (so one bad view does not
move its neighbours' scores); the score is the median absolute texel difference over the texels
the view and at least one other see. A view
whose robust z-score ``(score − median) / (1.4826 · MAD)`` exceeds the threshold is dropped; the
``min_views`` best are always kept.
"""

from __future__ import annotations

import numpy as np


def select_views(names: list, sums: list, threshold: float, min_views: int = 2) -> list[dict]:
    """One entry per view: ``{"view", "score", "z", "kept", "reason"}``; ``sums`` are the
    views' ``(S [R·R, 3], W [R·R])`` splat sums."""
    own = []
    for s, w in sums:
        v = np.full(s.shape, np.nan, np.float32)
        seen = w > 1e-6
        v[seen] = s[seen] / w[seen, None]
        own.append(v)
    scores = []
    for i, (_, w) in enumerate(sums):
        texels = np.nonzero(w > 1e-6)[0]
        others = np.stack([own[j][texels] for j in range(len(sums)) if j != i]) if len(sums) > 1 \
            else np.full((1, len(texels), 3), np.nan, np.float32)
        seen_by = np.isfinite(others[..., 0]).sum(0)
        ok = seen_by >= 1
        if ok.sum() < 4:
            scores.append(np.nan)
            continue
        # per texel the median of the other views (one bad view does not move it)
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                rest = np.nanmedian(others[:, ok], axis=0)
        scores.append(float(np.median(np.abs(own[i][texels[ok]] - rest).mean(1))))
    sc = np.array(scores)
    finite = np.isfinite(sc)
    med = float(np.median(sc[finite])) if finite.any() else 0.0
    mad = float(np.median(np.abs(sc[finite] - med))) if finite.any() else 0.0
    z = (sc - med) / (1.4826 * mad + 1e-9)
    keep = finite & (z <= threshold)
    if keep.sum() < min_views:
        order = np.argsort(np.where(finite, sc, np.inf))
        keep[order[:min_views]] = True
    out = []
    for i, name in enumerate(names):
        if not finite[i]:
            reason = "shares < 4 texels with the other views: nothing to compare"
        elif keep[i]:
            reason = f"z {z[i]:.2f} <= threshold {threshold:g}" if z[i] <= threshold else \
                "kept to reach min_views"
        else:
            reason = f"z {z[i]:.2f} > threshold {threshold:g}: inconsistent with the other views"
        out.append({"view": name, "score": None if not finite[i] else round(float(sc[i]), 6),
                    "z": None if not finite[i] else round(float(z[i]), 3), "kept": bool(keep[i]),
                    "reason": reason})
    return out
