"""View selection for removers that edit views independently.

Each edited view is reprojected into UV (its own closed-form texture) and scored against the
texture fitted from all the other views (leave-one-out: the per-view splat sums make this a
subtraction): the score is the median absolute texel difference over the texels both see. A view
whose robust z-score ``(score − median) / (1.4826 · MAD)`` exceeds the threshold is dropped; the
``min_views`` best are always kept.
"""

from __future__ import annotations

import numpy as np


def select_views(names: list, sums: list, threshold: float, min_views: int = 2) -> list[dict]:
    """One entry per view: ``{"view", "score", "z", "kept", "reason"}``; ``sums`` are the
    views' ``(S [R·R, 3], W [R·R])`` splat sums."""
    S = sum(s for s, _ in sums)
    W = sum(w for _, w in sums)
    scores = []
    for s, w in sums:
        wo = W - w
        both = (w > 1e-6) & (wo > 1e-6)
        if both.sum() < 4:
            scores.append(np.nan)
            continue
        own = s[both] / w[both, None]
        rest = (S - s)[both] / wo[both, None]
        scores.append(float(np.median(np.abs(own - rest).mean(1))))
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
