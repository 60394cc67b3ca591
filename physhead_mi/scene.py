"""Moved to :mod:`physhead_mi.mitsuba_scene` (re-export kept until every branch is merged)."""
from .mitsuba_scene import SceneError, explain_parser_error, known_plugin_names, load_scene, parse_defines  # noqa: F401
