"""The hairy frames as head-layer targets (the no-layering and single-layer rows).

The head stage fits ``BALD/bald/TTTTT_CC.png`` in the head mask ``bald_fg_mask_path``. For the
rows that fit the head on the hairy frames, :func:`hairy_targets` writes a view of the capture
whose bald frames are the hairy images and whose head mask is the full foreground mask (hair
included): the capture's own files, referenced by absolute paths, nothing rendered again.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path


def hairy_targets(capture, out) -> tuple[Path, Path]:
    """``(capture view, bald folder)`` under ``out`` for ``-D capture=... -D bald=...``."""
    src, out = Path(capture).resolve(), Path(out)
    cap, bald = out / "capture", out / "bald_hairy"
    (bald / "bald").mkdir(parents=True, exist_ok=True)
    cap.mkdir(parents=True, exist_ok=True)
    for js in sorted(src.glob("transforms*.json")):
        data = json.loads(js.read_text())
        for f in data.get("frames", []):
            for key in ("file_path", "fg_mask_path", "flame_param_path", "hair_mask_path",
                        "face_mask_path", "bald_file_path", "strands_path", "bald_fg_mask_path",
                        "bald_face_mask_path"):
                if f.get(key):
                    f[key] = str((js.parent / f[key]).resolve())
            f["bald_file_path"] = f["file_path"]
            f["bald_fg_mask_path"] = f["fg_mask_path"]
            name = f"{int(f['timestep_index']):05d}_{int(f['camera_index']):02d}.png"
            target = bald / "bald" / name
            if not target.exists():
                shutil.copyfile(f["file_path"], target)
        (cap / js.name).write_text(json.dumps(data, indent=2))
    for name in ("manifest.json", "canonical_flame_param.npz"):
        if (src / name).is_file():
            shutil.copyfile(src / name, cap / name)
    return cap, bald
