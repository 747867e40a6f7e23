"""B's raw output -> R-buffer in numpy: W2S projection, bilinear lookup, UV lookup, hybrid fallback.

The torch-free twin of ml/refraction/projection.py, ml/refraction/fallback.py and
ml/models/inference.rbuffer_from_output
for one frame (channels first, no batch axis), so Blender runs an ONNX B without torch.
Same conventions: clip = P @ V @ [p, 1], NDC x right and y up with [-1, 1] spanning the
outer pixel edges, image row 0 at the top, off-screen lookups read the border texel
(grid_sample's bilinear, border padding, align_corners=False). tests/test_onnx.py checks
every function against its torch original on exported frames.
"""

from __future__ import annotations

import numpy as np

from ..errors import SsnrbError
from ..formats.frames import OPAQUE_INPUT_LAYOUT, SceneBounds, layout_slice
# the projection is the image-space layer's, shared with the analytic prior; re-exported for this module's callers
from ..image_space.projection import MIN_CLIP_W, NDC_LIMIT, clip_coordinates, project_to_ndc  # noqa: F401

# ml/refraction/fallback.DEFAULT_TOLERANCE (the docstring there says how it was chosen)
OCCLUSION_TOLERANCE = 0.02

_OPAQUE_POSITION = layout_slice(OPAQUE_INPUT_LAYOUT, "position")
_OPAQUE_COVERAGE = layout_slice(OPAQUE_INPUT_LAYOUT, "coverage")


