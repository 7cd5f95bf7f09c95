"""Add-on preferences: the user's own body-model file (SMPL/SMPL+H/SMPL-X) and default model."""

import bpy

# Preferences are keyed by the extension's package: "bl_ext.<repo>.noisetail" when installed as an
# extension, or "noisetail_addon" when the package is registered directly (tests, scripts).
ADDON_PACKAGE = __package__.rsplit(".noisetail_addon", 1)[0] if ".noisetail_addon" in __package__ \
    else __package__.rsplit(".", 1)[0]


class NOISETAIL_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    body_path: bpy.props.StringProperty(
        name="Body model file",
        description="Your own SMPL, SMPL+H or SMPL-X file (.pkl/.npz); empty uses the free default body",
        subtype="FILE_PATH",
        default="",
    )

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "body_path")
        layout.label(text="SMPL files are licence-restricted: NoiseTail never downloads or ships them.")


def get_preferences(context=None):
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon else None


def register():
    bpy.utils.register_class(NOISETAIL_AP_preferences)


def unregister():
    bpy.utils.unregister_class(NOISETAIL_AP_preferences)
