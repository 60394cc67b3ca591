"""Moved to :mod:`physhead_mi.gaussians.gaussian_set` (re-export kept until every branch is merged)."""
from .gaussian_set import ELLIPSOID_STRUCT_SIZE, UNIT_QUAT_TOL, GaussianSet, GaussianSetError, from_ellipsoid_data, sh_degree_from_count, to_ellipsoid_data  # noqa: F401
