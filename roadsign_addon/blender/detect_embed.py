"""Detect & Embed in Blender: the job's settings on the scene, the modal operator and its panel.

The work is ``core.embed.EmbedJob``; this module only feeds it the scene's settings, advances it
from a timer (Blender stays responsive; the panel and the status bar show progress; Esc or the
panel's Cancel button stops it) and hands its inventory to ``placement.place_signs`` for the
scene the run started in. One run at a time. Nothing touches the scene before the job has
finished and ``place_signs`` has checked its input, so a cancel or a failure leaves the scene as
it was; the placement is the operator's one undo step.
"""

from __future__ import annotations


import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from ..core.detector_tiling import LARGEST_SIGN_PX, LARGEST_TILE_PX
from ..core.errors import InputError
from ..core.templates import DEFAULT_STYLE, STYLES
from .import_operators import block_property
from .panels import RoadSignsSidebar
from .timer_run import TimerOperator, TimerRun



class RoadSignJob(bpy.types.PropertyGroup):
    """What Detect & Embed reads, stored on the scene (``scene.roadsign_job``)."""

    photos_dir: StringProperty(name="Photos Folder", subtype='DIR_PATH',
                               description="Folder holding the photos the pose file names")
    pose_file: StringProperty(name="Pose File", subtype='FILE_PATH',
                              description="Camera poses: BlocksExchange / ContextScene / Metashape XML, "
                                          "a COLMAP model folder or an OpenSfM reconstruction.json")
    block: block_property()
    tiles_dir: StringProperty(name="City Mesh Tiles", subtype='DIR_PATH',
                              description="Optional: the city mesh (folder with metadata.xml and "
                                          "Data/Tile_*/*.obj, or tileset.json) for the ground under the signs")
    area: PointerProperty(type=bpy.types.Object, name="Area",
                          description="Optional: detect only in the photos that see this object's extent (seen "
                                      "from above) and keep only the signs inside it")
    selected_cameras_only: BoolProperty(name="Selected Cameras Only", default=False,
                                        description="Detect only in the photos whose cameras are selected "
                                                    "(the cameras Photos as Cameras adds)")
    score_threshold: FloatProperty(name="Score Threshold", default=0.5, min=0.0, max=1.0,
                                   description="Detections scoring lower are ignored")
    # From twice the overlap (below, most of each tile is detected twice) to the largest tile the
    # detector's memory allows.
    tile: IntProperty(name="Detector Tile Size", default=1024, min=2 * LARGEST_SIGN_PX, max=LARGEST_TILE_PX,
                      subtype='PIXEL', description="Photos are detected in tiles of this side; smaller needs "
                                                   f"less memory (tiles overlap by {LARGEST_SIGN_PX} px)")
    device: EnumProperty(name="Device", default='auto',
                         items=[('auto', "Auto", "The GPU where torch sees one, else the CPU"),
                                ('cpu', "CPU", "Always the CPU"),
                                ('cuda', "GPU (CUDA)", "The CUDA GPU")])
    method: EnumProperty(name="Localization", default='refined',
                         items=[('refined', "Refined", "Epipolar-checked matches, outline fit of the plate"),
                                ('paper', "Paper", "The paper's plain method (ratio test, box center of "
                                                   "the points, z = ax + by + c)")])
    min_points: IntProperty(name="Min Points", default=12, min=3, max=1000,
                            description="Signs with fewer matched points are placed from their boxes alone")
    place_doubtful: BoolProperty(name="Place Doubtful Signs", default=False,
                                 description="Also place signs whose boxes no single plate explains, or whose "
                                             "detections are too weak (flagged boxes_disagree / weak_detections); "
                                             "they are in the inventory either way")
    style: EnumProperty(name="Sign Style", default=DEFAULT_STYLE,
                        items=[(k, v.title, f"The city's road signs are drawn as {v.title} draws them: "
                                            "their plates, standard sizes and artwork") for k, v in STYLES.items()],
                        description="The road sign style of the city, whose plates, sizes and artwork "
                                    "the placed signs take")
    templates: EnumProperty(name="Templates", default='link',
                            items=[('link', "Link", "Link the sign templates from the extension's templates "
                                                    "file: a small city file, whose signs need that file"),
                                   ('append', "Append", "Copy the sign templates into the city file: it opens "
                                                        "on any machine (render farms) without the extension")])


