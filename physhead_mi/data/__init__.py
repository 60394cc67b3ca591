"""physhead_mi.data: capture datasets (GaussianAvatars / NeRSemble layout) and the synthetic capture.

- :mod:`.cameras`   ``Camera`` (OpenCV intrinsics + camera-to-world), rigs, ``camera_to_sensor``
- :mod:`.dataset`   ``read_capture`` (typed records, clear errors), the writer
- :mod:`.synthetic` ``generate_capture``: path-traced ground truth (RGB, bald, masks, strands)
- :mod:`.capture_scene` ``load_capture_scene`` for ``<capture>`` scene files
- :mod:`.texture`, :mod:`.lighting`, :mod:`.subject`: the procedural subject and its light
See ``docs/capture.md``.
"""

from .cameras import Camera, CameraError, RigConfig, camera_to_sensor, ring_rig, sphere_cap_rig
from .dataset import Capture, CaptureError, FrameRecord, read_capture, read_flame_npz

__all__ = ["Camera", "CameraError", "Capture", "CaptureError", "FrameRecord", "RigConfig",
           "camera_to_sensor", "read_capture", "read_flame_npz", "ring_rig", "sphere_cap_rig"]
