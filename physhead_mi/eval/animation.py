"""Animation error: guide-strand simulation + propagation against the all-strand ground truth.

The held-out motions of a capture (``motions/<name>/``) hold every strand simulated at the
capture's settings (``strands/TTTTT.npz``) and the rest pose (``strands_rest.npz``). Here the
same scene (same effects, same wind) is simulated from that rest pose with ``g`` guide strands
(farthest-point sampled, propagated to every strand by k-NN inverse-distance weights) at the
given substeps × iterations, and every dense strand is compared per frame
(:func:`physhead_mi.eval.strands.sequence_error`).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import PhysheadError


class AnimationEvalError(PhysheadError):
    """A held-out motion that cannot be evaluated (missing strands, a capture without its scene)."""


@dataclass
class SimSetting:
    guides: str          # a count ("300") or "all"
    substeps: int
    iterations: int

    @property
    def label(self) -> str:
        return f"{self.guides} guides, {self.substeps}x{self.iterations}"


def parse_settings(guides: str, sim: str) -> list[SimSetting]:
    """``guides`` "100, 300, 1000, all" × ``sim`` "4x2, 16x8" (substeps x iterations)."""
    gs = [g.strip() for g in guides.split(",") if g.strip()]
    out = []
    for s in (x.strip() for x in sim.split(",") if x.strip()):
        try:
            sub, it = (int(v) for v in s.lower().split("x"))
        except ValueError:
            raise AnimationEvalError(f"simulator setting {s!r}: write substeps x iterations, e.g. 16x8")
        for g in gs:
            if g != "all" and not g.isdigit():
                raise AnimationEvalError(f"guide count {g!r}: a number or 'all'")
            out.append(SimSetting(g, sub, it))
    return out


def load_motion_truth(motion_dir) -> tuple[np.ndarray, list[np.ndarray], dict]:
    """``(rest [m, n, 3] head frame, strands per frame [m, n, 3] world, manifest)``."""
    import json

    d = Path(motion_dir)
    try:
        manifest = json.loads((d / "manifest.json").read_text())
        rest = np.load(d / "strands_rest.npz", allow_pickle=False)["strands"].astype(np.float64)
        frames = [np.load(d / "strands" / f"{t:05d}.npz", allow_pickle=False)["strands"].astype(np.float64)
                  for t in range(int(manifest["frames"]))]
    except (OSError, KeyError, ValueError) as e:
        raise AnimationEvalError(f"{d}: not a held-out motion folder with strands ({e})") from e
    return rest, frames, manifest


def capture_config(capture_dir):
    """The :class:`~physhead_mi.data.synthetic.CaptureConfig` a capture was made with (its scene
    file and defines, from ``manifest.json``)."""
    import json

    from ..data.capture_scene import load_capture_scene

    m = json.loads((Path(capture_dir) / "manifest.json").read_text())
    cfg = m.get("config") or {}
    scene_file = cfg.get("scene_file")
    if not scene_file or not Path(scene_file).is_file():
        raise AnimationEvalError(f"{capture_dir}: its scene file {scene_file!r} is not there; the "
                                 f"animation error needs the capture's <simulation>")
    return load_capture_scene(scene_file, **(cfg.get("defines") or {}))


def simulate_setting(cfg, name: str, rest, params: list, fps: float, setting: SimSetting,
                     backend: str = "numpy"):
    """Dense strands per frame ``[m, n, 3]`` (world) for one setting, and the seconds its frames
    took (simulation + propagation; the set-up of the collider is left out)."""
    from ..data.synthetic import head_transform, heldout_sim_scene
    from ..flame.sequence import interpolated_motion
    from ..data.subject import load_head
    from ..sim.run import Simulation

    scene = heldout_sim_scene(cfg, name)
    n = rest.shape[1]
    guides = (dataclasses.replace(scene.guides, type="all", points=n) if setting.guides == "all" else
              dataclasses.replace(scene.guides, type="fps", count=min(int(setting.guides), len(rest)),
                                  points=n))
    scene = dataclasses.replace(scene, guides=guides, groom=dataclasses.replace(scene.groom, settle=0.0),
                                solver=dataclasses.replace(scene.solver, substeps=setting.substeps,
                                                           iterations=setting.iterations))
    head = load_head(cfg.head.filename or None)
    transforms = [head_transform(head, p) for p in params]
    sim = Simulation(scene, backend=backend, dense=rest)
    sim.dt = 1.0 / fps
    sim.motion = interpolated_motion(transforms, sim.dt)
    t0 = time.perf_counter()          # the frames only (not the collider's set-up)
    out = [rest @ transforms[0][0].T + transforms[0][1]]
    for dense, _ in sim.run(len(params) - 1):
        out.append(np.asarray(dense, np.float64))
    return out, time.perf_counter() - t0


def animation_error(capture_dir, motion: str, settings: list[SimSetting], backend: str = "numpy") -> list[dict]:
    """One dict per setting: ``guides, substeps, iterations, seconds, ms_per_frame, mean_mm,
    p95_mm, max_mm, frames`` (per-frame errors) on the held-out motion ``motion``."""
    from ..data.dataset import read_flame_npz
    from .strands import sequence_error

    d = Path(capture_dir) / "motions" / motion
    rest, truth, manifest = load_motion_truth(d)
    cfg = capture_config(capture_dir)
    params = [read_flame_npz(d / "flame_param" / f"{t:05d}.npz") for t in range(len(truth))]
    rows = []
    for s in settings:
        pred, seconds = simulate_setting(cfg, motion, rest, params, float(manifest["fps"]), s, backend)
        err = sequence_error(pred[1:], truth[1:])   # frame 0 is the rest pose in both
        rows.append({"motion": motion, "guides": s.guides, "substeps": s.substeps,
                     "iterations": s.iterations, "seconds": seconds,
                     "ms_per_frame": 1e3 * seconds / max(len(truth) - 1, 1), **err})
    return rows