def detector_paths(context, python: str = "", checkpoint: str = "") -> tuple[str, str]:
    """The detector interpreter and weights (see ``detector_setup.active_detector``)."""
    from .detector_setup import active_detector

    detector = active_detector(context, python, checkpoint)
    return detector.python, detector.checkpoint


def register_properties() -> None:
    """``scene.roadsign_job``, once the classes are registered. Not a ``register`` classmethod
    of the group: with one, the Blender 4.2 module crashes when Python exits."""
    bpy.types.Scene.roadsign_job = PointerProperty(type=RoadSignJob)


def unregister_properties() -> None:
    del bpy.types.Scene.roadsign_job


def job_from_settings(settings, python: str, checkpoint: str, scene_georef=None, store_dir=None,
                      scene_ground=None):
    """An ``EmbedJob`` for the scene's ``roadsign_job`` settings (Blender paths made absolute),
    checked against ``scene_georef`` before it detects, keeping detections in ``store_dir``, the
    poles standing on ``scene_ground`` (the scene's own meshes) where given, else on the tiles."""
    from ..core.embed import EmbedJob, EmbedSettings

    def path(p):
        return bpy.path.abspath(p) if p else None

    tuned = EmbedSettings(score_threshold=settings.score_threshold, tile=settings.tile, device=settings.device,
                          method=settings.method, min_points=settings.min_points,
                          place_doubtful=settings.place_doubtful, style=settings.style)
    return EmbedJob(path(settings.photos_dir), path(settings.pose_file), python, checkpoint,
                    path(settings.tiles_dir), tuned, scene_georef=scene_georef,
                    block=settings.block.strip() or None, store_dir=store_dir, scene_ground=scene_ground)


def detections_folder():
    """Where Detect & Embed keeps each photo's detections (``core.detection_store``): the
    extension's user folder when installed, the user's cache folder in a checkout."""
    from ..core.detection_store import default_folder

    try:
        from .preferences import ADDON_PACKAGE

        return bpy.utils.extension_path_user(ADDON_PACKAGE, path="detections", create=True)
    except (ValueError, AttributeError, TypeError, OSError):
        return str(default_folder())


def embed(scene, job, report) -> None:
    """Place the finished ``job``'s inventory in ``scene`` (checked first: on error, unchanged)."""
    from .placement import place_signs

    place_signs(scene, job.to_place(), report=report, templates=scene.roadsign_job.templates)
    for note in job.notes:
        report({'WARNING'}, note)


def job_for_scene(context, python: str = "", checkpoint: str = ""):
    """The job the active scene's settings ask for: the detector from ``detector_paths``, and only
    the selected cameras' photos where Selected Cameras Only is on."""
    from .scene_georef import scene_georeference
    from .scene_ground import scene_ground

    from ..core.templates import TEMPLATES_BLEND
    from .template_library import require_style_templates

    settings = context.scene.roadsign_job
    require_style_templates(TEMPLATES_BLEND, settings.style)
    # The ground from the meshes already in the scene (built here, on the main thread), else the tiles.
    job = job_from_settings(settings, *detector_paths(context, python, checkpoint),
                            scene_georef=scene_georeference(context.scene), store_dir=detections_folder(),
                            scene_ground=scene_ground(context.scene))
    if settings.selected_cameras_only:
        # The photos' names as the pose file gives them, which is how EmbedJob knows its cameras.
        job.only_photos = selected_photo_names(context)
    if settings.area is not None:
        job.area = area_of(settings.area, job.scene_georef)
    from .detector_setup import cluster_preferences

    job.ray, job.ray_threads = cluster_preferences(context)
    return job


