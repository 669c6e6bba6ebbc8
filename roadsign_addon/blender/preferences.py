"""The add-on's preferences: the detector's environment (Set Up Detector), and the interpreter
and weights that override it."""

import bpy
from bpy.props import EnumProperty, IntProperty, StringProperty

from ..ray_cluster import ACTOR_THREADS

# Blender keys add-on preferences by the add-on's package: the top package (``roadsign_addon``
# in a checkout, ``bl_ext.<repo>.roadsign`` installed), not this ``.blender`` subpackage.
ADDON_PACKAGE = __package__.rpartition(".")[0]


class RoadSignPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    setup_device: EnumProperty(
        name="Device",
        items=[('CPU', "CPU", "PyTorch's CPU build (about 1.5 GB; PyPI's Linux build where PyTorch's own index "
                              "cannot be reached)"),
               ('CUDA', "CUDA", "PyTorch with CUDA, for an NVIDIA GPU (about 7 GB; needs the NVIDIA driver)")],
        default='CPU',
        description="What Set Up Detector installs PyTorch for",
    )
    base_python: StringProperty(
        name="Base Python",
        description="Python 3.11 or newer that Set Up Detector makes the environment from (Blender's own when empty)",
        subtype='FILE_PATH',
    )
    wheel_folder: StringProperty(
        name="Wheel Folder",
        description="Install offline from this folder of wheels (torch, torchvision, numpy, OpenCV) instead of the "
                    "package index (empty: the package index)",
        subtype='DIR_PATH',
    )
    detector_python: StringProperty(
        name="Detector Python",
        description="A Python interpreter with torch to run the detector instead of the environment Set Up "
                    "Detector made (empty: that environment, or a checkout's .venv)",
        subtype='FILE_PATH',
    )
    checkpoint: StringProperty(
        name="Detector Weights",
        description="Trained detector checkpoint (.pt) loaded by the detector (empty: the default weights "
                    "shipped with the extension)",
        subtype='FILE_PATH',
    )

    ray_cluster: StringProperty(
        name="Ray Cluster",
        description="Detect on a Ray cluster: its head node's HOST:PORT (or ray://HOST:PORT), auto (RAY_ADDRESS, "
                    "else the cluster last started on this computer) or local (every GPU and core of this "
                    "computer). The nodes read the photos from the same path; the detector Python needs ray. "
                    "Empty: detect in one process here",
    )
    ray_threads: IntProperty(
        name="Threads per Actor",
        description="CPU threads of each detector on cluster nodes without a GPU (a node of 16 cores runs "
                    "16 / this many detectors)",
        default=ACTOR_THREADS, min=1, max=256,
    )

    def draw(self, context):
        from .detector_setup import draw_detector_settings

        layout = self.layout
        draw_detector_settings(self, layout, context)
        column = layout.column()
        column.use_property_split = True
        column.label(text="Overrides")
        column.prop(self, "detector_python")
        column.prop(self, "checkpoint")
        column = layout.column()
        column.use_property_split = True
        column.label(text="City Scale")
        column.prop(self, "ray_cluster")
        row = column.row()
        row.enabled = bool(self.ray_cluster.strip())
        row.prop(self, "ray_threads")


def addon_preferences(context) -> RoadSignPreferences | None:
    """The preferences, or None when the classes are registered without enabling the add-on
    (``register()`` called from a script or a test)."""
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return None if addon is None else addon.preferences


classes = (RoadSignPreferences,)
