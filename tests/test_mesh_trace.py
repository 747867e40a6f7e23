"""Rays inside a glass mesh (image_space/mesh_trace.py) against tests/reference_tracer.py on a faceted gem at IOR 2.4.

The gem: a convex brilliant-like hull (table, crown, girdle, pavilion to a culet), flat-shaded, over
a floor; camera rays from above and aside. The reference follows each camera ray in float64 with up
to 8 total internal reflections (an export's --tir-reflections for gems); the test enters the gem with
the mesh's own first hit, traces inside with image_space.mesh_trace.trace_inside and meets the floor
plane. A third of the paths that reach the floor reflect inside first (up to 7 times).
"""

import math

import numpy as np
import pytest
import trimesh
from reference_tracer import camera_matrices, trace_refraction

from ssnrb.formats.camera import camera_ray_directions
from ssnrb.image_space import mesh_trace

IOR = 2.4
FLOOR_Z = -1.0
REFLECTIONS = 8


def gem_mesh() -> trimesh.Trimesh:
    """Table ring, girdle ring and culet, 8-fold, as a convex hull (outward winding)."""
    points = [(0.0, 0.0, -0.85)]
    for k in range(8):
        angle = 2 * math.pi * k / 8
        points.append((math.cos(angle), math.sin(angle), 0.0))
        half = angle + math.pi / 8
        points.append((0.55 * math.cos(half), 0.55 * math.sin(half), 0.35))
    return trimesh.convex.convex_hull(np.array(points))


def as_glass_mesh(mesh: trimesh.Trimesh) -> np.ndarray:
    """(T, 6, 3): corners and their (flat) shading normals, as the export writes glass_mesh."""
    corners = mesh.vertices[mesh.faces]
    normals = np.repeat(mesh.face_normals[:, None], 3, axis=1)
    return np.concatenate([corners, normals], axis=1).astype(np.float32)


@pytest.fixture(scope="module")
def scene():
    gem = gem_mesh()
    floor = trimesh.Trimesh([(-20, -20, FLOOR_Z), (20, -20, FLOOR_Z), (20, 20, FLOOR_Z), (-20, 20, FLOOR_Z)],
                            [(0, 1, 2), (0, 2, 3)], process=False)
    view, projection = camera_matrices((1.2, -2.4, 2.6), (0.0, 0.0, -0.1), (0, 0, 1), math.radians(30), 1.0, 0.1, 100)
    origin, directions = camera_ray_directions(view, projection, 48, 48)
    reference = trace_refraction(origin, directions, [(gem, IOR, False)], [floor], tir_reflections=REFLECTIONS)
    return gem, origin, directions.reshape(-1, 3), reference


def _through_gem(scene, reflections, ior=IOR, gem=None):
    """Each camera ray into the gem (or ``gem``, the same shape cut finer), traced inside, to the floor:
    (position (M, 3), usable (M,))."""
    scene_gem, origin, directions, _ = scene
    mesh = as_glass_mesh(scene_gem if gem is None else gem)
    rays = len(directions)
    start = np.repeat(np.asarray(origin, np.float32)[None], rays, axis=0)
    t, triangle, _, _ = mesh_trace.nearest_hit(mesh, start, directions.astype(np.float32),
                                               np.full(rays, -1), 1e-6)
    entered = np.isfinite(t)
    normal = mesh[triangle, 3]
    d = directions.astype(np.float32)
    cosine = -np.sum(d * normal, axis=1)
    k = 1 - (1 / IOR) ** 2 * (1 - cosine ** 2)
    inside = d / IOR + ((cosine / IOR) - np.sqrt(np.maximum(k, 0)))[:, None] * normal
    point = start + t[:, None] * d
    exit_point, leaving, left, first = mesh_trace.trace_inside(mesh, point[entered], inside[entered], ior,
                                                               reflections, 5.0)
    position = np.full((rays, 3), np.nan, np.float32)
    usable = np.zeros(rays, bool)
    down = left & (leaving[:, 2] < 0)
    floor_t = (FLOOR_Z - exit_point[:, 2]) / np.where(down, leaving[:, 2], -1.0)
    ids = np.flatnonzero(entered)
    position[ids[down]] = (exit_point + floor_t[:, None] * leaving)[down]
    usable[ids[down]] = True
    assert np.all(first[left] > 0)
    return position, usable, entered


def _agreement(scene, reflections, ior=IOR, gem=None):
    _, _, _, reference = scene
    position, usable, entered = _through_gem(scene, reflections, ior, gem)
    valid = reference["valid"].reshape(-1)
    through = reference["interfaces"].reshape(-1) >= 2
    both = usable & valid & through
    error = np.linalg.norm(position - reference["position"].reshape(-1, 3), axis=1)
    compared = valid & through & entered
    return float(np.mean((error < 1e-3)[compared] & both[compared])), int(compared.sum())


