"""FLAME linear blend skinning in NumPy float64: the slow, obvious reference.

The Dr.Jit version (:mod:`physhead_mi.flame.lbs`) is tested against it. Steps (FLAME / SMPL):

1. ``v_shaped = v_template + static_offset + shapedirs · [shape, expr]``
2. ``J = J_regressor · v_shaped``
3. ``R_k = rodrigues(pose_k)`` for the 5 joints; pose correctives
   ``v_posed = v_shaped + posedirs^T · vec(R_1..4 − I)``
4. kinematic chain ``G_k = G_parent · [R_k | J_k − J_parent]``, ``A_k = G_k · [I | −J_k]``
5. ``v = Σ_k w_k A_k · v_posed + translation``
"""

from __future__ import annotations

import numpy as np

from ..gaussians.quaternion import rodrigues
from .model import FlameModel
from .params import FlameParams, padded


def shaped_vertices(model: FlameModel, params: FlameParams) -> np.ndarray:
    """Template + static offset + shape/expression blend shapes [V,3]."""
    betas = np.concatenate([padded(params.shape, model.n_shape, "shape"),
                            padded(params.expr, model.n_expr, "expr")])
    v = model.v_template.astype(np.float64)
    if params.static_offset is not None and np.size(params.static_offset):
        v = v + np.asarray(params.static_offset, dtype=np.float64).reshape(-1, 3)
    return v + model.shapedirs @ betas


def joint_transforms(model: FlameModel, params: FlameParams, v_shaped: np.ndarray):
    """(rotations R [5,3,3], global transforms G [5,4,4], skinning transforms A [5,4,4])."""
    J = model.J_regressor @ v_shaped
    R = rodrigues(np.asarray(params.full_pose).reshape(-1, 3))
    parents = model.parents
    G = np.zeros((model.n_joints, 4, 4))
    for k in range(model.n_joints):
        local = np.eye(4)
        local[:3, :3] = R[k]
        local[:3, 3] = J[k] - (J[parents[k]] if k > 0 else 0.0)
        G[k] = local if k == 0 else G[parents[k]] @ local
    A = G.copy()
    A[:, :3, 3] -= np.einsum("kij,kj->ki", G[:, :3, :3], J)
    return R, G, A


def flame_vertices_numpy(model: FlameModel, params: FlameParams, return_joints: bool = False):
    """Posed vertices [V,3] (float64, metres); with ``return_joints`` also posed joints [5,3]."""
    v_shaped = shaped_vertices(model, params)
    R, G, A = joint_transforms(model, params, v_shaped)
    pose_feature = (R[1:] - np.eye(3)).reshape(-1)
    v_posed = v_shaped + (pose_feature @ model.posedirs).reshape(-1, 3)
    T = np.einsum("vk,kij->vij", model.weights, A)
    v = np.einsum("vij,vj->vi", T[:, :3, :3], v_posed) + T[:, :3, 3]
    v = v + np.asarray(params.translation, dtype=np.float64)
    if return_joints:
        return v, G[:, :3, 3] + np.asarray(params.translation, dtype=np.float64)
    return v


def head_transform(model: FlameModel, params: FlameParams):
    """The rigid motion of the skull: ``(R [3,3], t [3])`` with ``x_posed = R·x_rest + t``.

    It is the skinning transform of the neck joint (1), which carries the scalp: global rotation
    · neck pose about the shaped joints, plus translation. Hair roots on the scalp follow it
    (the bundled head's scalp has weight 1 on joint 1 and no pose correctives).
    """
    p = params.to_numpy() if not isinstance(params.rotation, np.ndarray) else params
    _, _, A = joint_transforms(model, p, shaped_vertices(model, p))
    return A[1, :3, :3].copy(), A[1, :3, 3] + np.asarray(p.translation, dtype=np.float64)


def posed_joints(model: FlameModel, params: FlameParams) -> np.ndarray:
    """Posed joint positions [5,3] (metres, with translation)."""
    return flame_vertices_numpy(model, params, return_joints=True)[1]
