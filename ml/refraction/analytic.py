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
- McGuire & Mara 2014 (screen-space marching): the exit ray is clipped to the view
  frustum and marched with perspective-correct steps (1/w linear in screen space, a fixed
  number per ray, so the stride grows with the resolution) against the opaque
  buffer and every glass layer's front buffer: a hit is a crossing of the tangent plane of
  the surface seen at the step's pixel, near that pixel's surface point (within its
  footprint, the thickness test); the first crossing wins, so overlapping glass is chained
  front to back by depth whatever the layer order; the hit is refined like the exit point.
  The segment inside the glass is marched against the opaque buffer too (an object passing
  through the glass). Where the ray hits nothing, the point where it first passes behind an
  opaque surface stands in (what the screen shows there).

Only glass pixels are traced (gathered into a flat list, scattered back), every step is a
tensor op over all of them at once, CPU or CUDA: the function can run inside a data
pipeline or a model's forward pass. Limits shared with all screen-space methods: only what
the buffers hold can be hit (occluded geometry is missed) and each layer holds one front
and one back surface (the far wall of a shell is not in any buffer).
"""

from __future__ import annotations

import torch

from ...formats.frames import GLASS_INPUT_LAYOUT, OPAQUE_INPUT_LAYOUT, SceneBounds, layout_slice
# shared with the numpy twin (ssnrb_addon/numpy_analytic.py); re-exported for this module's importers
from ...formats.refraction_prior import (CONVERGED, CREASE_COSINE, REASON_NAMES, REASON_NO_HIT,  # noqa: F401
    REASON_OFF_SCREEN, REASON_OK, REASON_TIR, AnalyticOptions)
from ...formats.refraction_prior import EPS as _EPS

_AIR, _OPAQUE = -1, -2  # march outcomes besides "entered glass layer j >= 0"


# -- vector helpers ------------------------------------------------------------------------------

def _dot(a, b):
    return (a * b).sum(-1)


def _normalise(v):
    return v / v.norm(dim=-1, keepdim=True).clamp(min=1e-12)


def _refract(direction, normal, eta):
    """Snell in vector form; ``normal`` faces the incoming ray. -> (direction, total internal reflection)."""
    cos_i = (-_dot(direction, normal)).clamp(min=0.0)
    k = 1.0 - eta * eta * (1.0 - cos_i * cos_i)
    tir = k < 0.0
    out = eta[:, None] * direction + (eta * cos_i - k.clamp(min=0.0).sqrt())[:, None] * normal
    return _normalise(out), tir


def _reflect(direction, normal):
    return direction - 2.0 * _dot(direction, normal)[:, None] * normal


# -- the buffers as flat per-pixel tables ---------------------------------------------------------

class _Buffers:
    """Per-pixel tables (channels last, one row per pixel) and the per-frame camera.

    Surface tables hold position (3), normal (3; opaque and front normals face the camera,
    back normals point out of the glass), view depth (1) and the radius of the pixel's
    footprint on the surface (1); ``frame * H * W + row * W + col`` indexes the opaque table,
    ``(frame * L + layer) * H * W + ...`` the glass ones. Depth tables hold +inf where nothing
    is (uncovered, or no back surface).
    """

    def __init__(self, batch: dict, bounds: SceneBounds):
        opaque, glass = batch["opaque"], batch["glass"]
        self.device, self.dtype = opaque.device, opaque.dtype
        self.n, self.layers = glass.shape[0], glass.shape[1]
        self.h, self.w = opaque.shape[-2:]
        self.view = batch["V"].to(self.dtype)
        self.clip = torch.matmul(batch["P"].to(self.dtype), self.view)
        self.eye = torch.linalg.inv(self.view)[:, :3, 3]

        eye = self.eye[:, :, None, None]
        pixel_height = 2.0 / (self.h * batch["P"][:, 1, 1].to(self.dtype).abs().clamp(min=_EPS))  # NDC -> view

        def table(position_normalised, normal, covered, towards_camera):
            """(..., 8) rows: position, normal (turned to face the camera if asked), view depth,
            and the radius of the pixel's footprint on the surface (pixel size / |cos|)."""
            position = bounds.denormalise(position_normalised)
            depth = self._view_depth_map(position)
            per_frame = (self.n, -1, 3, self.h, self.w)
            sight = position.reshape(per_frame) - eye[:, None]
            sight = sight / sight.norm(dim=2, keepdim=True).clamp(min=1e-12)
            cosine = (normal.reshape(per_frame) * sight).sum(2, keepdim=True)
            if towards_camera:
                normal = torch.where(cosine > 0, -normal.reshape(per_frame), normal.reshape(per_frame))
            normal = normal.reshape(position.shape)
            # a pixel is pixel_height * depth across in perspective, pixel_height in orthographic views
            perspective = (self.clip[:, 3, 2].abs() > 1e-6)[:, None, None, None, None]
            depth_per_frame = depth.reshape(self.n, -1, 1, self.h, self.w)
            footprint = pixel_height[:, None, None, None, None] * torch.where(perspective, depth_per_frame, 1.0)
            radius = (footprint / cosine.abs().clamp(min=0.25)).reshape(depth.shape)
            values = torch.cat([position, normal, depth, radius], dim=-3)  # (..., 8, H, W)
            values = values.movedim(-3, -1).reshape(-1, 8)
            return values, covered.reshape(-1)

        o = lambda name: opaque[:, layout_slice(OPAQUE_INPUT_LAYOUT, name)]
        g = lambda name: glass[:, :, layout_slice(GLASS_INPUT_LAYOUT, name)]
        opaque_covered = o("coverage")[:, 0] > 0.5
        glass_covered = g("coverage")[:, :, 0] > 0.5
        has_back = glass_covered & (g("back.normal").norm(dim=2) > 0.5)
        self.opaque, self.opaque_ok = table(o("position"), o("normal"), opaque_covered, True)
        self.front, self.front_ok = table(g("front.position"), g("front.normal"), glass_covered, True)
        self.back, self.back_ok = table(g("back.position"), g("back.normal"), has_back, False)
        inf = torch.tensor(float("inf"), dtype=self.dtype, device=self.device)
        self.front_depth = torch.where(self.front_ok, self.front[:, 6], inf)
        self.back_depth = torch.where(self.back_ok, self.back[:, 6], inf)
        # IOR per (frame, layer): constant over an object, so the covered pixels' value
        self.ior = (g("ior")[:, :, 0] * glass_covered).flatten(2).amax(-1) + 1.0  # (N, L)
        low = torch.tensor(bounds.low, dtype=self.dtype, device=self.device)
        high = torch.tensor(bounds.high, dtype=self.dtype, device=self.device)
        self.box_low, self.box_high = low, high
        self._tap_rows = torch.tensor([[0.0, 0.0, 1.0, 1.0]], dtype=self.dtype, device=self.device)
        self._tap_cols = torch.tensor([[0.0, 1.0, 0.0, 1.0]], dtype=self.dtype, device=self.device)
        self.diagonal = float((high - low).norm())

    def _view_depth_map(self, position):
        """(..., 3, H, W) world -> (..., 1, H, W) distance in front of the camera (-z_view)."""
        shape = position.shape
        flat = position.reshape(self.n, -1, 3, self.h, self.w)
        row = self.view[:, 2]  # (N, 4)
        depth = -(torch.einsum("nc,nlchw->nlhw", row[:, :3], flat) + row[:, 3, None, None, None])
        return depth.reshape(shape[:-3] + (1,) + shape[-2:])

    # per-ray camera quantities ------------------------------------------------------------------
    def depth_of(self, frame, points):
        row = self.view[frame, 2]
        return -(_dot(row[:, :3], points) + row[:, 3])

    def clip_of(self, frame, points, homogeneous=1.0):
        matrix = self.clip[frame]
        return torch.einsum("mij,mj->mi", matrix[:, :, :3], points) + homogeneous * matrix[:, :, 3]

    def ndc_of(self, frame, points):
        clip = self.clip_of(frame, points)
        return clip[:, :2] / clip[:, 3:4].clamp(min=_EPS)

    # reads --------------------------------------------------------------------------------------
    def _base(self, frame, layer):
        return frame * self.h * self.w if layer is None else (frame * self.layers + layer) * self.h * self.w

    def pixel_index(self, ndc, frame, layer=None):
        """Nearest pixel of NDC (..., 2) -> (flat index, inside the image)."""
        col = torch.floor((ndc[..., 0] + 1.0) * 0.5 * self.w)
        row = torch.floor((1.0 - ndc[..., 1]) * 0.5 * self.h)
        inside = (col >= 0) & (col < self.w) & (row >= 0) & (row < self.h)
        col = col.clamp(0, self.w - 1).long()
        row = row.clamp(0, self.h - 1).long()
        return self._base(frame, layer) + row * self.w + col, inside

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
            weight = (ok[index] & inside).to(self.dtype)
            return (values[index] * weight[:, None], weight) if ray is None else \
                (values[index] * weight[:, None], weight, None)
        u = (ndc[:, 0] + 1.0) * 0.5 * self.w - 0.5
        v = (1.0 - ndc[:, 1]) * 0.5 * self.h - 0.5
        c0, r0 = torch.floor(u), torch.floor(v)
        fu, fv = (u - c0)[:, None], (v - r0)[:, None]
        r = r0[:, None] + self._tap_rows  # (M, 4): the four taps at once
        c = c0[:, None] + self._tap_cols
        tap = torch.where(self._tap_rows > 0, fv, 1 - fv) * torch.where(self._tap_cols > 0, fu, 1 - fu)
        inside = (r >= 0) & (r < self.h) & (c >= 0) & (c < self.w)
        base = self._base(frame, layer)
        index = base[:, None] + r.clamp(0, self.h - 1).long() * self.w + c.clamp(0, self.w - 1).long()
        rows = values[index]  # (M, 4, 8)
        present = ok[index] & inside
        w = tap * present.to(self.dtype)
        weight_sum = w.sum(1)
        mean = (w[..., None] * rows).sum(1) / weight_sum.clamp(min=1e-12)[:, None], (weight_sum > 1e-6).to(self.dtype)
        if ray is None:
            return mean
        origin, direction = ray
        normal = rows[..., 3:6]
        denominator = (direction[:, None] * normal).sum(-1)
        usable = present & (denominator.abs() > 1e-4)
        t = ((rows[..., 0:3] - origin[:, None]) * normal).sum(-1) / torch.where(usable, denominator, 1.0)
        hit = origin[:, None] + t[..., None] * direction[:, None]  # (M, 4, 3)
        clip = torch.einsum("mij,mtj->mti", self.clip[frame][:, :, :3], hit) + self.clip[frame][:, None, :, 3]
        hit_ndc = clip[..., :2] / clip[..., 3:4].clamp(min=_EPS)
        hu = (hit_ndc[..., 0] + 1.0) * 0.5 * self.w - 0.5
        hv = (1.0 - hit_ndc[..., 1]) * 0.5 * self.h - 0.5
        off_pixel = torch.maximum((hu - c).abs(), (hv - r).abs())  # 0.5 at the tap pixel's border
        consistent = usable & (off_pixel <= 0.5 + 1e-3)
        # the ray meets the first of the consistent faces first; with none, the face hit
        # nearest its own pixel (a point on a box edge between two faces' pixels)
        t_consistent = torch.where(consistent, t, float("inf"))
        best_t, best = t_consistent.min(dim=1)
        nearest = torch.where(usable, off_pixel, float("inf")).argmin(dim=1)
        near_enough = usable.gather(1, nearest[:, None]).squeeze(1) & (off_pixel.gather(
            1, nearest[:, None]).squeeze(1) <= 1.0)
        fallback = ~torch.isfinite(best_t) & near_enough
        best = torch.where(fallback, nearest, best)
        best_t = torch.where(fallback, t.gather(1, nearest[:, None]).squeeze(1), best_t)
        found = torch.isfinite(best_t)
        best_normal = normal.gather(1, best[:, None, None].expand(-1, 1, 3)).squeeze(1)
        # a crease inside the footprint: some tap faces another way (smooth surfaces turn by far
        # less than this between neighbouring pixels)
        cosine = (normal * best_normal[:, None]).sum(-1)  # G-buffer normals are unit length
        crease = found & (present & (cosine < CREASE_COSINE)).any(1)
        planes = {"t": torch.where(found, best_t, torch.zeros_like(best_t)), "found": found, "normal": best_normal,
                  "crease": crease}
        return mean[0], mean[1], planes


