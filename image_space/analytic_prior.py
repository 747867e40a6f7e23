"""The `analytic` refraction prior: image-space refraction from the G-buffers, no learned weights.

For every glass pixel it follows the camera ray through the glass with Snell's law using
only what B sees (opaque and glass-layer positions and normals, the IOR, the camera) and
returns the world position of the opaque point reached, a validity flag and why a pixel
failed. The published methods it follows:

- Wyman 2005 (two interfaces): refract at the front surface; the exit point starts at the
  front-to-back distance along the view ray (d_V) and is refined against the back-surface
  buffer; refract out at the back normal there. Reads of the buffers are bilinear (with
  coverage weights, so no tap from outside an object is mixed in); each refinement step
  intersects the ray with a tangent plane, kept inside a bisection bracket on the
  view-depth difference: the plane of the tap whose own pixel the ray meets it in (so at a
  crease, a box edge or a floor meeting a wall, the face actually hit), else the plane
  through the bilinear mean. Exact after one step on planar faces.
- Davis & Wyman 2007: on total internal reflection, reflect and search the layer's
  front/back interval for the next interface, a bounded number of times, then give up.
- Where the inputs carry a glass object's own triangles (``glass_mesh``: small objects such as
  gems, which the export and the preview read from the scene), the ray that entered it is traced
  against them instead, with its internal reflections (image_space/mesh_trace.py), as real-time
  gem shaders do; the march then goes on from where it leaves.
- McGuire & Mara 2014 (screen-space marching): the exit ray is clipped to the view
  frustum and marched with perspective-correct steps (1/w linear in screen space, a fixed
  number per ray, so the stride grows with the resolution) against the opaque buffer and
  every glass layer's front buffer: a hit is a crossing of the tangent plane of the surface
  seen at the step's pixel, near that pixel's surface point (within its footprint, the
  thickness test; at an opaque silhouette, where the surface ends inside the pixel, within a
  narrower one); the first crossing wins, so overlapping glass is chained front to back by
  depth whatever the layer order; the hit is refined like the exit point. The segment inside
  the glass is marched against the opaque buffer too (an object passing through the glass).
  Where the ray hits nothing, the point where it first passes behind an opaque surface
  stands in (what the screen shows there).
- At the preview's large sizes (from 1280 px) only a grid of every k-th glass pixel is traced
  first; a pixel between four samples that ended alike and close together on screen takes
  their mix, every other one is traced itself (``trace_every``).

One implementation, in numpy float32: the trainer calls it through ml/refraction/analytic.py
(tensors in and out), the Blender preview directly, so B sees at run time exactly the prior
it was trained on. Vectorised over all glass pixels at once (no per-pixel Python loop);
runs on numpy 1.26 (Blender's). Limits shared with all screen-space methods: only what the
buffers hold can be hit (occluded geometry is missed) and each layer holds one front and one
back surface (the far wall of a shell is not in any buffer).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import cached_property, partial

import numpy as np

from ..formats.frames import GLASS_INPUT_LAYOUT, OPAQUE_INPUT_LAYOUT, SceneBounds, layout_slice
from ..formats.refraction_prior import (CONVERGED, CREASE_COSINE, EPS, PRIOR_CHANNELS, PRIOR_LAYOUT, PRIOR_NDC,
                                        PRIOR_POSITION, REASON_NO_HIT, REASON_OFF_SCREEN, REASON_OK, REASON_TIR,
                                        SILHOUETTE_JUMP, SILHOUETTE_REACH, AnalyticOptions)
from .glass_slots import nearest_first
from .mesh_trace import hit_table, mesh_triangles, trace_inside
from .vectors import dot as _dot, norm as _norm, normalise as _normalise, reflect as _reflect, \
    refract as _refract, sum3 as _sum3
from .projection import project_to_ndc

_AIR, _OPAQUE = -1, -2  # march outcomes besides "entered glass layer j >= 0"
_F32 = np.float32
RAYS_PER_TASK = 16384  # the most glass pixels traced together (bench/results/prior_speed.md)
MIN_RAYS_PER_TASK = 16384  # the fewest a thread takes: on smaller slices the threads wait on Python's lock more
# than they gain (bench/results/prior_speed.md)
_INF = np.float32(np.inf)
# the four samples around a pixel answer it where their points project within this many of the grid's spacings of
# each other on screen (both axes): a refracted image magnified at most this much between them, with no edge inside
SAMPLE_SPREAD = 4.0
# the preview traces a frame on every k-th row and column, k = its larger side // PRIOR_TRACE_SIZE (so from 1280 px)
# up to PRIOR_TRACE_EVERY_LIMIT (analytic_refraction's trace_every; bench/results/design_choices.md)
PRIOR_TRACE_SIZE = 640
PRIOR_TRACE_EVERY_LIMIT = 3
FEW_RAYS = 512  # rays a march takes in one chunk of all its steps
GLASS_MAP_LIMIT = 1 << 24  # layers x pixels up to which glass_row reads a map (4 bytes each), not the peels
PER_PIXEL_GLASS_LAYERS = 1  # glass layers up to which the glass tables hold a row per pixel of each layer
_OPAQUE_POSITION = layout_slice(OPAQUE_INPUT_LAYOUT, "position")


def _planes(table, ok):
    """The tangent planes of a surface table for the march, one gathered array per coefficient: (nx, ny, nz, d)
    with n . x = d on the plane; where nothing is covered (0, 0, 0, -1), which every ray sees in front of it
    (height 1, slope 0), so the march needs no separate coverage read."""
    nx, ny, nz = (np.where(ok, table[:, c], _F32(0.0)) for c in (3, 4, 5))
    d = np.where(ok, table[:, 0] * table[:, 3] + table[:, 1] * table[:, 4] + table[:, 2] * table[:, 5], _F32(-1.0))
    return nx, ny, nz, d


def _channels_at(planes, rows, pixels):
    """[x, y, z], each (rows,): the 3-channel surface buffers ``planes`` (..., 3, H, W) at flat ``rows`` (surface *
    H * W + pixel), gathered (nothing read at the rows not asked for: most of a small glass object's layer)."""
    planes = planes.reshape(-1, 3, pixels)
    if len(rows) == planes.shape[0] * pixels:  # every row: a copy, not a gather
        return [planes[:, c].reshape(-1) for c in range(3)]
    if planes.shape[0] == 1:  # one surface (a frame's opaque one): a take from each contiguous channel
        return [np.take(planes[0, c], rows) for c in range(3)]
    surface, pixel = np.divmod(rows, pixels)
    return [planes[surface, c, pixel] for c in range(3)]


def _components(points):
    """x, y and z of points (M, 3)."""
    return points[:, 0], points[:, 1], points[:, 2]


# -- the buffers as flat per-pixel tables ---------------------------------------------------------

class _Buffers:
    """Per-pixel tables (channels last, one row per pixel) and the per-frame camera.

    Surface tables hold position (3), normal (3; opaque and front normals face the camera,
    back normals point out of the glass), view depth (1) and the radius of the pixel's
    footprint on the surface (1); ``frame * H * W + row * W + col`` indexes the opaque table,
    ``(frame * L + layer) * H * W + ...`` the glass ones. Depth tables hold +inf where nothing
    is (uncovered, or no back surface).
    """

    def __init__(self, batch: dict, bounds: SceneBounds, glass_tables: bool = True):
        """``glass_tables`` False: the opaque surface's tables only, for rays that ignore the glass."""
        opaque, glass = np.asarray(batch["opaque"], _F32), np.asarray(batch["glass"], _F32)
        self.bounds = bounds
        self.n, sources = glass.shape[0], glass.shape[1]  # the input's glass layers: one per object, or depth peels
        self.h, self.w = opaque.shape[-2:]
        # depth-peel inputs (generator_inputs of a frame whose glass is packed, formats/glass_peels.py) name each
        # peel's object (its glass slot, -1 where empty); per-object inputs are their own slots
        peel_slots = batch.get("glass_slot")
        peel_slots = None if peel_slots is None else np.asarray(peel_slots, np.int64).reshape(-1)
        self.layers = sources if peel_slots is None else max(int(batch.get("glass_objects") or 0),
                                                             int(peel_slots.max(initial=-1)) + 1, 1)
        projection = np.asarray(batch["P"], _F32)
        self.view = np.asarray(batch["V"], _F32)
        self.clip = np.matmul(projection, self.view)
        self.eye = np.linalg.inv(self.view)[:, :3, 3]

        self.pixel_height = _F32(2.0) / (self.h * np.maximum(np.abs(projection[:, 1, 1]), _F32(EPS)))
        self.perspective = np.abs(self.clip[:, 3, 2]) > 1e-6  # per frame
        low, high = np.asarray(bounds.low, _F32), np.asarray(bounds.high, _F32)
        pixels = self.h * self.w

        def table(position_normalised, normal, rows, size, towards_camera, has_normal=False, compact=None):
            """-> ((rows, 8): position, normal (turned to face the camera if asked), view depth and the
            radius of the pixel's footprint on the surface (pixel size / |cos|), one row per pixel of each
            surface; the flat bool of the rows it holds; their indices). Computed on the covered ``rows`` (flat
            indices into ``size`` rows) only (the others stay 0 and are never read), channel by channel (numpy's
            loops over a last axis of 3 are slow). ``has_normal``: hold only the covered rows whose normal is not
            zero (a back surface's, where the glass has none). ``compact``: lay the table out with the covered
            glass rows only, row i + 1 for glass_rows[i], row 0 empty."""
            surfaces_per_frame = size // (self.n * pixels)
            normal = _channels_at(normal, rows, pixels)
            if has_normal:
                kept = np.sqrt(normal[0] * normal[0] + normal[1] * normal[1] + normal[2] * normal[2]) > 0.5
                rows, normal = rows[kept], [n[kept] for n in normal]
            # one frame (the preview): its camera as constants, not gathered per row
            frame = 0 if self.n == 1 else rows // (surfaces_per_frame * pixels)
            span = high - low
            position = [(p + _F32(1.0)) * _F32(0.5) * span[c] + low[c]
                        for c, p in enumerate(_channels_at(position_normalised, rows, pixels))]
            view_row, eye = self.view[frame, 2], self.eye[frame]
            depth = -(view_row[..., 0] * position[0] + view_row[..., 1] * position[1] + view_row[..., 2] * position[2]
                      + view_row[..., 3])
            towards = [p - eye[..., c] for c, p in enumerate(position)]
            length = np.maximum(np.sqrt(towards[0] * towards[0] + towards[1] * towards[1] + towards[2] * towards[2]),
                                _F32(1e-12))
            cosine = normal[0] * (towards[0] / length) + normal[1] * (towards[1] / length) \
                + normal[2] * (towards[2] / length)
            if towards_camera:
                away = cosine > 0
                normal = [np.where(away, -n, n) for n in normal]
            radius = self.footprint(frame, depth) / np.maximum(np.abs(cosine), _F32(0.25))
            rows_values = np.empty((len(rows), 8), _F32)
            for c, channel in enumerate(position + normal + [depth, radius]):
                rows_values[:, c] = channel
            if compact is not None:  # one row per covered glass row, after the empty row 0
                slots = np.searchsorted(glass_rows, rows) + 1
                values = np.zeros((len(glass_rows) + 1, 8), _F32)
                values[slots] = rows_values
                held = np.zeros(len(values), bool)
                held[slots] = True
                return values, held, slots
            if len(rows) == size:  # everything covered (the opaque surface, mostly): no scatter
                return rows_values, np.ones(size, bool), rows
            values = np.zeros((size, 8), _F32)
            values[rows] = rows_values
            held = np.zeros(size, bool)
            held[rows] = True
            return values, held, rows

        def o(name):
            return opaque[:, layout_slice(OPAQUE_INPUT_LAYOUT, name)]

        def g(name):
            return glass[:, :, layout_slice(GLASS_INPUT_LAYOUT, name)]

        opaque_covered = o("coverage")[:, 0] > 0.5
        glass_covered = g("coverage")[:, :, 0] > 0.5
        self.opaque, self.opaque_ok, _ = table(o("position"), o("normal"), np.flatnonzero(opaque_covered),
                                               opaque_covered.size, True)
        self.opaque_plane = _planes(self.opaque, self.opaque_ok)
        self.opaque_pyramid = self._opaque_pyramid()
        glass_rows = np.flatnonzero(glass_covered)  # into the input's (frame * sources + source) * H * W + pixel
        source_surface, source_pixel = np.divmod(glass_rows, pixels)
        row_layer = source_surface % sources if peel_slots is None else peel_slots[glass_rows]
        # one glass layer: tables per pixel, read without a lookup; several (one per object, each covering a little
        # of the image, or depth peels): tables of the covered rows only (row 0 empty), a layer's pixel found by
        # glass_row, so cost and memory follow the glass's pixels, not objects x pixels
        self.per_pixel_glass = peel_slots is None and self.layers <= PER_PIXEL_GLASS_LAYERS
        compact = None if self.per_pixel_glass else True
        if glass_tables:
            self.front, self.front_ok, front_rows = table(g("front.position"), g("front.normal"), glass_rows,
                                                          glass_covered.size, True, compact=compact)
            self.back, self.back_ok, back_rows = table(g("back.position"), g("back.normal"), glass_rows,
                                                       glass_covered.size, False, has_normal=True, compact=compact)
            self.front_depth = self._depths(self.front, front_rows)
            self.back_depth = self._depths(self.back, back_rows)
            self._peel_fronts(sources, source_surface, source_pixel, row_layer,
                              self.front_depth[glass_rows if self.per_pixel_glass else np.arange(1, len(glass_rows) + 1)])
            self.peel_plane = _planes(self.peel_front, self.peel_ok)
        # IOR per (frame, layer): constant over an object, so the covered pixels' value (the layers' planes are
        # read at their covered pixels only; a layer per object is mostly empty)
        ior = np.zeros(self.n * self.layers, _F32)
        np.maximum.at(ior, source_surface // sources * self.layers + row_layer,
                      g("ior")[:, :, 0].reshape(-1, pixels)[source_surface, source_pixel])
        self.ior = ior.reshape(self.n, self.layers) + _F32(1.0)
        self.box_low, self.box_high = np.asarray(bounds.low, _F32), np.asarray(bounds.high, _F32)
        self._tap_rows = np.array([[0.0], [0.0], [1.0], [1.0]], _F32)  # the four bilinear taps, on the first axis
        self._tap_cols = np.array([[0.0], [1.0], [0.0], [1.0]], _F32)
        self.diagonal = float(_norm(self.box_high - self.box_low))
        # the glass objects' own triangles where the inputs carry them, padding dropped once per frame and layer
        meshes = batch.get("glass_mesh")
        self.meshes = {} if meshes is None else {
            (f, l): triangles for f in range(self.n) for l in range(min(self.layers, np.shape(meshes)[1]))
            if len(triangles := mesh_triangles(np.asarray(meshes[f, l], _F32)))}
        self.has_mesh = np.zeros((self.n, self.layers), bool)
        for f, l in self.meshes:
            self.has_mesh[f, l] = True
        self._hit_tables = {}

    def opaque_hit_radius(self, rows):
        """The opaque surface's hit radius (column 7) at table ``rows``, at most SILHOUETTE_REACH pixel footprints
        where the pixel is a silhouette, not up to 4 (1/|cos| at grazing): the surface ends inside the pixel, so its
        tangent plane, grazing there, would let a ray that passes behind the edge count as a hit. A silhouette: a
        4-neighbour's surface lies more than SILHOUETTE_JUMP hit radii behind the pixel's, or the neighbour shows
        none (beyond the image's border the pixel's own surface goes on). Read at the march's crossings only."""
        table, ok, w = self.opaque, self.opaque_ok, self.w
        radius, depth = table[rows, 7], table[rows, 6]
        frame, pixel = np.divmod(rows, self.h * w)
        row, column = np.divmod(pixel, w)
        edge = np.zeros(len(rows), bool)
        for neighbour, inside in ((rows - w, row > 0), (rows + w, row < self.h - 1), (rows - 1, column > 0),
                                  (rows + 1, column < w - 1)):
            neighbour = np.where(inside, neighbour, rows)
            edge |= ~ok[neighbour] | (table[neighbour, 6] - depth > _F32(SILHOUETTE_JUMP) * radius)
        return np.where(edge, np.minimum(radius, _F32(SILHOUETTE_REACH) * self.footprint(frame, depth)), radius)

    def footprint(self, frame, depth):
        """A pixel's width at view ``depth`` on a surface facing the camera, for each row's ``frame``: pixel height x
        depth in perspective, the pixel height in orthographic views (one perspective frame, the preview: no
        gather)."""
        if self.n == 1 and self.perspective[0]:
            return self.pixel_height[0] * depth
        return self.pixel_height[frame] * np.where(self.perspective[frame], depth, _F32(1.0))

    def hit_table(self, frame: int, layer: int):
        """mesh_trace.hit_table of the object's triangles, made on first use and kept: an object is traced in a
        few calls (threads' slices, rays that come back into it), each bounce of each against the same table."""
        key = (frame, layer)
        if key not in self._hit_tables:  # threads may both make it: the same table either way
            self._hit_tables[key] = hit_table(self.meshes[key])
        return self._hit_tables[key]

    @staticmethod
    def _depths(table, rows):
        """A surface table's view depth per row, +inf but at the ``rows`` it holds."""
        depth = np.full(len(table), _INF)
        depth[rows] = table[rows, 6]
        return depth

    def glass_row(self, frame, layer, pixel):
        """The rows of the glass tables (front, back and their depths) that hold glass layer ``layer``'s pixel
        ``pixel`` (a flat index into a frame) of frame ``frame`` (arrays broadcast together): read off glass_map where
        it is kept, else found among the depth peels covering the pixel; the empty row 0 where none is that layer's."""
        if self.per_pixel_glass:
            return (frame * self.layers + layer) * (self.h * self.w) + pixel
        if self.glass_map is not None:
            return np.take(self.glass_map, (frame * self.layers + layer) * (self.h * self.w) + pixel)
        base = frame * (self.peels * self.h * self.w) + pixel
        row = np.zeros(np.broadcast(base, layer).shape, np.int64)
        for peel in range(self.peels):
            at = base + peel * (self.h * self.w)
            row = np.where(np.take(self.peel_layer, at) == layer, np.take(self.peel_row, at), row)
        return row

    def _peel_fronts(self, sources, source_surface, source_pixel, row_layer, row_depth):
        """The glass fronts at each pixel in depth order, whatever layer holds them: peel k is the k-th nearest,
        ``peel_layer`` its layer (-1 where fewer overlap), ``peel_row`` its row of the glass tables. The march reads
        as many surfaces per step as overlap at a pixel, not one per glass object. From the input's covered rows
        (``source_surface`` = frame * sources + source, ``source_pixel``, their layer and front depth), sorted at
        the pixels they cover only."""
        pixels = self.h * self.w
        columns, column = np.unique(source_pixel, return_inverse=True)
        depth = np.full((self.n * sources, len(columns)), _INF)
        depth[source_surface, column] = row_depth
        source_at, present_at = nearest_first(depth.reshape(self.n, sources, len(columns)))  # (N, K, covered)
        self.peels = source_at.shape[1]
        # each covered (frame, source, pixel)'s place in the input's rows, its table row and its layer
        key = np.full((self.n * sources, len(columns)), -1, np.int64)
        key[source_surface, column] = np.arange(len(source_pixel))
        frames = np.arange(self.n)[:, None, None]
        taken = np.where(present_at, key[frames * sources + source_at, np.arange(len(columns))], -1)  # (N, K, covered)
        table_row = (np.where(taken >= 0, taken + 1, 0) if not self.per_pixel_glass else
                     (frames * sources + source_at) * pixels + columns)
        peel_row = np.zeros((self.n, self.peels, pixels), np.int64)
        peel_layer = np.full((self.n, self.peels, pixels), -1, np.int64)
        peel_row[:, :, columns] = table_row
        peel_layer[:, :, columns] = np.where(taken >= 0, row_layer[np.maximum(taken, 0)], -1)
        present = peel_layer >= 0
        # where a map from every layer's pixel to its row is small, one gather finds a row instead of one per peel
        self.glass_map = None
        if not self.per_pixel_glass and self.n * self.layers * pixels <= GLASS_MAP_LIMIT:
            self.glass_map = np.zeros(self.n * self.layers * pixels, np.int32)
            frame_of = np.broadcast_to(frames, present.shape)[present]
            self.glass_map[(frame_of * self.layers + peel_layer[present]) * pixels
                           + np.nonzero(present)[2]] = peel_row[present]
        self.peel_row, self.peel_layer = peel_row.reshape(-1), peel_layer.reshape(-1)
        # one layer per pixel: its only peel is the layer itself, row for row
        self.peel_front = self.front if self.per_pixel_glass and sources == 1 else np.take(self.front, self.peel_row,
                                                                                           axis=0)
        self.peel_ok = present.reshape(-1)

    def _pyramid(self, planes):
        """Per level l (tiles of 2**l pixels) each of ``planes`` ((N, H, W) array, its reduce ufunc, the value
        where nothing is) reduced over the tile, every level of a plane in one flat array (so a read at many
        levels is one gather): -> (flat planes, their reduce ufuncs, per level its offset, height and width)."""
        reduces = [reduce for _, reduce, _ in planes]
        level = [plane for plane, _, _ in planes]
        levels = [level]
        while max(level[0].shape[1:]) > 1:
            h, w = level[0].shape[1:]
            padded = [np.pad(plane, ((0, 0), (0, h % 2), (0, w % 2)), constant_values=empty) if h % 2 or w % 2
                      else plane for plane, (_, _, empty) in zip(level, planes)]
            level = [reduce(reduce(q[:, 0::2, 0::2], q[:, 0::2, 1::2]), reduce(q[:, 1::2, 0::2], q[:, 1::2, 1::2]))
                     for q, reduce in zip(padded, reduces)]
            levels.append(level)
        flat = [np.concatenate([lv[i].reshape(-1) for lv in levels]) for i in range(len(planes))]
        sizes = np.array([lv[0][0].size for lv in levels], np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes * self.n)[:-1]]).astype(np.int64)
        shapes = np.array([lv[0].shape[1:] for lv in levels], np.int64)
        return flat, reduces, offsets, shapes[:, 0], shapes[:, 1]

    def _opaque_pyramid(self):
        """Per level l: each tile's nearest opaque depth and largest footprint radius; +inf and 0 where nothing
        is covered (_pyramid's)."""
        depth = np.where(self.opaque_ok, self.opaque[:, 6], _INF).reshape(self.n, self.h, self.w)
        radius = np.where(self.opaque_ok, self.opaque[:, 7], _F32(0.0)).reshape(self.n, self.h, self.w)
        return self._pyramid([(depth, np.minimum, np.inf), (radius, np.maximum, 0.0)])

    @cached_property
    def glass_pyramid(self):
        """Per level l: each tile's lowest and highest glass layer whose front is there, in any peel; the layer
        count and -1 where no glass is (_pyramid's)."""
        layer = self.peel_layer.reshape(self.n, self.peels, self.h, self.w)
        lowest = np.where(layer >= 0, layer, self.layers).min(1)
        return self._pyramid([(lowest, np.minimum, self.layers), (layer.max(1), np.maximum, -1)])

    def _over_box(self, pyramid, frame, ends):
        """Per ray each plane of ``pyramid`` (_pyramid's) reduced over the tiles under the screen box of a march
        between the NDC ``ends`` ((x, y), each (2, M): its first and last point): the 2 x 2 tiles at the level
        whose tiles are as large as the box, which cover it, a pixel of margin around it (a step between the two
        ends may round into the next pixel)."""
        planes, reduces, offsets, heights, widths = pyramid
        col, row = self.pixel_of_xy(*ends)  # (2, M) each
        c0, c1 = (np.minimum(np.maximum(c, 0), self.w - 1).astype(np.int64)
                  for c in (np.minimum(col[0], col[1]) - 1, np.maximum(col[0], col[1]) + 1))
        r0, r1 = (np.minimum(np.maximum(r, 0), self.h - 1).astype(np.int64)
                  for r in (np.minimum(row[0], row[1]) - 1, np.maximum(row[0], row[1]) + 1))
        span = np.maximum(c1 - c0, r1 - r0) + 1
        level = np.minimum(np.ceil(np.log2(span)).astype(np.int64), len(offsets) - 1)
        width = widths[level]
        base = offsets[level] + frame * heights[level] * width
        reduced = None
        for rows in (r0 >> level, r1 >> level):
            for cols in (c0 >> level, c1 >> level):
                values = [np.take(plane, base + rows * width + cols) for plane in planes]
                reduced = values if reduced is None else [f(a, v) for a, v, f in zip(reduced, values, reduces)]
        return reduced

    def in_front_of_opaque(self, frame, ends, deepest, reach):
        """Whether a march between the NDC ``ends`` (as _over_box's), its view depth at most ``deepest`` (M,), stays
        farther in front of every opaque surface point under its screen box than the march's footprint test
        reaches (``reach`` pixels' footprints), so it cannot hit the opaque surface: the box's min-depth tiles
        decide, conservatively."""
        if not len(frame):
            return np.zeros(0, bool)
        nearest, widest = self._over_box(self.opaque_pyramid, frame, ends)
        slack = _F32(1e-4 * self.diagonal)
        return nearest - deepest > reach * widest + slack

    def no_glass_but(self, frame, ends, layer):
        """Whether no glass front but layer ``layer``'s (M,) is under the screen box of a march between the NDC
        ``ends`` (as _over_box's): a march that may not enter that layer (inside it) then hits no glass."""
        if not len(frame):
            return np.zeros(0, bool)
        lowest, highest = self._over_box(self.glass_pyramid, frame, ends)
        return (highest < 0) | ((lowest == layer) & (highest == layer))

    def affine(self, matrices, row, frame, x, y, z, homogeneous=1.0):
        """Row ``row`` of each ray's frame matrix (``matrices`` (N, 4, 4)) applied to the points with components
        ``x``, ``y``, ``z`` (..., M), the rays on the last axis (``frame`` (M,)), as (x, y, z, homogeneous). One
        frame (the preview) multiplies by scalars, a batch by each ray's row broadcast over the leading axes; the
        same arithmetic either way, so a frame alone gets what it gets in a batch."""
        r = matrices[0, row] if self.n == 1 else tuple(matrices[frame, row, i] for i in range(4))
        return x * r[0] + y * r[1] + z * r[2] + _F32(homogeneous) * r[3]

    def ndc_xy_of(self, frame, x, y, z):
        """NDC x and y of the points with components ``x``, ``y``, ``z`` (..., M), rays on the last axis."""
        w = np.maximum(self.affine(self.clip, 3, frame, x, y, z), _F32(EPS))
        return self.affine(self.clip, 0, frame, x, y, z) / w, self.affine(self.clip, 1, frame, x, y, z) / w

    def depth_of(self, frame, points):
        """View depth of ``points`` (M, 3)."""
        return -self.affine(self.view, 2, frame, *_components(points))

    def clip_of(self, frame, points, homogeneous=1.0):
        """(M, 4) clip coordinates of ``points`` (M, 3); z is not needed by any caller and left 0."""
        x, y, w = (self.affine(self.clip, row, frame, *_components(points), homogeneous) for row in (0, 1, 3))
        return np.stack([x, y, np.zeros_like(x), w], axis=-1)

    def ndc_of(self, frame, points):
        """(M, 2) NDC of ``points`` (M, 3)."""
        return np.stack(self.ndc_xy_of(frame, *_components(points)), axis=-1)

    # reads --------------------------------------------------------------------------------------
    def _row(self, frame, layer, pixel):
        """The table row of a frame's ``pixel``: the opaque surface's (``layer`` None) or glass layer ``layer``'s."""
        return frame * self.h * self.w + pixel if layer is None else self.glass_row(frame, layer, pixel)

    def pixel_of_xy(self, x, y):
        """(column, row) of the pixel holding NDC x, y, as floats, unclipped."""
        return np.floor((x + _F32(1.0)) * _F32(0.5) * self.w), np.floor((_F32(1.0) - y) * _F32(0.5) * self.h)

    def pixel_index(self, ndc, frame, layer=None):
        """Nearest pixel of NDC (..., 2) -> (flat index, inside the image)."""
        return self.pixel_index_xy(ndc[..., 0], ndc[..., 1], frame, layer)

    def pixel_index_xy(self, x, y, frame, layer=None):
        """pixel_index of NDC given as x and y."""
        col, row = self.pixel_of_xy(x, y)
        inside = (col >= 0) & (col < self.w) & (row >= 0) & (row < self.h)
        col = np.minimum(np.maximum(col, 0), self.w - 1).astype(np.int64)  # np.clip's own overhead is large
        row = np.minimum(np.maximum(row, 0), self.h - 1).astype(np.int64)
        return self._row(frame, layer, row * self.w + col), inside

    def read(self, values, ok, ndc, frame, layer=None, bilinear=True, ray=None):
        """Coverage-weighted bilinear (or nearest) read of a surface table at NDC (M, 2).

        -> (values (M, 8), weight (M,)): the mean over the covered taps; weight 0 where no
        tap is covered (values then 0). With ``ray`` = (origin, direction) also the ray's
        first intersection with the tangent planes of the taps that are *consistent* (the
        plane is hit inside that tap's own pixel): its t, whether there is one, its normal. On piecewise-planar geometry (a box, a floor
        meeting a wall) this picks the face actually hit where the bilinear mean mixes two.
        """
        if not bilinear:
            index, inside = self.pixel_index(ndc, frame, layer)
            weight = (ok[index] & inside).astype(_F32)
            read = values[index] * weight[:, None]
            return (read, weight) if ray is None else (read, weight, None)
        # the four taps on the first axis, the rays on the last (numpy's loops are slow over a short last axis)
        u = (ndc[:, 0] + _F32(1.0)) * _F32(0.5) * self.w - _F32(0.5)
        v = (_F32(1.0) - ndc[:, 1]) * _F32(0.5) * self.h - _F32(0.5)
        c0, r0 = np.floor(u), np.floor(v)
        fu, fv = u - c0, v - r0
        r = r0 + self._tap_rows  # (4, M)
        c = c0 + self._tap_cols
        tap = np.where(self._tap_rows > 0, fv, 1 - fv) * np.where(self._tap_cols > 0, fu, 1 - fu)
        inside = (r >= 0) & (r < self.h) & (c >= 0) & (c < self.w)
        index = self._row(frame, layer, np.minimum(np.maximum(r, 0), self.h - 1).astype(np.int64) * self.w
                          + np.minimum(np.maximum(c, 0), self.w - 1).astype(np.int64))
        channel = np.take(values, index, axis=0).transpose(2, 0, 1)  # (8, 4, M): channel, tap, ray
        present = np.take(ok, index) & inside
        w = tap * present.astype(_F32)
        weight_sum = w[0] + w[1] + w[2] + w[3]
        scale = np.maximum(weight_sum, _F32(1e-12))
        mean = np.empty((len(u), values.shape[1]), _F32)
        for k, taps in enumerate(channel):
            mean[:, k] = (w[0] * taps[0] + w[1] * taps[1] + w[2] * taps[2] + w[3] * taps[3]) / scale
        weight = (weight_sum > 1e-6).astype(_F32)
        if ray is None:
            return mean, weight
        origin, direction = ray
        ox, oy, oz = origin[:, 0], origin[:, 1], origin[:, 2]
        dx, dy, dz = direction[:, 0], direction[:, 1], direction[:, 2]
        px, py, pz, nx, ny, nz = channel[:6]
        denominator = dx * nx + dy * ny + dz * nz
        usable = present & (np.abs(denominator) > 1e-4)
        t = ((px - ox) * nx + (py - oy) * ny + (pz - oz) * nz) / np.where(usable, denominator, _F32(1.0))
        hit_x, hit_y = self.ndc_xy_of(frame, ox + t * dx, oy + t * dy, oz + t * dz)
        hu = (hit_x + _F32(1.0)) * _F32(0.5) * self.w - _F32(0.5)
        hv = (_F32(1.0) - hit_y) * _F32(0.5) * self.h - _F32(0.5)
        off_pixel = np.maximum(np.abs(hu - c), np.abs(hv - r))  # 0.5 at the tap pixel's border
        consistent = usable & (off_pixel <= 0.5 + 1e-3)
        t_consistent = np.where(consistent, t, _INF)
        rays = np.arange(len(u))
        best = t_consistent.argmin(0)
        best_t = t_consistent[best, rays]
        nearest = np.where(usable, off_pixel, _INF).argmin(0)
        near_enough = usable[nearest, rays] & (off_pixel[nearest, rays] <= 1.0)
        fallback = ~np.isfinite(best_t) & near_enough
        best = np.where(fallback, nearest, best)
        best_t = np.where(fallback, t[nearest, rays], best_t)
        found = np.isfinite(best_t)
        best_normal = [n[best, rays] for n in (nx, ny, nz)]
        cosine = nx * best_normal[0] + ny * best_normal[1] + nz * best_normal[2]
        crease = found & (present & (cosine < CREASE_COSINE)).any(0)
        planes = {"t": np.where(found, best_t, _F32(0.0)), "found": found, "normal": np.stack(best_normal, axis=-1),
                  "crease": crease}
        return mean, weight, planes


