"""Scene roles and variation ranges, stored on Blender data (objects and the scene).

Everything an export needs to know lives here, editable from Python and the UI alike:
``obj.ssnrb.role = 'REFRACTIVE'``, ``scene.ssnrb.camera_mode = 'ORBIT'`` and so on.
"""

import math

import bpy
from bpy.props import (
    BoolProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

ROLE_ITEMS = (
    ("OPAQUE", "Opaque", "Seen directly and through glass (the default)"),
    ("REFRACTIVE", "Refractive", "Glass: gets its own G-buffer layer and refracts in the targets"),
    ("IGNORED", "Ignored", "Hidden from every SSNRB render"),
)
CAMERA_MODE_ITEMS = (
    ("FIXED", "Fixed", "Use the scene camera as it is in every frame"),
    ("ORBIT", "Orbit", "Sample the camera on an orbit around a target"),
    ("PATH", "Animated Path", "Use the scene camera's animation, one timeline frame per dataset frame"),
)
PRESET_ITEMS = tuple((p.upper(), p.title(), f"The {p} preset") for p in ("draft", "standard", "paper"))


class SSNRB_ObjectSettings(bpy.types.PropertyGroup):
    role: EnumProperty(name="Role", items=ROLE_ITEMS, default="OPAQUE")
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

    camera_mode: EnumProperty(name="Camera", items=CAMERA_MODE_ITEMS, default="FIXED")
    camera_target: FloatVectorProperty(name="Target", subtype="TRANSLATION", size=3, default=(0, 0, 0))
    radius_min: FloatProperty(name="Radius Min", default=6.0, min=0.01)
    radius_max: FloatProperty(name="Radius Max", default=8.0, min=0.01)
    azimuth_min: FloatProperty(name="Azimuth Min", subtype="ANGLE", default=-math.pi / 4)
    azimuth_max: FloatProperty(name="Azimuth Max", subtype="ANGLE", default=math.pi / 4)
    elevation_min: FloatProperty(name="Elevation Min", subtype="ANGLE", default=math.radians(10))
    elevation_max: FloatProperty(name="Elevation Max", subtype="ANGLE", default=math.radians(35))


CLASSES = (SSNRB_ObjectSettings, SSNRB_SceneSettings)


def attach():
    bpy.types.Object.ssnrb = PointerProperty(type=SSNRB_ObjectSettings)
    bpy.types.Scene.ssnrb = PointerProperty(type=SSNRB_SceneSettings)


def detach():
    del bpy.types.Scene.ssnrb
    del bpy.types.Object.ssnrb