def _bilinear(texture: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """texture (C,h,w) at texel coordinates x, y (H,W) (0 = the first texel's centre), border-clamped."""
    height, width = texture.shape[-2:]
    x = np.clip(x, 0.0, width - 1.0)
    y = np.clip(y, 0.0, height - 1.0)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    wx, wy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    texture = np.asarray(texture, np.float32)
    top = texture[:, y0, x0] * (1.0 - wx) + texture[:, y0, x1] * wx
    bottom = texture[:, y1, x0] * (1.0 - wx) + texture[:, y1, x1] * wx
    return top * (1.0 - wy) + bottom * wy


def lookup(texture: np.ndarray, ndc: np.ndarray, where: np.ndarray | None = None) -> np.ndarray:
    """Bilinear texture (C,kH,kW) at NDC (2,H,W) -> (C,H,W); off-screen reads the border. ``where`` ((1,)H,W bool):
    only those pixels are read, the rest are 0 (the glass: a frame's R-buffer texture is zero off it)."""
    height, width = texture.shape[-2:]
    ndc = np.asarray(ndc, np.float32)
    if where is not None:
        where = np.asarray(where, bool).reshape(ndc.shape[-2:])
        result = np.zeros((texture.shape[0],) + ndc.shape[-2:], np.float32)
        result[:, where] = lookup(texture, ndc[:, where][:, None])[:, 0]
        return result
    x = ((ndc[0] + 1.0) * width - 1.0) * 0.5
    y = ((1.0 - ndc[1]) * height - 1.0) * 0.5  # NDC y is up, row 0 is the top
    return _bilinear(texture, x, y)


def uv_lookup(object_textures: list[np.ndarray], uv: np.ndarray, object_index: np.ndarray) -> np.ndarray:
    """Per-object albedo at UV (2,H,W), v up; textures[k] (3,tH,tW) is object k + 1; index 0 reads black."""
    index = np.rint(object_index).astype(np.int64)
    result = np.zeros((3,) + uv.shape[-2:], np.float32)
    for position, texture in enumerate(object_textures):
        selected = index == position + 1
        if not selected.any():
            continue
        height, width = texture.shape[-2:]
        x = (np.asarray(uv[0], np.float32) * 2.0 * width - 1.0) * 0.5  # grid x = 2u - 1 -> texel (2uW - 1) / 2
        y = ((1.0 - np.asarray(uv[1], np.float32)) * 2.0 * height - 1.0) * 0.5  # row 0 is v = 1
        result = np.where(selected, _bilinear(texture, x, y), result)
    return result


def camera_depth(points_world: np.ndarray, view: np.ndarray) -> np.ndarray:
    """(3,H,W) world points -> (1,H,W) distance along the view axis (the camera looks down -Z)."""
    row = np.asarray(view, np.float32)[2]
    return -(np.einsum("j,jhw->hw", row[:3], np.asarray(points_world, np.float32)) + row[3])[None]


def screen_visibility(points_world: np.ndarray, inputs: dict, bounds: SceneBounds,
                      tolerance: float = OCCLUSION_TOLERANCE) -> dict:
    """Why the screen lookup of each point fails (ml/refraction/fallback.screen_visibility): (1,H,W) bool masks + ndc."""
    ndc, in_frustum = project_to_ndc(points_world, inputs["V"], inputs["P"])
    opaque = np.asarray(inputs["opaque"], np.float32)
    height, width = opaque.shape[-2:]
    coverage = opaque[_OPAQUE_COVERAGE] > 0.5
    surface_depth = camera_depth(bounds.denormalise(opaque[_OPAQUE_POSITION]), inputs["V"])
    surface_depth = np.where(coverage, surface_depth, np.float32(np.inf))  # background hides nothing
    columns = np.clip(np.floor((ndc[0] + 1.0) * 0.5 * width).astype(np.int64), 0, width - 1)
    rows = np.clip(np.floor((1.0 - ndc[1]) * 0.5 * height).astype(np.int64), 0, height - 1)
    point_depth = camera_depth(points_world, inputs["V"])
    occluded = in_frustum & (point_depth > (1.0 + tolerance) * surface_depth[0, rows, columns][None])
    background = in_frustum & ~coverage[0, rows, columns][None]
    offscreen = ~in_frustum
    return {"offscreen": offscreen, "occluded": occluded, "background": background,
            "unusable": offscreen | occluded | background, "ndc": ndc}


def rbuffer_from_output(method: str, output: np.ndarray, inputs: dict, bounds: SceneBounds | None,
                        object_textures: list | None = None, screen: np.ndarray | None = None) -> dict:
    """B's raw head output (C,H,W) -> coordinates, ndc, rbuffer_texture, valid (as ml/models/inference.py).

    ``inputs`` are formats/frames.generator_inputs' arrays (glass_mask, screen, V, P, opaque).
    hybrid adds ``uv``, ``object_index`` and ``fallback``; uv adds ``object_index`` and has ndc None.
    ``screen``: the image the projected points are looked up in (C,kH,kW), default inputs["screen"]
    (the albedo texture); the preview passes EEVEE's lit glass-free image, so rbuffer_texture is
    the refraction it shows.
    """
    output = np.asarray(output, np.float32)
    glass = np.asarray(inputs["glass_mask"]) > 0.5
    screen = inputs["screen"] if screen is None else screen
    if screen is None and method != "uv":
        raise SsnrbError(f"the {method} method looks its points up in a screen image, and none was given")
    screen = None if screen is None else np.asarray(screen, np.float32)
    result = {}
    if method in ("ssnrb", "hybrid") and bounds is None:
        raise SsnrbError(f"the {method} method needs the scene bounds to turn its output into world positions")
    if method in ("uv", "hybrid") and not object_textures:
        raise SsnrbError(f"the {method} method needs the opaque objects' albedo textures (dataset object_textures/)")
    if method == "ssnrb":
        coordinates = bounds.denormalise(output[:3])
        ndc, in_frustum = project_to_ndc(coordinates, inputs["V"], inputs["P"])
        texture = lookup(screen, ndc, glass)
    elif method == "screen":
        coordinates = output[:2]
        ndc = np.clip(coordinates, -NDC_LIMIT, NDC_LIMIT)
        in_frustum = (np.abs(ndc) <= 1.0).all(axis=0, keepdims=True)
        texture = lookup(screen, ndc, glass)
    elif method == "uv":
        coordinates = output[:2]
        index = output[2:].argmax(axis=0)[None]
        ndc, in_frustum = None, index > 0
        texture = uv_lookup(object_textures, coordinates, index)
        result["object_index"] = index
    elif method == "hybrid":
        coordinates = bounds.denormalise(output[:3])
        uv, index = output[3:5], output[5:].argmax(axis=0)[None]
        visibility = screen_visibility(coordinates, inputs, bounds)
        ndc, fallback = visibility["ndc"], visibility["unusable"]
        texture = np.where(fallback, uv_lookup(object_textures, uv, index), lookup(screen, ndc))
        in_frustum = np.where(fallback, index > 0, True)
        result.update(uv=uv, object_index=index, fallback=fallback & glass)
    else:
        raise SsnrbError(f"unknown method {method!r}")
    result.update(coordinates=coordinates, ndc=ndc, rbuffer_texture=texture * glass, valid=glass & in_frustum)
    return result