# -- the tracer -----------------------------------------------------------------------------------

class _Tracer:
    def __init__(self, buffers: _Buffers, options: AnalyticOptions):
        self.b, self.o = buffers, options

    def _surface(self, kind):
        b = self.b
        if kind == "opaque":
            return b.opaque, b.opaque_ok
        return (b.front, b.front_ok) if kind == "front" else (b.back, b.back_ok)

    def refine(self, kind, frame, layer, origin, direction, t_lo, t_hi, t, steps, missing_is_beyond):
        """Root of (ray depth - surface depth) along origin + t * direction in [t_lo, t_hi].

        Each step reads the surface at the current point, shrinks the bracket by the sign of
        the depth difference, and jumps to the ray's intersection with the tangent plane read
        there if that lies inside the bracket, else bisects (or doubles t while the bracket is
        open). Where no surface is read, the point counts as beyond it (``missing_is_beyond``:
        past a silhouette) or in front of it. A ray stops once its step moves it by at most CONVERGED of
        the scene, so its answer does not depend on the other rays'. -> (t, values read at the final t, weight).
        """
        b = self.b
        values, ok = self._surface(kind)
        t, t_lo, t_hi = t.copy(), t_lo.copy(), t_hi.copy()
        active = np.arange(len(t))  # the rays still moving: a ray that has converged takes no more steps
        for _ in range(steps):
            if not len(active):
                break
            o_a, d_a, f_a, t_a = origin[active], direction[active], frame[active], t[active]
            lo, hi = t_lo[active], t_hi[active]
            point = o_a + t_a[:, None] * d_a
            read, weight, planes = b.read(values, ok, b.ndc_of(f_a, point), f_a,
                                          None if layer is None else layer[active], self.o.bilinear, ray=(o_a, d_a))
            present = weight > 0
            beyond = np.where(present, b.depth_of(f_a, point) >= read[:, 6], missing_is_beyond)
            lo = np.where(beyond, lo, np.maximum(lo, t_a))
            hi = np.where(beyond, np.minimum(hi, t_a), hi)
            normal = read[:, 3:6]
            denominator = _dot(d_a, normal)
            usable = present & (np.abs(denominator) > 1e-4)
            t_plane = _dot(read[:, 0:3] - o_a, normal) / np.where(usable, denominator, _F32(1.0))
            if planes is not None and self.o.tap_planes:
                t_plane = np.where(planes["found"], planes["t"], t_plane)
                usable = usable | planes["found"]
            slack = _F32(1e-5) * np.minimum(hi - lo, _F32(b.diagonal)) + _F32(1e-7 * b.diagonal)
            inside = usable & (t_plane >= lo - slack) & (t_plane <= hi + slack)
            fallback = np.where(np.isfinite(hi), _F32(0.5) * (lo + hi), _F32(2.0) * np.maximum(t_a, _F32(EPS)))
            t_next = np.where(inside, t_plane, fallback)
            t[active], t_lo[active], t_hi[active] = t_next, lo, hi
            active = active[np.abs(t_next - t_a) > _F32(CONVERGED * b.diagonal)]
        point = origin + t[:, None] * direction
        read, weight, planes = b.read(values, ok, b.ndc_of(frame, point), frame, layer, self.o.bilinear,
                                      ray=(origin, direction))
        if not self.o.bilinear:  # the ablation: take the pixel's own surface point as the answer
            t = np.where(weight > 0, _dot(read[:, 0:3] - origin, direction), t)
        elif self.o.tap_planes:  # at a crease the face hit gives the normal
            read = read.copy()
            read[:, 3:6] = np.where(planes["crease"][:, None], planes["normal"], read[:, 3:6])
        return t, read, weight

    def fallback_normal(self, frame, point, direction):
        """Wyman's stand-in where no back surface is read: perpendicular to the view, along the ray."""
        view = _normalise(point - self.b.eye[frame])
        sideways = direction - _dot(direction, view)[:, None] * view
        return _normalise(np.where(_norm(sideways, -1, True) > 1e-6, sideways, -view))

    def find_exit(self, frame, layer, entry, direction):
        """Where the ray from ``entry`` inside glass layer ``layer`` meets its back surface
        (Wyman 2005: start at d_V, refine). -> (point, outward normal there, distance)."""
        b = self.b
        ndc = b.ndc_of(frame, entry)
        front, front_weight = b.read(b.front, b.front_ok, ndc, frame, layer, self.o.bilinear)
        back, back_weight = b.read(b.back, b.back_ok, ndc, frame, layer, self.o.bilinear)
        d_v = np.where((front_weight > 0) & (back_weight > 0), _norm(back[:, 0:3] - front[:, 0:3]), _F32(0.0))
        t0 = np.maximum(d_v, _F32(1e-3 * b.diagonal))
        zeros = np.zeros_like(t0)
        infinite = np.full_like(t0, np.inf)
        t, read, weight = self.refine("back", frame, layer, entry, direction, zeros, infinite, t0,
                                      self.o.exit_steps, missing_is_beyond=True)
        point = entry + t[:, None] * direction
        normal = np.where(weight[:, None] > 0, _normalise(read[:, 3:6]), self.fallback_normal(frame, point, direction))
        outward = np.where(_dot(direction, normal)[:, None] >= 0, normal, -normal)
        return point, outward, t

    def exit_layer(self, frame, layer, entry, direction):
        """From an entry point inside glass layer ``layer``, where the ray leaves it (Wyman 2005,
        Davis & Wyman 2007). -> (exit point, refracted direction, total internal reflection)."""
        point, outward, _ = self.find_exit(frame, layer, entry, direction)
        eta = self.b.ior[frame, layer]
        refracted, tir = _refract(direction, -outward, eta)
        for _ in range(self.o.tir_retries):
            ids = np.flatnonzero(tir)
            if not len(ids):
                break
            reflected = _normalise(_reflect(direction[ids], outward[ids]))
            point_r, normal_r = self.bounce_inside(frame[ids], layer[ids], point[ids], reflected)
            outward_r = np.where(_dot(reflected, normal_r)[:, None] >= 0, normal_r, -normal_r)
            refracted_r, tir_r = _refract(reflected, -outward_r, eta[ids])
            point, direction, outward, refracted = point.copy(), direction.copy(), outward.copy(), refracted.copy()
            point[ids], direction[ids], outward[ids], refracted[ids] = point_r, reflected, outward_r, refracted_r
            tir = tir.copy()
            tir[ids] = tir_r
        return point, refracted, tir

    def exit_glass(self, frame, layer, entry, direction):
        """Where the ray that entered glass layer ``layer`` at ``entry`` leaves it: along the object's own triangles
        where the inputs carry them (image_space/mesh_trace.py, with its internal reflections), else from the
        layer's back surface (exit_layer). -> (exit point, direction out, total internal reflection, length of
        the first straight segment inside)."""
        point = np.zeros_like(entry)
        refracted = np.zeros_like(direction)
        tir = np.zeros(len(entry), bool)
        length = np.zeros(len(entry), _F32)
        meshed = self.b.has_mesh[frame, layer]
        rest = np.flatnonzero(~meshed)
        if len(rest):
            point[rest], refracted[rest], tir[rest] = self.exit_layer(frame[rest], layer[rest], entry[rest],
                                                                      direction[rest])
            length[rest] = _norm(point[rest] - entry[rest])
        # each meshed object of each frame: its rays in ascending order (a stable sort by object, then split)
        rays = np.flatnonzero(meshed)
        keys = frame[rays] * self.b.layers + layer[rays]
        order = np.argsort(keys, kind="stable")
        rays, keys = rays[order], keys[order]
        starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]]) if len(keys) else np.zeros(0, np.int64)
        for ids, key in zip(np.split(rays, starts[1:]), keys[starts]):
            f, l = divmod(int(key), self.b.layers)
            point[ids], refracted[ids], left, length[ids] = trace_inside(
                self.b.meshes[(f, l)], entry[ids], direction[ids], float(self.b.ior[f, l]), self.o.mesh_reflections,
                self.b.diagonal, table=self.b.hit_table(f, l))
            tir[ids] = ~left
        return point, refracted, tir, length

    def through_intersection(self, frame, first, second, point, direction, surface):
        """Two glass objects that intersect: inside ``first`` the ray meets ``second``'s front at
        ``point``. Every interface is air to glass, as Cycles' per-surface IOR has it: refract
        into ``second``, leave whichever back comes first, then the other one.
        -> ((exit point, direction after the last exit), total internal reflection)."""
        b = self.b
        normal = _normalise(surface[:, 3:6])
        normal = np.where(_dot(direction, normal)[:, None] > 0, -normal, normal)
        direction, _ = _refract(direction, normal, _F32(1.0) / b.ior[frame, second])
        exits = [self.find_exit(frame, layer, point, direction) for layer in (first, second)]
        first_out = exits[0][2] <= exits[1][2]
        leave = np.where(first_out, first, second)
        remain = np.where(first_out, second, first)
        out_point = np.where(first_out[:, None], exits[0][0], exits[1][0])
        outward = np.where(first_out[:, None], exits[0][1], exits[1][1])
        direction, tir = _refract(direction, -outward, b.ior[frame, leave])
        final, refracted, tir_last = self.exit_layer(frame, remain, out_point, direction)
        return (np.where(tir[:, None], out_point, final), refracted), tir | tir_last

    def bounce_inside(self, frame, layer, origin, direction):
        """After a reflection inside the glass: the next front or back interface of the layer.

        The layer occupies [front depth, back depth] along each view ray; march until the
        ray's depth leaves that interval, then refine on the surface it crossed.
        """
        b = self.b
        samples = self.o.samples
        t_far = np.maximum(self.box_exit(origin, direction), _F32(EPS))
        # a step per row, a ray per column (numpy's loops are slow over a short last axis)
        ts = np.linspace(0.0, 1.0, samples + 1, dtype=_F32)[1:, None] * t_far
        points = [origin[:, c] + ts * direction[:, c] for c in range(3)]
        index, inside = b.pixel_index_xy(*b.ndc_xy_of(frame, *points), frame, layer)
        depth = -b.affine(b.view, 2, frame, *points)
        front, back = np.take(b.front_depth, index), np.take(b.back_depth, index)
        through_front = inside & np.isfinite(front) & (depth < front)
        through_back = ~inside | ~np.isfinite(front) | (depth > np.where(np.isfinite(back), back, front))
        out = through_front | through_back
        out[-1] = True
        k = out.argmax(0)
        rays = np.arange(len(k))
        use_front = through_front[k, rays]
        t_hi = ts[k, rays]
        t_lo = np.where(k > 0, ts[np.maximum(k - 1, 0), rays], _F32(0.0))
        t = _F32(0.5) * (t_lo + t_hi)
        read = np.zeros((len(t), b.front.shape[1]), _F32)
        weight = np.zeros(len(t), _F32)
        # each ray refined on the surface it crossed only (a ray's refinement does not depend on the others')
        for kind, rays in (("front", np.flatnonzero(use_front)), ("back", np.flatnonzero(~use_front))):
            if len(rays):
                t[rays], read[rays], weight[rays] = self.refine(
                    kind, frame[rays], layer[rays], origin[rays], direction[rays], t_lo[rays], t_hi[rays], t[rays],
                    self.o.exit_steps, missing_is_beyond=kind == "back")
        point = origin + t[:, None] * direction
        normal = np.where(weight[:, None] > 0, _normalise(read[:, 3:6]), self.fallback_normal(frame, point, direction))
        return point, normal

    def box_exit(self, origin, direction):
        """Distance along the ray to where it leaves the scene box (0 if it starts outside)."""
        safe = np.where(np.abs(direction) < 1e-12, _F32(1e-12), direction)
        t1 = (self.b.box_low - origin) / safe
        t2 = (self.b.box_high - origin) / safe
        return np.maximum(np.maximum(t1, t2).min(-1), _F32(0.0))

    def frustum_interval(self, frame, origin, direction, t_max):
        """[t_enter, t_exit] of the ray inside the view frustum (clip-space Liang-Barsky), and
        whether the screen edge (not the scene box) ends it."""
        c0 = self.b.clip_of(frame, origin)
        c1 = self.b.clip_of(frame, direction, homogeneous=0.0)
        w0, w1 = c0[:, 3], c1[:, 3]
        near = _F32(1e-3 * self.b.diagonal)
        a = np.stack([w0 - c0[:, 0], w0 + c0[:, 0], w0 - c0[:, 1], w0 + c0[:, 1], w0 - near], axis=-1)
        slope = np.stack([w1 - c1[:, 0], w1 + c1[:, 0], w1 - c1[:, 1], w1 + c1[:, 1], w1], axis=-1)
        ratio = -a / np.where(np.abs(slope) < 1e-12, _F32(1e-12), slope)
        enter = np.maximum(np.where(slope > 0, ratio, -_INF).max(-1), _F32(0.0))
        leave = np.where(slope < 0, ratio, _INF).min(-1)
        never = ((np.abs(slope) < 1e-12) & (a < 0)).any(-1)
        screen_ends = leave < t_max
        leave = np.minimum(leave, t_max)
        empty = never | (leave <= enter)
        return enter, leave, screen_ends, empty

    def march(self, frame, origin, direction, t_limit=None, glass=True, exclude=None, stand_in=True):
        """March the ray against the opaque buffer and (``glass``) every glass layer's front.

        ``t_limit`` (M,) ends the ray early (a segment inside glass); ``exclude`` (M,) a layer
        not to enter (the one the segment is inside). -> (outcome: the layer
        entered (>= 0), _OPAQUE or _AIR; t of the hit, refined, or for _AIR where the ray first
        passed behind an opaque surface (else its end; ``stand_in`` False: a caller that reads no _AIR t,
        whose rays that cannot hit are then not marched); the surface read there; leaves_screen:
        the screen edge, not the scene box, ended the ray).
        """
        b, o = self.b, self.o
        m = len(origin)
        t_box = self.box_exit(origin, direction)
        if t_limit is not None:
            t_box = np.minimum(t_box, t_limit)
        t_enter, t_exit, screen_ends, empty = self.frustum_interval(frame, origin, direction, t_box)
        t_exit = np.where(empty, t_enter, t_exit)
        p0 = origin + t_enter[:, None] * direction
        p1 = origin + t_exit[:, None] * direction
        c0, c1 = b.clip_of(frame, p0), b.clip_of(frame, p1)
        k0, k1 = _F32(1.0) / np.maximum(c0[:, 3], _F32(EPS)), _F32(1.0) / np.maximum(c1[:, 3], _F32(EPS))
        n0, n1 = c0[:, :2] * k0[:, None], c1[:, :2] * k1[:, None]
        length_px = _norm((n1 - n0) * np.array([b.w / 2, b.h / 2], _F32))
        samples = o.samples
        reach = length_px / _F32(samples) + _F32(1.0)
        outcome = np.full((m,), _AIR, np.int64)
        t_lo, t_hi, t_hit = t_enter.copy(), t_exit.copy(), t_exit.copy()
        first_hidden = t_exit.copy()
        unhidden = np.ones(m, bool)
        pending = np.flatnonzero(~empty)
        marches_glass = glass and not (exclude is not None and b.layers == 1)  # the one layer is excluded: no glass
        # skip the steps that stay in front of the opaque surface where no glass can be hit either (none marched,
        # or none but the excluded layer under them: a segment inside a glass object among others)
        cull = not stand_in and (not marches_glass or exclude is not None)
        def steps(rays, s):
            """t and NDC x and y (each (S, R): steps first, rays last) of the rays' steps at screen fractions
            ``s`` (S, 1)."""
            k0p, k1p = k0[rays], k1[rays]
            alpha = s * k1p / ((1 - s) * k0p + s * k1p)  # perspective-correct: 1/w is linear on screen
            ts = t_enter[rays] + alpha * (t_exit - t_enter)[rays]
            return ts, [n0[rays, c] * (1 - s) + n1[rays, c] * s for c in (0, 1)]

        # the chunk's arrays hold a step per row and a ray per column (numpy's loops are slow over a short last axis)
        # few rays (a later traversal's, going on into another glass object): one chunk, since numpy's per-call cost,
        # not the steps after a hit, is then what a chunk costs
        chunk = o.chunk if m > FEW_RAYS else samples
        for first in range(1, samples + 1, chunk):
            if not len(pending):
                break
            ks = np.arange(first - 1, min(first + chunk, samples + 1), dtype=_F32)
            s = (ks / _F32(samples))[:, None]
            taken = np.arange(len(pending))  # the pending rays this chunk marches
            if cull:  # the chunk's steps span the screen box and depths of its first and last sample
                t_ends, ndc_ends = steps(pending, s[[0, -1]])
                o_e, d_e = origin[pending], direction[pending]
                deepest = -b.affine(b.view, 2, frame[pending], *(o_e[:, c] + t_ends * d_e[:, c] for c in range(3)))
                skip = b.in_front_of_opaque(frame[pending], ndc_ends, deepest.max(0), reach[pending])
                if marches_glass:
                    ids = np.flatnonzero(skip)
                    skip[ids] = b.no_glass_but(frame[pending[ids]], [np.take(e, ids, axis=1) for e in ndc_ends],
                                               exclude[pending[ids]])
                taken = np.flatnonzero(~skip)
                if not len(taken):
                    continue
            rays = pending[taken]
            f = frame[rays]
            columns = np.arange(len(rays))
            ts, (x, y) = steps(rays, s)
            o_p, d_p, reach_p = origin[rays], direction[rays], reach[rays]
            ox, oy, oz = (np.ascontiguousarray(o_p[:, c]) for c in range(3))
            dx, dy, dz = (np.ascontiguousarray(d_p[:, c]) for c in range(3))
            index, inside = b.pixel_index_xy(x, y, f)  # every sample of the chunk, its first one included
            pixel = index - f * b.h * b.w
            best_t = np.full(ts[1:].shape, np.inf, _F32)
            choice = np.full(best_t.shape, _AIR, np.int64)
            # the opaque surface, then each glass peel (its layer read per step)
            tables = [(None, b.opaque, b.opaque_plane, index)]
            tables += [(b.peel_layer, b.peel_front, b.peel_plane, (f * b.peels + peel) * b.h * b.w + pixel)
                       for peel in (range(b.peels) if marches_glass else ())]
            for layers, table, plane_of, rows_all in tables:
                # a hit between samples k-1 and k: the ray crosses the tangent plane of the surface
                # seen at sample k's pixel, near that pixel's surface point (within its footprint)
                nx, ny, nz, d = (np.take(c, rows_all) for c in plane_of)  # (K + 1, M) each
                # the origin's signed distance to each sample's plane, and its change along the ray
                height = ox * nx + oy * ny + oz * nz - d
                slope = dx * nx + dy * ny + dz * nz
                own = height + ts * slope  # each sample's height over the plane of its own pixel
                before = height[1:] + ts[:-1] * slope[1:]  # sample k-1's over sample k's plane
                after, own_before = own[1:], own[:-1]
                rows_of = rows_all[1:]
                if layers is None:  # where the ray first passes behind an opaque surface: the no-hit stand-in
                    hidden = inside[1:] & (after < 0)
                    newly = unhidden[rays] & hidden.any(0)
                    at = hidden.argmax(0)
                    first_hidden[rays[newly]] = ts[1:][at, columns][newly]
                    unhidden[rays[newly]] = False
                # the rest only where a plane is crossed (a few steps per ray); on a curved surface the ray can
                # also pass from in front of one pixel's plane to behind the next one's without crossing either
                # within its step (the seam between two tangent planes): that counts as a crossing too
                crossed = (before > 0) & (after <= 0)
                seam = np.zeros_like(crossed)
                if o.seam_crossings:
                    covered_before = (nx[:-1] != 0) | (ny[:-1] != 0) | (nz[:-1] != 0)  # (0, 0, 0, -1): none
                    seam = ~crossed & (own_before > 0) & (after <= 0) & inside[:-1] & covered_before
                step, ray = np.nonzero(inside[1:] & (crossed | seam))
                b0 = np.where(seam[step, ray], own_before[step, ray], before[step, ray])
                b1 = after[step, ray]
                t0, t1 = ts[step, ray], ts[step + 1, ray]
                t_cross = t0 + b0 / (b0 - b1) * (t1 - t0)
                crossing_rows = rows_of[step, ray]
                read = table[crossing_rows]  # (crossings, 8)
                gap = o_p[ray] + t_cross[:, None] * d_p[ray] - read[:, 0:3]  # hit point - surface point
                radius = read[:, 7] if layers is not None else b.opaque_hit_radius(crossing_rows)
                near = _sum3(gap * gap) <= (reach_p[ray] * radius) ** 2
                value = np.full(ray.shape, _OPAQUE) if layers is None else layers[crossing_rows]
                if exclude is not None and layers is not None:
                    near &= exclude[rays][ray] != value
                ray, step, t_cross, value = ray[near], step[near], t_cross[near], value[near]
                nearer = t_cross < best_t[step, ray]
                ray, step = ray[nearer], step[nearer]
                best_t[step, ray] = t_cross[nearer]
                choice[step, ray] = value[nearer]
            hit = choice != _AIR
            any_hit = hit.any(0)
            k = hit.argmax(0)
            done = rays[any_hit]
            outcome[done] = choice[k, columns][any_hit]
            t_lo[done], t_hi[done] = ts[k, columns][any_hit], ts[k + 1, columns][any_hit]
            t_hit[done] = best_t[k, columns][any_hit]
            pending = np.delete(pending, taken[any_hit])
        t = np.where(outcome == _AIR, first_hidden, t_hit)
        surface = np.zeros((m, 8), _F32)
        # the opaque hits, then every glass front hit at once (each ray reads its own layer): one refine per kind,
        # not per glass object
        for kind, ids in (("opaque", np.flatnonzero(outcome == _OPAQUE)), ("front", np.flatnonzero(outcome >= 0))):
            if not len(ids):
                continue
            t_sub, read, _ = self.refine(kind, frame[ids], None if kind == "opaque" else outcome[ids], origin[ids],
                                         direction[ids], t_lo[ids], t_hi[ids], t_hit[ids], o.hit_steps,
                                         missing_is_beyond=False)
            t[ids] = t_sub
            surface[ids] = read
        leaves_screen = screen_ends | empty
        return outcome, t, surface, leaves_screen