def area_of(obj, georef) -> tuple[float, float, float, float]:
    """``(x_min, y_min, x_max, y_max)`` of ``obj``'s world bounding box seen from above, in the
    scene's CRS (``EmbedJob``'s area)."""
    import numpy as np

    from .placement import world_matrix

    if georef is None:
        raise InputError(None, "Area", "the scene has no georeference to say where the area lies; "
                                       "import the tiles or read a georeference first")
    corners = np.array([list(c) + [1.0] for c in obj.bound_box]) @ world_matrix(obj).T
    xy = georef.to_crs(np.column_stack([corners[:, :2], np.zeros(8)]))[:, :2]
    (x0, y0), (x1, y1) = xy.min(axis=0), xy.max(axis=0)
    if not (x1 > x0 and y1 > y0):
        raise InputError(None, "Area", f'object "{obj.name}" has no extent seen from above')
    return float(x0), float(y0), float(x1), float(y1)


def selected_photo_names(context) -> list[str]:
    """The photos (their names in the pose file) whose cameras are selected, sorted."""
    from .photo_cameras import PHOTO_NAME_KEY

    return sorted({obj[PHOTO_NAME_KEY] for obj in context.selected_objects
                   if obj.type == 'CAMERA' and isinstance(obj.get(PHOTO_NAME_KEY), str)})


def why_it_cannot_start(context) -> str | None:
    """Why Detect & Embed cannot start now (the greyed-out button's tooltip), or None when it can."""
    if ModalRun.current is not None:
        return "Detect & Embed is already running (Esc or Cancel in its panel stops it)"
    settings = getattr(context.scene, "roadsign_job", None)
    if settings is None:
        return "Detect & Embed is not registered"
    if not settings.photos_dir:
        return "Set the Photos Folder in the Detect & Embed panel"
    if not settings.pose_file:
        return "Set the Pose File in the Detect & Embed panel"
    if settings.selected_cameras_only and not selected_photo_names(context):
        return "Select the cameras of the photos to detect in, or turn off Selected Cameras Only"
    from .detector_setup import active_detector, why_busy

    return why_busy() or active_detector(context).problem



class ModalRun(TimerRun):
    """The modal operator's run (``timer_run``): ``handle`` answers one event with the operator's
    return set. ``ModalRun.current`` is the run in progress (one at a time)."""

    current: "ModalRun | None" = None

    def __init__(self, context, job, report):
        # Only the sidebar redraws: its panel shows the progress.
        super().__init__(context, regions=('UI',))
        self.job, self.report = job, report
        # The scene is found again by its session id, not kept as a Python reference: a deleted
        # scene leaves a reference that must not be touched, and a rename must not lose it.
        self.scene_uid, self.scene_name = context.scene.session_uid, context.scene.name
        self.cancel_requested = False
        ModalRun.current = self
        self._show()

    def starting_scene(self):
        """The scene the run started in, or None when it was deleted since."""
        return next((scene for scene in bpy.data.scenes if scene.session_uid == self.scene_uid), None)

    def handle(self, context, event_type: str, event_value: str = 'NOTHING') -> set:
        if self.cancel_requested or (event_type == 'ESC' and event_value == 'PRESS'):
            return self._stop({'INFO'}, "Detect & Embed cancelled; the scene is unchanged")
        if event_type != 'TIMER':
            return {'PASS_THROUGH'}
        scene = self.starting_scene()
        if scene is None:
            return self._stop({'ERROR'}, f"Detect & Embed cancelled: the scene \"{self.scene_name}\" it "
                                         "started in was deleted; nothing was placed")
        try:
            if not self.advance(self.job.step):
                self._show()
                return {'PASS_THROUGH'}
            self.end()
            embed(scene, self.job, self.report)
        except InputError as error:
            return self._stop({'ERROR'}, str(error))
        except InterruptedError:
            self.end()
            return {'CANCELLED'}
        except Exception as error:   # a bug, not bad input: still one message, the worker stopped
            return self._stop({'ERROR'}, f"Detect & Embed failed: {type(error).__name__}: {error}")
        return {'FINISHED'}

    def request_cancel(self) -> None:
        """Cancel at the next event (the panel's button: an operator cannot end another's run)."""
        self.cancel_requested = True

    def progress(self) -> tuple[float, str]:
        """How far the job is (0..1) and what it does, as the panel and the status bar say it."""
        return self.job.fraction, f"{100 * self.job.fraction:.0f}% {self.job.message}"

    def _stop(self, kinds: set, message: str) -> set:
        self.job.cancel()
        self.end()
        self.report(kinds, message)
        return {'CANCELLED'}

    def _show(self) -> None:
        self.show(f"Detect & Embed: {self.progress()[1]} (Esc to cancel)")

    def abandon(self) -> None:
        """Blender ended the operator (its window closed): stop the job."""
        self.job.cancel()
        self.end()

    def end(self) -> None:
        if ModalRun.current is self:
            ModalRun.current = None
        super().end()