# -- the tracer -----------------------------------------------------------------------------------

class _Tracer:
    def __init__(self, buffers: _Buffers, options: AnalyticOptions):
        self.b, self.o = buffers, options

    def _surface(self, kind):
        b = self.b
        return {"opaque": (b.opaque, b.opaque_ok), "front": (b.front, b.front_ok), "back": (b.back, b.back_ok)}[kind]

    def refine(self, kind, frame, layer, origin, direction, t_lo, t_hi, t, steps, missing_is_beyond):
        """Root of (ray depth - surface depth) along origin + t * direction in [t_lo, t_hi].

        Each step reads the surface at the current point, shrinks the bracket by the sign of
        the depth difference, and jumps to the ray's intersection with the tangent plane read
        there if that lies inside the bracket, else bisects (or doubles t while the bracket is
        open). Where no surface is read, the point counts as beyond it (``missing_is_beyond``:
        past a silhouette) or in front of it. -> (t, values read at the final t, weight).
        """
        values, ok = self._surface(kind)
        for _ in range(steps):
            point = origin + t[:, None] * direction
            read, weight, planes = self.b.read(values, ok, self.b.ndc_of(frame, point), frame, layer,
                                               self.o.bilinear, ray=(origin, direction))
            present = weight > 0
            beyond = torch.where(present, self.b.depth_of(frame, point) >= read[:, 6],
                                 torch.full_like(present, missing_is_beyond))
            t_lo = torch.where(beyond, t_lo, torch.maximum(t_lo, t))
            t_hi = torch.where(beyond, torch.minimum(t_hi, t), t_hi)
            normal = read[:, 3:6]
            denominator = _dot(direction, normal)
            usable = present & (denominator.abs() > 1e-4)
            t_plane = _dot(read[:, 0:3] - origin, normal) / torch.where(usable, denominator, torch.ones_like(t))
            if planes is not None and self.o.tap_planes:  # a face the ray hits inside its own pixel wins
                t_plane = torch.where(planes["found"], planes["t"], t_plane)
                usable = usable | planes["found"]
            # inclusive, with slack: a converged step lands on the bracket end it just set
            slack = 1e-5 * (t_hi - t_lo).clamp(max=self.b.diagonal) + 1e-7 * self.b.diagonal
            inside = usable & (t_plane >= t_lo - slack) & (t_plane <= t_hi + slack)
            fallback = torch.where(torch.isfinite(t_hi), 0.5 * (t_lo + t_hi), 2.0 * t.clamp(min=_EPS))
            t_next = torch.where(inside, t_plane, fallback)
            converged = len(t) == 0 or bool(((t_next - t).abs() <= CONVERGED * self.b.diagonal).all())
            t = t_next
            if converged:  # every ray sits on its plane (one step on planar faces)
                break
        point = origin + t[:, None] * direction
        read, weight, planes = self.b.read(values, ok, self.b.ndc_of(frame, point), frame, layer, self.o.bilinear,
                                           ray=(origin, direction))
        if not self.o.bilinear:  # the ablation: take the pixel's own surface point as the answer
            t = torch.where(weight > 0, _dot(read[:, 0:3] - origin, direction), t)
        elif self.o.tap_planes:
            # at a crease the mean normal mixes two faces: there the face hit gives the normal
            read = read.clone()
            read[:, 3:6] = torch.where(planes["crease"][:, None], planes["normal"], read[:, 3:6])
        return t, read, weight

    def fallback_normal(self, frame, point, direction):
        """Wyman's stand-in where no back surface is read: perpendicular to the view, along the ray."""
        view = _normalise(point - self.b.eye[frame])
        sideways = direction - _dot(direction, view)[:, None] * view
        return _normalise(torch.where(sideways.norm(dim=-1, keepdim=True) > 1e-6, sideways, -view))

    def find_exit(self, frame, layer, entry, direction):
        """Where the ray from ``entry`` inside glass layer ``layer`` meets its back surface
        (Wyman 2005: start at d_V, refine). -> (point, outward normal there, distance)."""
        b = self.b
        ndc = b.ndc_of(frame, entry)
        front, front_weight = b.read(b.front, b.front_ok, ndc, frame, layer, self.o.bilinear)
        back, back_weight = b.read(b.back, b.back_ok, ndc, frame, layer, self.o.bilinear)
        d_v = torch.where((front_weight > 0) & (back_weight > 0), (back[:, 0:3] - front[:, 0:3]).norm(dim=-1),
                          torch.zeros_like(front_weight))
        t0 = d_v.clamp(min=1e-3 * b.diagonal)
        zeros = torch.zeros_like(t0)
        infinite = torch.full_like(t0, float("inf"))
        t, read, weight = self.refine("back", frame, layer, entry, direction, zeros, infinite, t0,
                                      self.o.exit_steps, missing_is_beyond=True)
        point = entry + t[:, None] * direction
        normal = torch.where(weight[:, None] > 0, _normalise(read[:, 3:6]),
                             self.fallback_normal(frame, point, direction))
        outward = torch.where(_dot(direction, normal)[:, None] >= 0, normal, -normal)
        return point, outward, t

    def exit_layer(self, frame, layer, entry, direction):
        """From an entry point inside glass layer ``layer``, where the ray leaves it (Wyman 2005,
        Davis & Wyman 2007). -> (exit point, refracted direction, total internal reflection)."""
        point, outward, _ = self.find_exit(frame, layer, entry, direction)
        eta = self.b.ior[frame, layer]
        refracted, tir = _refract(direction, -outward, eta)
        for _ in range(self.o.tir_retries):
            ids = tir.nonzero().squeeze(1)
            if not len(ids):
                break
            reflected = _normalise(_reflect(direction[ids], outward[ids]))
            point_r, normal_r = self.bounce_inside(frame[ids], layer[ids], point[ids], reflected)
            outward_r = torch.where(_dot(reflected, normal_r)[:, None] >= 0, normal_r, -normal_r)
            refracted_r, tir_r = _refract(reflected, -outward_r, eta[ids])
            point, direction, outward, refracted = point.clone(), direction.clone(), outward.clone(), refracted.clone()
            point[ids], direction[ids], outward[ids], refracted[ids] = point_r, reflected, outward_r, refracted_r
            tir = tir.clone()
            tir[ids] = tir_r
        return point, refracted, tir

    def through_intersection(self, frame, first, second, point, direction, surface):
        """Two glass objects that intersect: inside ``first`` the ray meets ``second``'s front at
        ``point``. Every interface is air to glass, as Cycles' per-surface IOR has it: refract
        into ``second``, leave whichever back comes first, then the other one.
        -> ((exit point, direction after the last exit), total internal reflection)."""
        b = self.b
        normal = _normalise(surface[:, 3:6])
        normal = torch.where(_dot(direction, normal)[:, None] > 0, -normal, normal)
        direction, _ = _refract(direction, normal, 1.0 / b.ior[frame, second])
        exits = [self.find_exit(frame, layer, point, direction) for layer in (first, second)]
        first_out = exits[0][2] <= exits[1][2]
        leave = torch.where(first_out, first, second)
        remain = torch.where(first_out, second, first)
        out_point = torch.where(first_out[:, None], exits[0][0], exits[1][0])
        outward = torch.where(first_out[:, None], exits[0][1], exits[1][1])
        direction, tir = _refract(direction, -outward, b.ior[frame, leave])
        final, refracted, tir_last = self.exit_layer(frame, remain, out_point, direction)
        return (torch.where(tir[:, None], out_point, final), refracted), tir | tir_last

    def bounce_inside(self, frame, layer, origin, direction):
        """After a reflection inside the glass: the next front or back interface of the layer.

        The layer occupies [front depth, back depth] along each view ray; march until the
        ray's depth leaves that interval, then refine on the surface it crossed.
        """
        b = self.b
        samples = self.o.samples
        t_far = self.box_exit(origin, direction).clamp(min=_EPS)
        ts = t_far[:, None] * torch.linspace(0.0, 1.0, samples + 1, device=b.device, dtype=b.dtype)[1:]
        points = origin[:, None] + ts[..., None] * direction[:, None]
        clip = torch.einsum("mij,msj->msi", b.clip[frame][:, :, :3], points) + b.clip[frame][:, None, :, 3]
        ndc = clip[..., :2] / clip[..., 3:4].clamp(min=_EPS)
        index, inside = b.pixel_index(ndc, frame[:, None], layer[:, None])
        depth = -(torch.einsum("mc,msc->ms", b.view[frame, 2, :3], points) + b.view[frame, 2, 3][:, None])
        front, back = b.front_depth[index], b.back_depth[index]
        through_front = inside & torch.isfinite(front) & (depth < front)
        through_back = ~inside | ~torch.isfinite(front) | (depth > torch.where(torch.isfinite(back), back, front))
        out = through_front | through_back
        out[:, -1] = True
        k = torch.argmax(out.to(torch.int8), dim=1)
        rows = torch.arange(len(k), device=b.device)
        use_front = through_front[rows, k]
        t_hi = ts[rows, k]
        t_lo = torch.where(k > 0, ts[rows, (k - 1).clamp(min=0)], torch.zeros_like(t_hi))
        t = 0.5 * (t_lo + t_hi)
        t_front, read_front, w_front = self.refine("front", frame, layer, origin, direction, t_lo, t_hi, t,
                                                   self.o.exit_steps, missing_is_beyond=False)
        t_back, read_back, w_back = self.refine("back", frame, layer, origin, direction, t_lo, t_hi, t,
                                                self.o.exit_steps, missing_is_beyond=True)
        t = torch.where(use_front, t_front, t_back)
        read = torch.where(use_front[:, None], read_front, read_back)
        weight = torch.where(use_front, w_front, w_back)
        point = origin + t[:, None] * direction
        normal = torch.where(weight[:, None] > 0, _normalise(read[:, 3:6]),
                             self.fallback_normal(frame, point, direction))
        return point, normal

    def box_exit(self, origin, direction):
        """Distance along the ray to where it leaves the scene box (0 if it starts outside)."""
        safe = torch.where(direction.abs() < 1e-12, torch.full_like(direction, 1e-12), direction)
        t1 = (self.b.box_low - origin) / safe
        t2 = (self.b.box_high - origin) / safe
        return torch.maximum(t1, t2).amin(-1).clamp(min=0.0)

    def frustum_interval(self, frame, origin, direction, t_max):
        """[t_enter, t_exit] of the ray inside the view frustum (clip-space Liang-Barsky), and
        whether the screen edge (not the scene box) ends it."""
        c0 = self.b.clip_of(frame, origin)
        c1 = self.b.clip_of(frame, direction, homogeneous=0.0)
        w0, w1 = c0[:, 3], c1[:, 3]
        near = 1e-3 * self.b.diagonal
        # each constraint a + b t >= 0: w -+ x, w -+ y, w - near
        a = torch.stack([w0 - c0[:, 0], w0 + c0[:, 0], w0 - c0[:, 1], w0 + c0[:, 1], w0 - near], dim=-1)
        slope = torch.stack([w1 - c1[:, 0], w1 + c1[:, 0], w1 - c1[:, 1], w1 + c1[:, 1], w1], dim=-1)
        ratio = -a / torch.where(slope.abs() < 1e-12, torch.full_like(slope, 1e-12), slope)
        inf = torch.full_like(ratio, float("inf"))
        enter = torch.where(slope > 0, ratio, -inf).amax(-1).clamp(min=0.0)
        leave = torch.where(slope < 0, ratio, inf).amin(-1)
        never = ((slope.abs() < 1e-12) & (a < 0)).any(-1)
        screen_ends = leave < t_max
        leave = torch.minimum(leave, t_max)
        empty = never | (leave <= enter)
        return enter, leave, screen_ends, empty

    def march(self, frame, origin, direction, t_limit=None, glass=True, exclude=None):
        """March the ray against the opaque buffer and (``glass``) every glass layer's front.

        ``t_limit`` (M,) ends the ray early (a segment inside glass); ``exclude`` (M,) a layer
        not to enter (the one the segment is inside). -> (outcome: the layer
        entered (>= 0), _OPAQUE or _AIR; t of the hit, refined, or for _AIR where the ray first
        passed behind an opaque surface (else its end); the surface read there; leaves_screen:
        the screen edge, not the scene box, ended the ray).
        """
        b, o = self.b, self.o
        m = len(origin)
        t_box = self.box_exit(origin, direction)
        if t_limit is not None:  # a segment, not a ray (inside glass: up to its exit)
            t_box = torch.minimum(t_box, t_limit)
        t_enter, t_exit, screen_ends, empty = self.frustum_interval(frame, origin, direction, t_box)
        t_exit = torch.where(empty, t_enter, t_exit)
        p0 = origin + t_enter[:, None] * direction
        p1 = origin + t_exit[:, None] * direction
        c0, c1 = b.clip_of(frame, p0), b.clip_of(frame, p1)
        k0, k1 = 1.0 / c0[:, 3].clamp(min=_EPS), 1.0 / c1[:, 3].clamp(min=_EPS)
        n0, n1 = c0[:, :2] * k0[:, None], c1[:, :2] * k1[:, None]
        length_px = ((n1 - n0) * torch.tensor([b.w / 2, b.h / 2], dtype=b.dtype, device=b.device)).norm(dim=-1)
        # the same number of steps on every ray, spread over its on-screen length: a ray's result
        # does not depend on the other rays of the batch
        samples = o.samples
        reach = length_px / samples + 1.0  # the step in pixels, plus one: how far a crossing may be
        outcome = torch.full((m,), _AIR, dtype=torch.long, device=b.device)
        t_lo, t_hi, t_hit = t_enter.clone(), t_exit.clone(), t_exit.clone()
        first_hidden = t_exit.clone()
        unhidden = torch.ones(m, dtype=torch.bool, device=b.device)
        pending = (~empty).nonzero().squeeze(1)
        # samples in chunks, dropping the rays that hit: most hit within a few dozen pixels
        for first in range(1, samples + 1, o.chunk):
            if not len(pending):
                break
            ks = torch.arange(first - 1, min(first + o.chunk, samples + 1), device=b.device, dtype=b.dtype)
            s = (ks / samples)[None]  # (1, K+1), the chunk's samples and the one before
            f, k0p, k1p = frame[pending], k0[pending, None], k1[pending, None]
            alpha = s * k1p / ((1 - s) * k0p + s * k1p)  # perspective-correct: 1/w is linear on screen
            ts = t_enter[pending, None] + alpha * (t_exit - t_enter)[pending, None]
            ndc = n0[pending, None] * (1 - s[..., None]) + n1[pending, None] * s[..., None]
            o_p, d_p = origin[pending], direction[pending]
            points = o_p[:, None] + ts[..., None] * d_p[:, None]
            index, inside = b.pixel_index(ndc[:, 1:], f[:, None])
            pixel = index - f[:, None] * b.h * b.w  # row * W + col within the frame
            best_t = torch.full_like(ts[:, 1:], float("inf"))
            choice = torch.full(best_t.shape, _AIR, dtype=torch.long, device=b.device)
            tables = [(_OPAQUE, b.opaque, b.opaque_ok, index)]
            tables += [(layer, b.front, b.front_ok, (f[:, None] * b.layers + layer) * b.h * b.w + pixel)
                       for layer in (range(b.layers) if glass else ())
                       if exclude is None or bool((exclude[pending] != layer).any())]
            for value, table, ok, rows_of in tables:
                # a hit between samples k-1 and k: the ray crosses the tangent plane of the surface
                # seen at sample k's pixel, near that pixel's surface point (within its footprint)
                read = table[rows_of]  # (M, K, 8)
                surface, normal = read[..., 0:3], read[..., 3:6]
                before = ((points[:, :-1] - surface) * normal).sum(-1)
                after = ((points[:, 1:] - surface) * normal).sum(-1)
                present = ok[rows_of] & inside
                crossing = present & (before > 0) & (after <= 0)
                fraction = before / torch.where(crossing, before - after, torch.ones_like(before))
                t_cross = ts[:, :-1] + fraction * (ts[:, 1:] - ts[:, :-1])
                point = o_p[:, None] + t_cross[..., None] * d_p[:, None]
                crossing &= ((point - surface) ** 2).sum(-1) <= (reach[pending, None] * read[..., 7]) ** 2
                if exclude is not None and value >= 0:
                    crossing &= (exclude[pending] != value)[:, None]
                if value == _OPAQUE:  # where the ray first passes behind an opaque surface: the no-hit stand-in
                    hidden = present & (after < 0)
                    newly = unhidden[pending] & hidden.any(1)
                    at = torch.argmax(hidden.to(torch.int8), dim=1, keepdim=True)
                    first_hidden[pending[newly]] = ts[:, 1:].gather(1, at).squeeze(1)[newly]
                    unhidden[pending[newly]] = False
                nearer = crossing & (t_cross < best_t)
                best_t = torch.where(nearer, t_cross, best_t)
                choice = torch.where(nearer, torch.full_like(choice, value), choice)
            hit = choice != _AIR
            any_hit = hit.any(dim=1)
            k = torch.argmax(hit.to(torch.int8), dim=1)
            rows = torch.arange(len(pending), device=b.device)
            done = pending[any_hit]
            outcome[done] = choice[rows, k][any_hit]
            t_lo[done], t_hi[done] = ts[rows, k][any_hit], ts[rows, k + 1][any_hit]
            t_hit[done] = best_t[rows, k][any_hit]
            pending = pending[~any_hit]
        t = torch.where(outcome == _AIR, first_hidden, t_hit)
        surface = torch.zeros((m, 8), dtype=b.dtype, device=b.device)
        for kind_value in [_OPAQUE] + list(range(b.layers) if glass else []):
            chosen = outcome == kind_value
            if not bool(chosen.any()):
                continue
            ids = chosen.nonzero().squeeze(1)
            kind, layer = ("opaque", None) if kind_value == _OPAQUE else ("front", torch.full_like(ids, kind_value))
            t_sub, read, _ = self.refine(kind, frame[ids], layer, origin[ids], direction[ids], t_lo[ids], t_hi[ids],
                                         t_hit[ids], o.hit_steps, missing_is_beyond=False)
            t[ids] = t_sub
            surface[ids] = read
        leaves_screen = screen_ends | empty
        return outcome, t, surface, leaves_screen