def test_rays_inside_a_gem_follow_the_reference_through_internal_reflections(scene):
    _, _, _, reference = scene
    valid = reference["valid"].reshape(-1) & (reference["interfaces"].reshape(-1) >= 2)
    reflected = reference["reflections"].reshape(-1)[valid]
    assert valid.sum() > 200
    assert np.mean(reflected > 0) > 0.25  # a third reflect inside, up to 7 times: the reflections are under test
    fraction, compared = _agreement(scene, REFLECTIONS)
    print(f"within 1e-3 of the reference: {fraction:.4f} of {compared}")
    assert fraction >= 0.98
    # broken: no reflection followed (the first total internal reflection gives up), the IOR inside misread
    broken, _ = _agreement(scene, 0)
    print(f"  no reflections: {broken:.4f}")
    assert broken < 0.75
    broken, _ = _agreement(scene, REFLECTIONS, ior=2.3)
    print(f"  IOR 2.3 inside: {broken:.4f}")
    assert broken < 0.5


def _finely_cut(mesh: trimesh.Trimesh, times: int) -> trimesh.Trimesh:
    """The same facets, each cut into 4 ** times coplanar triangles."""
    for _ in range(times):
        mesh = mesh.subdivide()
    return mesh


def test_a_mesh_of_many_triangles_is_traced_through_its_boxes_as_through_every_triangle(scene):
    """Above BRUTE_FORCE_TRIANGLES the hit test visits only the triangles in the leaf boxes a ray passes through.
    The gem cut into 64 times as many coplanar triangles has the same optics, so it must follow the reference
    traced on the coarse gem as closely; and every ray must meet the triangle the test against every triangle
    meets (of equal t the lowest index), at the same t to float32 rounding."""
    fine = _finely_cut(scene[0], 3)
    mesh = as_glass_mesh(fine)
    table = mesh_trace.hit_table(mesh)
    assert len(mesh) > mesh_trace.BRUTE_FORCE_TRIANGLES and table.boxes is not None and len(table.boxes.levels) >= 1
    fraction, compared = _agreement(scene, REFLECTIONS, gem=fine)
    coarse, _ = _agreement(scene, REFLECTIONS)
    print(f"{len(mesh)} triangles through boxes: {fraction:.4f} of {compared} within 1e-3 (the coarse gem {coarse:.4f})")
    assert fraction >= 0.98 and fraction >= coarse - 0.005
    every = mesh_trace.HitTable(table.at_point, table.centre, table.triangles)  # no boxes: every triangle at once
    rng = np.random.default_rng(0)
    for start, leaving in ((np.zeros(3), True), (np.array([0.0, 0.0, 3.0]), False)):
        origin = (start + rng.uniform(-0.4, 0.4, (4000, 3))).astype(np.float32)
        aim = rng.normal(size=(4000, 3)) if leaving else rng.uniform(-0.6, 0.6, (4000, 3)) - origin  # outside: at it
        direction = (aim / np.linalg.norm(aim, axis=1, keepdims=True)).astype(np.float32)
        skip = rng.integers(-1, len(mesh), 4000)
        boxed, exact = (mesh_trace.nearest_hit(t, origin, direction, skip, 1e-6, leaving) for t in (table, every))
        assert np.array_equal(boxed[1], exact[1])
        hit = exact[1] >= 0
        assert hit.mean() > (0.9 if leaving else 0.2)
        assert np.allclose(boxed[0][hit], exact[0][hit], rtol=0, atol=1e-5)
        assert not np.isfinite(boxed[0][~hit]).any()


