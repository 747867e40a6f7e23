"""The glass layers as depth peels in the G-buffer file (formats/glass_peels.py): nearest first, as many peels as
objects overlap at a pixel, and unpacked to exactly the per-object layers they were packed from."""

import numpy as np
import pytest
from synthetic_dataset import store_glass_as_peels, synthetic_dataset, write_synthetic_dataset  # noqa: F401 (fixture)

from ssnrb.errors import SsnrbError
from ssnrb.formats import contract, glass_peels
from ssnrb.formats.exr import read_exr, write_exr
from ssnrb.formats.frames import CAMERA_VIEW_KEY, load_frame, read_gbuffer

HEIGHT, WIDTH = 9, 11


def _layers(rng, slots, share=0.45):
    """Per-object glass layers (contract channels, (H, W)) of ``slots``, each covering a random ``share`` of the
    pixels, plus an opaque channel; fronts at random depths along -z of the identity view, backs behind them."""
    channels = {"opaque.depth": rng.uniform(1, 9, (HEIGHT, WIDTH)).astype(np.float32)}
    for slot in slots:
        covered = rng.random((HEIGHT, WIDTH)) < share
        depth = rng.uniform(1.0, 8.0, (HEIGHT, WIDTH))
        for name in glass_peels.LAYER_CHANNELS:
            channels[f"glass{slot}.{name}"] = np.where(covered, rng.normal(size=(HEIGHT, WIDTH)), 0).astype(np.float32)
        channels[f"glass{slot}.front.position.z"] = np.where(covered, -depth, 0).astype(np.float32)
        channels[f"glass{slot}.back.position.z"] = np.where(covered, -depth - 0.5, 0).astype(np.float32)
        channels[f"glass{slot}.coverage"] = covered.astype(np.float32)
    return channels


def test_peels_are_nearest_first_as_many_as_overlap_and_unpack_exactly():
    rng = np.random.default_rng(3)
    slots = [0, 1, 2, 3, 4]
    channels = _layers(rng, slots)
    packed = glass_peels.pack(channels, slots, np.eye(4))
    assert not any(name.startswith("glass") for name in packed)
    assert np.array_equal(packed["opaque.depth"], channels["opaque.depth"])
    overlap = sum(channels[f"glass{slot}.coverage"] for slot in slots)
    assert glass_peels.peel_count(packed) == overlap.max() > 2
    for row in range(HEIGHT):  # the reference: each pixel's covering slots sorted by front depth, in a loop
        for column in range(WIDTH):
            there = sorted((-channels[f"glass{s}.front.position.z"][row, column], s) for s in slots
                           if channels[f"glass{s}.coverage"][row, column] > 0.5)
            for k in range(glass_peels.peel_count(packed)):
                slot_plus_one = packed[f"peel{k}.glass_slot"][row, column]
                assert slot_plus_one == (there[k][1] + 1 if k < len(there) else 0)
    unpacked = glass_peels.unpack(packed, slots)
    assert set(unpacked) == set(channels)
    for name, values in channels.items():
        assert np.array_equal(unpacked[name], values), name


def test_one_object_is_its_own_only_peel():
    """Depth peels equal per-object layers on a one-object scene."""
    channels = _layers(np.random.default_rng(5), [0], share=0.6)
    packed = glass_peels.pack(channels, [0], np.eye(4))
    assert glass_peels.peel_count(packed) == 1
    for name in glass_peels.LAYER_CHANNELS:
        assert np.array_equal(packed[f"peel0.{name}"], channels[f"glass0.{name}"])
    assert np.array_equal(packed["peel0.glass_slot"], channels["glass0.coverage"])