class ROADSIGN_OT_detect_embed(TimerOperator, bpy.types.Operator):
    """Detect road signs in the photos, locate them from the poses and place their templates"""

    bl_idname = "roadsign.detect_embed"
    bl_label = "Detect & Embed"
    bl_options = {'REGISTER', 'UNDO'}

    python: StringProperty(name="Detector Python", options={'HIDDEN', 'SKIP_SAVE'},
                           description="Overrides the add-on preferences (scripts, batch runs)")
    checkpoint: StringProperty(name="Detector Weights", options={'HIDDEN', 'SKIP_SAVE'},
                               description="Overrides the add-on preferences (scripts, batch runs)")

    @classmethod
    def poll(cls, context):
        if context.scene is None:
            return False
        why = why_it_cannot_start(context)
        if why is not None:
            cls.poll_message_set(why)
        return why is None

    def execute(self, context):
        """The whole job at once (background mode, scripts): blocks until placed."""
        try:
            job = job_for_scene(context, self.python, self.checkpoint)
            job.run()
            embed(context.scene, job, self.report)
        except InputError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        except InterruptedError:
            return {'CANCELLED'}
        return {'FINISHED'}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            job = job_for_scene(context, self.python, self.checkpoint)
        except InputError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        return self.run_modal(context, ModalRun(context, job, self.report))


class ROADSIGN_OT_cancel_detect_embed(bpy.types.Operator):
    """Stop Detect & Embed; the scene stays as it was"""

    bl_idname = "roadsign.cancel_detect_embed"
    bl_label = "Cancel Detect & Embed"
    bl_options = {'INTERNAL'}

    @classmethod
    def poll(cls, context):
        if ModalRun.current is None:
            cls.poll_message_set("Detect & Embed is not running")
            return False
        return True

    def execute(self, context):
        ModalRun.current.request_cancel()
        return {'FINISHED'}


class ROADSIGN_PT_detect_embed(RoadSignsSidebar, bpy.types.Panel):
    bl_label = "Detect & Embed"
    bl_idname = "ROADSIGN_PT_detect_embed"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        job = getattr(context.scene, "roadsign_job", None)
        if job is None:
            layout.label(text="Detect & Embed is not registered", icon='ERROR')
            return
        column = layout.column(align=True)
        column.prop(job, "photos_dir")
        column.prop(job, "pose_file")
        column.prop(job, "block")
        column.prop(job, "tiles_dir")
        layout.prop(job, "area")
        layout.prop(job, "selected_cameras_only")
        column = layout.column(heading="Detector", align=True)
        column.prop(job, "score_threshold")
        column.prop(job, "tile")
        column.prop(job, "device")
        column = layout.column(heading="Localization", align=True)
        column.prop(job, "method")
        column.prop(job, "min_points")
        column.prop(job, "place_doubtful")
        layout.prop(job, "style")
        layout.prop(job, "templates", expand=True)
        run = ModalRun.current
        if run is not None:
            factor, text = run.progress()
            row = layout.row(align=True)
            row.progress(factor=factor, text=text)
            row.operator(ROADSIGN_OT_cancel_detect_embed.bl_idname, text="Cancel", icon='CANCEL')
            return
        layout.operator(ROADSIGN_OT_detect_embed.bl_idname, icon='PLAY')
        why = why_it_cannot_start(context)
        if why is not None:
            layout.label(text=why, icon='INFO')


classes = (RoadSignJob, ROADSIGN_OT_detect_embed, ROADSIGN_OT_cancel_detect_embed, ROADSIGN_PT_detect_embed)
