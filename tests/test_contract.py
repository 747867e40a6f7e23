"""The dataset contract's readers fail with our own clear errors, never a crash."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ssnrb.errors import SsnrbError
from ssnrb.formats import contract
from ssnrb.formats.exr import read_exr, write_exr


def _valid_manifest():
    return {
        "schema": contract.SCHEMA, "schema_version": contract.SCHEMA_VERSION,
        "scene": {"name": "s", "file": None, "content_hash": "abc"}, "blender_version": "5.0.1",
        "settings": {"resolution": 8, "texture_scale": 4, "spp": 1, "base_seed": 0, "frames": 2, "beauty": False},
        "glass": [{"slot": 0, "id": "glass:G", "name": "G", "ior": 1.5}],
        "opaque_objects": [{"index": 1, "name": "Floor", "texture": None}],
        "bounds": {"min": [-1, -1, -1], "max": [1, 1, 1]},
        "frames": {"0": {"seed": 1, "status": "done"}, "1": {"seed": 2, "status": "pending"}},
    }


def test_exr_round_trip_keeps_float32_positions(tmp_path):
    rng = np.random.default_rng(0)
    channels = {"opaque.position.x": rng.normal(size=(5, 7)).astype(np.float32) * 100,
                "opaque.albedo.r": rng.random((5, 7)).astype(np.float32)}
    write_exr(tmp_path / "f.exr", channels, contract.is_full_precision)
    back = read_exr(tmp_path / "f.exr")
    np.testing.assert_array_equal(back["opaque.position.x"], channels["opaque.position.x"])
    assert np.abs(back["opaque.albedo.r"] - channels["opaque.albedo.r"]).max() < 1e-3  # half
    assert not list(tmp_path.glob(".*tmp*")), "no temp file may be left behind"


def test_truncated_and_missing_exr_name_the_file(tmp_path):
    write_exr(tmp_path / "f.exr", {"a": np.ones((16, 16), np.float32)})
    data = (tmp_path / "f.exr").read_bytes()
    (tmp_path / "cut.exr").write_bytes(data[: len(data) // 2])
    with pytest.raises(SsnrbError, match="cut.exr: unreadable EXR"):
        read_exr(tmp_path / "cut.exr")
    with pytest.raises(SsnrbError, match="nothere.exr: file not found"):
        read_exr(tmp_path / "nothere.exr")
    with pytest.raises(SsnrbError, match="missing channel.*target.valid"):
        read_exr(tmp_path / "f.exr", ["a", "target.valid"])


def test_manifest_versions_and_shapes(tmp_path):
    manifest = _valid_manifest()
    assert contract.validate_manifest(manifest) is manifest
    assert contract.done_frames(manifest) == [0]
    (tmp_path / "dataset.json").write_text(json.dumps({**manifest, "schema_version": 99}))
    with pytest.raises(SsnrbError, match="schema version 99 is not the supported version"):
        contract.read_manifest(tmp_path)
    (tmp_path / "dataset.json").write_text("{truncated")
    with pytest.raises(SsnrbError, match="not valid JSON"):
        contract.read_manifest(tmp_path)
    with pytest.raises(SsnrbError, match="not an SSNRB dataset folder"):
        contract.read_manifest(tmp_path / "elsewhere")


def test_frame_seeds_depend_on_base_seed_and_index_only():
    seeds = [contract.frame_seed(3, i) for i in range(100)]
    assert len(set(seeds)) == 100
    assert seeds == [contract.frame_seed(3, i) for i in range(100)]
    assert contract.frame_seed(4, 0) != seeds[0]
    assert [contract.split_of(i) for i in range(10)].count("train") == 8


json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
                           lambda children: st.lists(children, max_size=4)
                           | st.dictionaries(st.text(max_size=8), children, max_size=4), max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(key=st.sampled_from(sorted(_valid_manifest())), value=json_values)
def test_fuzzed_manifest_fields_raise_only_our_error(key, value):
    manifest = _valid_manifest()
    manifest[key] = value
    try:
        contract.validate_manifest(manifest)
    except SsnrbError:
        pass


@settings(max_examples=200, deadline=None)
@given(data=json_values)
def test_fuzzed_manifest_documents_raise_only_our_error(data):
    try:
        contract.validate_manifest(data)
    except SsnrbError:
        pass
