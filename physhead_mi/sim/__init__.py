"""physhead_mi.sim — the strand simulator (XPBD, Dr.Jit, scene-declared effects).

- :mod:`.model`: :class:`Model` (static), :class:`State`, :class:`Control`, :func:`build_model`,
  :func:`spatial_order` (the strand order that keeps SIMD packets coherent)
- :mod:`.solver`: :class:`SolverStrandXPBD` (``step(state_in, state_out, control, dt)``)
- :mod:`.effects`: every effect once — its parameters (the scene file's names and ranges), the
  values derived from them (wind gusts and turbulence with their RNG), :data:`~.effects.EFFECTS`
  in execution order
- :mod:`.step`: the frame, written once for Dr.Jit and NumPy, over :mod:`.backends`,
  :mod:`.constraints` (stretch, bending, shape, LRA) and :mod:`.contacts` (colliders, body plane,
  the follow-the-leader pass)
- :mod:`.scene_file`: ``<simulation type="xpbd">`` scene files → typed configs (:func:`load_sim_scene`)
- :mod:`.colliders`, :mod:`.head`: head colliders (spheres, capsules, SDF grid), head motion
- :mod:`.guides`: k-NN propagation guide → dense (:class:`Propagator`; the guides are chosen by
  :mod:`physhead_mi.hair.guides`)
- :mod:`.run`: :class:`Simulation`, :func:`simulate`; the subcommand ``physhead-mi simulate`` is
  :mod:`physhead_mi.commands.simulate`

See docs/simulation.md.
"""

from .model import Control, Model, State, build_model, spatial_order
from .scene_file import SimSceneError, load_sim_scene, strip_simulation
from .solver import SolverStrandXPBD

__all__ = ["Control", "Model", "State", "build_model", "spatial_order", "SolverStrandXPBD", "SimSceneError",
           "load_sim_scene", "strip_simulation"]
