"""Benchmark peers of the strand simulator, outside the installed package: the frame of
:mod:`physhead_mi.sim.step` ported to Numba (``numba_step``, float64) and Warp (``warp_step``,
float32), from the ``bench`` extra. They import only public names of ``physhead_mi``; the
benchmark (``scripts/bench_sim.py``) and ``tests/test_sim_peers.py`` put ``scripts/`` on the path."""
