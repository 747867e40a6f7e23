"""Glass shading of the preview's composite, in numpy (Blender's Python, no torch): DESIGN.md §8.

Inside the glass the preview shows ``F · reflection + (1 − F) · T · L``:
- ``F``: the exact dielectric Fresnel reflectance (unpolarised) of the nearest glass front, from its
  normal, the view direction and the IOR;
- ``reflection``: what the mirrored view ray sees, looked up in the lit image where it lands on an
  opaque surface on screen, else the world's radiance along it;
- ``T``: the transmittance, the material's transmission colour once per interface times
  Beer–Lambert ``exp(−σ_a · d)`` over the front-to-back thickness ``d`` of every glass layer the
  pixel's view ray crosses (the G-buffer holds both sides);
- ``L``: the refracted lookup of the lit image at B's point, blurred over a footprint that grows
  with the glass's roughness and the distance from the exit point to the hit (``BlurPyramid``).

Where a smooth glass's mirrored or refracted ray meets one of the scene's lights (``Emitter``) before
what the lit image shows, reflection or L is the light's own radiance: no image of EEVEE's draws the
lights as surfaces, and Cycles shows them there.

Each function works on whole images (channels last, row 0 at the top) with no per-pixel loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..formats import glass_peels
from ..image_space import upsample
from ..image_space.vectors import dot_first, length_first, normalised_first

_F32 = np.float32
# B3-spline taps of the à trous pyramid: a kernel of variance 1 at spacing 1, 4**l at spacing 2**l
_B3 = np.array([1.0, 4.0, 6.0, 4.0, 1.0], _F32) / _F32(16.0)
# The angular spread (radians, one standard deviation) of light through a rough glass, per unit of GGX
# alpha (= roughness²), both interfaces together: the frosted template's best at 256 px on its val frames, with
# the lit image at the preview's samples (bench/results/design_choices.md).
SPREAD_PER_ALPHA = 0.875
# The least blur of the refracted lookup, in pixels: a pixel's own footprint, as the path tracer's pixel filter
# integrates it, where one sharp sample aliases. bench/results/design_choices.md: 0.5 of 0.5, 1, 1.5, 2.
PIXEL_SIGMA = 0.5
# BlurPyramid's levels kept at every pixel (sigma up to 4.6 px); the wider ones are kept every 2, 4, ... pixels.
# Fewer change the frosted template's image (one full-resolution level: glass FLIP +1.3 %), more do not.
FULL_RESOLUTION_LEVELS = 3
# Where the prior gave up on a glass pixel the preview looks up its stand-in point (where the ray left the screen,
# where it first passed behind an opaque surface, its exit under total internal reflection) blurred, one sigma as
# a share of the image's height, by why it gave up: a ray lost off the screen sees, on average, what lies around
# where it left it. bench/results/design_choices.md.
STAND_IN_SIGMA = {"off_screen": 0.2, "no_hit": 0.025, "tir": 0.025}
# The mirrored rays are traced on every k-th pixel of a larger image, k = its larger side // REFLECTION_TRACE_SIZE,
# and their colour upsampled inside the glass: Fresnel weighs the reflection a few per cent at most angles, and at
# 512 px k = 2 moved glass L1 by 0.1 % (bench/results/design_choices.md).
REFLECTION_TRACE_SIZE = 256
# where a mirrored ray hits no opaque surface, a light up to this many scene diagonals away is still seen along it
REFLECTION_REACH_CAP = 1e3


def reflection_factor(height: int, width: int) -> int:
    """The internal-resolution factor of the mirrored rays of a height x width image (REFLECTION_TRACE_SIZE)."""
    return max(1, max(height, width) // REFLECTION_TRACE_SIZE)


@dataclass(frozen=True)
class GlassOptics:
    """What the shading reads of one glass object's material (roles.GlassObject's optics)."""

    ior: float
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    roughness: float = 0.0
    absorption: tuple[float, float, float] = (0.0, 0.0, 0.0)  # σ_a per world unit


def fresnel_dielectric(cos_incident: np.ndarray, eta) -> np.ndarray:
    """Unpolarised Fresnel reflectance of a smooth dielectric interface.

    ``cos_incident``: cosine between the incoming ray (reversed) and the normal on its side, in [0, 1];
    ``eta``: the IOR ratio transmitted side / incident side (glass seen from air: its IOR). Total
    internal reflection gives 1. At normal incidence ((eta − 1) / (eta + 1))², at grazing 1.
    """
    cos_i = np.clip(np.asarray(cos_incident, _F32), 0.0, 1.0)
    eta = np.asarray(eta, _F32)
    sin_t2 = (1.0 - cos_i * cos_i) / (eta * eta)
    cos_t = np.sqrt(np.maximum(1.0 - sin_t2, 0.0))
    r_s = (cos_i - eta * cos_t) / np.maximum(cos_i + eta * cos_t, _F32(1e-12))
    r_p = (eta * cos_i - cos_t) / np.maximum(eta * cos_i + cos_t, _F32(1e-12))
    return np.where(sin_t2 >= 1.0, _F32(1.0), 0.5 * (r_s * r_s + r_p * r_p)).astype(_F32)


def beer_lambert(absorption, thickness: np.ndarray) -> np.ndarray:
    """Transmittance exp(−σ_a · d), (..., 3), of ``thickness`` (...) world units through σ_a (3,)."""
    return np.exp(-np.asarray(absorption, _F32) * np.asarray(thickness, _F32)[..., None]).astype(_F32)


def level_sigmas(levels: int) -> np.ndarray:
    """Standard deviation in pixels of each pyramid level's kernel: level l sums the variances 4**k, k <= l."""
    return np.sqrt((4.0 ** (np.arange(levels) + 1) - 1.0) / 3.0).astype(_F32)


