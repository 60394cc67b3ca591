"""FLAME: model files (official ``.pkl`` via a restricted unpickler, ``.npz``), the bundled
procedural head, parameters, and linear blend skinning (Dr.Jit, with a NumPy reference).

>>> from physhead_mi.flame import load_flame, FlameParams, flame_vertices_numpy, head_transform
>>> model = load_flame()                     # the bundled head (no licensed data)
>>> v = flame_vertices_numpy(model, FlameParams(jaw_pose=[0.2, 0, 0]))
"""

from .lbs_reference import flame_vertices_numpy, head_transform, posed_joints, rodrigues
from .model import (JOINT_NAMES, FlameModel, FlameModelError, LandmarkEmbedding, load_flame,
                    load_landmark_embedding, region_uv_masks, save_flame_npz, subdivide_model,
                    write_template_obj)
from .params import FlameParams, FlameParamsError
from .safe_pickle import UnsafePickleError

__all__ = ["FlameModel", "FlameModelError", "FlameParams", "FlameParamsError", "JOINT_NAMES",
           "LandmarkEmbedding", "UnsafePickleError", "flame_vertices_numpy", "head_transform",
           "load_flame", "load_landmark_embedding", "posed_joints", "region_uv_masks", "rodrigues",
           "save_flame_npz", "subdivide_model", "write_template_obj"]
