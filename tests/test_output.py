"""Output folders: complete or absent, never mixed between runs (physhead_mi.io.output)."""

import json

import pytest

from physhead_mi.io.output import (MANIFEST, OutputDir, OutputError, atomic_write, read_manifest,
                                   write_json_atomic)


def _write(o: OutputDir, names, text="x"):
    for n in names:
        p = o.dir / n
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


def test01_complete_output_has_manifest_listing_its_files(tmp_path):
    out = tmp_path / "run"
    with OutputDir(out, command="test") as o:
        _write(o, ["a.txt", "sub/b.txt"], "hello")
        o.manifest({"frames": 2})
    assert not (tmp_path / "run.partial").exists()
    m = read_manifest(out)
    assert m["command"] == "test" and m["frames"] == 2
    assert m["files"] == {"a.txt": 5, "sub/b.txt": 5}


def test02_non_empty_folder_refused_without_overwrite(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "old.txt").write_text("old")
    with pytest.raises(OutputError, match="not empty.*--overwrite"):
        OutputDir(out)
    OutputDir(tmp_path / "empty_is_fine")  # a missing folder is fine
    (tmp_path / "empty").mkdir()
    OutputDir(tmp_path / "empty")


def test03_overwrite_replaces_whole_folder_no_mix(tmp_path):
    out = tmp_path / "run"
    with OutputDir(out) as o:
        _write(o, ["frame0.txt", "frame1.txt", "static/s.txt"])
    with OutputDir(out, overwrite=True) as o:
        _write(o, ["frame0.txt"], "new")
    assert sorted(read_manifest(out)["files"]) == ["frame0.txt"]
    assert not (out / "frame1.txt").exists() and not (out / "static").exists()
    assert (out / "frame0.txt").read_text() == "new"


def test04_interrupt_leaves_target_untouched_and_resume_continues(tmp_path):
    out = tmp_path / "run"
    with OutputDir(out) as o:
        _write(o, ["v1.txt"], "v1")
    with pytest.raises(KeyboardInterrupt):
        with OutputDir(out, overwrite=True) as o:
            _write(o, ["v2_part.txt"])
            raise KeyboardInterrupt
    # the old complete output is intact; the staging folder has no manifest
    assert sorted(read_manifest(out)["files"]) == ["v1.txt"]
    partial = tmp_path / "run.partial"
    assert (partial / "v2_part.txt").exists() and not (partial / MANIFEST).exists()
    with pytest.raises(OutputError, match="no .physhead_output.json"):
        read_manifest(partial)
    with OutputDir(out, resume=True) as o:
        assert o.resumed and (o.dir / "v2_part.txt").exists()
        _write(o, ["v2_rest.txt"])
    assert sorted(read_manifest(out)["files"]) == ["v2_part.txt", "v2_rest.txt"]


def test05_fresh_run_clears_stale_staging(tmp_path):
    out = tmp_path / "run"
    (tmp_path / "run.partial").mkdir()
    (tmp_path / "run.partial" / "stale.txt").write_text("stale")
    with OutputDir(out) as o:
        _write(o, ["new.txt"])
    assert sorted(read_manifest(out)["files"]) == ["new.txt"]


def test06_resume_a_finished_folder(tmp_path):
    out = tmp_path / "run"
    with OutputDir(out) as o:
        _write(o, ["a.txt"])
    with OutputDir(out, resume=True) as o:
        assert o.resumed and (o.dir / "a.txt").exists()
        _write(o, ["b.txt"])
    assert sorted(read_manifest(out)["files"]) == ["a.txt", "b.txt"]


def test07_manifest_mismatch_refused(tmp_path):
    out = tmp_path / "run"
    with OutputDir(out) as o:
        _write(o, ["a.txt", "b.txt"], "abc")
    (out / "b.txt").write_text("changed size")
    with pytest.raises(OutputError, match="b.txt has 12 bytes"):
        read_manifest(out)
    (out / "b.txt").unlink()
    with pytest.raises(OutputError, match="b.txt is listed"):
        read_manifest(out)
    (out / MANIFEST).write_text("{not json")
    with pytest.raises(OutputError, match="unreadable manifest"):
        read_manifest(out)


def test08_subfolder_of_existing_output(tmp_path):
    avatar = tmp_path / "avatar"
    with OutputDir(avatar / "head") as o:
        _write(o, ["binding.npz"])
    with OutputDir(avatar / "hair") as o:
        _write(o, ["strands.npz"])
    assert read_manifest(avatar / "head")["files"] == {"binding.npz": 1}
    assert read_manifest(avatar / "hair")["files"] == {"strands.npz": 1}


def test09_atomic_write_keeps_old_file_on_error(tmp_path):
    p = tmp_path / "x.json"
    write_json_atomic(p, {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_write(p, "w") as f:
            f.write('{"a": 2, "trunc')
            raise RuntimeError("killed")
    assert json.loads(p.read_text()) == {"a": 1}
    assert [q.name for q in tmp_path.iterdir()] == ["x.json"]  # no temporary left behind
