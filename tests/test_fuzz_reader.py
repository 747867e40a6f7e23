"""Hypothesis against the dataset reader: damaged manifests, frame.json files and EXRs raise SsnrbError only.

Every property runs a fixed, derandomised set of examples (CI sees the same ones each run).
The targets are what a user's damaged or foreign dataset reaches: ``contract.read_manifest``
on arbitrary bytes and JSON documents and on mutations of a valid manifest (keys deleted,
values replaced by wrong types, NaN, infinities, integers beyond float range, strings),
then the reader that trusts a manifest that passed (``RefractionFrames``, its object
textures, ``ssnrb info``); ``frame.json`` (the camera) the same way; ``read_exr`` on
truncated files, byte flips of a valid EXR and random bytes; and one frame load through
``ml.dataset`` with a corrupted gbuffer.exr.

Crashes these found and fixed at their source: a nesting-too-deep or 5000-digit JSON
manifest or frame.json (RecursionError, ValueError), an integer beyond float range in the
camera (OverflowError), a non-string texture path or a non-list opaque_objects (TypeError
in the reader), a scene that is no object (AttributeError in train), an IOR that is no
number (``ssnrb info``), an infinite or 1e308 scene box (silently NaN inputs), frame keys
such as " 1" or "1_0" that int() accepts; and read_exr returned every channel in its file
type instead of the requested ones as float32.
"""

import copy
import json
import math
import os
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from synthetic_dataset import write_synthetic_dataset
from ssnrb.errors import SsnrbError
from ssnrb.formats import contract
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.formats.frames import SceneBounds, frame_arrays, load_frame
from ssnrb.formats.exr import read_exr, write_exr
from ssnrb.formats.dataset_info import describe_dataset



def fuzz(examples: int) -> settings:
    """A fixed set of examples (derandomised, no example database), no per-example deadline."""
    return settings(max_examples=examples, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


LEAVES = (st.none() | st.booleans() | st.integers() | st.floats()
          | st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -0.0, 2 ** 70, -(2 ** 70), 10 ** 400])
          | st.text(max_size=6) | st.sampled_from(["done", "pending", "0", "-1", " 1", "1e3", "", "../x"]))
KEYS = st.text(max_size=6) | st.sampled_from(["0", "1", "-1", "slot", "id", "index", "texture", "min", "max",
                                              "seed", "status", "camera", "view", "projection"])
JSON_VALUES = st.recursive(LEAVES, lambda children: st.lists(children, max_size=5)
                           | st.dictionaries(KEYS, children, max_size=4), max_leaves=16)


def _paths(value, prefix=()):
    """Every key path inside a JSON value (the places a mutation can hit)."""
    if prefix:
        yield prefix
    if isinstance(value, dict):
        for key, child in value.items():
            yield from _paths(child, prefix + (key,))
    elif isinstance(value, list):
        for index, child in enumerate(value):
            yield from _paths(child, prefix + (index,))