def analytic_refraction(batch: dict, bounds: SceneBounds, options: AnalyticOptions | None = None) -> dict:
    """Image-space refraction of a batch of B's inputs, no learned weights.

    ``batch``: RefractionFrames.batch's dict (``opaque`` (N,C,H,W), ``glass`` (N,L,Cg,H,W) with
    positions normalised by ``bounds``, ``V``, ``P`` (N,4,4); other keys are ignored).
    Returns {``position`` (N,3,H,W) world position of the opaque point reached after
    refraction, ``valid`` (N,1,H,W) bool, ``reason`` (N,1,H,W) int64: REASON_OK,
    REASON_OFF_SCREEN, REASON_NO_HIT or REASON_TIR}. Outside glass the position is the
    opaque point seen at the pixel (valid where there is one, else REASON_NO_HIT). Failed
    glass pixels get a finite stand-in: the glass exit point (TIR), the ray where it leaves
    the screen (off-screen), where it first passes behind an opaque surface or else leaves
    the scene box (no hit). Never NaN for finite inputs. Not differentiable (in-place
    scatters, data-dependent branches): an input or a base for B, not part of its graph.
    """
    options = options or AnalyticOptions()
    buffers = _Buffers(batch, bounds)
    tracer = _Tracer(buffers, options)
    b = buffers
    n, h, w, layers = b.n, b.h, b.w, b.layers
    position = b.opaque[:, 0:3].clone()
    valid = b.opaque_ok.clone()
    reason = torch.where(valid, REASON_OK, REASON_NO_HIT).to(torch.int64)

    # the first glass interface of every pixel: the layer whose front is nearest
    front_depth = b.front_depth.reshape(n, layers, h * w)
    nearest_depth, first_layer = front_depth.min(dim=1)
    pixels = torch.isfinite(nearest_depth).reshape(-1).nonzero().squeeze(1)
    if len(pixels):
        frame = pixels // (h * w)
        layer = first_layer.reshape(-1)[pixels]
        entry_row = (frame * layers + layer) * h * w + pixels % (h * w)
        entry = b.front[entry_row, 0:3]
        view = _normalise(entry - b.eye[frame])
        normal = _normalise(b.front[entry_row, 3:6])
        normal = torch.where(_dot(view, normal)[:, None] > 0, -normal, normal)
        direction, _ = _refract(view, normal, 1.0 / b.ior[frame, layer])

        result_position = torch.zeros((len(pixels), 3), dtype=b.dtype, device=b.device)
        result_reason = torch.full((len(pixels),), REASON_NO_HIT, dtype=torch.int64, device=b.device)
        active = torch.arange(len(pixels), device=b.device)
        for traversal in range(options.max_traversals):
            exit_point, out_direction, tir = tracer.exit_layer(frame, layer, entry, direction)
            result_position[active[tir]] = exit_point[tir]
            result_reason[active[tir]] = REASON_TIR
            # inside the glass: an opaque surface (an object passing through it) ends the path
            # early; another glass object's front (the two intersect) is an interface of its own
            inside, t_in, surface_in, _ = tracer.march(frame, entry, direction,
                                                       t_limit=(exit_point - entry).norm(dim=-1), exclude=layer)
            stopped = ~tir & (inside == _OPAQUE)
            result_position[active[stopped]] = (entry + t_in[:, None] * direction)[stopped]
            result_reason[active[stopped]] = REASON_OK
            nested = (~tir & (inside >= 0)).nonzero().squeeze(1)
            if len(nested):
                tir = tir.clone()
                exit_point, out_direction = exit_point.clone(), out_direction.clone()
                point, tir_n = tracer.through_intersection(
                    frame[nested], layer[nested], inside[nested], entry[nested] + t_in[nested, None] * direction[nested],
                    direction[nested], surface_in[nested])
                exit_point[nested], out_direction[nested], tir[nested] = point[0], point[1], tir_n
                result_position[active[nested[tir_n]]] = point[0][tir_n]
                result_reason[active[nested[tir_n]]] = REASON_TIR
            go = ~tir & ~stopped
            active, frame, exit_point, out_direction = active[go], frame[go], exit_point[go], out_direction[go]
            if not len(active):
                break
            outcome, t, surface, leaves_screen = tracer.march(frame, exit_point, out_direction)
            reached = exit_point + t[:, None] * out_direction
            result_position[active] = reached
            result_reason[active] = torch.where(
                outcome == _OPAQUE, REASON_OK,
                torch.where((outcome == _AIR) & leaves_screen, REASON_OFF_SCREEN, REASON_NO_HIT))
            into_glass = outcome >= 0
            if traversal == options.max_traversals - 1 or not bool(into_glass.any()):
                break
            active, frame, layer = active[into_glass], frame[into_glass], outcome[into_glass]
            entry, surface, incoming = reached[into_glass], surface[into_glass], out_direction[into_glass]
            normal = _normalise(surface[:, 3:6])
            normal = torch.where(_dot(incoming, normal)[:, None] > 0, -normal, normal)
            direction, _ = _refract(incoming, normal, 1.0 / b.ior[frame, layer])
        result_position = torch.nan_to_num(result_position, nan=0.0, posinf=0.0, neginf=0.0)
        position[pixels] = result_position
        reason[pixels] = result_reason
        valid[pixels] = result_reason == REASON_OK
    return {
        "position": position.reshape(n, h, w, 3).permute(0, 3, 1, 2).contiguous(),
        "valid": valid.reshape(n, 1, h, w),
        "reason": reason.reshape(n, 1, h, w),
    }
