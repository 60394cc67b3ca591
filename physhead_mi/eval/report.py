"""The report: ``report.md`` (tables in the paper's layout, the paper's numbers beside ours),
plots, image grids and a side-by-side video, all from the ``metrics.json`` dictionary — the
report prints the numbers of that dictionary and no other."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

# PhysHead (CVPR 2026), Table 1: PSNR / SSIM / LPIPS on their real multi-view captures
PAPER = {"PhysHead": (30.28, 0.946, 0.061), "GaussianHaircut": (30.55, 0.915, 0.071),
         "PhysHead w/o consistency": (28.24, 0.893, 0.078)}
PAPER_ROW = {"full": "PhysHead", "no_consistency": "PhysHead w/o consistency",
             "no_layering": "GaussianHaircut"}
GRID_ROWS = ("full", "no_consistency", "single_layer")


def fmt(x, digits: int) -> str:
    """A number as the report prints it (``—`` for missing, ``inf`` for identical images)."""
    if x is None:
        return "—"
    if isinstance(x, str):              # metrics.json writes infinities as "inf"
        return x
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:.{digits}f}"


DIGITS = {"psnr": 2, "ssim": 4, "flip": 4, "psnr_hair": 2, "ssim_hair": 4}


def _metric_table(metrics: dict, key: str) -> list[str]:
    cols = ["psnr", "ssim", "flip", "psnr_hair", "ssim_hair"]
    head = ["row", "PSNR ↑", "SSIM ↑", "ꟻLIP ↓", "PSNR hair ↑", "SSIM hair ↑", "paper PSNR / SSIM / LPIPS"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in metrics["rows"]:
        paper = PAPER.get(PAPER_ROW.get(r["name"], ""), None)
        ref = (f"{PAPER_ROW[r['name']]}: {paper[0]:.2f} / {paper[1]:.3f} / {paper[2]:.3f}"
               if paper and key == "novel_view" else "")
        if r["status"] != "ok":
            lines.append(f"| {r['label']} | failed: {r['error'].splitlines()[0][:120]} |" + " |" * 5)
            continue
        m = r["metrics"].get(key, {}).get("mean", {})
        lines.append("| " + " | ".join([r["label"]] + [fmt(m.get(c), DIGITS[c]) for c in cols] + [ref]) + " |")
    return lines


def _animation_table(metrics: dict) -> list[str]:
    rows = metrics.get("animation", {}).get("rows", [])
    if not rows:
        return ["(no held-out motion with strands in the capture: no animation error)"]
    lines = ["| motion | guides | substeps × iterations | mean mm | p95 mm | max mm | ms / frame |",
             "|---|---|---|---|---|---|---|"]
    for a in rows:
        lines.append(f"| {a['motion']} | {a['guides']} | {a['substeps']} × {a['iterations']} | "
                     f"{fmt(a['mean_mm'], 3)} | {fmt(a['p95_mm'], 3)} | {fmt(a['max_mm'], 3)} | "
                     f"{fmt(a['ms_per_frame'], 1)} |")
    return lines


def write_report_md(metrics: dict, path) -> Path:
    m = metrics
    nf = m.get("noise_floor") or {}
    floor = ", ".join(f"{k} {v.get('spp')} spp: {fmt(v.get('noise_floor_db'), 2)} dB"
                      for k, v in nf.items() if isinstance(v, dict)) or "not measured"
    L = ["# physhead-mi evaluation", "",
         f"Capture `{m['capture']}`; machine: {m['machine']}; variant {m['variant']}; "
         f"{m['minutes']:.1f} min in all.", "",
         "What differs from the paper: our numbers are on a **synthetic** capture (the bundled "
         "FLAME-compatible head, a simulated procedural groom, Mitsuba's path tracer) at small "
         "resolution, fitted for a few hundred iterations on a CPU, and the metrics use ꟻLIP "
         "where the paper used LPIPS; the paper's numbers are on real multi-view captures "
         "(600k iterations on a GPU). They are printed beside ours for reference only.", "",
         f"Ground-truth noise floor (PSNR of one render against the converged image): {floor}."
         + (" **The held-out images are below 40 dB from converged: scores above that are noise-"
            "limited (raise heldout_spp).**"
            if (nf.get("heldout") or {}).get("noise_floor_db") not in (None,) and
            (nf.get("heldout") or {}).get("noise_floor_db") < 40 else ""),
         f"LPIPS: {m['lpips']}. ꟻLIP: {'flip-evaluator' if m['flip'] else 'not installed (pip install physhead-mi[flip])'}.", ""]
    titles = {"novel_view": "Novel view (the val camera)", "self_reenactment": "Self-reenactment (test timesteps)"}
    for key in m["sets"]:
        L += [f"## {titles.get(key, 'Novel motion: ' + key.split('/', 1)[-1])} [`{key}`]", "",
              *_metric_table(m, key), ""]
    L += ["## Animation error (dense strands vs the all-strand ground truth)", "",
          *_animation_table(m), "",
          "## Cost per row", "", "| row | status | minutes | fit | render + score |", "|---|---|---|---|---|"]
    for r in m["rows"]:
        c = r.get("cost", {})
        L.append(f"| {r['label']} | {r['status']} | {fmt(c.get('minutes'), 2)} | "
                 f"{fmt(c.get('fit_minutes'), 2)} | {fmt(c.get('eval_minutes'), 2)} |")
    L += ["", "## Files", "", *(f"- {k}: `{v}`" for k, v in sorted(m.get("files", {}).items())), ""]
    path = Path(path)
    path.write_text("\n".join(L))
    return path


# ---------------------------------------------------------------- plots, grids, video

def plot_motion_metrics(metrics: dict, path) -> Path | None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in metrics["sets"] if k.startswith("novel_motion/")]
    if not keys:
        return None
    fig, axes = plt.subplots(1, len(keys), figsize=(4.5 * len(keys), 3.4), squeeze=False)
    for ax, key in zip(axes[0], keys):
        for r in metrics["rows"]:
            if r["status"] != "ok" or key not in r["metrics"]:
                continue
            im = r["metrics"][key]["images"]
            ax.plot([i["timestep"] for i in im], [i["psnr"] for i in im], marker="o", label=r["label"])
        ax.set_title(key.split("/", 1)[1]); ax.set_xlabel("frame"); ax.set_ylabel("PSNR (dB)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout(); fig.savefig(path, dpi=110); plt.close(fig)
    return Path(path)


def plot_animation_error(metrics: dict, path) -> Path | None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = metrics.get("animation", {}).get("rows", [])
    if not rows:
        return None
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.4))
    groups = {}
    for a in rows:
        groups.setdefault((a["motion"], a["substeps"], a["iterations"]), []).append(a)
    for (motion, s, it), g in groups.items():
        lab = f"{motion} {s}×{it}"
        xs = [a["guides"] for a in g]
        a1.plot(range(len(xs)), [a["mean_mm"] for a in g], marker="o", label=lab)
        a1.set_xticks(range(len(xs)), xs)
        a2.plot([a["ms_per_frame"] for a in g], [a["mean_mm"] for a in g], marker="o", label=lab)
    a1.set_xlabel("guide strands"); a1.set_ylabel("mean error (mm)"); a1.grid(alpha=0.3)
    a2.set_xlabel("simulation ms / frame"); a2.set_ylabel("mean error (mm)"); a2.set_xscale("log")
    a2.grid(alpha=0.3); a1.legend(fontsize=7)
    fig.tight_layout(); fig.savefig(path, dpi=110); plt.close(fig)
    return Path(path)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = np.ascontiguousarray((np.clip(img, 0, 1) * 255).astype(np.uint8))
    cv2.putText(out, text, (2, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return out.astype(np.float64) / 255


def grid_panels(metrics: dict, set_key: str, index: int = 0, root="."):
    """``[(label, sRGB image)]``: ground truth | full | w/o consistency | single layer (rows that
    failed or were not run are left out) for image ``index`` of the set ``set_key``."""
    from ..data.dataset import read_rgb

    panels = []
    for r in metrics["rows"]:
        if r["name"] not in GRID_ROWS or r["status"] != "ok" or set_key not in r["metrics"]:
            continue
        im = r["metrics"][set_key]["images"]
        if not panels:
            gt = Path(root) / metrics["sets"][set_key]["gt_images"][index]
            panels.append(("ground truth", read_rgb(gt, linear=False)))
        t, c = im[index]["timestep"], im[index]["camera"]
        p = Path(root) / r["images_dir"] / set_key.replace("/", "_") / f"{t:05d}_{c:02d}.png"
        panels.append((r["label"], read_rgb(p, linear=False)))
    return panels


def write_grid(metrics: dict, set_key: str, path, index: int = 0, root=".") -> Path | None:
    from ..io.images import write_image

    panels = grid_panels(metrics, set_key, index, root)
    if len(panels) < 2:
        return None
    grid = np.concatenate([_label(p, t) for t, p in panels], axis=1)   # sRGB
    write_image(path, np.where(grid <= 0.04045, grid / 12.92, ((grid + 0.055) / 1.055) ** 2.4))
    return Path(path)


def write_side_by_side_video(metrics: dict, set_key: str, path, fps: float, root=".") -> Path | None:
    from ..io.video import write_video

    n = len(metrics["sets"].get(set_key, {}).get("gt_images", []))
    frames = []
    for i in range(n):
        panels = grid_panels(metrics, set_key, i, root)
        if len(panels) < 2:
            return None
        grid = np.concatenate([_label(p, t) for t, p in panels], axis=1)   # sRGB
        frames.append(np.round(grid * 255).astype(np.uint8))
    if not frames:
        return None
    return Path(write_video(path, frames, fps))