def test_a_camera_inside_the_glass_keeps_its_back_only_layer():
    """Where the camera is inside an object its layer has a back and no front (coverage 0): it still packs, ordered
    by its back's depth, and comes back."""
    rng = np.random.default_rng(7)
    channels = _layers(rng, [0, 1])
    inside = np.zeros((HEIGHT, WIDTH), bool)
    inside[2:5, 3:7] = True
    for name in glass_peels.LAYER_CHANNELS:
        if not name.startswith("back."):
            channels[f"glass1.{name}"][inside] = 0
    channels["glass1.back.position.z"][inside] = -0.2  # nearer than any front
    channels["glass1.back.normal.x"][inside] = 1.0
    packed = glass_peels.pack(channels, [0, 1], np.eye(4))
    assert (packed["peel0.glass_slot"][inside] == 2).all()
    for name, values in glass_peels.unpack(packed, [0, 1]).items():
        assert np.array_equal(values, channels[name]), name


def test_a_peel_dataset_loads_as_the_per_object_one(tmp_path):
    """A dataset whose G-buffer files hold peels (manifest glass_layout "peels") loads, through load_frame, the same
    channels as the per-object files it was packed from; a missing peel channel or a slot the manifest lacks is a
    clear error naming the file."""
    folder = tmp_path / "data"
    write_synthetic_dataset(folder, frames=2, resolution=16, texture_scale=2)
    manifest = contract.read_manifest(folder)
    before = {index: load_frame(folder, index, manifest) for index in contract.done_frames(manifest)}
    manifest = store_glass_as_peels(folder)
    stored = read_exr(contract.frame_dir(folder, 0) / contract.GBUFFER_FILE)
    assert glass_peels.peel_count(stored) >= 1 and not any(name.startswith("glass") for name in stored)
    for index, frame in before.items():
        after = load_frame(folder, index, manifest)
        assert set(after) == set(frame)
        for name, values in frame.items():
            assert np.array_equal(after[name], values), name

    path = contract.frame_dir(folder, 0) / contract.GBUFFER_FILE
    del stored["peel0.ior"]
    write_exr(path, stored, contract.is_full_precision)
    with pytest.raises(SsnrbError, match="gbuffer.exr: missing channel.*peel0.ior"):
        read_gbuffer(folder, 0, manifest)
    stored["peel0.ior"] = stored["peel0.coverage"]
    stored["peel0.glass_slot"] = stored["peel0.glass_slot"] * 7
    write_exr(path, stored, contract.is_full_precision)
    with pytest.raises(SsnrbError, match="gbuffer.exr: peel 0 names glass slot"):
        load_frame(folder, 0, manifest)


def test_a_peel_frame_gives_the_per_object_inputs_and_glass_surface(synthetic_dataset):
    """generator_inputs of a frame whose glass is depth peels (the preview's) gives the peels and each peel's
    object, which glass_slots.per_object turns back into exactly the per-object frame's layers; the prior and
    glass_shading.glass_surface read both frames to the same values."""
    from ssnrb.formats.frames import SceneBounds, generator_inputs
    from ssnrb.image_space import analytic_prior
    from ssnrb.image_space.glass_slots import per_object
    from ssnrb.ssnrb_addon import glass_shading

    manifest = contract.read_manifest(synthetic_dataset)
    bounds = SceneBounds.from_manifest(manifest)
    slots = [glass["slot"] for glass in manifest["glass"]]
    frame = load_frame(synthetic_dataset, 3, manifest)
    packed = glass_peels.pack(frame, slots, frame[CAMERA_VIEW_KEY])
    objects = generator_inputs(frame, len(slots), bounds)
    peels = generator_inputs(packed, len(slots), bounds)
    assert "glass_slot" not in objects and peels["glass_objects"] == len(slots)
    assert peels["glass"].shape[0] == peels["glass_slot"].shape[0] == glass_peels.peel_count(packed)
    assert np.array_equal(per_object(peels["glass"], peels["glass_slot"], len(slots)), objects["glass"])
    assert np.array_equal(peels["glass_mask"], objects["glass_mask"])
    for name, values in analytic_prior.analytic_refraction(objects, bounds).items():
        assert np.array_equal(analytic_prior.analytic_refraction(peels, bounds)[name], values), name
    optics = [glass_shading.GlassOptics(ior=1.45, colour=(0.9, 0.6, 0.3), roughness=0.2, absorption=(0.5, 0.1, 2.0)),
              glass_shading.GlassOptics(ior=1.6, colour=(0.4, 1.0, 0.8), roughness=0.05)][:len(slots)]
    eye = np.linalg.inv(frame[CAMERA_VIEW_KEY])[:3, 3]
    one, other = glass_shading.glass_surface(frame, eye, optics), glass_shading.glass_surface(packed, eye, optics)
    assert one.mask.sum() > 10
    assert np.array_equal(one.pixels, other.pixels)
    for field in glass_shading.GlassSurface.FIELDS:
        assert np.array_equal(getattr(one, field), getattr(other, field)), field
        assert np.array_equal(one.at(field), other.at(field)), field


