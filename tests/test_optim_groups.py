"""Parameter groups and schedules on mi.ad.Adam (physhead_mi.optim.groups): the schedule against
GaussianAvatars' formula, one learning rate per group, moments that follow their Gaussian
through densify/prune, state saved and restored exactly."""

import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from physhead_mi.gaussians.binding import densify_clone, densify_split, init_per_triangle, prune
from physhead_mi.optim.groups import GroupOptimizer, OptimizerStateError, Schedule, lr_at


def ga_expon_lr(step, lr_init, lr_final, lr_delay_steps=0, lr_delay_mult=1.0, max_steps=1000000):
    """GaussianAvatars' get_expon_lr_func (utils/general_utils.py), as they write it."""
    if step < 0 or (lr_init == 0.0 and lr_final == 0.0):
        return 0.0
    if lr_delay_steps > 0:
        delay_rate = lr_delay_mult + (1 - lr_delay_mult) * np.sin(
            0.5 * np.pi * np.clip(step / lr_delay_steps, 0, 1))
    else:
        delay_rate = 1.0
    t = np.clip(step / max_steps, 0, 1)
    return delay_rate * np.exp(np.log(lr_init) * (1 - t) + np.log(lr_final) * t)


def test01_position_schedule_is_gaussianavatars(rng):
    extent = 0.37
    s = Schedule(lr=5e-3, lr_final=5e-5, scale=extent)
    assert lr_at(s, 0, 600) == pytest.approx(5e-3 * extent, rel=1e-12)
    assert lr_at(s, 300, 600) == pytest.approx(5e-4 * extent, rel=1e-12)  # geometric midpoint
    assert lr_at(s, 600, 600) == pytest.approx(5e-5 * extent, rel=1e-12)
    assert lr_at(s, 900, 600) == pytest.approx(5e-5 * extent, rel=1e-12)  # held after the end
    w = Schedule(lr=2e-3, lr_final=1e-5, warmup_steps=50, warmup_start=0.01, decay_steps=400)
    for step in (0, 1, 17, 49, 50, 51, 200, 399, 400, 1000):
        want = ga_expon_lr(step, 2e-3, 1e-5, 50, 0.01, 400)
        assert lr_at(w, step, 10) == pytest.approx(want, rel=1e-12)
    assert lr_at(Schedule(lr=0.05), 123, 200) == 0.05  # constant
    with pytest.raises(ValueError, match="lr_final"):
        Schedule(lr=1e-3, lr_final=0.0)


def test02_one_learning_rate_per_group():
    a = mi.TensorXf(np.zeros((4, 3), np.float32))
    b = mi.Float(np.zeros(5, np.float32))
    groups = {"position": Schedule(lr=1e-2, lr_final=1e-4), "features": Schedule(lr=0.25)}
    opt = GroupOptimizer({"a": a, "b": b}, {"a": "position", "b": "features"}, groups, iterations=10)
    opt.set_step(5)
    ga = np.random.default_rng(1).normal(size=(4, 3)).astype(np.float32)
    dr.backward(dr.sum(opt["a"].array * mi.Float(ga.ravel())) + dr.sum(opt["b"] * -2.0))
    opt.step()
    # Adam's first step moves every entry by lr against the sign of its gradient
    lr_a = math.sqrt(1e-2 * 1e-4)
    assert np.allclose(np.asarray(opt["a"]), -lr_a * np.sign(ga), rtol=1e-5, atol=0)
    assert np.allclose(np.asarray(opt["b"]), 0.25, rtol=1e-5, atol=0)
    assert opt.learning_rates() == pytest.approx({"position": lr_a, "features": 0.25})
    with pytest.raises(OptimizerStateError, match="no schedule"):
        GroupOptimizer({"a": a}, {"a": "opacity"}, groups, 10)


def _steps(opt, key, grads_per_row, n_steps, row):
    for _ in range(n_steps):
        g = mi.Float(np.asarray(grads_per_row, np.float32).ravel())
        dr.backward(dr.sum(opt[key].array * g) if dr.is_tensor_v(opt[key]) else dr.sum(opt[key] * g))
        opt.step()


