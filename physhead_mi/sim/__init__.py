"""physhead_mi.sim — the strand simulator (XPBD, Dr.Jit, scene-declared effects).

- :mod:`.model`: :class:`Model` (static), :class:`State`, :class:`Control`, :func:`build_model`,
  :func:`spatial_order` (the strand order that keeps SIMD packets coherent)
- :mod:`.solver`: :class:`SolverStrandXPBD` (``step(state_in, state_out, control, dt)``)
- :mod:`.step`: the frame, written once for Dr.Jit and NumPy
- :mod:`.scene`: ``<simulation type="xpbd">`` scene files → typed configs (:func:`load_sim_scene`)
- :mod:`.colliders`, :mod:`.head`: head colliders (spheres, capsules, SDF grid), head motion
- :mod:`.guides`: farthest-point guides, k-NN propagation (:class:`Propagator`)
- :mod:`.run`: :class:`Simulation`, :func:`simulate`; :mod:`.command`: ``physhead-mi simulate``

See docs/simulation.md.
"""

from .model import Control, Model, State, build_model, spatial_order
from .scene import SimSceneError, load_sim_scene, strip_simulation
from .solver import SolverStrandXPBD

__all__ = ["Control", "Model", "State", "build_model", "spatial_order", "SolverStrandXPBD", "SimSceneError",
           "load_sim_scene", "strip_simulation"]
