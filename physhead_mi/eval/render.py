"""Rendering an avatar at a capture's cameras and timesteps, for the metrics.

The face follows the capture's FLAME parameters (LBS, the head layer bound to it); the hair is
animated the way ``physhead-mi animate`` animates it — guide strands simulated from the rest pose
through every timestep of the sequence with the capture's own ``<simulation>`` effects, then
propagated to every strand — so self-reenactment and novel motion measure the whole avatar, not
the appearance alone. A single-layer avatar (no hair layer) renders its head layer only.
Images are linear RGB ``[H, W, 3]``.
"""

from __future__ import annotations

import dataclasses
import time
from collections import defaultdict

import numpy as np


def _sequence(folder, fps: float, model):
    from ..flame.sequence import read_sequence

    return read_sequence(folder, fps=fps, n_shape=model.n_shape, n_expr=model.n_expr)


def _guided(scene, guides: int, n_points: int):
    if scene is None:
        return None
    g = dataclasses.replace(scene.guides, type="fps", count=guides, points=n_points)
    return dataclasses.replace(scene, guides=g)


class _HeadOnly:
    """The head layer alone in a ``gaussian_splat`` scene (the single-layer row)."""

    def __init__(self, avatar, sequence, spp: int, seed: int):
        import mitsuba as mi

        from ..flame.lbs_reference import flame_vertices_numpy
        from ..gaussians.shape import make_gaussian_shape

        self.avatar, self.sequence, self.spp, self.seed = avatar, sequence, spp, seed
        g = avatar.head.gaussians_numpy(flame_vertices_numpy(avatar.model, sequence.params(0)))
        self.scene = mi.load_dict({"type": "scene", "integrator": {"type": "gaussian_splat"},
                                   "head": make_gaussian_shape("head", g)})
        self.params = mi.traverse(self.scene)

    def pose(self, k: int) -> None:
        from ..flame.lbs import flame_vertices
        from ..gaussians.binding import ellipsoid_data

        p = self.sequence.params(k)
        self.params["head.data"] = ellipsoid_data(self.avatar.head.gaussians(p, flame_vertices(self.avatar.model, p)))
        self.params.update()

    def render(self, camera, k: int) -> np.ndarray:
        import mitsuba as mi

        from ..data.cameras import camera_to_sensor

        sensor = camera_to_sensor(camera, spp=self.spp)
        return np.array(mi.render(self.scene, self.params, sensor=sensor, spp=self.spp,
                                  seed=self.seed + k))[..., :3]


def render_records(avatar, flame_folder, fps: float, records: list, sim_scene=None, *,
                   guides: int = 300, spp: int = 4, seed: int = 0) -> tuple[dict, float]:
    """``{(timestep, camera_index): image}`` for the frame records ``records`` (any split of one
    capture or held-out motion folder whose FLAME files are in ``flame_folder``, frame ``k`` at
    ``k / fps``), and the seconds it took. Every timestep up to the last asked is simulated."""
    from ..avatar.animate import AvatarAnimator

    t0 = time.perf_counter()
    by_t = defaultdict(list)
    for r in records:
        by_t[r.timestep_index].append(r)
    seq = _sequence(flame_folder, fps, avatar.model)
    out = {}
    if avatar.hair is None:
        avatar.require("head")
        r = _HeadOnly(avatar, seq, spp, seed)
        for t, recs in sorted(by_t.items()):
            r.pose(t)
            for rec in recs:
                out[(t, rec.camera_index)] = r.render(rec.camera, t)
        return out, time.perf_counter() - t0
    sim = _guided(sim_scene, min(guides, len(avatar.hair.strands)), avatar.hair.strands.shape[1])
    anim = AvatarAnimator(avatar, seq, sim, spp=spp, seed=seed)
    last = max(by_t) if by_t else -1
    for t in range(last + 1):
        recs = by_t.get(t, [])
        if not recs:
            if anim.sim is not None and t > 0:   # keep the simulation in step
                c = anim.sim.control(t - 1)
                anim.state, anim.spare = anim.sim.solver.step(anim.state, anim.spare, c, anim.dt), anim.state
            continue
        res = anim.frame(t, recs[0].camera)
        out[(t, recs[0].camera_index)] = res.image
        for rec in recs[1:]:
            out[(t, rec.camera_index)] = anim._render_hair(res.strands, rec.camera, t, {},
                                                           time.perf_counter())
    return out, time.perf_counter() - t0
