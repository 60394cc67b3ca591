"""The hairy frames as head-layer targets (the no-layering and single-layer rows).

The head stage fits ``BALD/bald/TTTTT_CC.png`` in the head mask ``bald_fg_mask_path``. For the
rows that fit the head on the hairy frames, :func:`hairy_targets` writes a copy of the capture
(the reader refuses paths that leave a capture folder) whose bald frames are the hairy images and
whose head mask is the full foreground mask (hair included), and a bald folder of the hairy
images. Nothing is rendered again.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

SKIP = ("motions", "static", "bald", "bald_exr")


def hairy_targets(capture, out) -> tuple[Path, Path]:
    """``(capture copy, bald folder)`` under ``out`` for ``-D capture=... -D bald=...``."""
    src, out = Path(capture).resolve(), Path(out)
    cap, bald = out / "capture", out / "bald_hairy"
    if cap.exists():
        shutil.rmtree(cap)
    shutil.copytree(src, cap, ignore=lambda d, names: [n for n in names if Path(d) == src and n in SKIP])
    # the copy is a changed capture (its JSONs differ, its bald/ left out): not the capture
    # command's output any more, so without that command's file listing
    from ..io.output import MANIFEST

    (cap / MANIFEST).unlink(missing_ok=True)
    (bald / "bald").mkdir(parents=True, exist_ok=True)
    for js in sorted(cap.glob("transforms*.json")):
        data = json.loads(js.read_text())
        for f in data.get("frames", []):
            f["bald_file_path"] = f["file_path"]
            f["bald_fg_mask_path"] = f["fg_mask_path"]
            name = f"{int(f['timestep_index']):05d}_{int(f['camera_index']):02d}.png"
            shutil.copyfile(js.parent / f["file_path"], bald / "bald" / name)
        js.write_text(json.dumps(data, indent=2))
    return cap, bald