def _mutated(document, edits):
    """A copy of document with each (path, action, value) applied: delete the key or replace its value."""
    document = copy.deepcopy(document)
    for path, action, value in edits:
        parent = document
        try:
            for key in path[:-1]:
                parent = parent[key]
            if action == "delete":
                del parent[path[-1]]
            else:
                parent[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            pass  # an earlier edit removed or retyped this place
    return document


def _edits(document):
    places = sorted(set(_paths(document)), key=repr)
    return st.lists(st.tuples(st.sampled_from(places), st.sampled_from(["delete", "set", "set"]), JSON_VALUES),
                    min_size=1, max_size=3)


def _dumps(value) -> str:
    return json.dumps(value, allow_nan=True)  # NaN and Infinity literals: Python's json reads them back


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two train frames at 8x8 (k = 2), two glass spheres."""
    folder = tmp_path_factory.mktemp("fuzz") / "dataset"
    write_synthetic_dataset(folder, frames=2, resolution=8, texture_scale=2)
    return folder


@pytest.fixture(scope="module")
def valid_manifest(dataset):
    return contract.read_manifest(dataset)


@pytest.fixture
def twin(dataset, tmp_path):
    """A dataset folder that shares dataset's frames and textures but has a manifest of its own."""
    folder = tmp_path / "twin"
    folder.mkdir()
    for name in (contract.FRAMES_DIR, contract.OBJECT_TEXTURES_DIR):
        os.symlink(dataset / name, folder / name)
    return folder


def _read_all(folder):
    """What a training run and `ssnrb info` read from a dataset folder, manifest first."""
    manifest = contract.read_manifest(folder)
    SceneBounds.from_manifest(manifest)
    frames = RefractionFrames(folder, "train", cache=False, manifest=manifest)
    frames.batch(list(range(len(frames))))
    frames.object_textures()
    describe_dataset(str(folder))


def test_the_fuzz_targets_accept_the_valid_dataset(dataset, twin, valid_manifest):
    """Without this the properties below could pass by every call failing for another reason."""
    (twin / contract.MANIFEST_NAME).write_text(_dumps(valid_manifest))
    _read_all(twin)
    assert len(RefractionFrames(twin, "train", cache=False)) == 2
    assert set(read_exr(contract.frame_dir(dataset, 0) / contract.GBUFFER_FILE)) == set(
        contract.channel_names(contract.gbuffer_groups(2)))


@fuzz(150)
@given(raw=st.binary(max_size=300) | JSON_VALUES.map(_dumps).map(str.encode))
def test_any_bytes_as_the_manifest_raise_only_our_error(twin, raw):
    (twin / contract.MANIFEST_NAME).write_bytes(raw)
    with pytest.raises(SsnrbError, match="dataset.json"):
        _read_all(twin)


@pytest.mark.parametrize("text", ["[" * 100_000, "1" * 5000, '{"schema": "\udcff"}', "\ufeff{}", ""])
def test_pathological_json_is_our_error(twin, text):
    (twin / contract.MANIFEST_NAME).write_text(text, encoding="utf-8", errors="surrogateescape")
    with pytest.raises(SsnrbError, match="dataset.json"):
        contract.read_manifest(twin)


@fuzz(250)
@given(data=st.data())
def test_a_mutated_manifest_is_read_or_refused_with_our_error(twin, valid_manifest, data):
    manifest = _mutated(valid_manifest, data.draw(_edits(valid_manifest)))
    (twin / contract.MANIFEST_NAME).write_text(_dumps(manifest))
    try:
        _read_all(twin)
    except SsnrbError:
        pass


@pytest.mark.parametrize("place, value, message", [
    (("scene",), [], "scene must be"),
    (("opaque_objects",), 3.5, "opaque_objects must be"),
    (("opaque_objects", 0, "texture"), True, "opaque_objects must be"),
    (("glass", 0, "ior"), "1.5", "IOR '1.5'"),
    (("bounds", "max", 0), 1e308, "bounds must be finite"),
    (("bounds", "min", 2), -math.inf, "bounds must be finite"),
    (("bounds", "max", 1), 10 ** 400, "bounds must be"),
])
def test_manifest_damage_the_fuzzer_found_names_the_problem(twin, valid_manifest, place, value, message):
    (twin / contract.MANIFEST_NAME).write_text(_dumps(_mutated(valid_manifest, [(place, "set", value)])))
    with pytest.raises(SsnrbError, match=message):
        _read_all(twin)


def test_frame_keys_must_be_plain_numbers(valid_manifest):
    for key in (" 0", "1_0", "+1", "-1", "01", "\u0661"):  # int() takes all but "-1" as a frame number
        manifest = copy.deepcopy(valid_manifest)
        manifest["frames"][key] = {"seed": 1, "status": "done"}
        with pytest.raises(SsnrbError, match="frame keys"):
            contract.validate_manifest(manifest)


# -- frame.json --------------------------------------------------------------------------

@pytest.fixture
def frame_copy(dataset, tmp_path):
    """A one-frame dataset whose frame 0 is a private copy (its files may be damaged)."""
    folder = tmp_path / "copy"
    shutil.copytree(contract.frame_dir(dataset, 0), contract.frame_dir(folder, 0))
    shutil.copy(dataset / contract.MANIFEST_NAME, folder / contract.MANIFEST_NAME)
    return folder, contract.read_manifest(folder)


@fuzz(200)
@given(data=st.data())
def test_a_damaged_frame_json_raises_only_our_error(frame_copy, data):
    folder, manifest = frame_copy
    meta_path = contract.frame_dir(folder, 0) / contract.FRAME_META_FILE
    original = json.loads(meta_path.read_text())
    choice = data.draw(st.sampled_from(["mutate", "mutate", "json", "bytes"]))
    if choice == "mutate":
        meta_path.write_text(_dumps(_mutated(original, data.draw(_edits({"camera": original["camera"]})))))
    elif choice == "json":
        meta_path.write_text(_dumps(data.draw(JSON_VALUES)))
    else:
        meta_path.write_bytes(data.draw(st.binary(max_size=200)))
    try:
        arrays = frame_arrays(load_frame(folder, 0, manifest), 2, SceneBounds.from_manifest(manifest))
        assert all(np.isfinite(a).all() for a in arrays.values())
    except SsnrbError as error:
        assert "frame.json" in str(error)
    finally:
        meta_path.write_text(_dumps(original))


def test_a_camera_beyond_float_range_is_our_error(frame_copy):
    folder, manifest = frame_copy
    meta_path = contract.frame_dir(folder, 0) / contract.FRAME_META_FILE
    meta = json.loads(meta_path.read_text())
    meta["camera"]["view"][0][0] = 10 ** 400
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(SsnrbError, match="frame.json: expected the camera"):
        load_frame(folder, 0, manifest)
    meta_path.write_text("[" * 100_000)
    with pytest.raises(SsnrbError, match="frame.json is not valid JSON"):
        load_frame(folder, 0, manifest)


# -- EXR files ---------------------------------------------------------------------------

EXR_DAMAGE = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0.0, 0.999)),
    st.tuples(st.just("flip"), st.lists(st.tuples(st.floats(0.0, 0.999), st.integers(0, 255)), min_size=1,
                                        max_size=8)),
    st.tuples(st.just("flip header"), st.lists(st.tuples(st.integers(0, 399), st.integers(0, 255)), min_size=1,
                                               max_size=4)),
    st.tuples(st.just("random"), st.binary(max_size=600)),
)


