import bpy


class SSNRB_PT_object(bpy.types.Panel):
    bl_label = "SSNRB"
    bl_idname = "SSNRB_PT_object"
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "object"

    @classmethod
    def poll(cls, context):
        return context.object is not None

    def draw(self, context):
        layout = self.layout
        obj = context.object
        settings = obj.ssnrb
        if obj.type == "LIGHT":
            layout.prop(settings, "variable_light")
            if settings.variable_light:
                row = layout.row(align=True)
                row.prop(settings, "energy_min")
                row.prop(settings, "energy_max")
                layout.prop(settings, "color_min")
                layout.prop(settings, "color_max")
        else:
            from ..ssnrb_addon.roles import resolved_role  # here: registering the panel stays light

            layout.prop(settings, "role")
            role, found_by = resolved_role(obj)
            if settings.role == "AUTO":
                layout.label(text=auto_role_text(role, found_by), icon="MATERIAL" if found_by else "INFO")
            if role == "REFRACTIVE":
                row = layout.row(align=True)
                row.prop(settings, "use_ior_override")
                sub = row.row()
                sub.enabled = settings.use_ior_override
                sub.prop(settings, "ior")
        layout.prop(settings, "movable")
        if settings.movable:
            col = layout.column(align=True)
            col.prop(settings, "location_min")
            col.prop(settings, "location_max")
            col = layout.column(align=True)
            col.prop(settings, "rotation_min")
            col.prop(settings, "rotation_max")


def auto_role_text(role: str, found_by: str | None) -> str:
    """What Auto resolved to, e.g. 'Auto: refractive (Glass BSDF)'."""
    if found_by:
        return f"Auto: refractive ({found_by})"
    return "Auto: opaque (its material is not glass)"
