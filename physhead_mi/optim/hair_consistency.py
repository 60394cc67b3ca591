"""Colour consistency between neighbouring strands (PhysHead's hidden-strand regulariser).

Strands that no training view sees learn nothing from the images; once the hair moves they show
whatever colour they started with. The consistency term diffuses colour along the k-NN strand
graph (:func:`physhead_mi.hair.neighbours.strand_knn`), **per segment index** (segment s of
strand i against segment s of each neighbour j, the paper's form)::

    L_c = λ · Σ_i Σ_{j∈N(i)} Σ_s ‖c_{i,s} − c_{j,s}‖²  /  (|E| · S · 3)

``edges [E, 2]`` are the directed pairs (i, j∈N(i)) of :func:`knn_edges` (``"directed"``); the
sum is normalised by the number of terms so that the weight does not change with the strand
count (PhysHead's code takes the MSE to the neighbours' mean with weight 1, which has the same
scale). ``c`` is each Gaussian's colour: either the DC term ``0.5 + C0·dc`` (``mode="dc"``) or
the SH evaluated along a view direction ``max(0.5 + Σ_k Y_k(d)·c_k, 0)`` (``mode="sh"``, the
paper's code: the direction of the step's training view).
"""

from __future__ import annotations

import numpy as np

from ..gaussians.sh import SH_C0, eval_sh_numpy  # optim may import gaussians; hair may not (cycle)

MODES = ("sh", "dc")


# ---- NumPy reference ------------------------------------------------------------------------

def colours_numpy(sh: np.ndarray, dirs: np.ndarray | None, mode: str) -> np.ndarray:
    """Colours ``[N, 3]`` of ``sh [N, K, 3]``: DC (``mode="dc"``) or along ``dirs [N, 3]``."""
    if mode == "dc":
        return 0.5 + SH_C0 * np.asarray(sh[:, 0], np.float64)
    return eval_sh_numpy(dirs, sh)


def consistency_numpy(colours: np.ndarray, edges: np.ndarray, m: int, s: int) -> float:
    """:math:`L_c / λ` of per-Gaussian ``colours [m·s, 3]`` over strand ``edges [E, 2]``."""
    c = np.asarray(colours, np.float64).reshape(m, s, 3)
    e = np.asarray(edges, np.int64)
    if not len(e):
        return 0.0
    d = c[e[:, 0]] - c[e[:, 1]]
    return float(np.sum(d * d) / (len(e) * s * 3))


# ---- Dr.Jit ---------------------------------------------------------------------------------

def colours_drjit(dc, rest, degree: int, dirs=None, mode: str = "dc"):
    """Per-Gaussian colours ``mi.Float [N·3]`` (Gaussian-major), differentiable in ``dc``
    (``mi.Float [N·3]``) and ``rest`` (``mi.Float [N·(K−1)·3]``, K−1 = the higher bands held;
    only the first ``(degree+1)² − 1`` are used). ``dirs``: ``mi.Vector3f [N]`` unit view
    directions (``mode="sh"``)."""
    import drjit as dr
    import mitsuba as mi

    n = dr.width(dc) // 3
    idx = dr.arange(mi.UInt32, n)
    if mode not in MODES:
        raise ValueError(f"consistency colour mode {mode!r}; choose one of {', '.join(MODES)}")
    k_rest = dr.width(rest) // (3 * n) if n else 0
    used = (degree + 1) ** 2 - 1 if mode == "sh" else 0
    if used > k_rest:
        raise ValueError(f"colours_drjit: degree {degree} needs {used} higher bands, have {k_rest}")
    basis = dr.sh_eval(dirs, degree) if used else None
    out = dr.zeros(mi.Float, 3 * n)
    for c in range(3):
        v = dr.gather(mi.Float, dc, idx * 3 + c) * SH_C0 + 0.5
        for k in range(used):
            v += basis[k + 1] * dr.gather(mi.Float, rest, (idx * k_rest + k) * 3 + c)
        if used:
            v = dr.maximum(v, 0.0)
        dr.scatter(out, v, idx * 3 + c)
    return out


def consistency_drjit(colours, edges: np.ndarray, m: int, s: int):
    """:math:`L_c / λ` (``mi.Float`` of width 1) of ``colours mi.Float [m·s·3]``; the Dr.Jit twin
    of :func:`consistency_numpy` (through ``neighbour_colour_loss`` with one strand's segments
    as its width)."""
    from ..gaussians.strands import neighbour_colour_loss

    e = np.asarray(edges, np.int64)
    return neighbour_colour_loss(colours, e, width=3 * s) * (1.0 / max(len(e) * s * 3, 1))


# ---- what the regulariser is for: the hidden strands ----------------------------------------

def hidden_strand_error(colours: np.ndarray, seen: np.ndarray, neighbours: np.ndarray,
                        m: int, s: int) -> dict:
    """Colour error of the strands no training view saw against the colour their neighbours
    learned where they were seen. ``colours [m·s, 3]``, ``seen [m, s]`` bool (per Gaussian: the
    image loss reached it), ``neighbours [m, k]``. A strand is hidden when none of its segments
    was seen; its segment s is scored against the mean colour of segment s of its neighbours
    that were seen there. Returns ``{"hidden", "scored" (hidden strands with a scored segment),
    "segments", "rms", "mean_abs"}`` over the scored segments and channels."""
    c = np.asarray(colours, np.float64).reshape(m, s, 3)
    seen = np.asarray(seen, bool).reshape(m, s)
    hidden = ~seen.any(axis=1)
    diffs, scored = [], 0
    for i in np.flatnonzero(hidden):
        nb = np.asarray(neighbours[i])
        w = seen[nb]                                   # [k, s]
        ok = w.any(axis=0)
        if not ok.any():
            continue
        scored += 1
        mean = (c[nb] * w[..., None]).sum(axis=0)[ok] / w.sum(axis=0)[ok][:, None]
        diffs.append(c[i][ok] - mean)
    d = np.concatenate(diffs) if diffs else np.zeros((0, 3))
    return {"hidden": int(hidden.sum()), "scored": scored, "segments": int(len(d)),
            "rms": float(np.sqrt(np.mean(d * d))) if len(d) else float("nan"),
            "mean_abs": float(np.mean(np.abs(d))) if len(d) else float("nan")}