def _damaged(good: bytes, damage) -> bytes:
    kind, detail = damage
    if kind == "truncate":
        return good[: int(detail * len(good))]
    if kind == "random":
        return good[:4] + detail if detail[:1] == b"\x00" else detail  # some with the EXR magic number
    data = bytearray(good)
    for where, value in detail:
        data[int(where * len(data)) if isinstance(where, float) else min(where, len(data) - 1)] = value
    return bytes(data)


@fuzz(300)
@given(damage=EXR_DAMAGE)
def test_a_damaged_exr_raises_only_our_error(dataset, tmp_path_factory, damage):
    good = (contract.frame_dir(dataset, 0) / contract.GBUFFER_FILE).read_bytes()
    path = tmp_path_factory.getbasetemp() / "damaged.exr"
    path.write_bytes(_damaged(good, damage))
    try:
        channels = read_exr(path)
        assert all(a.dtype == np.float32 and a.ndim == 2 for a in channels.values())
    except SsnrbError as error:
        assert "damaged.exr" in str(error)


@pytest.fixture(params=["objects", "peels"])
def layout_frame_copy(request):
    """frame_copy with its G-buffer's glass layers per object, or as depth peels (peel_frame_copy)."""
    return request.getfixturevalue("frame_copy" if request.param == "objects" else "peel_frame_copy")


@fuzz(150)
@given(damage=EXR_DAMAGE)
def test_a_frame_with_a_damaged_gbuffer_loads_or_raises_our_error(layout_frame_copy, damage):
    """Either layout of the glass layers; peels are unpacked on the way in (formats/glass_peels.py)."""
    folder, manifest = layout_frame_copy
    path = contract.frame_dir(folder, 0) / contract.GBUFFER_FILE
    good = path.read_bytes()
    path.write_bytes(_damaged(good, damage))
    try:
        arrays = frame_arrays(load_frame(folder, 0, manifest), 2, SceneBounds.from_manifest(manifest))
        assert all(np.isfinite(a).all() for a in arrays.values())
    except SsnrbError as error:
        assert "gbuffer.exr" in str(error)
    finally:
        path.write_bytes(good)


def test_non_finite_or_oddly_shaped_channels_are_our_error(frame_copy):
    folder, manifest = frame_copy
    path = contract.frame_dir(folder, 0) / contract.GBUFFER_FILE
    channels = read_exr(path)
    good = path.read_bytes()
    channels["glass1.front.position.y"][3, 4] = np.nan
    write_exr(path, channels, compression="NO")
    with pytest.raises(SsnrbError, match="gbuffer.exr: NaN or infinite values in glass1.front.position.y"):
        load_frame(folder, 0, manifest)
    path.write_bytes(good)
    screen = contract.frame_dir(folder, 0) / contract.SCREEN_FILE
    write_exr(screen, {name: np.zeros((16, 15), np.float32) for name in read_exr(screen)})
    with pytest.raises(SsnrbError, match="screen.exr: 16x15 pixels, expected 16x16"):
        load_frame(folder, 0, manifest)


@pytest.fixture
def peel_frame_copy(dataset, tmp_path):
    """frame_copy with its G-buffer's glass layers stored as depth peels (the exporter's layout)."""
    from ssnrb.formats import glass_peels
    from ssnrb.formats.frames import CAMERA_VIEW_KEY

    folder = tmp_path / "peels"
    shutil.copytree(contract.frame_dir(dataset, 0), contract.frame_dir(folder, 0))
    manifest = {**contract.read_manifest(dataset), "glass_layout": contract.GLASS_LAYOUT_PEELS}
    contract.atomic_write_json(folder / contract.MANIFEST_NAME, manifest)
    path = contract.frame_dir(folder, 0) / contract.GBUFFER_FILE
    view = load_frame(dataset, 0)[CAMERA_VIEW_KEY]
    write_exr(path, glass_peels.pack(read_exr(path), [g["slot"] for g in manifest["glass"]], view),
              contract.is_full_precision)
    return folder, contract.read_manifest(folder)


def test_a_peel_naming_a_slot_out_of_range_or_garbage_is_our_error(peel_frame_copy):
    folder, manifest = peel_frame_copy
    path = contract.frame_dir(folder, 0) / contract.GBUFFER_FILE
    channels = read_exr(path)
    assert load_frame(folder, 0, manifest)["glass1.coverage"].sum() > 0
    for garbage in (5.0, -3.0, 1e30):
        damaged = {**channels, "peel0.glass_slot": np.where(channels["peel0.glass_slot"] > 0, garbage, 0.0)}
        write_exr(path, damaged, contract.is_full_precision)
        with pytest.raises(SsnrbError, match="gbuffer.exr: peel 0 names glass slot"):
            load_frame(folder, 0, manifest)