@pytest.fixture(scope="module")
def peel_and_object_datasets(tmp_path_factory):
    """The synthetic dataset twice: its frames with per-object glass layers, and the same frames stored as peels. A
    third, small sphere lies in front of the large one in most frames' view, beside it in a few."""
    import shutil

    from synthetic_dataset import DEFAULT_SPHERES

    root = tmp_path_factory.mktemp("peel_training")
    write_synthetic_dataset(root / "objects", frames=20, resolution=24, texture_scale=2,
                            spheres=DEFAULT_SPHERES + ((0.9, -1.2, 0.9, 0.2, 1.45),))
    shutil.copytree(root / "objects", root / "peels")
    store_glass_as_peels(root / "peels")
    return root / "objects", root / "peels"


def test_training_frames_hold_a_peel_datasets_peels(peel_and_object_datasets):
    """RefractionFrames(glass_as="stored") keeps a peel dataset's peels: as many as the split's frame with the most
    (the others padded with empty peels of slot -1), each frame unpacking to exactly the per-object layers. The prior
    reads both to the bit, and a B that packs its glass gives the same output. The peels' cache lies beside the
    per-object one; a per-object dataset gives its layers either way."""
    import torch

    from ssnrb.formats.frames import GLASS_AS_STORED, stored_peel_count
    from ssnrb.image_space.glass_slots import per_object
    from ssnrb.ml.data.refraction_frames import CACHE_DIR_NAME, RefractionFrames
    from ssnrb.ml.models.build import build_generator
    from ssnrb.ml.models.generator import GeneratorConfig
    from ssnrb.ml.models.inference import generator_output
    from ssnrb.ml.refraction.prior import prior_channels

    objects_dir, peels_dir = peel_and_object_datasets
    unpacked = RefractionFrames(peels_dir, "train")
    peels = RefractionFrames(peels_dir, "train", glass_as=GLASS_AS_STORED)
    assert peels.peels and not unpacked.peels
    counts = [stored_peel_count(peels_dir, index) for index in peels.frame_indices]
    assert peels.peel_count == max(counts) == 2 and min(counts) == 1  # some frames pad
    assert sorted(p.name for p in (peels_dir / CACHE_DIR_NAME).iterdir()) == ["train", "train-peels"]
    objects = len(peels.manifest["glass"])
    everything = list(range(len(peels)))
    one, other = unpacked.batch(everything), peels.batch(everything)
    assert other["glass"].shape[1] == 2 and other["glass_slot"].dtype == torch.int64
    for position, count in enumerate(counts):
        assert (other["glass_slot"][position, count:] == -1).all() and not other["glass"][position, count:].any()
        assert np.array_equal(per_object(other["glass"][position].numpy(), other["glass_slot"][position].numpy(),
                                         objects), one["glass"][position].numpy())
    for name in ("opaque", "glass_mask", "target_position", "V", "P"):
        assert torch.equal(one[name], other[name]), name
    assert torch.equal(prior_channels(one, peels.bounds), prior_channels(other, peels.bounds))

    config = GeneratorConfig.for_size("ssnrb", "xs", num_objects=peels.num_objects, bounds=peels.manifest["bounds"],
                                      base="analytic", glass_slots=True)
    torch.manual_seed(0)
    model = build_generator(config).eval()
    with torch.no_grad():
        outputs = [generator_output(model, {**batch, "prior": prior_channels(batch, peels.bounds)})
                   for batch in (one, other)]
    assert torch.allclose(outputs[0], outputs[1], atol=1e-6)

    per_object_dataset = RefractionFrames(objects_dir, "train", glass_as=GLASS_AS_STORED)
    assert not per_object_dataset.peels and "glass_slot" not in per_object_dataset[0]
    assert torch.equal(per_object_dataset.batch(everything)["glass"], one["glass"])


