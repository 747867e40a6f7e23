"""The ml/ readers on real Cycles exports (the built-in test scene: floor, wall, glass slab + sphere).

Measured at 32x32, k = 4: projection within 5e-4 px of pixel centres; torch lookup vs
the albedo pass 0.0005-0.0009 (smooth texture, interior pixels); against the ray-traced
refracted albedo on the checker scene (8 train frames) the oracle scores 0.039 and
identity 0.187.
"""

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from blender_scenes import export, write_scene

from ssnrb.formats import contract
from ssnrb.ml.data.refraction_frames import RefractionFrames
from ssnrb.formats.frames import load_frame
from ssnrb.ml.models.inference import predict_rbuffer
from ssnrb.ml.eval.rbuffer_metrics import evaluate_split, mean_abs
from ssnrb.ml.refraction.projection import lookup, pixel_centre_ndc, project_to_ndc
from ssnrb.ml.train.train_generator import train


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("exported")
    datasets = {}
    for texture, frames in (("smooth", 2), ("checker", 10)):
        blend = write_scene(root / f"{texture}.blend", texture=texture, orbit=True)
        assert export(blend, root / texture, "--no-beauty", frames=frames, res=32) == 0
        datasets[texture] = root / texture
    return datasets


def test_torch_projection_and_lookup_round_trip_on_exported_frames(exported):
    data = exported["smooth"]
    manifest = contract.read_manifest(data)
    for index in contract.done_frames(manifest):
        frame = load_frame(data, index, manifest)
        position = torch.from_numpy(np.stack([frame[f"opaque.position.{c}"] for c in contract.XYZ]))[None]
        albedo = torch.from_numpy(np.stack([frame[f"opaque.albedo.{c}"] for c in contract.RGB]))[None]
        screen = torch.from_numpy(np.stack([frame[f"screen.albedo.{c}"] for c in contract.RGB]))[None]
        view = torch.from_numpy(frame["camera.view"]).float()[None]
        projection = torch.from_numpy(frame["camera.projection"]).float()[None]
        covered = torch.from_numpy(frame["opaque.coverage"])[None, None]
        interior = -F.max_pool2d(-covered, 3, 1, 1) > 0.5  # object edges mix in the k x texture
        ndc, in_frustum = project_to_ndc(position, view, projection)
        assert bool(in_frustum[covered > 0.5].all())
        error_px = (ndc - pixel_centre_ndc(1, 32, 32)).abs() * 16
        assert float(error_px[(covered > 0.5).expand(-1, 2, -1, -1)].max()) < 0.05
        assert float(mean_abs(lookup(screen, ndc), albedo)[interior].mean()) < 0.01


def test_oracle_and_identity_on_an_exported_refracting_scene(exported):
    frames = RefractionFrames(exported["checker"], "train")
    oracle, identity = evaluate_split("oracle", frames), evaluate_split("identity", frames)
    assert oracle["r_l1"] == 0.0 and oracle["albedo_l1"] < 0.06
    assert identity["albedo_l1"] > 3 * oracle["albedo_l1"]


@pytest.mark.parametrize("method", ["ssnrb", "uv"])
def test_training_and_inference_run_on_an_exported_dataset(exported, tmp_path, method):
    data = exported["checker"]
    summary = train(data, method=method, size="xs", steps=10, out_dir=tmp_path / method, device="cpu",
                    progress=False, val_every=10)
    assert summary["val"]["albedo_l1"] is not None
    frames = RefractionFrames(data, "test")
    textures = frames.object_textures() if method == "uv" else None
    result = predict_rbuffer(tmp_path / method, frames[0], object_textures=textures)
    assert bool(torch.isfinite(result["rbuffer_texture"]).all())
    assert bool((result["valid"] <= (frames[0]["glass_mask"] > 0.5)).all())
