"""Benchmark peers of the strand simulator (optional: each module needs its own package, e.g.
``numba_step`` needs Numba from the ``bench`` extra). Nothing in the library imports them."""