def _batched(inputs: dict) -> dict:
    """generator_inputs' arrays of one frame (opaque (C,H,W), V (4,4)) or of a batch (N,C,H,W), as a batch;
    ``glass_mesh`` (L,T,6,3) or (N,L,T,6,3) and a peel input's ``glass_slot`` (K,H,W) or (N,K,H,W) where the inputs
    carry them, and its ``glass_objects`` count."""
    names = ("opaque", "glass", "V", "P") + tuple(name for name in ("glass_mesh", "glass_slot")
                                                  if inputs.get(name) is not None)
    objects = {"glass_objects": inputs["glass_objects"]} if inputs.get("glass_objects") is not None else {}
    if np.ndim(inputs["opaque"]) == 3:
        return {**{name: np.asarray(inputs[name])[None] for name in names}, **objects}
    return {**{name: np.asarray(inputs[name]) for name in names}, **objects}


def in_slices(work, items: np.ndarray, threads: int | None) -> list:
    """``work(part)`` for slices of ``items``, in order, on ``threads`` threads (default: one per core; numpy lets go
    of the GIL in its loops): the same answers as one call, sooner. A slice is a share of the items per thread, at
    least MIN_RAYS_PER_TASK and at most RAYS_PER_TASK (numpy's per-call cost falls with the slice, its
    temporaries grow)."""
    workers = max(1, threads or os.cpu_count() or 1)
    size = int(min(RAYS_PER_TASK, max(MIN_RAYS_PER_TASK, -(-len(items) // workers))))
    slices = [items[i:i + size] for i in range(0, len(items), size)]
    workers = min(len(slices), workers)
    if workers <= 1:
        return [work(part) for part in slices]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(work, slices))


def _entering(b: _Buffers, first_layer: np.ndarray, pixels: np.ndarray) -> dict:
    """The camera rays of glass ``pixels`` (flat indices; ``first_layer`` the nearest front's layer of every
    pixel) refracted into that front: the paths' first traversal (``_traverse``'s rays)."""
    h, w = b.h, b.w
    frame = pixels // (h * w)
    layer = first_layer.reshape(-1)[pixels]
    entry_row = b.glass_row(frame, layer, pixels % (h * w))
    entry = b.front[entry_row, 0:3]
    view = _normalise(entry - b.eye[frame])
    normal = _normalise(b.front[entry_row, 3:6])
    normal = np.where(_dot(view, normal)[:, None] > 0, -normal, normal)
    direction, _ = _refract(view, normal, _F32(1.0) / b.ior[frame, layer])
    return {"path": np.arange(len(pixels)), "frame": frame, "layer": layer, "entry": entry, "direction": direction}


def _traverse(tracer: _Tracer, rays: dict, onward: bool, part: np.ndarray) -> tuple:
    """One glass object crossed by the rays ``part`` (indices) of ``rays`` (path index, frame, the layer entered,
    entry point, direction inside): through it (its exit, an opaque surface or another glass object inside it, total
    internal reflection), then marched to what the ray meets next. -> (their paths (M,), where each ray got to (M, 3),
    its reason (M,), the ray it left the glass on (M, 6: origin, direction; zero where it did not leave: total
    internal reflection, an opaque surface inside), the rays that entered another glass object, as ``rays``, if
    ``onward``). A ray's result does not depend on the others', so any split of the rays gives the same answers."""
    frame, layer, entry, direction = (rays[k][part] for k in ("frame", "layer", "entry", "direction"))
    path = rays["path"][part]
    position = np.zeros((len(part), 3), _F32)
    leaving = np.zeros((len(part), 6), _F32)
    reason = np.full((len(part),), REASON_NO_HIT, np.int64)
    exit_point, out_direction, tir, straight = tracer.exit_glass(frame, layer, entry, direction)
    position[tir] = exit_point[tir]
    reason[tir] = REASON_TIR
    # inside the glass: an opaque surface ends the path early; another glass object's front
    # (the two intersect) is an interface of its own
    inside, t_in, surface_in, _ = tracer.march(frame, entry, direction, t_limit=straight, exclude=layer,
                                               stand_in=False)
    stopped = ~tir & (inside == _OPAQUE)
    position[stopped] = (entry + t_in[:, None] * direction)[stopped]
    reason[stopped] = REASON_OK
    nested = np.flatnonzero(~tir & (inside >= 0))
    if len(nested):
        tir = tir.copy()
        exit_point, out_direction = exit_point.copy(), out_direction.copy()
        point, tir_n = tracer.through_intersection(
            frame[nested], layer[nested], inside[nested], entry[nested] + t_in[nested, None] * direction[nested],
            direction[nested], surface_in[nested])
        exit_point[nested], out_direction[nested], tir[nested] = point[0], point[1], tir_n
        position[nested[tir_n]] = point[0][tir_n]
        reason[nested[tir_n]] = REASON_TIR
    go = np.flatnonzero(~tir & ~stopped)
    onward_rays = {}
    if len(go):
        frame, exit_point, out_direction = frame[go], exit_point[go], out_direction[go]
        leaving[go, 0:3], leaving[go, 3:6] = exit_point, out_direction
        outcome, t, surface, leaves_screen = tracer.march(frame, exit_point, out_direction)
        reached = exit_point + t[:, None] * out_direction
        position[go] = reached
        reason[go] = np.where(outcome == _OPAQUE, REASON_OK,
                              np.where((outcome == _AIR) & leaves_screen, REASON_OFF_SCREEN, REASON_NO_HIT))
        into_glass = outcome >= 0
        if onward and into_glass.any():
            frame, layer = frame[into_glass], outcome[into_glass]
            entry, surface, incoming = reached[into_glass], surface[into_glass], out_direction[into_glass]
            normal = _normalise(surface[:, 3:6])
            normal = np.where(_dot(incoming, normal)[:, None] > 0, -normal, normal)
            direction, _ = _refract(incoming, normal, _F32(1.0) / tracer.b.ior[frame, layer])
            onward_rays = {"path": path[go][into_glass], "frame": frame, "layer": layer, "entry": entry,
                           "direction": direction}
    return path, position, reason, leaving, onward_rays


def _trace_paths(b: _Buffers, tracer: _Tracer, options: AnalyticOptions, first_layer: np.ndarray,
                 pixels: np.ndarray, threads: int | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Follow the camera rays of glass ``pixels`` (flat indices; ``first_layer`` the nearest front's layer
    of every pixel) through the glass, one glass object a round, each round's rays in slices on ``threads``
    (the few that go on into another object are one slice, not a few per thread).
    -> (landing position (M, 3), reason (M,), the ray each left its last glass object on (M, 6), as _traverse's)."""
    result_position = np.zeros((len(pixels), 3), _F32)
    result_reason = np.full((len(pixels),), REASON_NO_HIT, np.int64)
    result_leaving = np.zeros((len(pixels), 6), _F32)
    rays = _entering(b, first_layer, pixels)
    for traversal in range(options.max_traversals):
        onward = traversal < options.max_traversals - 1
        parts = in_slices(partial(_traverse, tracer, rays, onward), np.arange(len(rays["path"])), threads)
        for path, position, reason, leaving, _ in parts:
            result_position[path], result_reason[path], result_leaving[path] = position, reason, leaving
        going = [next_rays for *_, next_rays in parts if next_rays]
        if not going:
            break
        rays = {k: np.concatenate([g[k] for g in going]) for k in going[0]}
    return (np.nan_to_num(result_position, nan=0.0, posinf=0.0, neginf=0.0), result_reason,
            np.nan_to_num(result_leaving, nan=0.0, posinf=0.0, neginf=0.0))


class FrameTables:
    """One frame's buffers as the tracer's per-pixel tables, built once for every trace of the frame: the preview's
    prior and its mirrored rays (analytic_refraction, prior_channels_and_stand_in and opaque_marcher take it as
    ``tables``), instead of once each."""

    def __init__(self, inputs: dict, bounds: SceneBounds):
        self.inputs, self.buffers = inputs, _Buffers(_batched(inputs), bounds)

    @staticmethod
    def buffers_of(tables: "FrameTables | None", inputs: dict, bounds: SceneBounds, glass_tables: bool = True
                   ) -> "_Buffers":
        """``tables``' buffers where they were built from these ``inputs`` in these ``bounds``, else new ones."""
        if tables is None:
            return _Buffers(_batched(inputs), bounds, glass_tables=glass_tables)
        if tables.inputs is not inputs and not all(tables.inputs.get(k) is inputs.get(k) for k in ("opaque", "glass")):
            raise ValueError("FrameTables built from other inputs than the frame traced")
        if tables.buffers.bounds != bounds:
            raise ValueError(f"FrameTables built in the scene box {tables.buffers.bounds}, traced in {bounds}")
        return tables.buffers


def analytic_refraction(inputs: dict, bounds: SceneBounds, options: AnalyticOptions | None = None,
                        threads: int | None = None, tables: FrameTables | None = None, trace_every: int = 1,
                        leaving_rays: bool = False) -> dict:
    """Image-space refraction from B's inputs, no learned weights.

    ``inputs``: formats/frames.generator_inputs' arrays of one frame (``opaque`` (C,H,W),
    ``glass`` (L,Cg,H,W), ``V``, ``P`` (4,4)) or a batch of them (a leading N axis), positions
    normalised by ``bounds``; other keys are ignored.
    -> {``position`` (N,3,H,W) float32 world, ``valid`` (N,1,H,W) bool, ``reason`` (N,1,H,W)
    int64: REASON_OK, REASON_OFF_SCREEN, REASON_NO_HIT or REASON_TIR}, N = 1 for one frame.
    Outside glass the position is the opaque point seen at the pixel (valid where there is
    one, else REASON_NO_HIT). Failed glass pixels get a finite stand-in: the glass exit point
    (TIR), the ray where it leaves the screen (off-screen), where it first passes behind an
    opaque surface or else leaves the scene box (no hit). Never NaN for finite inputs. ``threads``:
    how many slices of the glass pixels are traced at once (default: the CPU count); ``tables``: the frame's
    FrameTables where the caller has them; ``trace_every`` k > 1: the glass pixels of every k-th row and column are
    traced, and a glass pixel between four of them that ended alike, close together on screen, takes their points'
    bilinear mix and their reason (_between_samples); every other glass pixel is traced itself. ``leaving_rays``:
    the result also holds ``leaving`` (N,6,H,W) float32 world, the ray each glass pixel's path left its last glass
    object on (origin, unit direction; zero where it did not leave it: total internal reflection, an opaque surface
    inside, no glass), what the preview follows past the screen (ssnrb_addon/glass_shading.SceneProbe).
    """
    options = options or AnalyticOptions()
    b = FrameTables.buffers_of(tables, inputs, bounds)
    tracer = _Tracer(b, options)
    n, h, w = b.n, b.h, b.w
    position = b.opaque[:, 0:3].copy()
    valid = b.opaque_ok.copy()
    reason = np.where(valid, REASON_OK, REASON_NO_HIT).astype(np.int64)

    # the first glass interface of every pixel: the nearest front, peel 0
    first_layer = b.peel_layer.reshape(n, b.peels, h * w)[:, 0]
    glass = first_layer.reshape(n, h, w) >= 0
    traced = glass
    if trace_every > 1:  # the sample grid's glass pixels first, then those its corners cannot answer
        traced = np.zeros_like(glass)
        traced[:, ::trace_every, ::trace_every] = glass[:, ::trace_every, ::trace_every]

    leaving = np.zeros((n * h * w, 6), _F32) if leaving_rays else None

    def answer(pixels, points, why, rays):
        position[pixels], reason[pixels], valid[pixels] = points, why, why == REASON_OK
        if leaving is not None:
            leaving[pixels] = rays

    def trace(pixels):
        if len(pixels):
            answer(pixels, *_trace_paths(b, tracer, options, first_layer, pixels, threads))

    trace(np.flatnonzero(traced.reshape(-1)))
    if trace_every > 1:
        rest = np.flatnonzero((glass & ~traced).reshape(-1))
        answered, mix = _between_samples(b, first_layer.reshape(-1), position, reason, rest, trace_every)
        if leaving is not None:
            rays = mix(leaving)
            rays[:, 3:6] = _normalise(rays[:, 3:6])
        answer(rest[answered], mix(position), mix(reason, nearest=True), None if leaving is None else rays)
        trace(rest[~answered])
    result = {
        "position": np.ascontiguousarray(position.reshape(n, h, w, 3).transpose(0, 3, 1, 2)),
        "valid": valid.reshape(n, 1, h, w),
        "reason": reason.reshape(n, 1, h, w),
    }
    if leaving is not None:
        result["leaving"] = np.ascontiguousarray(leaving.reshape(n, h, w, 6).transpose(0, 3, 1, 2))
    return result


def trace_every_for(height: int, width: int) -> int:
    """The sample grid's spacing analytic_refraction's trace_every takes for a height x width frame."""
    return int(min(PRIOR_TRACE_EVERY_LIMIT, max(1, max(height, width) // PRIOR_TRACE_SIZE)))


def _between_samples(b: _Buffers, first_layer: np.ndarray, position: np.ndarray, reason: np.ndarray,
                     pixels: np.ndarray, every: int) -> tuple[np.ndarray, Callable]:
    """The glass ``pixels`` (flat indices) that the traced samples at every ``every``-th row and column can answer:
    the four around the pixel ended for the same reason (``reason``: found a point, or failed alike, whose stand-in
    the preview looks up widely blurred: glass_shading.STAND_IN_SIGMA) through the same glass layer's front as the
    pixel's (``first_layer``, per flat pixel), and project within SAMPLE_SPREAD spacings of each other on screen.
    -> (which of ``pixels`` (bool), ``mix(values, nearest=False)``: a per-pixel array's (flat pixels first) samples
    at those pixels, mixed bilinearly at each pixel's place between them, or the first corner's (``nearest``)."""
    h, w = b.h, b.w
    frame, pixel = pixels // (h * w), pixels % (h * w)
    y, x = pixel // w, pixel % w
    y0, x0 = y - y % every, x - x % every
    # the next sample row and column (past the frame's edge: the pixel's own, where it lies on it, else none)
    y1 = np.where(y0 + every < h, y0 + every, np.where(y == y0, y0, -1))
    x1 = np.where(x0 + every < w, x0 + every, np.where(x == x0, x0, -1))
    ok = (y1 >= 0) & (x1 >= 0)
    y1, x1 = np.maximum(y1, 0), np.maximum(x1, 0)
    corners = [frame * h * w + yy * w + xx for yy, xx in ((y0, x0), (y0, x1), (y1, x0), (y1, x1))]
    for corner in corners:  # the same reason at every corner: a failed one's stand-in is looked up widely blurred
        ok &= (reason[corner] == reason[corners[0]]) & (first_layer[corner] == first_layer[pixels])
    texels = [b.ndc_of(frame, position[corner]) * np.array([w / 2, h / 2], _F32) for corner in corners]
    spread = np.max(texels, axis=0) - np.min(texels, axis=0)
    ok &= (spread.max(-1) <= SAMPLE_SPREAD * every) & np.all(np.isfinite(spread), -1)
    corners = [corner[ok] for corner in corners]
    wy = ((y - y0) / every).astype(_F32)[ok, None]
    wx = ((x - x0) / every).astype(_F32)[ok, None]

    def mix(values: np.ndarray, nearest: bool = False) -> np.ndarray:
        if nearest:
            return values[corners[0]]
        return ((1 - wy) * ((1 - wx) * values[corners[0]] + wx * values[corners[1]])
                + wy * ((1 - wx) * values[corners[2]] + wx * values[corners[3]]))

    return ok, mix


def prior_channels(inputs: dict, bounds: SceneBounds, options: AnalyticOptions | None = None,
                   tables: FrameTables | None = None, trace_every: int = 1) -> np.ndarray:
    """(N, PRIOR_CHANNELS, H, W) float32, B's ``prior`` input (ml/refraction/prior.py): the prior's position
    (normalised by ``bounds``), its NDC, validity and one-hot failure reason (formats/refraction_prior.PRIOR_LAYOUT).

    Where the prior failed the position is the opaque point at the pixel (refraction ignored): B learns
    better from it than from analytic_refraction's stand-in there (bench/results/design_choices.md).
    """
    return prior_channels_and_stand_in(inputs, bounds, options, tables, trace_every)[0]


def prior_channels_and_stand_in(inputs: dict, bounds: SceneBounds, options: AnalyticOptions | None = None,
                                tables: FrameTables | None = None, trace_every: int = 1, leaving_rays: bool = False
                                ) -> tuple[np.ndarray, np.ndarray]:
    """(prior_channels' array, (N, 3, H, W) world: analytic_refraction's position, its stand-in where the prior
    failed; with ``leaving_rays`` (N, 9, H, W): that and its ``leaving`` rays), from one trace (``tables``: the
    frame's FrameTables where the caller has them). The preview without its EEVEE comparison looks the stand-in up
    there, or follows the leaving ray past the screen."""
    batch = _batched(inputs)
    traced = analytic_refraction(inputs, bounds, options, tables=tables, trace_every=trace_every,
                                 leaving_rays=leaving_rays)
    valid, reason = traced["valid"], traced["reason"]
    # each channel written into its place (at 1920x1080 the frame-sized temporaries cost more than the arithmetic)
    channels = np.empty((len(valid), PRIOR_CHANNELS) + valid.shape[-2:], _F32)
    position = channels[:, PRIOR_POSITION]
    position[...] = bounds.denormalise(np.asarray(batch["opaque"], _F32)[:, _OPAQUE_POSITION])  # where it failed
    np.copyto(position, traced["position"], where=valid)
    for i in range(len(position)):
        channels[i, PRIOR_NDC] = project_to_ndc(position[i], batch["V"][i], batch["P"][i])[0]
    position[...] = bounds.normalise(position)
    for name, where in (("valid", valid), ("off_screen", reason == REASON_OFF_SCREEN),
                        ("no_hit", reason == REASON_NO_HIT), ("tir", reason == REASON_TIR)):
        channels[:, layout_slice(PRIOR_LAYOUT, name)] = where
    if leaving_rays:
        return channels, np.concatenate([traced["position"], traced["leaving"]], axis=1)
    return channels, traced["position"]


def opaque_marcher(inputs: dict, bounds: SceneBounds, options: AnalyticOptions | None = None,
                   threads: int | None = None, tables: FrameTables | None = None):
    """-> march(origins, directions): rays (M, 3) from world ``origins`` marched against one frame's opaque depth
    buffer (glass ignored), with the prior's march, in slices on ``threads`` -> (hit (M,) bool, position (M, 3)
    world of the hit). The buffers' tables are built once, for every set of rays marched, or taken from ``tables``
    (the frame's FrameTables, which the prior used). The preview's reflection rays."""
    b = FrameTables.buffers_of(tables, inputs, bounds, glass_tables=False)
    tracer = _Tracer(b, options or AnalyticOptions())

    def march(origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        origins, directions = np.asarray(origins, _F32), _normalise(np.asarray(directions, _F32))

        def part(rays):
            outcome, t, _, _ = tracer.march(np.zeros(len(rays), np.int64), origins[rays], directions[rays],
                                         glass=False, stand_in=False)
            return outcome == _OPAQUE, t

        marched = in_slices(part, np.arange(len(origins)), threads)
        hit = np.concatenate([p[0] for p in marched]) if marched else np.zeros(0, bool)
        t = np.concatenate([p[1] for p in marched]) if marched else np.zeros(0, _F32)
        return hit, np.where(hit[:, None], origins + t[:, None] * directions, 0.0).astype(_F32)

    return march


def trace_to_opaque(inputs: dict, bounds: SceneBounds, origins: np.ndarray, directions: np.ndarray,
                    options: AnalyticOptions | None = None, threads: int | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """opaque_marcher's march of one set of rays."""
    return opaque_marcher(inputs, bounds, options, threads)(origins, directions)
