"""physhead_mi.gaussians: 3D Gaussians (GaussianSet), SH, 3DGS .ply I/O, Mitsuba shapes.

Owners: ``gaussian_set``, ``shape``, ``proxy``, ``sh``, ``ply`` — integrator; ``strands`` — strands;
``binding`` — FLAME. Import submodules directly (``from physhead_mi.gaussians.gaussian_set import
GaussianSet``); nothing here imports Mitsuba at package import time.
"""
