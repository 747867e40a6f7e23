"""Camera conventions proven on exported data: positions project onto pixel centres and the
k x screen texture, looked up there, reproduces the albedo pass."""

import json

import numpy as np
import pytest
from blender_scenes import export, sha256, write_scene

from ssnrb.formats import contract
from ssnrb.formats.camera import ndc_to_pixel, pixel_centre_ndc, project_points
from ssnrb.formats.exr import read_exr


def bilinear(texture: np.ndarray, ndc: np.ndarray) -> np.ndarray:
    """Independent numpy lookup: texel centres at integer + 0.5, row 0 at the top."""
    height, width = texture.shape[:2]
    row, column = ndc_to_pixel(ndc, height, width)
    y, x = np.clip(row - 0.5, 0, height - 1), np.clip(column - 0.5, 0, width - 1)
    y0, x0 = np.floor(y).astype(int), np.floor(x).astype(int)
    y1, x1 = np.minimum(y0 + 1, height - 1), np.minimum(x0 + 1, width - 1)
    fy, fx = (y - y0)[..., None], (x - x0)[..., None]
    top = texture[y0, x0] * (1 - fx) + texture[y0, x1] * fx
    bottom = texture[y1, x0] * (1 - fx) + texture[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _stack(channels, group, suffixes):
    return np.stack([channels[f"{group}.{s}"] for s in suffixes], axis=-1)


@pytest.fixture(scope="module", params=["smooth", "checker"])
def dataset(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"roundtrip_{request.param}")
    blend = write_scene(root / "scene.blend", texture=request.param, orbit=True)
    before = sha256(blend)
    assert export(blend, root / "data", "--no-beauty", frames=2, res=48) == 0
    assert sha256(blend) == before, "export must not modify the input .blend"
    return request.param, root / "data"


def _frames(data):
    manifest = contract.read_manifest(data)
    for index in contract.done_frames(manifest):
        folder = contract.frame_dir(data, index)
        meta = json.loads((folder / contract.FRAME_META_FILE).read_text())
        yield manifest, read_exr(folder / contract.GBUFFER_FILE), read_exr(folder / contract.SCREEN_FILE), meta


def test_opaque_positions_project_onto_pixel_centres(dataset):
    _, data = dataset
    worst = 0.0
    for manifest, gbuffer, _, meta in _frames(data):
        view, projection = np.array(meta["camera"]["view"]), np.array(meta["camera"]["projection"])
        covered = gbuffer["opaque.coverage"] > 0.5
        assert covered.mean() > 0.5
        ndc, w = project_points(view, projection, _stack(gbuffer, "opaque.position", contract.XYZ))
        size = manifest["settings"]["resolution"]
        row, column = ndc_to_pixel(ndc, size, size)
        centre_row, centre_column = np.mgrid[0:size, 0:size] + 0.5
        error = np.hypot(row - centre_row, column - centre_column)[covered]
        assert np.all(w[covered] > 0)
        worst = max(worst, float(error.max()))
    assert worst < 0.05, f"max pixel-centre error {worst:.4f} px"


def test_screen_texture_lookup_reproduces_albedo(dataset):
    texture_kind, data = dataset
    errors, flipped_errors, shifted_errors = [], [], []
    for manifest, gbuffer, screen, _ in _frames(data):
        size = manifest["settings"]["resolution"]
        texture = _stack(screen, "screen.albedo", contract.RGB)
        assert texture.shape[:2] == (size * manifest["settings"]["texture_scale"],) * 2
        x, y = pixel_centre_ndc(size, size)
        ndc = np.stack([x, y], axis=-1)
        albedo = _stack(gbuffer, "opaque.albedo", contract.RGB)
        covered = gbuffer["opaque.coverage"] > 0.5
        errors.append(np.abs(bilinear(texture, ndc) - albedo)[covered].mean())
        flipped_errors.append(np.abs(bilinear(texture[::-1], ndc) - albedo)[covered].mean())
        half_texel = 1.0 / size  # half a low-resolution pixel in NDC
        shifted_errors.append(np.abs(bilinear(texture, ndc + half_texel) - albedo)[covered].mean())
    error, flipped, shifted = map(float, (np.mean(errors), np.mean(flipped_errors), np.mean(shifted_errors)))
    print(f"{texture_kind}: lookup L1 {error:.4f}, flipped rows {flipped:.4f}, half-pixel shift {shifted:.4f}")
    if texture_kind == "smooth":
        assert error < 0.01
        assert flipped > 10 * error
    else:
        assert error < 0.05
        assert flipped > 0.2 and shifted > 2 * error


def test_object_textures_looked_up_at_uv_reproduce_albedo(dataset):
    texture_kind, data = dataset
    manifest = contract.read_manifest(data)
    textures = {o["index"]: _stack(read_exr(data / o["texture"]), "albedo", contract.RGB)
                for o in manifest["opaque_objects"] if o["texture"]}
    assert sorted(textures) == [1, 2]
    errors = []
    for _, gbuffer, _, _ in _frames(data):
        for index, texture in textures.items():
            mine = (gbuffer["opaque.object_index"] == index) & (gbuffer["opaque.coverage"] > 0.5)
            # UV (0,0) is the bottom-left corner: NDC = 2 * uv - 1 in the contract's convention.
            ndc = np.stack([gbuffer["opaque.uv.u"] * 2 - 1, gbuffer["opaque.uv.v"] * 2 - 1], axis=-1)
            looked_up = bilinear(texture, ndc)
            errors.append(np.abs(looked_up - _stack(gbuffer, "opaque.albedo", contract.RGB))[mine].mean())
    error = float(np.mean(errors))
    print(f"{texture_kind}: object texture lookup L1 {error:.4f}")
    assert error < (0.01 if texture_kind == "smooth" else 0.06)