def test_a_frames_triangle_array_leaves_its_largest_objects_screen_space_past_its_byte_budget(monkeypatch):
    """One large glass object beside many small ones would pad every slot to its length: past MESH_ARRAY_BYTES the
    largest objects get no rows (the prior stays screen-space for them), the others keep theirs exactly."""
    from ssnrb.ssnrb_addon import glass_mesh

    rng = np.random.default_rng(1)
    large, small = rng.normal(size=(3000, 6, 3)), rng.normal(size=(40, 6, 3))
    slots = [small, large, None, small + 1]
    whole = glass_mesh.glass_mesh_array(None, None, slots)
    assert whole.shape == (4, 3000, 6, 3) and np.array_equal(whole[1], large.astype(np.float32))
    left_out = set()
    assert glass_mesh.glass_mesh_array(None, None, slots, left_out) is not None and left_out == set()
    monkeypatch.setattr(glass_mesh, "MESH_ARRAY_BYTES", 4 * 1000 * 72)  # 4 slots of 1000 triangles
    cut = glass_mesh.glass_mesh_array(None, None, slots, left_out)
    assert cut.shape == (4, 40, 6, 3) and not cut[1].any() and not cut[2].any() and left_out == {1}
    assert np.array_equal(cut[0], small.astype(np.float32)) and np.array_equal(cut[3], (small + 1).astype(np.float32))
    monkeypatch.setattr(glass_mesh, "MESH_ARRAY_BYTES", 10)
    assert glass_mesh.glass_mesh_array(None, None, slots, left_out) is None and left_out == {0, 1, 3}
    # over the per-object limit: that object alone; the export's summary names what the prior traces in screen space
    monkeypatch.setattr(glass_mesh, "MESH_ARRAY_BYTES", 1 << 26)
    monkeypatch.setattr(glass_mesh, "MESH_TRIANGLE_LIMIT", 1000)
    left_out = set()
    assert glass_mesh.glass_mesh_array(None, None, slots, left_out).shape == (4, 40, 6, 3) and left_out == {1}
    from ssnrb.ssnrb_addon.dataset_export import ExportSummary

    line = ExportSummary(out="d", rendered=[0], screen_space_glass=["Vase", "Bowl"]).one_line()
    assert "the prior traces Vase, Bowl in screen space" in line and "Decimate" in line
    assert "screen space" not in ExportSummary(out="d", rendered=[0]).one_line()


def test_padding_rows_are_never_hit():
    mesh = as_glass_mesh(gem_mesh())
    padded = np.concatenate([mesh, np.zeros((7, 6, 3), np.float32)])
    origin = np.zeros((5, 3), np.float32)
    direction = np.array([[0, 0, 1], [1, 0, 0], [0, 1, -1], [0.3, 0.2, 0.1], [-1, -1, 0]], np.float32)
    a = mesh_trace.trace_inside(mesh, origin, direction, IOR, REFLECTIONS, 5.0)
    b = mesh_trace.trace_inside(padded, origin, direction, IOR, REFLECTIONS, 5.0)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_glass_meshes_are_stored_once_per_object_and_read_back_exactly(tmp_path):
    """write_frame stores each glass object's triangles once, named by their content (contract.GLASS_MESHES_DIR):
    frames whose objects neither move nor deform share the files, a moved object gets a file of its own, a slot
    without triangles none. load_frame gives back the exporter's padded array to the bit. A damaged, missing or
    misnamed file is refused naming it."""
    import json

    from synthetic_dataset import write_synthetic_dataset

    from ssnrb.errors import SsnrbError
    from ssnrb.formats import contract, dataset_folder
    from ssnrb.formats.exr import read_exr
    from ssnrb.formats.frames import GLASS_MESH_KEY, load_frame

    manifest = write_synthetic_dataset(tmp_path, frames=10, resolution=16, beauty=False)
    glass_count = len(manifest["glass"])
    assert glass_count == 2
    gem = as_glass_mesh(gem_mesh())
    meshes = {}
    for index in range(3):  # slot 0 the gem (moved in frame 2), slot 1 a few of its triangles; frame 1 no slot 1
        mesh = np.zeros((glass_count, len(gem), 6, 3), np.float32)
        mesh[0] = gem + np.float32(0.25 if index == 2 else 0.0) * (np.arange(6) < 3)[:, None]
        if index != 1:
            mesh[1, :7] = gem[5:12]
        folder = contract.frame_dir(tmp_path, index)
        meta = json.loads((folder / contract.FRAME_META_FILE).read_text())
        dataset_folder.write_frame(tmp_path, index, read_exr(folder / contract.GBUFFER_FILE),
                                   read_exr(folder / contract.SCREEN_FILE), None, meta, glass_mesh=mesh)
        meshes[index] = mesh
        assert not (folder / contract.GLASS_MESH_FILE).exists()
    stored = sorted((tmp_path / contract.GLASS_MESHES_DIR).iterdir())
    assert len(stored) == 3  # the gem, the gem moved, the few triangles
    names = {index: json.loads((contract.frame_dir(tmp_path, index) / contract.FRAME_META_FILE).read_text())[
        contract.GLASS_MESH_META] for index in meshes}
    assert names[0][0] == names[1][0] != names[2][0] and names[0][1] == names[2][1] and names[1][1] is None
    for index, mesh in meshes.items():
        assert np.array_equal(load_frame(tmp_path, index)[GLASS_MESH_KEY], mesh)

    # training's arrays: frames 0-2 name different triangles and the rest none, so each frame keeps its own
    from ssnrb.ml.data.refraction_frames import RefractionFrames

    def rewrite(index, mesh):
        folder = contract.frame_dir(tmp_path, index)
        dataset_folder.write_frame(tmp_path, index, read_exr(folder / contract.GBUFFER_FILE),
                                   read_exr(folder / contract.SCREEN_FILE), None,
                                   json.loads((folder / contract.FRAME_META_FILE).read_text()), glass_mesh=mesh)

    frames = RefractionFrames(tmp_path, "train", cache=True)
    assert not frames.shared_mesh and frames.arrays["glass_mesh"].shape[0] == len(frames)
    assert np.array_equal(frames.batch([2])["glass_mesh"][0].numpy(), meshes[2])
    for index in range(1, 10):  # every frame the first's triangles: the split holds them once
        rewrite(index, meshes[0])
    for cache in (True, False):
        frames = RefractionFrames(tmp_path, "train", cache=cache)
        assert frames.shared_mesh and frames.arrays["glass_mesh"].shape[0] == 1
        batch = frames.batch(range(len(frames)))["glass_mesh"].numpy()
        assert batch.shape == (len(frames),) + meshes[0].shape and all(np.array_equal(m, meshes[0]) for m in batch)
    longer = np.zeros((glass_count, len(gem) + 5, 6, 3), np.float32)  # an object whose triangle count changes
    longer[0] = np.concatenate([gem, gem[:5] * np.float32(1.5)])
    rewrite(3, longer)
    for cache in (True, False):  # each frame padded to the split's longest, not to its first frame's
        batch = RefractionFrames(tmp_path, "train", cache=cache).batch(range(8))["glass_mesh"].numpy()
        assert batch.shape[2] == len(gem) + 5 and np.array_equal(batch[3], longer)
        assert np.array_equal(batch[0, :, :len(gem)], meshes[0]) and not batch[0, :, len(gem):].any()
    for index in (1, 2, 3):  # frames 1 to 3 as they were, for the checks below
        rewrite(index, meshes.get(index, meshes[0]))

    few = tmp_path / contract.GLASS_MESHES_DIR / names[0][1]
    np.save(few.with_suffix(".tmp.npy"), np.load(few) * 2)
    few.with_suffix(".tmp.npy").replace(few)  # right shape, wrong content: its name is not its hash
    with pytest.raises(SsnrbError, match=f"{names[0][1]}: damaged"):
        load_frame(tmp_path, 0)
    few.unlink()
    with pytest.raises(SsnrbError, match=f"{names[0][1]}: not found"):
        load_frame(tmp_path, 2)
    meta_path = contract.frame_dir(tmp_path, 1) / contract.FRAME_META_FILE
    meta = json.loads(meta_path.read_text())
    meta[contract.GLASS_MESH_META] = ["../../etc/passwd", None]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(SsnrbError, match="000001.*frame.json.*glass_mesh"):
        load_frame(tmp_path, 1)


