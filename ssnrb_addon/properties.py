"""Scene roles and variation ranges, stored on Blender data (objects and the scene).

Everything an export needs to know lives here, editable from Python and the UI alike:
``obj.ssnrb.role = 'REFRACTIVE'``, ``scene.ssnrb.camera_mode = 'ORBIT'`` and so on.
"""

import math

import bpy

from .. import vocabulary
from bpy.props import (
    BoolProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

# Blender stores an enum as its item's number, so the numbers are fixed: files saved before Auto
# existed keep Opaque (0), Refractive (1) and Ignored (2); an object whose role was never set reads
# as the default, Auto.
ROLE_ITEMS = (
    ("AUTO", "Auto", "Refractive when the material is a Glass, Refraction or fully transmissive "
                     "Principled BSDF, else opaque (the default)", "NONE", 3),
    ("OPAQUE", "Opaque", "Seen directly and through glass", "NONE", 0),
    ("REFRACTIVE", "Refractive", "Glass: gets its own G-buffer layer and refracts in the targets", "NONE", 1),
    ("IGNORED", "Ignored", "Hidden from every SSNRB render", "NONE", 2),
)
CAMERA_MODE_ITEMS = (
    ("FIXED", "Fixed", "Use the scene camera as it is in every frame"),
    ("ORBIT", "Orbit", "Sample the camera on an orbit around a target"),
    ("PATH", "Animated Path", "Use the scene camera's animation, one timeline frame per dataset frame"),
)
PRESET_ITEMS = tuple((p.upper(), p.title(), f"The {p} preset") for p in vocabulary.PRESETS)
METHOD_ITEMS = (
    ("ssnrb", "SSNRB", "Predict the world position seen through the glass (the paper's method)"),
    ("screen", "Screen Space", "Predict screen coordinates directly (the paper's ablation)"),
    ("uv", "UV", "Predict UV and object (CrystalNet's baseline)"),
    ("hybrid", "SSNRB + UV Fallback", "World position, plus UV where the refracted point is off-screen or hidden"),
)
SIZE_ITEMS = ((vocabulary.BASE_ONLY_SIZE, "None", "No network: the refraction prior alone, no training (the Bake "
                                                   "takes seconds)"),) + tuple(
    (s, s.upper(), f"Model size {s}") for s in vocabulary.SIZES) + (
    (vocabulary.AUTO_SIZE, "Auto", "Train a ladder of sizes and keep the smallest that is as good as the best"),)
DEVICE_ITEMS = (("auto", "Auto", "CUDA, then Apple MPS, then CPU"), ("cpu", "CPU", ""), ("cuda", "CUDA", ""))
PREVIEW_ITEMS = (
    ("EEVEE", "EEVEE", "EEVEE's own render, no SSNRB"),
    ("SSNRB", "SSNRB", "EEVEE with the reconstructed refraction inside the glass"),
    ("CYCLES", "Cycles", "Cycles' render of the preview frame, made by Preview Refraction at Cycles Samples "
                         "while Show is Cycles"),
)


def _preview_mode_changed(settings, context):
    from .preview_compositor import apply_preview_mode

    apply_preview_mode(context.scene)


class SSNRB_ObjectSettings(bpy.types.PropertyGroup):
    role: EnumProperty(name="Role", items=ROLE_ITEMS, default="AUTO")
    use_ior_override: BoolProperty(
        name="Override IOR", description="Use the IOR below instead of the one read from the material"
    )
    ior: FloatProperty(name="IOR", default=1.5, min=1.0, soft_max=2.5, max=4.0, precision=3)

    movable: BoolProperty(name="Movable", description="Vary location and rotation from frame to frame")
    location_min: FloatVectorProperty(name="Offset Min", subtype="TRANSLATION", size=3, default=(0, 0, 0))
    location_max: FloatVectorProperty(name="Offset Max", subtype="TRANSLATION", size=3, default=(0, 0, 0))
    rotation_min: FloatVectorProperty(name="Rotation Min", subtype="EULER", size=3, default=(0, 0, 0))
    rotation_max: FloatVectorProperty(name="Rotation Max", subtype="EULER", size=3, default=(0, 0, 0))

    variable_light: BoolProperty(name="Variable Light", description="Vary energy, colour and location")
    energy_min: FloatProperty(name="Energy Min", default=100.0, min=0.0)
    energy_max: FloatProperty(name="Energy Max", default=1000.0, min=0.0)
    color_min: FloatVectorProperty(name="Colour Min", subtype="COLOR", size=3, default=(1, 1, 1), min=0, max=1)
    color_max: FloatVectorProperty(name="Colour Max", subtype="COLOR", size=3, default=(1, 1, 1), min=0, max=1)


class SSNRB_SceneSettings(bpy.types.PropertyGroup):
    seed: IntProperty(name="Seed", default=0, min=0, description="Base seed: frame i's state depends on it and i only")
    preset: EnumProperty(name="Preset", items=PRESET_ITEMS, default="DRAFT")
    frames: IntProperty(name="Frames", default=0, min=0, description="0 uses the preset's count")
    resolution: IntProperty(name="Resolution", default=0, min=0, max=4096, description="0 uses the preset's")
    texture_scale: IntProperty(name="Texture Scale", default=4, min=1, max=8)
    spp: IntProperty(name="Samples", default=0, min=0, max=65536, description="Beauty samples; 0 uses the preset's")
    output_dir: StringProperty(name="Output", subtype="DIR_PATH", default="//ssnrb_dataset")
    tir_reflections: IntProperty(name="Internal Reflections", default=0, min=0, max=32,
                                 description="Total internal reflections a refraction target follows inside the "
                                             "glass before the path counts as lost (gems: 8); 0 ends it at the "
                                             "first, as the paper's targets do")
    bake_references: BoolProperty(name="Test References", default=False,
                                  description="Bake also renders each test frame's reference beauty at the preset's "
                                              "reference samples (1024), for scoring against Cycles with ssnrb "
                                              "evaluate or score; the Bake itself never reads it")

    camera_mode: EnumProperty(name="Camera", items=CAMERA_MODE_ITEMS, default="FIXED")
    camera_target: FloatVectorProperty(name="Target", subtype="TRANSLATION", size=3, default=(0, 0, 0))
    radius_min: FloatProperty(name="Radius Min", default=6.0, min=0.01)
    radius_max: FloatProperty(name="Radius Max", default=8.0, min=0.01)
    azimuth_min: FloatProperty(name="Azimuth Min", subtype="ANGLE", default=-math.pi / 4)
    azimuth_max: FloatProperty(name="Azimuth Max", subtype="ANGLE", default=math.pi / 4)
    elevation_min: FloatProperty(name="Elevation Min", subtype="ANGLE", default=math.radians(10))
    elevation_max: FloatProperty(name="Elevation Max", subtype="ANGLE", default=math.radians(35))

    method: EnumProperty(name="Method", items=METHOD_ITEMS, default="ssnrb")
    model_size: EnumProperty(name="Model Size", items=SIZE_ITEMS, default="s")
    use_minutes: BoolProperty(name="Time Budget", description="Train for a number of minutes instead of steps")
    steps: IntProperty(name="Steps", default=2000, min=1)
    minutes: FloatProperty(name="Minutes", default=10.0, min=0.1)
    device: EnumProperty(name="Device", items=DEVICE_ITEMS, default="auto")
    run_dir: StringProperty(name="Run Folder", subtype="DIR_PATH", default="//ssnrb_run")

    preview_mode: EnumProperty(name="Show", items=PREVIEW_ITEMS, default="SSNRB", update=_preview_mode_changed)
    preview_resolution: IntProperty(name="Preview Size", default=0, min=0, max=4096,
                                    description="The preview's larger side in pixels, in the render's aspect; 0 "
                                                "uses the scene's render size (times its percentage)")
    preview_samples: IntProperty(name="Preview Samples", default=0, min=0, max=4096,
                                 description="EEVEE's samples for the lit image SSNRB looks the refraction up in "
                                             "(from 8 in previews up to 256x256 with smooth glass, half of them "
                                             "at twice the width and height) and for the "
                                             "EEVEE comparison; 0 uses the scene's EEVEE render samples")
    preview_cycles_samples: IntProperty(name="Cycles Samples", default=16, min=1, max=65536,
                                        description="Samples of the Cycles render the preview makes when Show is "
                                                    "Cycles")
    render_output: StringProperty(name="Render Output", subtype="DIR_PATH", default="//ssnrb_render/",
                                  description="Folder of Render Animation with SSNRB's frames (ssnrb_FFFF.png|exr)")
    render_format: EnumProperty(name="Format", items=(("PNG", "PNG", "8-bit, display-mapped; also a video where "
                                                                     "Blender has FFmpeg"),
                                                      ("EXR", "EXR", "Linear radiance")), default="PNG")
    preview_view: StringProperty(default="", options={"HIDDEN"},
                                 description="The camera and frame size of the last preview (to tell it is stale)")
    preview_compare: BoolProperty(name="Compare with EEVEE", default=False,
                                  description="Also render EEVEE with its own refraction on (Show: EEVEE renders "
                                              "it anyway) and composite SSNRB over it (glass shadows, EEVEE's "
                                              "refraction where the prior has no point): about two thirds of "
                                              "the preview's time. Off, SSNRB is composited over the lit "
                                              "glass-free image")
    preview_probe: BoolProperty(name="Scene Probe", default=True,
                                description="Follow the refracted and mirrored rays that leave the screen (or pass "
                                            "behind what it shows) through a small Cycles render of the scene from "
                                            "the glass's centre, about a second per preview; off, they see the "
                                            "world, or a blurred guess on screen")
    show_ranges: BoolProperty(name="Show Sampling Ranges", default=True,
                              description="Draw location boxes and the camera orbit in the viewport")


class SSNRB_JobStatus(bpy.types.PropertyGroup):
    """What the panel shows of a running bake (filled by the modal operator's timer)."""

    running: BoolProperty(default=False)
    phase: StringProperty(default="")
    progress: FloatProperty(default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    message: StringProperty(default="")
    log_path: StringProperty(default="", subtype="FILE_PATH")
    preview_timings: StringProperty(default="")
    bake_report: StringProperty(default="")  # the finished bake's gate, one line per candidate (bake_report.py)


CLASSES = (SSNRB_ObjectSettings, SSNRB_SceneSettings, SSNRB_JobStatus)


def ensure_attached():
    """The property groups alone, for the core in scripts and ``python -m ssnrb`` (export, scenes, preview).

    The core reads and writes ``obj.ssnrb`` / ``scene.ssnrb`` but needs no operator or panel;
    the root's register() (the package's __init__.py) adds those and skips what is already here.
    """
    if hasattr(bpy.types.Object, "ssnrb"):
        return
    for cls in CLASSES:
        if not cls.is_registered:
            bpy.utils.register_class(cls)
    attach()


def attach():
    bpy.types.Object.ssnrb = PointerProperty(type=SSNRB_ObjectSettings)
    bpy.types.Scene.ssnrb = PointerProperty(type=SSNRB_SceneSettings)
    bpy.types.WindowManager.ssnrb_job = PointerProperty(type=SSNRB_JobStatus)


def detach():
    del bpy.types.WindowManager.ssnrb_job
    del bpy.types.Scene.ssnrb
    del bpy.types.Object.ssnrb
