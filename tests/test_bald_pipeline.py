"""The bald stage end to end on tiny captures (2 views x 2 timesteps, 32², 50 rigid strands):
hair-free captures come back unchanged, every frame is written, the errors name the key."""

import json
import shutil
import sys

import cv2
import numpy as np
import pytest

from physhead_mi.bald.config import BaldError, BlendConfig, parse_bald_string
from physhead_mi.bald.pipeline import run_bald
from test_capture_bald import tiny_capture

SCENE = """<scene version="3.0.0">
    <bald>
        <string name="capture" value="$capture"/>
        <remover type="$remover"/>
        <texture><integer name="resolution" value="32"/><integer name="iterations" value="3"/>
                 <integer name="views_per_step" value="1"/></texture>
        <blend><integer name="spp" value="4"/><integer name="mask_samples" value="2"/></blend>
        $masks
    </bald>
</scene>"""


def _cfg(capture, remover="texture", masks=""):
    return parse_bald_string(SCENE.replace("$masks", masks), capture=str(capture), remover=remover)


@pytest.fixture(scope="module")
def caps(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bald")
    return tmp, tiny_capture(tmp / "hair"), tiny_capture(tmp / "bare", hair="none")


def _rgb8(path):
    return cv2.imread(str(path), cv2.IMREAD_COLOR)


def test01_capture_without_hair_comes_back_unchanged(caps):
    tmp, _, bare = caps
    out = tmp / "out_bare"
    run_bald(_cfg(bare), out, log=lambda *_: None)
    names = sorted(p.name for p in (bare / "images").glob("*.png"))
    assert names == sorted(p.name for p in (out / "bald").glob("*.png")) and len(names) == 4
    for n in names:
        assert np.array_equal(_rgb8(out / "bald" / n), _rgb8(bare / "images" / n)), n


def test02_capture_with_hair_writes_every_frame_texture_views_and_metrics(caps):
    tmp, hair, _ = caps
    out = tmp / "out_hair"
    m = run_bald(_cfg(hair), out, log=lambda *_: None)
    assert sorted(p.name for p in (out / "bald").glob("*.png")) == \
        sorted(p.name for p in (hair / "images").glob("*.png"))
    for key in ("texture.png", "texture.exr", "views.json", "metrics.json"):
        assert (out / key).is_file()
    disk = json.loads((out / "metrics.json").read_text())
    assert disk["provider"] == "texture" and len(disk["per_frame"]) == 4
    assert m["psnr_hidden"] is not None and np.isfinite(m["psnr_hidden"])
    # the hair region changed, everything else is the input's bytes
    from physhead_mi.bald.removers import dilate

    for f in (hair / "images").glob("*.png"):
        a, b = _rgb8(f), _rgb8(out / "bald" / f.name)
        region = dilate(cv2.imread(str(hair / "hair_masks" / f.name), cv2.IMREAD_UNCHANGED),
                        BlendConfig().dilate)
        assert np.array_equal(a[~region], b[~region])
        assert region.sum() > 0 and np.abs(a[region].astype(int) - b[region]).max() > 10
    # the bald copies are closer to the ground truth than the input is (hair region and whole)
    from physhead_mi.bald.pipeline import evaluate
    from physhead_mi.data.dataset import read_capture

    frames = []
    for r in read_capture(hair).frames():
        hidden = r.load_mask("bald_fg_mask_path") * r.load_mask("hair_mask_path")
        frames.append((r.image_path.name, _rgb8(r.image_path)[..., ::-1],
                       _rgb8(r.bald_file_path)[..., ::-1], hidden))
    before = evaluate(frames)
    assert m["psnr_hidden"] > before["psnr_hidden"] + 3 and m["psnr_full"] > before["psnr_full"] + 1
    # pooled hidden PSNR agrees with the per-frame ones (weights = hidden pixels)
    per = [p for p in m["per_frame"] if p["psnr_hidden"] is not None]
    mse = sum(p["hidden_pixels"] * 10 ** (-p["psnr_hidden"] / 10) for p in per) / \
        sum(p["hidden_pixels"] for p in per)
    assert abs(10 * np.log10(1 / mse) - m["psnr_hidden"]) < 0.01


def _drop_key(src, dst, key):
    shutil.copytree(src, dst)
    for j in dst.glob("transforms*.json"):
        d = json.loads(j.read_text())
        for f in d["frames"]:
            f.pop(key, None)
        j.write_text(json.dumps(d))
    return dst


def test03_missing_hair_masks_name_the_key_and_the_masks_option(caps):
    tmp, hair, _ = caps
    cap = _drop_key(hair, tmp / "no_masks", "hair_mask_path")
    with pytest.raises(BaldError, match=r"no 'hair_mask_path' .*<masks type=\"command\">"):
        run_bald(_cfg(cap), tmp / "o3", log=lambda *_: None)
    # a masks program writing empty masks: the stage runs, and with no hair leaves the frames alone
    code = "import sys, cv2, numpy as np; cv2.imwrite(sys.argv[2], np.zeros(cv2.imread(sys.argv[1]).shape[:2], np.uint8))"
    masks = (f'<masks type="command"><string name="arg" value="{sys.executable}"/>'
             f'<string name="arg" value="-c"/><string name="arg" value="{code}"/>'
             f'<string name="arg" value="{{image}}"/><string name="arg" value="{{output}}"/>'
             f'<string name="cache_dir" value=""/></masks>')
    out = tmp / "o3b"
    run_bald(_cfg(cap, masks=masks), out, log=lambda *_: None)
    assert len(list((out / "hair_masks").glob("*.png"))) == 4
    for f in (cap / "images").glob("*.png"):
        assert np.array_equal(_rgb8(out / "bald" / f.name), _rgb8(f))


def test04_oracle_refused_without_ground_truth_and_selects_views_with_it(caps):
    tmp, hair, _ = caps
    cap = _drop_key(hair, tmp / "no_gt", "bald_file_path")
    with pytest.raises(BaldError, match=r"remover 'oracle': view 00000_00 has no 'bald_file_path'"):
        run_bald(_cfg(cap, remover="oracle"), tmp / "o4", log=lambda *_: None)
    out = tmp / "o4b"
    m = run_bald(_cfg(hair, remover="oracle"), out, log=lambda *_: None)
    views = json.loads((out / "views.json").read_text())["views"]
    assert [v["view"] for v in views] == ["00000_00", "00000_01"] and all(v["kept"] for v in views)
    assert m["provider"] == "oracle"