def test_a_b_that_packs_its_glass_trains_alike_on_peels_and_on_per_object_layers(peel_and_object_datasets, tmp_path):
    """train with --glass-layers peels reads a peel dataset as peels (its cache says so), and its losses, weights,
    the gate's scores and score's rows equal those of the same frames stored per object."""
    import json

    import torch

    from ssnrb.ml.data.refraction_frames import CACHE_DIR_NAME
    from ssnrb.ml.eval.score import score
    from ssnrb.ml.models.checkpoint import load_generator
    from ssnrb.ml.train.gate import gate_run
    from ssnrb.ml.train.train_generator import train

    runs = {}
    for name, folder in zip(("objects", "peels"), peel_and_object_datasets):
        runs[name] = tmp_path / name
        train(folder, size="xs", out_dir=runs[name], steps=4, batch_size=2, progress=False, glass_layers="peels",
              val_every=2)
    assert (peel_and_object_datasets[1] / CACHE_DIR_NAME / "train-peels").is_dir()
    logs = [[json.loads(line) for line in (runs[name] / "log.jsonl").read_text().splitlines()] for name in runs]
    losses = [[(row["split"], row["step"], row["loss"]) for row in log] for log in logs]
    assert len(losses[0]) >= 3 and losses[0] == losses[1]
    weights = [load_generator(runs[name]).state_dict() for name in runs]
    assert all(torch.equal(weights[0][key], weights[1][key]) for key in weights[0])
    gates = [gate_run(folder, runs[name]) for name, folder in zip(runs, peel_and_object_datasets)]
    assert (peel_and_object_datasets[1] / CACHE_DIR_NAME / "val-peels").is_dir()  # the gate read val as peels
    assert gates[0]["shipped"] == gates[1]["shipped"]
    assert [c["albedo_l1"] for c in gates[0]["candidates"]] == [c["albedo_l1"] for c in gates[1]["candidates"]]
    scores = [score(folder, [runs[name]], methods=["analytic", "identity"], split="val", timing_repeats=1)
              for name, folder in zip(runs, peel_and_object_datasets)]
    rows = [[(row["kind"], row["r_l1"], row["albedo_l1"], row["reasons"]) for row in result["rows"]]
            for result in scores]
    assert len(rows[0]) == 3 and rows[0] == rows[1]


def test_info_reads_every_file_of_a_peel_dataset_and_sums_up_many_glass_objects(peel_and_object_datasets):
    """`ssnrb info` reads each frame as training does (the peels as stored) and reports the same coverage for the
    two layouts; dozens of glass objects are counted by IOR, not listed one by one."""
    from ssnrb.formats.dataset_info import _glass_line, describe_dataset

    objects, peels = (describe_dataset(str(folder)).splitlines() for folder in peel_and_object_datasets)
    assert objects[-1] == peels[-1] and peels[-1].endswith("all 20 frames read back")
    assert "Sphere 0 (IOR 1.500), Sphere 1 (IOR 1.330), Sphere 2 (IOR 1.450)" in peels[-2]
    gems = [{"name": f"Gem{i}", "ior": 2.42 if i % 5 else 1.5} for i in range(47)]
    assert _glass_line(gems) == "47 objects (10 at IOR 1.500, 37 at IOR 2.420): Gem0, Gem1, Gem2, Gem3 and 43 more"
