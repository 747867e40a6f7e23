import bpy


def _count_roles(scene):
    """Glass (marked or found by Auto), the glass Auto found with its BSDF, and the ignored objects."""
    from ..ssnrb_addon.roles import resolved_role  # here: registering the panel stays light

    resolved = [(o, *resolved_role(o)) for o in scene.objects if not o.hide_render]
    refractive = [o for o, role, _ in resolved if role == "REFRACTIVE"]
    found = [(o, found_by) for o, _, found_by in resolved if found_by]
    ignored = [o for o, role, _ in resolved if role == "IGNORED"]
    return refractive, found, ignored


class _SidebarPanel:
    """Where every SSNRB panel lives: the 3D viewport's sidebar, tab "SSNRB"."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SSNRB"


class _SidebarSubPanel(_SidebarPanel):
    bl_parent_id = "SSNRB_PT_main"


class SSNRB_PT_main(_SidebarPanel, bpy.types.Panel):
    bl_label = "SSNRB"
    bl_idname = "SSNRB_PT_main"

    def draw(self, context):
        layout = self.layout
        scene = context.scene
        refractive, found, ignored = _count_roles(scene)
        col = layout.column(align=True)
        col.label(text=f"Glass objects: {len(refractive)}", icon="MATERIAL")
        if found:
            col.label(text="Found by material (role Auto):")
            for obj, found_by in sorted(found, key=lambda item: item[0].name):
                col.label(text=f"    {obj.name} ({found_by})", icon="SHADING_RENDERED")
        if ignored:
            col.label(text=f"Ignored objects: {len(ignored)}")
        if not refractive:
            col.label(text="Mark glass in Object Properties > SSNRB", icon="INFO")
        if scene.camera is None:
            col.label(text="The scene has no camera", icon="ERROR")
        settings = scene.ssnrb
        box = layout.box()
        box.prop(settings, "camera_mode")
        if settings.camera_mode == "ORBIT":
            box.prop(settings, "camera_target")
            row = box.row(align=True)
            row.prop(settings, "radius_min")
            row.prop(settings, "radius_max")
            row = box.row(align=True)
            row.prop(settings, "azimuth_min")
            row.prop(settings, "azimuth_max")
            row = box.row(align=True)
            row.prop(settings, "elevation_min")
            row.prop(settings, "elevation_max")


class SSNRB_PT_dataset(_SidebarSubPanel, bpy.types.Panel):
    bl_label = "Dataset"
    bl_idname = "SSNRB_PT_dataset"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.ssnrb
        layout.prop(settings, "preset")
        col = layout.column(align=True)
        for name in ("frames", "resolution", "texture_scale", "spp", "seed", "tir_reflections"):
            col.prop(settings, name)
        layout.prop(settings, "output_dir")
        layout.operator("ssnrb.export_dataset", icon="RENDER_STILL")
        layout.prop(context.scene.ssnrb, "show_ranges")


class SSNRB_PT_training(_SidebarSubPanel, bpy.types.Panel):
    bl_label = "Training"
    bl_idname = "SSNRB_PT_training"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.ssnrb
        layout.prop(settings, "method")
        layout.prop(settings, "model_size")
        row = layout.row(align=True)
        row.prop(settings, "use_minutes")
        row.prop(settings, "minutes" if settings.use_minutes else "steps")
        layout.prop(settings, "device")
        layout.prop(settings, "bake_references")
        job = context.window_manager.ssnrb_job
        if job.running:
            layout.progress(factor=job.progress, text=job.message or job.phase)
            layout.operator("ssnrb.cancel_bake", icon="CANCEL")
        else:
            layout.operator("ssnrb.bake", icon="RENDER_ANIMATION")
            if job.message:
                layout.label(text=job.message)
            if job.bake_report:
                box = layout.box()
                for line in job.bake_report.splitlines():
                    box.label(text=line)
                box.label(text="image SSNRB Bake Error: where the shipped bake is weak")
        if job.log_path:
            layout.label(text=f"log: {job.log_path}")


class SSNRB_PT_preview(_SidebarSubPanel, bpy.types.Panel):
    bl_label = "Preview"
    bl_idname = "SSNRB_PT_preview"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.ssnrb
        from ..ssnrb_addon.preview import preview_is_stale

        layout.prop(settings, "preview_mode", expand=True)
        layout.prop(settings, "preview_resolution")
        layout.prop(settings, "preview_samples")
        if settings.preview_mode == "CYCLES":
            layout.prop(settings, "preview_cycles_samples")
        layout.prop(settings, "preview_compare")
        layout.prop(settings, "preview_probe")
        layout.operator("ssnrb.preview", icon="SHADING_RENDERED")
        if preview_is_stale(context.scene):
            layout.label(text="Stale: the camera or frame size changed since this preview", icon="ERROR")
        timings = context.window_manager.ssnrb_job.preview_timings
        for line in timings.split(";") if timings else ():
            layout.label(text=line.strip())


class SSNRB_PT_render(_SidebarSubPanel, bpy.types.Panel):
    bl_label = "Render Animation"
    bl_idname = "SSNRB_PT_render"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.ssnrb
        layout.prop(settings, "render_output")
        layout.prop(settings, "render_format", expand=True)
        layout.operator("ssnrb.render_animation", icon="RENDER_ANIMATION")
