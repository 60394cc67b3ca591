"""Benchmark: FLAME LBS in Dr.Jit against the NumPy float64 reference, and the triangle-binding
transform (local → world Gaussians) against its NumPy reference.

Tables (one run, same machine):

1. LBS forward and forward+backward (reverse mode, gradients on shape, expression and all
   poses) for the bundled head (~5k vertices; all 300+100 components, and 100+50) and its 4×
   subdivision (~22k vertices); the error column is the max vertex distance (m) to the float64
   reference. The blend-shape product dominates: time follows the component count K;
2. binding transform for 10k / 100k Gaussians (bound to the subdivided head's triangles,
   several per triangle), forward and forward+backward; error = max |Δ mean| to the reference.

First (compiling) calls are reported apart from warm ones (median of ``--repeats``);
timings use ``dr.sync_thread()`` inside the timer. ``--quick`` runs the small sizes in well
under a minute; ``--plot FILE.png`` draws time per size.

    python scripts/bench_flame.py --quick
    python scripts/bench_flame.py --repeats 10 --plot bench_flame.png
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np


@dataclass
class Row:
    task: str
    size: int
    components: int   # shape + expression components (LBS); 0 for the binding
    method: str
    first_ms: float
    warm_ms: float
    error: float


def timed(fn, repeats: int) -> tuple[object, float, float]:
    """(result of the first call, first-call ms, median warm ms); fn must sync itself."""
    t0 = time.perf_counter()
    out = fn()
    first = (time.perf_counter() - t0) * 1e3
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        warm.append((time.perf_counter() - t0) * 1e3)
    return out, first, float(np.median(warm))


def _random_params(model, rng):
    from physhead_mi.flame import FlameParams

    return FlameParams(shape=rng.normal(size=model.n_shape) * 0.5, expr=rng.normal(size=model.n_expr) * 0.5,
                       rotation=rng.normal(size=3) * 0.2, neck_pose=rng.normal(size=3) * 0.2,
                       jaw_pose=[0.2, 0.0, 0.0], eyes_pose=rng.normal(size=6) * 0.1,
                       translation=rng.normal(size=3) * 0.05)


def _drjit_params(p):
    import drjit as dr
    import mitsuba as mi

    q = p.to_numpy()
    for name in ("shape", "expr", "rotation", "neck_pose", "jaw_pose", "eyes_pose", "translation"):
        x = mi.Float(np.asarray(getattr(q, name), np.float32))
        dr.enable_grad(x)
        setattr(q, name, x)
    return q


def bench_lbs(model, repeats, rng) -> list[Row]:
    import drjit as dr
    import mitsuba as mi
    from physhead_mi.flame import flame_vertices_numpy
    from physhead_mi.flame.lbs import flame_vertices

    p = _random_params(model, rng)
    ref, t_first, t_warm = timed(lambda: flame_vertices_numpy(model, p), repeats)
    K = model.n_shape + model.n_expr
    rows = [Row("LBS fwd", model.n_vertices, K, "NumPy f64 (reference)", t_first, t_warm, 0.0)]

    def fwd():
        v = flame_vertices(model, p)
        dr.eval(v)
        dr.sync_thread()
        return v

    v, t_first, t_warm = timed(fwd, repeats)
    rows.append(Row("LBS fwd", model.n_vertices, K, "Dr.Jit", t_first, t_warm,
                    float(np.abs(v.numpy() - ref).max())))
    w = mi.TensorXf(rng.normal(size=(model.n_vertices, 3)).astype(np.float32))

    def fwd_bwd():
        q = _drjit_params(p)
        loss = dr.sum(flame_vertices(model, q) * w, axis=None)
        dr.backward(loss)
        g = dr.grad(q.expr)
        dr.eval(g, dr.grad(q.shape), dr.grad(q.jaw_pose))
        dr.sync_thread()
        return g

    _, t_first, t_warm = timed(fwd_bwd, repeats)
    rows.append(Row("LBS fwd+bwd", model.n_vertices, K, "Dr.Jit", t_first, t_warm, float("nan")))
    return rows


def bench_binding(model, n_gaussians, repeats, rng) -> list[Row]:
    import drjit as dr
    import mitsuba as mi
    from physhead_mi.flame import FlameParams, flame_vertices_numpy
    from physhead_mi.gaussians.binding import (TriangleBinding, binding_table, bound_gaussians,
                                               bound_gaussians_numpy)

    F = len(model.f)
    fi = rng.integers(0, F, n_gaussians)
    b = TriangleBinding(face_index=fi, local_means=rng.normal(size=(n_gaussians, 3)) * 0.3,
                        log_scales=rng.normal(size=(n_gaussians, 3)) * 0.3,
                        local_quats=rng.normal(size=(n_gaussians, 4)), opacity_logits=rng.normal(size=n_gaussians),
                        sh=np.zeros((n_gaussians, 1, 3)))
    verts = flame_vertices_numpy(model, FlameParams(jaw_pose=[0.2, 0, 0]))
    ref, t_first, t_warm = timed(lambda: bound_gaussians_numpy(b, verts, model.f), repeats)
    rows = [Row("binding fwd", n_gaussians, 0, "NumPy f64 (reference)", t_first, t_warm, 0.0)]
    bd = b.to_drjit()
    table = binding_table(model.f, b)
    vd = mi.TensorXf(verts.astype(np.float32))

    def fwd():
        g = bound_gaussians(bd, vd, model.f, table=table)
        dr.eval(g.means, g.scales, g.quats, g.opacities)
        dr.sync_thread()
        return g

    g, t_first, t_warm = timed(fwd, repeats)
    rows.append(Row("binding fwd", n_gaussians, 0, "Dr.Jit", t_first, t_warm,
                    float(np.abs(g.means.numpy() - ref.means).max())))
    wm = mi.TensorXf(rng.normal(size=(n_gaussians, 3)).astype(np.float32))

    def fwd_bwd():
        for x in (bd.local_means, bd.log_scales, bd.local_quats):
            dr.enable_grad(x)
        v = mi.TensorXf(vd)
        dr.enable_grad(v)
        g = bound_gaussians(bd, v, model.f, table=table)
        loss = dr.sum(g.means * wm, axis=None) + dr.sum(g.scales * wm, axis=None) + dr.sum(g.quats, axis=None)
        dr.backward(loss)
        dr.eval(dr.grad(bd.local_means), dr.grad(bd.local_quats), dr.grad(v))
        dr.sync_thread()

    _, t_first, t_warm = timed(fwd_bwd, repeats)
    rows.append(Row("binding fwd+bwd", n_gaussians, 0, "Dr.Jit", t_first, t_warm, float("nan")))
    return rows


def print_table(rows: list[Row]) -> None:
    print(f"{'task':<16} {'size':>7} {'K':>4} {'method':<22} {'first ms':>9} {'warm ms':>9} {'vs NumPy':>9} "
          f"{'max error':>10}")
    # the NumPy reference has no backward pass: the ratio compares like with like (fwd only)
    ref = {(r.task, r.size, r.components): r.warm_ms for r in rows if r.method.startswith("NumPy")}
    for r in rows:
        peer = ref.get((r.task, r.size, r.components))
        ratio = "" if r.method.startswith("NumPy") or peer is None else f"{peer / r.warm_ms:8.1f}x"
        err = "" if np.isnan(r.error) else f"{r.error:10.2e}"
        k = str(r.components) if r.components else "-"
        print(f"{r.task:<16} {r.size:>7} {k:>4} {r.method:<22} {r.first_ms:9.1f} {r.warm_ms:9.2f} {ratio:>9} {err}")


def plot(rows: list[Row], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, kind in zip(axes, ("LBS", "binding")):
        for task in sorted({r.task for r in rows if r.task.startswith(kind)}):
            for method in sorted({r.method for r in rows if r.task == task}):
                sel = [r for r in rows if r.task == task and r.method == method
                       and r.components in (0, max(q.components for q in rows))]
                ax.loglog([r.size for r in sel], [r.warm_ms for r in sel], "o-", label=f"{task}, {method}")
        ax.set_xlabel("vertices" if kind == "LBS" else "Gaussians")
        ax.set_ylabel("warm time [ms]")
        ax.set_title(kind)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes only (5k vertices, 10k Gaussians)")
    ap.add_argument("--repeats", type=int, default=5, help="warm calls per measurement (median)")
    ap.add_argument("--variant", default=None, help="Mitsuba variant (default: llvm_ad_rgb / $PHYSHEAD_VARIANT)")
    ap.add_argument("--plot", default=None, help="save a plot to this PNG")
    args = ap.parse_args(argv)

    import physhead_mi

    variant = physhead_mi.set_variant(args.variant)
    from physhead_mi.flame import load_flame
    from physhead_mi.flame.model import subdivide_model

    rng = np.random.default_rng(0)
    base = load_flame()
    models = [base] if args.quick else [base, load_flame(n_shape=100, n_expr=50), subdivide_model(base)]
    print(f"variant {variant}; model {base.name}: n_shape={base.n_shape}, n_expr={base.n_expr}")
    rows = []
    for m in models:
        rows += bench_lbs(m, args.repeats, rng)
    dense = models[-1] if not args.quick else subdivide_model(load_flame(n_shape=1, n_expr=1))
    for n in ([10_000] if args.quick else [10_000, 100_000]):
        rows += bench_binding(dense, n, args.repeats, rng)
    print_table(rows)
    if args.plot:
        plot(rows, args.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
