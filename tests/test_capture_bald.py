"""Capture additions for the bald stage: the bald render's own masks and the clean ground truth
(bald frames and held-out frames at their own spp, noise floors in the manifest)."""

from pathlib import Path

import numpy as np
import pytest

from physhead_mi.data.dataset import read_capture

TINY = """<scene version="3.0.0">
    <capture type="synthetic">
        <boolean name="static" value="false"/>
        <rig><integer name="n_views" value="2"/><integer name="width" value="32"/>
             <integer name="height" value="32"/><float name="fov_x_deg" value="20"/>
             <vector name="target" value="0, 0.02, 0"/></rig>
        <render><integer name="spp" value="4"/><integer name="bald_spp" value="16"/>
                <integer name="heldout_spp" value="16"/><integer name="max_depth" value="3"/>
                <integer name="mask_samples" value="2"/></render>
        <head><integer name="texture_resolution" value="64"/></head>
        <hair><string name="source" value="$hair"/><integer name="count" value="50"/>
              <integer name="points" value="6"/><float name="radius" value="1.5e-3"/></hair>
        <motion><integer name="frames" value="$frames"/><float name="turn_deg" value="10"/></motion>
        <envmap><integer name="width" value="32"/><integer name="height" value="16"/></envmap>
    </capture>
</scene>
"""


def tiny_capture(folder: Path, hair: str = "groom", frames: int = 2) -> Path:
    """2 views x ``frames`` timesteps, 32², 4 spp (bald / held-out 16), 50 rigid strands."""
    from physhead_mi.data.capture_scene import parse_capture_string
    from physhead_mi.data.synthetic import generate_capture

    cfg = parse_capture_string(TINY, hair=hair, frames=frames)
    generate_capture(cfg, folder, progress=False)
    return folder


@pytest.fixture(scope="module")
def cap(tmp_path_factory):
    return read_capture(tiny_capture(tmp_path_factory.mktemp("cap") / "c"))


def test01_bald_masks_are_read_and_hair_only_hides(cap):
    hidden = 0.0
    for f in cap.frames():
        assert f.bald_fg_mask_path.is_file() and f.bald_face_mask_path.is_file()
        fg, bfg = f.load_mask("fg_mask_path"), f.load_mask("bald_fg_mask_path")
        face, bface = f.load_mask("face_mask_path"), f.load_mask("bald_face_mask_path")
        hair = f.load_mask("hair_mask_path")
        # hair only covers things: whatever the bald render hits, the full render hits too,
        # and the face it shows is at least the face the full render shows (8-bit rounding)
        assert np.all(bfg <= fg + 1.5 / 255)
        assert np.all(face <= bface + 1.5 / 255)
        # where the full render sees no hair, both see the same first surface
        assert np.abs(fg - bfg)[hair == 0].max() <= 1.5 / 255
        hidden += float((bfg * hair).sum())
    assert hidden > 5.0  # the hair does hide some head: the region the metric uses is not empty


def test02_ground_truth_spp_and_noise_floors_in_the_manifest(cap):
    gt = cap.manifest["ground_truth"]
    assert gt["spp"] == {"train": 4, "bald": 16, "heldout": 16}
    floors = {k: v["noise_floor_db"] for k, v in gt["noise_floor"].items()}
    # 4x the samples: about 6 dB less noise (ldsampler: more); both measured on the same view
    assert floors["bald"] > floors["train"] + 3 and floors["heldout"] > floors["train"] + 3
    assert [f.split for f in cap.frames()] == ["train", "train", "test", "test"]


def test03_spp_keys_are_checked():
    from physhead_mi.data.synthetic import RenderConfig

    with pytest.raises(ValueError, match="ldsampler needs heldout_spp = 4\\^k"):
        RenderConfig(heldout_spp=100)
    assert RenderConfig(spp=16).spp_of("bald") == 16 and RenderConfig(bald_spp=64).spp_of("bald") == 64
