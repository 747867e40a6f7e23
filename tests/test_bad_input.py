"""Bad-input cases that no other test held: each a clear error before any work, nothing written.

The rest of the list lives next to the code it exercises (tests/test_export_dataset.py,
test_contract.py, test_ml_dataset.py, test_ml_checkpoint.py, test_bake_job.py,
test_fuzz_reader.py); this file adds the camera modes without a camera or a range, an
infinite transform, another tool's dataset.json in the output folder, a pickle whose
unpickling would leave a trace, and a resume on another scene's dataset.
"""

import json
import pickle
import shutil

import pytest
from blender_scenes import export, scene_variant, sha256, write_scene

from synthetic_dataset import write_synthetic_dataset
from ssnrb.errors import SsnrbError
from ssnrb.ml.models.checkpoint import list_checkpoints, load_checkpoint, load_generator, read_checkpoint_config
from ssnrb.ml.train.train_generator import train


def _orbit_without_camera(bpy):
    bpy.context.scene.ssnrb.camera_mode = "ORBIT"
    bpy.data.objects.remove(bpy.data.objects["Camera"])


def _path_without_animation(bpy):
    bpy.context.scene.ssnrb.camera_mode = "PATH"
    bpy.data.objects["Camera"].animation_data_clear()


def _orbit_radius_inverted(bpy):
    settings = bpy.context.scene.ssnrb
    settings.camera_mode = "ORBIT"
    settings.radius_min, settings.radius_max = 9.0, 7.0


def _infinite_scale(bpy):
    bpy.data.objects["GlassSphere"].scale = (1.0, float("inf"), 1.0)


@pytest.mark.parametrize("name, change, expected", [
    ("orbit_without_camera", _orbit_without_camera, "has no scene camera to move along the orbit"),
    ("path_without_animation", _path_without_animation, "camera 'Camera' has no animation"),
    ("orbit_radius_inverted", _orbit_radius_inverted, "camera orbit: Radius Min is above Radius Max"),
    ("infinite_scale", _infinite_scale, "object 'GlassSphere' has a non-finite transform"),
])
def test_camera_modes_without_a_camera_or_range_and_inf_transforms_are_refused(tmp_path, capsys, name, change,
                                                                               expected):
    blend = scene_variant(tmp_path, name, change)
    before = sha256(blend)
    assert export(blend, tmp_path / "out") == 1
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "out").exists(), "nothing may be written for a refused scene"
    assert sha256(blend) == before


def test_another_tools_dataset_json_in_the_output_folder_is_left_alone(tmp_path, capsys):
    blend = write_scene(tmp_path / "scene.blend")
    foreign = tmp_path / "their_dataset"
    foreign.mkdir()
    (foreign / "dataset.json").write_text(json.dumps({"images": ["a.png"], "version": 3}))
    (foreign / "a.png").write_bytes(b"not ours")
    assert export(blend, foreign) == 1
    error = capsys.readouterr().err
    assert "their_dataset/dataset.json: not an SSNRB dataset manifest" in error and "nothing was written" in error
    assert sorted(p.name for p in foreign.iterdir()) == ["a.png", "dataset.json"]  # no frames/, no lock file


class _LeavesATrace:
    """Unpickling this creates a file: the proof that a loader unpickled it."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """A two-step run on a 2-frame 8x8 dataset, and a second dataset of another scene."""
    folder = tmp_path_factory.mktemp("bad_input")
    first, other = folder / "first", folder / "other"
    write_synthetic_dataset(first, frames=2, resolution=8, texture_scale=2, base_seed=0)
    write_synthetic_dataset(other, frames=2, resolution=8, texture_scale=2, base_seed=1)  # another content hash
    run = folder / "run"
    train(first, size="xs", steps=2, out_dir=run, device="cpu", batch_size=1, progress=False, cache=False)
    return first, other, run


def test_a_pickle_is_refused_without_being_unpickled(small_run, tmp_path):
    marker = tmp_path / "unpickled"
    payload = pickle.dumps({"weights": _LeavesATrace(marker)})
    pickle.loads(payload)["weights"].close()  # the trace works ...
    assert marker.exists()
    marker.unlink()
    offered = tmp_path / "model.pt"
    offered.write_bytes(payload)
    run = tmp_path / "run"
    shutil.copytree(small_run[2], run)
    (run / "step_0000002.safetensors").write_bytes(payload)  # smuggled in under the checkpoint's own name
    for attempt in (lambda: load_checkpoint(offered), lambda: load_generator(offered),
                    lambda: read_checkpoint_config(offered), lambda: load_generator(run)):
        with pytest.raises(SsnrbError, match="not a safetensors file"):
            attempt()
    assert not marker.exists(), "... and no loader ran it"


def test_resuming_on_another_scenes_dataset_is_refused_before_training(small_run, tmp_path):
    _, other, trained = small_run
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    log = (run / "log.jsonl").read_text()
    with pytest.raises(SsnrbError, match="trained on another dataset"):
        train(other, size="xs", steps=4, out_dir=run, resume=True, device="cpu", batch_size=1, progress=False,
              cache=False)
    assert [p.name for p in list_checkpoints(run)] == ["step_0000002.json"]
    assert (run / "log.jsonl").read_text() == log
