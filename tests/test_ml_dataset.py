"""The dataset reader: named channels, clear errors, B's inputs, the memory-mapped cache."""

import json
import shutil

import numpy as np
import pytest

from synthetic_dataset import synthetic_dataset, write_synthetic_dataset  # noqa: F401 (fixture)
from ssnrb.errors import SsnrbError
from ssnrb.formats import contract
from ssnrb.formats.frames import (CAMERA_PROJECTION_KEY, CAMERA_VIEW_KEY, GLASS_INPUT_LAYOUT, OPAQUE_INPUT_LAYOUT,
    SceneBounds, frame_arrays, layout_slice, load_frame)
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.formats.exr import read_exr, write_exr


@pytest.fixture
def small_dataset(tmp_path):
    folder = tmp_path / "small"
    write_synthetic_dataset(folder, frames=2, resolution=16, texture_scale=2)
    return folder


def test_load_frame_has_every_contract_channel_and_the_camera(synthetic_dataset):
    manifest = contract.read_manifest(synthetic_dataset)
    frame = load_frame(synthetic_dataset, 3, manifest)
    expected = contract.channel_names(contract.gbuffer_groups(2)) + contract.channel_names(contract.SCREEN_GROUPS)
    assert set(expected) <= set(frame)
    assert frame["opaque.position.x"].shape == (32, 32) and frame["screen.albedo.r"].shape == (128, 128)
    assert frame[CAMERA_VIEW_KEY].shape == (4, 4) and frame[CAMERA_PROJECTION_KEY].shape == (4, 4)


def test_missing_channel_is_a_clear_error(small_dataset):
    path = contract.frame_dir(small_dataset, 0) / contract.GBUFFER_FILE
    channels = read_exr(path)
    del channels["glass0.ior"]
    write_exr(path, channels)
    with pytest.raises(SsnrbError, match="missing channel.*glass0.ior"):
        load_frame(small_dataset, 0)


def test_truncated_file_is_a_clear_error(small_dataset):
    path = contract.frame_dir(small_dataset, 1) / contract.SCREEN_FILE
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(SsnrbError, match="screen.exr: truncated or damaged EXR"):
        load_frame(small_dataset, 1)
    path = contract.frame_dir(small_dataset, 0) / contract.GBUFFER_FILE
    path.write_bytes(path.read_bytes()[:40])  # cut inside the header
    with pytest.raises(SsnrbError, match="gbuffer.exr: unreadable EXR"):
        load_frame(small_dataset, 0)


def test_unknown_schema_and_missing_camera_are_clear_errors(small_dataset):
    (contract.frame_dir(small_dataset, 0) / contract.FRAME_META_FILE).write_text('{"camera": {"view": [1, 2]}}')
    with pytest.raises(SsnrbError, match="frame.json: expected the camera"):
        load_frame(small_dataset, 0)
    (contract.frame_dir(small_dataset, 1) / contract.FRAME_META_FILE).unlink()
    with pytest.raises(SsnrbError, match="frame.json not found"):
        load_frame(small_dataset, 1)
    manifest_path = small_dataset / contract.MANIFEST_NAME
    manifest = json.loads(manifest_path.read_text())
    manifest["schema_version"] = 99
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(SsnrbError, match="schema version 99"):
        load_frame(small_dataset, 0)


def test_inputs_ignore_channels_that_differ_between_renderers(synthetic_dataset):
    """Direct light, UV, object index and depth never reach B; albedo (which agrees) does."""
    manifest = contract.read_manifest(synthetic_dataset)
    bounds = SceneBounds.from_manifest(manifest)
    frame = load_frame(synthetic_dataset, 0, manifest)
    reference = frame_arrays(frame, 2, bounds)
    rng = np.random.default_rng(0)
    perturbed = dict(frame)
    for name in ("direct.r", "direct.g", "direct.b", "opaque.uv.u", "opaque.uv.v", "opaque.object_index",
                 "opaque.depth"):
        perturbed[name] = rng.uniform(0, 5, frame[name].shape).astype(np.float32)
    changed = frame_arrays(perturbed, 2, bounds)
    np.testing.assert_array_equal(changed["opaque"], reference["opaque"])
    np.testing.assert_array_equal(changed["glass"], reference["glass"])
    perturbed["opaque.albedo.r"] = frame["opaque.albedo.r"] + 0.25
    assert not np.array_equal(frame_arrays(perturbed, 2, bounds)["opaque"], reference["opaque"])


def test_frame_tensors_shapes_normalisation_and_masks(synthetic_dataset):
    frames = RefractionFrames(synthetic_dataset, "train")
    assert len(frames) == 16
    frame = frames[0]
    assert tuple(frame["opaque"].shape) == (14, 32, 32)
    assert tuple(frame["glass"].shape) == (2, 17, 32, 32)
    assert tuple(frame["screen"].shape) == (3, 128, 128)
    assert tuple(frame["V"].shape) == (4, 4) and tuple(frame["target_position"].shape) == (3, 32, 32)
    positions = frames.batch(range(len(frames)))["opaque"][:, layout_slice(OPAQUE_INPUT_LAYOUT, "position")]
    assert float(positions.abs().max()) <= 1.0 + 1e-6
    coverage = frame["glass"][:, layout_slice(GLASS_INPUT_LAYOUT, "coverage")]
    np.testing.assert_array_equal(frame["glass_mask"].numpy(), (coverage.max(0).values > 0.5).float().numpy())
    assert 0.05 < float(frame["glass_mask"].mean()) < 0.5
    world = frames.bounds.denormalise(frames.bounds.normalise(frame["target_position"]))
    assert float((world - frame["target_position"]).abs().max()) < 1e-5


def test_cache_is_written_once_then_memory_mapped_and_equal(synthetic_dataset):
    in_memory = RefractionFrames(synthetic_dataset, "val", cache=False)
    first = RefractionFrames(synthetic_dataset, "val", cache=True)
    assert (synthetic_dataset / ".ssnrb_cache" / "val" / "cache.json").is_file()
    second = RefractionFrames(synthetic_dataset, "val", cache=True)
    assert isinstance(second.arrays["opaque"], np.memmap)
    for name, values in in_memory.arrays.items():
        np.testing.assert_array_equal(np.asarray(first.arrays[name]), values)
        np.testing.assert_array_equal(np.asarray(second.arrays[name]), values)


def test_empty_split_and_missing_glass_are_clear_errors(tmp_path, synthetic_dataset):
    folder = tmp_path / "copy"
    shutil.copytree(synthetic_dataset, folder, ignore=shutil.ignore_patterns(".ssnrb_cache"))
    manifest = json.loads((folder / contract.MANIFEST_NAME).read_text())
    for key in manifest["frames"]:
        if contract.split_of(int(key)) == "train":
            manifest["frames"][key]["status"] = "pending"
    (folder / contract.MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(SsnrbError, match="'train' split has no finished frames"):
        RefractionFrames(folder, "train")
    manifest["glass"] = []
    (folder / contract.MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(SsnrbError, match="no glass"):
        RefractionFrames(folder, "val")
