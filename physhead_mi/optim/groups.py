"""Parameter groups with learning-rate schedules on ``mi.ad.Adam``; optimiser state that follows
the Gaussians through densification and pruning, and that is saved as plain arrays.

A fitting stage names its variables (Dr.Jit arrays or tensors, one per key) and puts each in a
group (``position``, ``features``, ``opacity`` ...). A group has one schedule
(:class:`Schedule`, the ``<group name="...">`` keys of a fitting scene). :class:`GroupOptimizer`
holds one ``mi.ad.Adam`` for all keys and sets every key's learning rate from its group's
schedule at each step (:meth:`GroupOptimizer.set_step`).

**Changing the parameter count.** ``mi.ad.Adam`` resets a key's moments when a value of another
shape is assigned. :meth:`GroupOptimizer.reindex` instead gathers the rows of the first and
second moments by ``source`` (the index arrays ``gaussians.binding.densify_clone / densify_split
/ prune`` return: new row ``i`` came from old row ``source[i]``), so a kept Gaussian keeps its
moments and a clone or split child starts with its parent's. The step counter ``t`` (Adam's bias
correction) is per key and unchanged.

This relies on the layout of ``drjit.opt.Adam.state[key]`` in Dr.Jit 1.5: ``(value, promoted,
lr, (t, m, v, v_max))`` with ``m``, ``v`` flat arrays of the value's width; :func:`_adam_extra`
checks it and fails loudly on another layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from ..errors import PhysheadError
from ..xmlsyntax import meta

__all__ = ["Schedule", "lr_at", "GroupOptimizer", "OptimizerStateError"]


class OptimizerStateError(PhysheadError, ValueError):
    """Optimiser state that does not fit the parameters (shape, key or layout)."""


@dataclass
class Schedule:
    """One group's learning rate over the run (the keys of ``<group name="...">``).

    Exponential (log-linear) decay from ``lr`` at step 0 to ``lr_final`` at ``decay_steps``
    (−1: the run's ``iterations``), times a warm-up factor that rises from ``warmup_start`` to 1
    along a quarter sine over ``warmup_steps`` — GaussianAvatars' ``get_expon_lr_func``
    (``lr_delay_mult`` = ``warmup_start``, ``lr_delay_steps`` = ``warmup_steps``). Both rates are
    multiplied by ``scale`` (GaussianAvatars scales the position rates by the scene extent).
    ``lr_final`` −1 means constant. Position, GaussianAvatars: ``lr 5e-3, lr_final 5e-5,
    scale = extent``.
    """
    lr: float = field(default=1e-3, metadata=meta("initial learning rate", 0.0))
    lr_final: float = field(default=-1.0, metadata=meta("final learning rate (-1: = lr)", -1.0))
    decay_steps: int = field(default=-1, metadata=meta("steps to reach lr_final (-1: iterations)", -1))
    warmup_steps: int = field(default=0, metadata=meta("steps of the sine warm-up", 0))
    warmup_start: float = field(default=1.0, metadata=meta("warm-up factor at step 0", 0.0, 1.0))
    scale: float = field(default=1.0, metadata=meta("multiplies lr and lr_final", 0.0))

    def __post_init__(self):
        if self.lr_final == 0.0 and self.lr > 0:
            raise ValueError("lr_final must be > 0 for an exponential decay (-1: constant)")
        if self.lr_final != -1.0 and self.lr_final < 0:
            raise ValueError(f"lr_final={self.lr_final}: must be > 0, or -1 for a constant rate")


def lr_at(s: Schedule, step: int, iterations: int) -> float:
    """The learning rate of schedule ``s`` at ``step`` (0-based) of a run of ``iterations``."""
    if s.lr == 0.0:
        return 0.0
    if s.warmup_steps > 0:
        ramp = min(max(step / s.warmup_steps, 0.0), 1.0)
        warm = s.warmup_start + (1.0 - s.warmup_start) * math.sin(0.5 * math.pi * ramp)
    else:
        warm = 1.0
    if s.lr_final < 0:
        return s.scale * warm * s.lr
    n = iterations if s.decay_steps < 0 else s.decay_steps
    t = min(max(step / n, 0.0), 1.0) if n > 0 else 1.0
    return s.scale * warm * math.exp(math.log(s.lr) * (1 - t) + math.log(s.lr_final) * t)


def _adam_extra(opt, key: str):
    entry = opt.state[key]
    if len(entry) != 4 or not isinstance(entry[3], tuple) or len(entry[3]) != 4:
        raise OptimizerStateError(f"unexpected drjit.opt.Adam state layout for {key!r} "
                                  f"(expected (value, promoted, lr, (t, m, v, v_max)))")
    return entry


class GroupOptimizer:
    """``mi.ad.Adam`` over ``variables`` (key → differentiable array/tensor), each key in a group.

    ``groups``: group name → :class:`Schedule`; ``group_of``: key → group name. Use
    ``opt[key]`` for the current (gradient-tracking) value, :meth:`set_step` before each step,
    :meth:`step` after the backward pass.
    """

    def __init__(self, variables: dict, group_of: dict[str, str], groups: dict[str, Schedule],
                 iterations: int, **adam_kw):
        missing = sorted(set(group_of.values()) - set(groups))
        if missing:
            raise OptimizerStateError(f"no schedule for group(s) {missing}; have {sorted(groups)}")
        if set(group_of) != set(variables):
            raise OptimizerStateError(f"variables {sorted(variables)} and their groups "
                                      f"{sorted(group_of)} name different keys")
        self.groups, self.group_of, self.iterations = groups, dict(group_of), int(iterations)
        self.adam = mi.ad.Adam(lr=1.0, **adam_kw)
        for key, value in variables.items():
            self.adam[key] = value
        self.step_index = 0

    def __getitem__(self, key: str):
        return self.adam[key]

    def keys(self):
        return list(self.adam.keys())

    def learning_rates(self) -> dict[str, float]:
        """Group → learning rate at the current step."""
        return {g: lr_at(s, self.step_index, self.iterations) for g, s in self.groups.items()}

    def set_step(self, step: int) -> None:
        """Set every key's learning rate to its group's schedule at ``step``."""
        self.step_index = int(step)
        lrs = self.learning_rates()
        self.adam.set_learning_rate({k: lrs[g] for k, g in self.group_of.items()})

    def step(self) -> None:
        """One Adam step on the gradients accumulated since the last step."""
        self.adam.step()

    def reindex(self, key: str, value, source, row: int) -> None:
        """Set ``key`` to ``value`` (a new count of rows of ``row`` values each) and gather its
        moments by ``source`` [rows_new] (old row of each new row)."""
        source = np.asarray(source, dtype=np.int64)
        old_value, promoted, lr, (t, m, v, vmax) = _adam_extra(self.adam, key)
        n_old = dr.width(old_value.array if dr.is_tensor_v(old_value) else old_value) // row
        if source.size and (source.min() < 0 or source.max() >= n_old):
            raise OptimizerStateError(f"{key}: source indices outside [0, {n_old})")
        width = dr.width(value.array if dr.is_tensor_v(value) else value)
        if width != source.size * row:
            raise OptimizerStateError(f"{key}: {width} values for {source.size} rows of {row}")
        flat = (source[:, None] * row + np.arange(row)[None, :]).ravel()
        UInt = dr.uint32_array_t(type(m))
        idx = UInt(flat.astype(np.uint32))
        gathered = tuple(None if a is None else dr.gather(type(a), a, idx) for a in (m, v, vmax))
        self.adam[key] = value  # a new shape: Adam resets; then put the gathered moments back
        new_value, promoted, _, _ = _adam_extra(self.adam, key)
        self.adam.state[key] = (new_value, promoted, lr, (t, *gathered))

    # ---- state as arrays (checkpoints) --------------------------------------------------------
    def state_arrays(self) -> tuple[dict[str, np.ndarray], dict]:
        """``(arrays, info)``: per key ``value`` (with its shape), ``m``, ``v`` as NumPy, and
        ``{key: {"t": Adam step count, "shape": [...]}}`` plus the step index."""
        arrays, info = {}, {"step_index": self.step_index, "keys": {}}
        for key in self.adam.keys():
            value, _, _, (t, m, v, vmax) = _adam_extra(self.adam, key)
            arrays[f"value/{key}"] = np.array(dr.detach(value))
            arrays[f"m/{key}"] = np.array(m)
            arrays[f"v/{key}"] = np.array(v)
            if vmax is not None:
                arrays[f"vmax/{key}"] = np.array(vmax)
            info["keys"][key] = {"t": int(np.array(t).ravel()[0]) if dr.width(t) else 0,
                                 "shape": list(dr.shape(value))}
        return arrays, info

    def load_state_arrays(self, arrays: dict, info: dict) -> None:
        """Restore what :meth:`state_arrays` returned (the same keys; shapes may differ)."""
        if set(info["keys"]) != set(self.adam.keys()):
            raise OptimizerStateError(f"checkpoint keys {sorted(info['keys'])} differ from the "
                                      f"stage's {sorted(self.adam.keys())}")
        for key, meta_ in info["keys"].items():
            cur = self.adam[key]
            tp = type(cur)
            vals = np.asarray(arrays[f"value/{key}"])
            value = tp(vals) if dr.is_tensor_v(tp) else tp(vals.ravel())
            self.adam[key] = value
            new_value, promoted, lr, (t, m, v, vmax) = _adam_extra(self.adam, key)
            Flat = type(m)
            loaded = [Flat(np.asarray(arrays[f"{n}/{key}"]).ravel()) for n in ("m", "v")]
            vm = Flat(np.asarray(arrays[f"vmax/{key}"]).ravel()) if vmax is not None else None
            T = type(t)
            self.adam.state[key] = (new_value, promoted, lr, (T(meta_["t"]), *loaded, vm))
        self.set_step(int(info["step_index"]))