@pytest.mark.parametrize("op", ["clone", "split", "prune"])
def test03_moments_follow_their_gaussian(rng, op):
    """After densify/prune, every new row behaves exactly as its source row does in an optimiser
    that never changed size (same gradients): its moments came with it."""
    n, row = 6, 3
    b = init_per_triangle(n)
    b.local_means = rng.normal(size=(n, 3))
    b.opacity_logits = rng.normal(size=n)
    grads = rng.normal(size=(n, row))
    groups = {"position": Schedule(lr=0.1)}

    def make():
        o = GroupOptimizer({"p": mi.TensorXf(b.local_means.astype(np.float32))}, {"p": "position"},
                           groups, 10)
        o.set_step(0)
        _steps(o, "p", grads, 3, row)
        return o

    ref, opt = make(), make()
    mask = np.zeros(n, bool)
    mask[[1, 4]] = True
    if op == "clone":
        nb, source = densify_clone(b, mask)
    elif op == "split":
        nb, source = densify_split(b, mask, n_split=2, seed=0)
    else:
        b.face_index = np.array([0, 0, 1, 2, 2, 3])  # Gaussian 1 shares face 0: it may go
        nb, source = prune(b, mask, n_faces=4)
    old = np.asarray(opt["p"])
    new_values = old[source]  # (a split child's own position is irrelevant to its moments)
    opt.reindex("p", mi.TensorXf(new_values.astype(np.float32)), source, row)
    m_old = np.asarray(ref.adam.state["p"][3][1]).reshape(n, row)
    assert np.array_equal(np.asarray(opt.adam.state["p"][3][1]).reshape(-1, row), m_old[source])
    _steps(opt, "p", grads[source], 2, row)
    _steps(ref, "p", grads, 2, row)
    assert np.array_equal(np.asarray(opt["p"]), np.asarray(ref["p"])[source])
    assert len(source) == nb.count and len(source) != n


def test04_reindex_refuses_bad_sources():
    opt = GroupOptimizer({"p": mi.Float(np.zeros(6, np.float32))}, {"p": "g"},
                         {"g": Schedule(lr=0.1)}, 10)
    with pytest.raises(OptimizerStateError, match="outside"):
        opt.reindex("p", mi.Float(np.zeros(6, np.float32)), [0, 3], 3)
    with pytest.raises(OptimizerStateError, match="rows of 3"):
        opt.reindex("p", mi.Float(np.zeros(5, np.float32)), [0, 1], 3)


def test05_state_arrays_restore_exactly(rng):
    groups = {"g": Schedule(lr=0.05, lr_final=0.001)}
    init = {"x": mi.TensorXf(rng.normal(size=(5, 2)).astype(np.float32)),
            "y": mi.Float(rng.normal(size=7).astype(np.float32))}
    grads = {"x": rng.normal(size=10), "y": rng.normal(size=7)}

    def run(opt, steps):
        for s in steps:
            opt.set_step(s)
            loss = dr.sum(dr.square(opt["x"].array) * mi.Float(grads["x"])) + \
                dr.sum(opt["y"] * mi.Float(grads["y"]))
            dr.backward(loss)
            opt.step()

    a = GroupOptimizer(dict(init), {"x": "g", "y": "g"}, groups, 8)
    run(a, range(8))
    b = GroupOptimizer(dict(init), {"x": "g", "y": "g"}, groups, 8)
    run(b, range(4))
    arrays, info = b.state_arrays()
    c = GroupOptimizer({k: v * 0 for k, v in init.items()}, {"x": "g", "y": "g"}, groups, 8)
    c.load_state_arrays(arrays, info)
    assert info["keys"]["x"]["t"] == 4 and c.step_index == 3
    run(c, range(4, 8))
    for k in init:
        assert np.array_equal(np.asarray(a[k]), np.asarray(c[k]))