def test_a_frames_glass_mesh_is_read_and_a_damaged_one_names_its_file(tmp_path):
    """frames/N/glass_mesh.npy (contract.GLASS_MESH_FILE, as frames were written before) reaches the trainer's batch as ``glass_mesh`` and the
    prior's mesh path; a frame without one gets no triangles; a damaged one is refused naming the file."""
    from synthetic_dataset import write_synthetic_dataset

    from ssnrb.errors import SsnrbError
    from ssnrb.formats import contract
    from ssnrb.formats.frames import load_frame
    from ssnrb.ml.data.refraction_frames import RefractionFrames

    manifest = write_synthetic_dataset(tmp_path, frames=10, resolution=16, beauty=False)
    glass_count = len(manifest["glass"])
    gem = as_glass_mesh(gem_mesh())
    mesh = np.zeros((glass_count, len(gem), 6, 3), np.float32)
    mesh[0] = gem
    for index in range(10):
        np.save(contract.frame_dir(tmp_path, index) / contract.GLASS_MESH_FILE, mesh)
    batch = RefractionFrames(tmp_path, "train", cache=False).batch([0, 1])
    assert tuple(batch["glass_mesh"].shape) == (2, glass_count, len(gem), 6, 3)
    assert np.array_equal(batch["glass_mesh"][1].numpy(), mesh)
    (contract.frame_dir(tmp_path, 3) / contract.GLASS_MESH_FILE).unlink()
    assert "glass_mesh" not in load_frame(tmp_path, 3)
    np.save(contract.frame_dir(tmp_path, 4) / contract.GLASS_MESH_FILE, mesh[:, :, :4])
    with pytest.raises(SsnrbError, match="000004.*glass_mesh.npy"):
        load_frame(tmp_path, 4)
    (contract.frame_dir(tmp_path, 5) / contract.GLASS_MESH_FILE).write_bytes(b"not an array")
    with pytest.raises(SsnrbError, match="000005.*glass_mesh.npy"):
        load_frame(tmp_path, 5)
