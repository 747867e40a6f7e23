"""Determinism, shards, resume after SIGKILL, and bad input caught before any render."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from blender_scenes import export, scene_variant, sha256, write_scene

from ssnrb.formats import contract
from ssnrb.formats.exr import read_exr
from ssnrb.formats.frames import read_gbuffer


@pytest.fixture(scope="module")
def blend(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("scene") / "scene.blend", orbit=True)


def _gbuffers(data):
    manifest = contract.read_manifest(data)
    return {i: read_exr(contract.frame_dir(data, i) / contract.GBUFFER_FILE) for i in contract.done_frames(manifest)}


def _same(a, b):
    assert a.keys() == b.keys()
    for index in a:
        assert a[index].keys() == b[index].keys()
        for name in a[index]:
            np.testing.assert_array_equal(a[index][name], b[index][name], err_msg=f"frame {index} {name}")


def test_same_seed_same_dataset_and_shards_equal_full_run(blend, tmp_path):
    assert export(blend, tmp_path / "a", "--seed", "7", "--no-beauty", frames=3) == 0
    assert export(blend, tmp_path / "b", "--seed", "7", "--no-beauty", frames=3) == 0
    assert (tmp_path / "a" / "dataset.json").read_text() == (tmp_path / "b" / "dataset.json").read_text()
    full = _gbuffers(tmp_path / "a")
    assert sorted(full) == [0, 1, 2]
    _same(full, _gbuffers(tmp_path / "b"))
    for shard in ("1/2", "0/2"):
        assert export(blend, tmp_path / "sharded", "--seed", "7", "--no-beauty", "--shard", shard, frames=3) == 0
    _same(full, _gbuffers(tmp_path / "sharded"))
    from ssnrb.formats.shards import merge_shards

    for shard in ("0/2", "1/2"):  # a farm: each job its own folder, merged afterwards
        assert export(blend, tmp_path / f"job{shard[0]}", "--seed", "7", "--no-beauty", "--shard", shard,
                      frames=3) == 0
    merge_shards([str(tmp_path / "job0"), str(tmp_path / "job1")], str(tmp_path / "merged"))
    _same(full, _gbuffers(tmp_path / "merged"))
    assert contract.read_manifest(tmp_path / "merged")["frames"] == contract.read_manifest(tmp_path / "a")["frames"]
    states = [json.loads((contract.frame_dir(tmp_path / "a", i) / "frame.json").read_text())["state"]
              for i in range(3)]
    assert states[0]["camera"] != states[1]["camera"], "orbit camera must vary between frames"


def test_rerun_skips_finished_frames(blend, tmp_path, capsys):
    assert export(blend, tmp_path / "d", "--no-beauty", frames=2) == 0
    capsys.readouterr()
    assert export(blend, tmp_path / "d", "--no-beauty", frames=2) == 0
    assert "0 frame(s) rendered, 2 already done" in capsys.readouterr().out


def test_test_frames_get_a_reference_beauty_and_a_rerun_adds_only_that(blend, tmp_path, capsys):
    """--reference-spp renders the test frames' (i % 10 == 9) beauty again at reference quality; a re-run with
    another value re-renders only the references; more samples land closer to a higher-sample render."""
    data = tmp_path / "references"

    def reference(spp):
        assert export(blend, data, "--reference-spp", str(spp), frames=10, res=16) == 0
        channels = read_exr(contract.frame_dir(data, 9) / contract.REFERENCE_FILE)
        return np.stack([channels[f"reference.{c}"] for c in contract.RGB])

    assert export(blend, data, "--reference-spp", "0", frames=10, res=16) == 0
    assert not list(data.glob(f"frames/*/{contract.REFERENCE_FILE}"))
    capsys.readouterr()
    low = reference(64)
    assert "0 frame(s) rendered, 10 already done, 1 reference(s) rendered" in capsys.readouterr().out
    assert [p.parent.name for p in data.glob(f"frames/*/{contract.REFERENCE_FILE}")] == ["000009"]
    meta = json.loads((contract.frame_dir(data, 9) / contract.FRAME_META_FILE).read_text())
    assert meta["reference"] == {"spp": 64, "denoise": False}
    assert reference(64) is not None and "reference(s) rendered" not in capsys.readouterr().out  # nothing to redo
    high = reference(1024)
    beauty_channels = read_exr(contract.frame_dir(data, 9) / contract.BEAUTY_FILE)
    beauty = np.stack([beauty_channels[f"beauty.{c}"] for c in contract.RGB])  # 2 spp
    low_error, beauty_error = float(np.abs(low - high).mean()), float(np.abs(beauty - high).mean())
    print(f"mean |x - 1024 spp|: 64-spp reference {low_error:.4f}, 2-spp beauty {beauty_error:.4f}")
    assert low_error < 0.5 * beauty_error


def test_sigkill_during_export_then_resume(blend, tmp_path):
    data = tmp_path / "killed"
    command = [sys.executable, "-m", "ssnrb", "export", str(blend), "--out", str(data), "--frames", "8",
               "--res", "32", "--spp", "2"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.time() + 120
    while time.time() < deadline and not (contract.frame_dir(data, 1) / "frame.json").exists():
        time.sleep(0.02)
    time.sleep(0.15)  # land somewhere inside a later frame
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    done_before = {i for i in range(8) if (contract.frame_dir(data, i) / "frame.json").exists()}
    assert 2 <= len(done_before) < 8, f"kill came too late to test anything: {sorted(done_before)}"
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    rendered = 8 - len(done_before)
    assert f"{rendered} frame(s) rendered, {len(done_before)} already done" in result.stdout
    manifest = contract.read_manifest(data)
    assert contract.done_frames(manifest) == list(range(8))
    for index in range(8):
        folder = contract.frame_dir(data, index)
        assert len(read_gbuffer(data, index, manifest)) == len(contract.channel_names(contract.gbuffer_groups(2)))
        read_exr(folder / contract.SCREEN_FILE)
        read_exr(folder / contract.BEAUTY_FILE)
    assert not list((data / contract.FRAMES_DIR).glob(".tmp-*"))


def _no_camera(bpy):
    bpy.data.objects.remove(bpy.data.objects["Camera"])


def _no_glass(bpy):
    for obj in bpy.data.objects:
        obj.ssnrb.role = "OPAQUE"


def _glass_curve(bpy):
    curve = bpy.data.curves.new("Ring", "CURVE")
    obj = bpy.data.objects.new("GlassCurve", curve)
    bpy.context.scene.collection.objects.link(obj)
    obj.ssnrb.role = "REFRACTIVE"


def _ior_below_one(bpy):
    bpy.data.objects["GlassSphere"].ssnrb.use_ior_override = True
    bpy.data.objects["GlassSphere"].ssnrb.ior = 1.0


def _glass_without_material(bpy):
    bpy.data.objects["GlassSlab"].data.materials.clear()


def _glass_diffuse_material(bpy):
    bpy.data.objects["GlassSlab"].data.materials[0] = bpy.data.materials["Floor"]


@pytest.mark.parametrize("name, change, expected", [
    ("no_camera", _no_camera, "has no camera"),
    ("no_glass", _no_glass, "has no refractive object"),
    ("glass_curve", _glass_curve, "'GlassCurve' is a curve, not a mesh"),
    ("ior_below_one", _ior_below_one, "'GlassSphere' has IOR 1.0"),
    ("no_material", _glass_without_material, "'GlassSlab' has no material"),
    ("diffuse_material", _glass_diffuse_material, "material 'Floor' of refractive object 'GlassSlab'"),
])
def test_bad_scene_is_refused_before_rendering(tmp_path, capsys, name, change, expected):
    blend = scene_variant(tmp_path, name, change)
    before = sha256(blend)
    assert export(blend, tmp_path / "out") == 1
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "out").exists(), "nothing may be written for a refused scene"
    assert sha256(blend) == before


@pytest.mark.parametrize("options, code, expected", [
    (["--texture-scale", "9"], 1, "texture scale 9 is out of range"),
    (["--res", "4"], 1, "resolution 4 is out of range"),
    (["--preset", "huge"], 2, "invalid choice: 'huge'"),
    (["--shard", "2/2"], 2, "need 0 <= i < N"),
    (["--frames", "0"], 2, "expected a positive integer"),
])
def test_bad_options_are_refused(blend, tmp_path, capsys, options, code, expected):
    from ssnrb.cli import main

    assert main(["export", str(blend), "--out", str(tmp_path / "out"), *options]) == code
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_unwritable_or_foreign_output_is_refused(blend, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    assert export(blend, blocker / "sub") == 1
    assert "cannot create the output folder" in capsys.readouterr().err
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("someone else's")
    assert export(blend, foreign) == 1
    assert "is not empty and holds no SSNRB dataset" in capsys.readouterr().err
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


def _missing_image(bpy):
    import numpy as np

    image = bpy.data.images.new("Bricks", 4, 4)
    image.filepath_raw = "/nonexistent/bricks.png"
    image.source = "FILE"
    material = bpy.data.materials["Floor"]
    node = material.node_tree.nodes.new("ShaderNodeTexImage")
    node.image = image


def _nan_transform(bpy):
    bpy.data.objects["Floor"].location = (float("nan"), 0.0, 0.0)


def _glass_without_faces(bpy):
    mesh = bpy.data.meshes.new("Points")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [])
    obj = bpy.data.objects.new("GlassPoints", mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.ssnrb.role = "REFRACTIVE"


@pytest.mark.parametrize("name, change, expected", [
    ("missing_image", _missing_image, "image 'Bricks' used by material 'Floor' (object 'Floor') is missing"),
    ("nan_transform", _nan_transform, "object 'Floor' has a non-finite transform"),
    ("glass_without_faces", _glass_without_faces, "refractive object 'GlassPoints' has no faces"),
])
def test_more_bad_scenes_are_refused(tmp_path, capsys, name, change, expected):
    blend = scene_variant(tmp_path, name, change)
    assert export(blend, tmp_path / "out") == 1
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_dataset_of_another_scene_is_not_overwritten(blend, tmp_path, capsys):
    assert export(blend, tmp_path / "d", "--no-beauty", frames=1) == 0
    other = scene_variant(tmp_path, "other", lambda bpy: setattr(bpy.data.objects["GlassSlab"], "location",
                                                                  (0.0, 0.0, 1.0)))
    before = (tmp_path / "d" / "dataset.json").read_text()
    assert export(other, tmp_path / "d", "--no-beauty", frames=1) == 1
    assert "belongs to another bake (scene differs" in capsys.readouterr().err
    assert (tmp_path / "d" / "dataset.json").read_text() == before


def test_disk_full_keeps_finished_frames(blend, tmp_path, capsys, monkeypatch):
    import errno

    from ssnrb.formats import dataset_folder

    real = dataset_folder.write_exr
    calls = {"n": 0}

    def fill_up(path, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 4:  # frame 0 (gbuffer, screen, beauty) and one file of frame 1 fit
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(dataset_folder, "write_exr", fill_up)
    assert export(blend, tmp_path / "full", frames=3) == 1
    assert "the disk is full" in capsys.readouterr().err
    monkeypatch.setattr(dataset_folder, "write_exr", real)
    assert contract.done_frames(contract.read_manifest(tmp_path / "full")) == [0]
    assert not list((tmp_path / "full" / "frames").glob(".tmp-*"))
    assert export(blend, tmp_path / "full", frames=3) == 0
    assert contract.done_frames(contract.read_manifest(tmp_path / "full")) == [0, 1, 2]