def _atrous_pass(image: np.ndarray, spacing: int, axis: int, keep: int = 1) -> np.ndarray:
    """One B3 tap set along ``axis`` with taps ``spacing`` apart, the border pixel repeated; every ``keep``-th
    output along ``axis`` (from the first). The taps pair up (1 and 5, 2 and 4): three products, not five."""
    size = image.shape[axis]
    pad = [(0, 0)] * image.ndim
    pad[axis] = (2 * spacing, 2 * spacing)
    padded = np.pad(np.asarray(image, _F32), pad, mode="edge")

    def tap(k):
        index = [slice(None)] * image.ndim
        index[axis] = slice(k * spacing, k * spacing + size, keep)
        return padded[tuple(index)]

    out = tap(0) + tap(4)
    out *= _B3[0]
    pair = tap(1) + tap(3)
    pair *= _B3[1]
    out += pair
    np.multiply(tap(2), _B3[2], out=pair)
    out += pair
    return out


class BlurPyramid:
    """The lit image blurred at a ladder of widths (à trous B3-spline levels), read with a per-pixel width: the
    two levels around it, bilinear in each, mixed linearly in sigma.

    Level 0 is the image itself (sigma 0); level l's kernel has sigma ``level_sigmas(l)[l - 1]``. Level l is kept
    every ``steps[l] = 2**max(0, l - FULL_RESOLUTION_LEVELS)`` pixels: its taps, 2**(l - 1) apart, fall on the
    samples the level below keeps, so a kept sample is the full-resolution level's own (but within a tap reach of
    the right and bottom border), and the wide levels together cost about one more full-resolution level,
    however wide the widest (the ladder ends at a step as large as the image).
    """

    def __init__(self, image: np.ndarray, max_sigma: float):
        self.levels = [np.asarray(image, _F32)]
        self.steps = [1]
        self.sigmas = [0.0]
        while max_sigma > self.sigmas[-1] and 2 ** (len(self.levels) - 1) < max(self.levels[0].shape[:2]):
            count = len(self.levels) - 1
            spacing = 2 ** count // self.steps[-1]  # the taps' spacing, in the level below's samples
            step = 2 ** max(0, count - FULL_RESOLUTION_LEVELS + 1)  # this level's step, in pixels of the image
            keep = step // self.steps[-1]
            previous = self.levels[-1]
            self.levels.append(_atrous_pass(_atrous_pass(previous, spacing, 0, keep), spacing, 1, keep))
            self.steps.append(step)
            self.sigmas.append(float(level_sigmas(count + 1)[-1]))
        self.sigmas = np.asarray(self.sigmas, _F32)

    def level_read(self, level: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear reads of one level at texel coordinates x, y of the image."""
        step = _F32(self.steps[level])
        return bilinear(self.levels[level], np.asarray(x, _F32) / step, np.asarray(y, _F32) / step)

    def read(self, x: np.ndarray, y: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """Bilinear reads at texel coordinates x, y (0 = the first texel's centre) of the image blurred by
        ``sigma`` pixels (clamped to the ladder); -> (..., 3)."""
        if len(self.sigmas) == 1:
            return bilinear(self.levels[0], x, y)
        sigma = np.clip(np.asarray(sigma, _F32), 0.0, self.sigmas[-1])
        upper = np.clip(np.searchsorted(self.sigmas, sigma, side="left"), 1, len(self.sigmas) - 1)
        lower = upper - 1
        span = self.sigmas[upper] - self.sigmas[lower]
        mix = (sigma - self.sigmas[lower]) / span
        result = np.zeros(np.shape(x) + (self.levels[0].shape[-1],), _F32)
        x, y = np.asarray(x), np.asarray(y)
        for level in np.union1d(lower, upper):  # each level read by the pixels whose width falls next to it
            reads = (lower == level) | (upper == level)
            weight = np.where((lower == level)[reads], 1.0 - mix[reads], mix[reads])
            values = self.level_read(level, x[reads], y[reads])
            for c in range(values.shape[-1]):  # channel by channel: numpy is slow over a short last axis
                result[reads, c] += weight * values[:, c]
        return result


def bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """image (H,W,C) at texel coordinates x, y (0 = the first texel's centre), border-clamped -> (..., C)."""
    height, width, channels = image.shape
    x = np.minimum(np.maximum(np.asarray(x, _F32), 0.0), width - 1.0)  # np.clip's wrapper costs more than the work
    y = np.minimum(np.maximum(np.asarray(y, _F32), 0.0), height - 1.0)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    wx, wy = x - x0, y - y0
    # each corner's texels in one gather of whole rows, then channel by channel (numpy is slow over a short last axis)
    flat = image.reshape(height * width, channels)
    a, b, c, d = (np.take(flat, row * width + col, axis=0) for row, col in ((y0, x0), (y0, x1), (y1, x0), (y1, x1)))
    out = np.empty(x.shape + (channels,), _F32)
    for k in range(channels):
        top = a[..., k] * (1.0 - wx) + b[..., k] * wx
        bottom = c[..., k] * (1.0 - wx) + d[..., k] * wx
        out[..., k] = top * (1.0 - wy) + bottom * wy
    return out


def ndc_to_texel(ndc: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """NDC (2, ...) (x right, y up, [-1, 1] spanning the outer pixel edges) -> texel x, y (row 0 at the top)."""
    return ((ndc[0] + 1.0) * width - 1.0) * 0.5, ((1.0 - ndc[1]) * height - 1.0) * 0.5


def _normalised(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), _F32(1e-12))


# GlassSurface's fields: what each holds per glass pixel, and its value where there is no glass
_SURFACE_FIELDS = {
    "mask": False,          # bool: a glass front is seen
    "position": 0.0,        # the nearest front, world
    "exit": 0.0,            # that layer's back (where the refracted ray leaves), world; the front if none
    "back_normal": 0.0,     # that layer's back normal (outward; zero where it has no back)
    "normal": 0.0,          # its normal, turned towards the camera
    "view": 0.0,            # unit camera ray through the pixel
    "ior": 1.0,             # of the nearest front's object
    "fresnel": 0.0,         # F at the nearest front
    "back_fresnel": 0.0,    # F where the refracted ray meets that layer's back (0 without one, or under TIR)
    "transmittance": 1.0,   # T (3): colours per interface and Beer–Lambert over every crossed layer
    "absorbed": 1.0,        # Beer–Lambert alone (3): what EEVEE's own refraction lacks (BLENDER_5_NOTES §14)
    "roughness": 0.0,       # of the nearest front's object
}


class GlassSurface:
    """Per pixel of the frame, what the shading needs of its glass (_SURFACE_FIELDS). Held on the glass pixels only:
    ``at(name)`` gives a field's values there ((M,) or (M, 3), in the order of the frame's glass pixels, row by row);
    the field's attribute (``surface.exit``) is its frame-sized image (HxW or HxWx3, channels last, the no-glass value
    elsewhere), made on first use. At 1920x1080 the twelve images are 230 MB, which the preview's shading never
    needs: fresh memory is what costs there."""

    FIELDS = tuple(_SURFACE_FIELDS)

    def __init__(self, shape: tuple[int, int], pixels: np.ndarray, values: dict):
        self.shape, self.pixels, self._values, self._images = tuple(shape), pixels, values, {}

    def at(self, name: str) -> np.ndarray:
        """The field's values on the glass pixels."""
        return self._values[name]

    def image(self, name: str) -> np.ndarray:
        """The field's frame-sized image (made once)."""
        if name not in self._images:
            values = self._values[name]
            out = np.full((self.shape[0] * self.shape[1],) + values.shape[1:], _SURFACE_FIELDS[name], values.dtype)
            out[self.pixels] = values
            self._images[name] = out.reshape(self.shape + values.shape[1:])
        return self._images[name]

    def __getattr__(self, name: str) -> np.ndarray:
        if name.startswith("_") or name not in _SURFACE_FIELDS:
            raise AttributeError(name)
        return self.image(name)


def glass_surface(frame: dict, eye, optics: list[GlassOptics]) -> GlassSurface:
    """``frame``: the decoded G-buffer (render.FrameRenderer.decode's names, glass{slot}.* or peel{k}.*), ``eye``
    the camera position (3,), ``optics`` one entry per glass slot. Computed and held on the pixels some glass covers
    (the work follows the glass, not the frame)."""
    height, width = frame["opaque.coverage"].shape
    eye = np.asarray(eye, _F32)
    # the glass layers: one per glass slot, or depth peels naming their slot (formats/glass_peels.py)
    packed = glass_peels.holds_peels(frame)
    prefixes = ([f"peel{k}." for k in range(glass_peels.peel_count(frame))] if packed else
                [f"glass{slot}." for slot in range(len(optics))])
    covered_any = np.zeros(height * width, bool)
    for prefix in prefixes:
        covered_any |= frame[prefix + "coverage"].reshape(-1) > 0.5
    pixels = np.flatnonzero(covered_any)
    count = len(pixels)

    # vectors held (3, count), components first
    def vec(name):
        return np.stack([frame[f"{name}.{axis}"].reshape(-1)[pixels] for axis in "xyz"]).astype(_F32)

    eye_column = eye[:, None]
    depth = np.full(count, np.inf, _F32)
    position = np.zeros((3, count), _F32)
    exit_point = np.zeros((3, count), _F32)
    back_normal = np.zeros((3, count), _F32)
    normal = np.zeros((3, count), _F32)
    ior = np.ones(count, _F32)
    roughness = np.zeros(count, _F32)
    transmittance = np.ones((3, count), _F32)
    absorbed = np.ones((3, count), _F32)
    # each slot's material, gathered per pixel by the slot its layer holds there
    ior_of = np.array([glass.ior for glass in optics] or [1.0], _F32)
    roughness_of = np.array([glass.roughness for glass in optics] or [0.0], _F32)
    colour_of = np.array([glass.colour for glass in optics] or [(1.0, 1.0, 1.0)], _F32)
    absorption_of = np.array([glass.absorption for glass in optics] or [(0.0, 0.0, 0.0)], _F32)
    for layer, prefix in enumerate(prefixes):
        slot = (np.maximum(np.rint(frame[prefix + glass_peels.SLOT_CHANNEL].reshape(-1)[pixels]).astype(np.int64) - 1,
                           0) if packed else np.full(count, layer))
        covered = frame[prefix + "coverage"].reshape(-1)[pixels] > 0.5
        front, back, slot_back_normal = vec(prefix + "front.position"), vec(prefix + "back.position"), \
            vec(prefix + "back.normal")
        has_back = covered & (length_first(slot_back_normal) > 0.5)
        distance = length_first(front - eye_column)
        nearer = covered & (distance < depth)
        depth = np.where(nearer, distance, depth)
        position = np.where(nearer, front, position)
        exit_point = np.where(nearer, np.where(has_back, back, front), exit_point)
        back_normal = np.where(nearer, np.where(has_back, slot_back_normal, 0.0), back_normal)
        normal = np.where(nearer, vec(prefix + "front.normal"), normal)
        ior = np.where(nearer, ior_of[slot], ior)
        roughness = np.where(nearer, roughness_of[slot], roughness)
        thickness = np.where(has_back, length_first(back - front), 0.0)
        colour = colour_of[slot].T ** np.where(has_back, 2.0, 1.0)  # one per interface
        absorption = beer_lambert(absorption_of[slot], thickness).T
        transmittance = np.where(covered, transmittance * colour * absorption, transmittance)
        absorbed = np.where(covered, absorbed * absorption, absorbed)
    mask = np.isfinite(depth)
    view = normalised_first(np.where(mask, position - eye_column, 0.0))
    normal = normalised_first(normal)
    facing = dot_first(view, normal)
    normal = np.where(facing > 0, -normal, normal)
    cosine = np.abs(facing)
    fresnel = np.where(mask, fresnel_dielectric(cosine, ior), 0.0).astype(_F32)
    inside, _ = _refract_first(view, normal, 1.0 / ior)
    back_cosine = np.abs(dot_first(inside, normalised_first(back_normal)))
    back = fresnel_dielectric(back_cosine, 1.0 / ior)
    has_back = length_first(back_normal) > 0.5
    back_fresnel = np.where(mask & has_back & (back < 1.0), back, 0.0).astype(_F32)

    on_glass = {"mask": mask, "position": position, "exit": exit_point, "back_normal": back_normal, "normal": normal,
                "view": view, "ior": ior, "fresnel": fresnel, "back_fresnel": back_fresnel,
                "transmittance": transmittance, "absorbed": absorbed, "roughness": roughness}
    # the pixels whose nearest front was found (a covered layer of no finite distance has none), components last
    return GlassSurface((height, width), pixels[mask],
                        {name: np.ascontiguousarray((values.T if values.ndim == 2 else values)[mask])
                         for name, values in on_glass.items()})


def _refract(direction: np.ndarray, normal: np.ndarray, eta) -> tuple[np.ndarray, np.ndarray]:
    """Snell in vector form, ``normal`` facing the incoming ray, eta = n_in / n_out -> (direction, TIR mask);
    under total internal reflection the mirrored direction. Components last (..., 3)."""
    refracted, tir = _refract_first(np.moveaxis(direction, -1, 0), np.moveaxis(normal, -1, 0), eta)
    return np.moveaxis(refracted, 0, -1), tir


def _refract_first(direction: np.ndarray, normal: np.ndarray, eta) -> tuple[np.ndarray, np.ndarray]:
    """_refract with the components on the first axis (3, ...)."""
    cosine = -dot_first(direction, normal)
    eta = np.asarray(eta, _F32)
    k = 1.0 - eta * eta * (1.0 - cosine * cosine)
    tir = k < 0.0
    refracted = eta * direction + (eta * cosine - np.sqrt(np.maximum(k, 0.0))) * normal
    mirrored = direction + 2.0 * cosine * normal
    return normalised_first(np.where(tir, mirrored, refracted)), tir


def exit_directions(surface: GlassSurface, back_normal: np.ndarray) -> np.ndarray:
    """Where a view ray leaves the nearest glass layer, refracted at its front and at its back (the back
    normal, outward, read at the same pixel: the G-buffer's thin-lens view of the layer), (H,W,3)."""
    inside, _ = _refract(surface.view, surface.normal, 1.0 / surface.ior)
    outward = _normalised(back_normal)
    facing = np.where((np.sum(inside * outward, axis=-1) > 0)[..., None], -outward, outward)  # towards the ray
    has_back = np.linalg.norm(back_normal, axis=-1) > 0.5
    leaving, _ = _refract(inside, facing, surface.ior)
    return np.where(has_back[..., None], leaving, inside)


def reflected_directions(surface: GlassSurface, on_glass: bool = False) -> np.ndarray:
    """The mirrored view ray at the nearest front, (H,W,3), or (M,3) on the glass pixels only (``on_glass``)."""
    v, n = (surface.at("view"), surface.at("normal")) if on_glass else (surface.view, surface.normal)
    return _normalised(v - 2.0 * np.sum(v * n, axis=-1, keepdims=True) * n)


def upsampled_reflection(reflected_at, covered: np.ndarray, glass: np.ndarray, factor: int) -> np.ndarray:
    """HxWxC: what ``reflected_at(pixels)`` (HxW bool -> (count, C), finite) gives for the mirrored rays, traced on
    every ``factor``-th pixel of the glass (``covered``) and upsampled inside it, guided by the glass fronts of
    ``glass`` (L, Cg, H, W: B's glass inputs; image_space/upsample.py); a pixel with no traced sample among its
    neighbours (glass thinner than the factor) is traced itself. Zero off the glass."""
    sampled = np.zeros_like(covered)
    start = factor // 2
    sampled[start::factor, start::factor] = covered[start::factor, start::factor]
    if not sampled.any():  # glass too small to hold a sample: every pixel traced
        values = reflected_at(covered)
        reflection = np.zeros(covered.shape + values.shape[1:], np.float32)
        reflection[covered] = values
        return reflection
    values = reflected_at(sampled)
    channels = values.shape[1]
    low = np.zeros((1, channels + 1) + upsample.point_sampled(covered, factor).shape, np.float32)
    low[0, :channels, sampled[start::factor, start::factor]] = values  # (K, C): the mask's axis comes first
    low[0, channels] = sampled[start::factor, start::factor]
    up = upsample.guided_upsample(low, upsample.GlassGuide(glass[None]), factor, where=covered,
                                  low_weight=low[:, channels], compact=True)  # (C + 1, the covered pixels)
    reflection = np.zeros(covered.shape + (channels,), np.float32)
    reflection[covered] = up[:channels].T
    alone = np.zeros_like(covered)
    alone[covered] = up[channels] < 0.5
    if alone.any():
        reflection[alone] = reflected_at(alone)
    return reflection


def blur_sigma_pixels(roughness: np.ndarray, exit_to_hit: np.ndarray, hit_depth: np.ndarray, height: int,
                      projection: np.ndarray, spread_per_alpha: float | None = None,
                      pixel_sigma: float | None = None) -> np.ndarray:
    """The refracted lookup's blur (pixels, one sigma): the angular spread of a rough glass (``spread_per_alpha``
    x GGX alpha) over the exit-to-hit distance, divided by a pixel's world size at the hit's view depth, added
    in quadrature to a pixel's own footprint (``pixel_sigma``)."""
    projection = np.asarray(projection, np.float64)
    perspective = abs(projection[3, 2]) > 1e-6
    pixel = 2.0 / (height * max(abs(projection[1, 1]), 1e-12))
    pixel_world = pixel * (np.maximum(hit_depth, 1e-6) if perspective else 1.0)
    alpha = np.asarray(roughness, _F32) ** 2
    spread_per_alpha = SPREAD_PER_ALPHA if spread_per_alpha is None else spread_per_alpha
    return np.hypot(spread_per_alpha * alpha * np.asarray(exit_to_hit, _F32) / pixel_world,
                    PIXEL_SIGMA if pixel_sigma is None else pixel_sigma).astype(_F32)


def composite_glass(surface: GlassSurface, refraction: np.ndarray, reflection: np.ndarray,
                    fresnel: bool = True, transmittance: bool = True, back_fresnel: bool = False) -> np.ndarray:
    """``F · reflection + (1 − F) · T · refraction`` on the glass (HxWx3); zero elsewhere. ``fresnel`` /
    ``transmittance`` off drop that term (the broken variants the tests and bench compare against);
    ``back_fresnel`` also takes (1 − F_back) off the refraction: physically the second interface's loss, but
    off by default, since it measured worse against Cycles (whose light reflected inside the glass leaves
    through it elsewhere; bench/results/design_choices.md)."""
    pixels = surface.pixels
    zero = np.zeros(len(pixels), _F32)
    f = surface.at("fresnel") if fresnel else zero  # on the glass pixels only, channel by channel
    f_back = surface.at("back_fresnel") if fresnel and back_fresnel else zero
    t = surface.at("transmittance") if transmittance else np.ones((len(zero), 3), _F32)
    reflection, refraction = (np.take(image.reshape(-1, 3), pixels, axis=0) for image in (reflection, refraction))
    glass = np.zeros((surface.shape[0] * surface.shape[1], 3), _F32)
    for c in range(3):
        glass[pixels, c] = f * reflection[:, c] + (1.0 - f) * (1.0 - f_back) * t[:, c] * refraction[:, c]
    return glass.reshape(surface.shape + (3,))


class WorldMap:
    """The world's radiance by direction: an equirectangular image (Blender's convention: longitude
    pi - 2 pi u, latitude pi / 2 - pi v, row 0 at the top, z up), or one colour for a uniform world."""

    def __init__(self, image: np.ndarray | None = None, colour=(0.0, 0.0, 0.0)):
        self.image = None if image is None else np.asarray(image, _F32)
        self.colour = np.asarray(colour, _F32)

    def __call__(self, directions: np.ndarray) -> np.ndarray:
        """(..., 3) world directions -> (..., 3) radiance."""
        directions = np.asarray(directions, _F32)
        if self.image is None:
            return np.broadcast_to(self.colour, directions.shape).astype(_F32)
        height, width = self.image.shape[:2]
        x, y = _equirect_texel(_normalised(directions), width, height)
        return _bilinear_wrapped(self.image, x, y).astype(_F32)

    def along(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """(M, 3) rays -> (M, 3) radiance: the world is at infinity, so only the directions count."""
        return self(directions)


def _equirect_texel(directions: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) unit directions -> continuous texel (x, y) in WorldMap's equirectangular convention."""
    u = ((np.pi - np.arctan2(directions[..., 1], directions[..., 0])) / (2.0 * np.pi)) % 1.0
    v = (np.pi / 2 - np.arcsin(np.clip(directions[..., 2], -1.0, 1.0))) / np.pi
    return (u * width - 0.5).astype(_F32), np.clip(v * height - 0.5, 0.0, height - 1.0).astype(_F32)


PROBE_STEPS = 24       # samples along a ray marched through the probe's distances
PROBE_REFINEMENTS = 6  # bisections of the step a ray first passes behind a probe's surface in
PROBE_REACH = 4.0      # the march's length, in units of the probe's farthest surface from its centre
PROBE_THICKNESS = 1.0  # the most a refined hit may lie past the surface, as a share of its distance
PROBE_STAGE = "scene probe (Cycles)"  # the probe's render in a preview's milliseconds (preview.run_preview)


class SceneProbe:
    """What the scene around the glass shows along a ray that leaves the screen: an equirectangular render from the
    glass's centre with the glass hidden (WorldMap's convention), and how far each texel's surface is from it (inf
    where the world shows). A ray is marched against those distances, like a distance impostor (Szirmay-Kalos et
    al. 2005, "Approximate ray-tracing on the GPU with distance impostors"): its first sample behind the surface
    seen from the centre in its direction, refined by bisection, is the hit, looked up by the direction from the
    centre; a ray that passes behind no surface sees ``world`` along it. Off the centre a surface hidden from it
    is missed, as a screen misses what the camera does not see."""

    def __init__(self, image: np.ndarray, distance: np.ndarray, centre, world: WorldMap | None = None):
        self.image = np.asarray(image, _F32)
        self.distance = np.asarray(distance, _F32)
        self.centre = np.asarray(centre, _F32)
        self.world = world if world is not None else WorldMap(image=self.image)
        finite = self.distance[np.isfinite(self.distance)]
        self.reach = _F32(PROBE_REACH * (float(finite.max()) if finite.size else 1.0))

    def _behind(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 3) points -> (how far past the surface the probe sees in their direction they lie, as a share of
        that surface's distance (negative: before it), that direction)."""
        offset = points - self.centre
        radius = np.sqrt(np.einsum("...i,...i->...", offset, offset))
        towards = offset / np.maximum(radius, _F32(1e-12))[..., None]
        height, width = self.distance.shape
        x, y = _equirect_texel(towards, width, height)
        seen = self.distance[np.minimum(np.rint(y).astype(np.int64), height - 1), np.rint(x).astype(np.int64) % width]
        return radius / seen - _F32(1.0), towards

    def along(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """(M, 3) rays (world origins, unit directions) -> (M, 3) radiance, in slices on the cores as the prior
        traces its rays (analytic_prior.in_slices)."""
        from ..image_space.analytic_prior import in_slices

        origins, directions = np.asarray(origins, _F32), np.asarray(directions, _F32)
        if len(origins) == 0:
            return np.zeros((0, 3), _F32)
        return np.concatenate(in_slices(lambda part: self._along(origins[part], directions[part]),
                                        np.arange(len(origins)), None))

    def _along(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        steps = (np.arange(1, PROBE_STEPS + 1, dtype=_F32) / _F32(PROBE_STEPS)) ** 2 * self.reach  # fine near
        past, _ = self._behind(origins[:, None] + steps[None, :, None] * directions[:, None])
        behind = past >= 0
        hit = behind.any(axis=1)
        first = np.argmax(behind, axis=1)
        far = steps[first]
        near = np.where(first > 0, steps[np.maximum(first - 1, 0)], _F32(0.0))
        for _ in range(PROBE_REFINEMENTS):  # keep `far` behind the surface, `near` before it
            middle = (near + far) * _F32(0.5)
            past, _ = self._behind(origins + middle[:, None] * directions)
            far, near = np.where(past >= 0, middle, far), np.where(past >= 0, near, middle)
        past, towards = self._behind(origins + far[:, None] * directions)
        hit &= past <= PROBE_THICKNESS  # else it passed behind an edge seen from the centre, not through a surface
        height, width = self.image.shape[:2]
        x, y = _equirect_texel(towards, width, height)
        return np.where(hit[:, None], _bilinear_wrapped(self.image, x, y), self.world(directions)).astype(_F32)


def _bilinear_wrapped(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """An equirectangular image read bilinearly at texel (x, y), longitude wrapping around."""
    height, width = image.shape[:2]
    x0 = np.floor(x).astype(np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), height - 1)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    x0, x1 = x0 % width, (x0 + 1) % width
    y1 = np.minimum(y0 + 1, height - 1)
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


# Roughness above which a light seen in or through the glass is left out: a sharp ray test would draw a blurred
# light as a sharp one (the frosted template's 0.3 among them).
LIGHT_ROUGHNESS_LIMIT = 0.05


@dataclass(frozen=True)
class Emitter:
    """A light as a surface a ray can meet, with Cycles' radiance (measured: an area light of power P and area A
    shows P / (pi A), a point or spot light of radius r shows P / (4 pi · pi r²); tests/test_glass_shading.py).

    ``shape``: "rectangle" or "ellipse" (an area light: ``centre``, world half-axes ``u``, ``v``, emitting along
    ``facing``) or "sphere" (a point or spot light of ``radius``; a spot's cone as ``facing`` and ``cos_half``).
    ``glossy`` / ``transmission``: whether reflected / refracted rays see it (the light's ray visibility)."""

    shape: str
    centre: tuple
    radiance: tuple
    u: tuple = (0.0, 0.0, 0.0)
    v: tuple = (0.0, 0.0, 0.0)
    facing: tuple = (0.0, 0.0, -1.0)
    radius: float = 0.0
    cos_half: float = -1.0
    glossy: bool = True
    transmission: bool = True


def emitter_hits(emitters, origins: np.ndarray, directions: np.ndarray, t_max: np.ndarray,
                 seen_by: str) -> tuple[np.ndarray, np.ndarray]:
    """The nearest of ``emitters`` (Emitter) that each ray (M, 3) meets before ``t_max`` (M,; inf: unbounded),
    among those visible to ``seen_by`` ("glossy" or "transmission") rays. -> (hit (M,) bool, radiance (M, 3))."""
    origins, directions = np.asarray(origins, np.float64), np.asarray(directions, np.float64)
    nearest = np.asarray(t_max, np.float64).copy()
    hit = np.zeros(len(origins), bool)
    radiance = np.zeros((len(origins), 3), _F32)
    for emitter in emitters:
        if not getattr(emitter, seen_by):
            continue
        centre, facing = np.asarray(emitter.centre, np.float64), np.asarray(emitter.facing, np.float64)
        if emitter.shape == "sphere":
            to_centre = centre - origins
            along = (to_centre * directions).sum(-1)
            gap = np.maximum((to_centre * to_centre).sum(-1) - along * along, 0.0)
            inside = emitter.radius ** 2 - gap
            t = np.where(inside >= 0, along - np.sqrt(np.maximum(inside, 0.0)), np.inf)
            towards_viewer = -to_centre / np.maximum(np.linalg.norm(to_centre, axis=-1, keepdims=True), 1e-12)
            met = (inside >= 0) & ((towards_viewer @ facing) >= emitter.cos_half)  # a spot only inside its cone
        else:
            u, v = np.asarray(emitter.u, np.float64), np.asarray(emitter.v, np.float64)
            normal = np.cross(u, v)
            normal /= max(np.linalg.norm(normal), 1e-12)
            across = directions @ normal
            t = np.where(np.abs(across) > 1e-12, ((centre - origins) @ normal) / np.where(across == 0, 1, across),
                         np.inf)
            offset = origins + t[:, None] * directions - centre
            a, b = (offset @ u) / max(u @ u, 1e-24), (offset @ v) / max(v @ v, 1e-24)
            within = (np.abs(a) <= 1) & (np.abs(b) <= 1) if emitter.shape == "rectangle" else a * a + b * b <= 1
            met = within & ((directions @ facing) < 0)  # the ray meets the emitting side
        met &= (t > 1e-6) & (t < nearest)
        nearest = np.where(met, t, nearest)
        hit |= met
        radiance[met] = np.asarray(emitter.radiance, _F32)
    return hit, radiance
