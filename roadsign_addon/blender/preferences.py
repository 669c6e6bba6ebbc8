"""The add-on's preferences: where the detector's Python interpreter and its trained weights are."""

import bpy
from bpy.props import StringProperty

from ..core.worker_client import default_checkpoint, default_detector_python

# Blender keys add-on preferences by the add-on's package: the top package (``roadsign_addon``
# in a checkout, ``bl_ext.<repo>.roadsign`` installed), not this ``.blender`` subpackage.
ADDON_PACKAGE = __package__.rpartition(".")[0]


class RoadSignPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    detector_python: StringProperty(
        name="Detector Python",
        description="Python interpreter with torch that runs the sign detector (the project's .venv)",
        subtype='FILE_PATH',
        default=default_detector_python(),
    )
    checkpoint: StringProperty(
        name="Detector Weights",
        description="Trained detector checkpoint (.pt or .safetensors) loaded by the detector "
                    "(the project's default weights when left empty)",
        subtype='FILE_PATH',
        default=default_checkpoint(),
    )

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "detector_python")
        layout.prop(self, "checkpoint")


def addon_preferences(context) -> RoadSignPreferences | None:
    """The preferences, or None when the classes are registered without enabling the add-on
    (``register()`` called from a script or a test)."""
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return None if addon is None else addon.preferences


classes = (RoadSignPreferences,)
