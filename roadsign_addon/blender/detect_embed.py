"""Detect & Embed in Blender: the job's settings on the scene, the modal operator and its panel.

The work is ``core.embed.EmbedJob``; this module only feeds it the scene's settings, advances it
from a timer (Blender stays responsive, the status bar shows progress, Esc cancels) and hands
its inventory to ``placement.place_signs``. Nothing touches the scene before the job has
finished and ``place_signs`` has checked its input, so a cancel or a failure leaves the scene as
it was; the placement is the operator's one undo step.
"""

from __future__ import annotations

import time

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from ..core.errors import InputError

TIMER_S = 0.1
STEP_BUDGET_S = 0.05     # of each timer tick spent advancing the job, so the UI keeps up


class RoadSignJob(bpy.types.PropertyGroup):
    """What Detect & Embed reads, stored on the scene (``scene.roadsign_job``)."""

    photos_dir: StringProperty(name="Photos", subtype='DIR_PATH',
                               description="Folder holding the photos the pose file names")
    pose_file: StringProperty(name="Pose File", subtype='FILE_PATH',
                              description="Camera poses: BlocksExchange / ContextScene / Metashape XML, "
                                          "a COLMAP model folder or an OpenSfM reconstruction.json")
    tiles_dir: StringProperty(name="City Mesh Tiles", subtype='DIR_PATH',
                              description="Optional: the city mesh (folder with metadata.xml and "
                                          "Data/Tile_*/*.obj, or tileset.json) for the ground under the signs")
    score_threshold: FloatProperty(name="Score Threshold", default=0.5, min=0.0, max=1.0,
                                   description="Detections scoring lower are ignored")
    tile: IntProperty(name="Tile Size", default=1024, min=64, max=8192, subtype='PIXEL',
                      description="Photos are detected in tiles of this side; smaller needs less memory")
    device: EnumProperty(name="Device", default='auto',
                         items=[('auto', "Auto", "The GPU where torch sees one, else the CPU"),
                                ('cpu', "CPU", "Always the CPU"),
                                ('cuda', "GPU (CUDA)", "The CUDA GPU")])
    method: EnumProperty(name="Localisation", default='refined',
                         items=[('refined', "Refined", "Epipolar-checked matches, outline fit of the plate"),
                                ('paper', "Paper", "The paper's plain method (ratio test, box centre of "
                                                   "the points, z = ax + by + c)")])
    min_points: IntProperty(name="Min Points", default=12, min=3, max=1000,
                            description="Signs with fewer matched points are placed from their boxes alone")
    place_doubtful: BoolProperty(name="Place Doubtful Signs", default=False,
                                 description="Also place signs whose boxes no single plate explains, or whose "
                                             "detections are too weak (flagged boxes_disagree / weak_detections); "
                                             "they are in the inventory either way")

    @classmethod
    def register(cls):
        bpy.types.Scene.roadsign_job = PointerProperty(type=cls)

    @classmethod
    def unregister(cls):
        del bpy.types.Scene.roadsign_job


def detector_paths(context, python: str = "", checkpoint: str = "") -> tuple[str, str]:
    """The detector interpreter and weights: given ones, else the preferences, else defaults."""
    from .preferences import addon_preferences, default_checkpoint, default_detector_python

    prefs = addon_preferences(context)
    python = python or (prefs.detector_python if prefs else "") or default_detector_python()
    checkpoint = checkpoint or (prefs.checkpoint if prefs else "") or default_checkpoint()
    return bpy.path.abspath(python) if python else "", bpy.path.abspath(checkpoint) if checkpoint else ""


def job_from_settings(settings, python: str, checkpoint: str):
    """An ``EmbedJob`` for the scene's ``roadsign_job`` settings (Blender paths made absolute)."""
    from ..core.embed import EmbedJob, EmbedSettings

    def path(p):
        return bpy.path.abspath(p) if p else None

    tuned = EmbedSettings(score_threshold=settings.score_threshold, tile=settings.tile,
                          overlap=min(128, settings.tile // 4), device=settings.device,
                          method=settings.method, min_points=settings.min_points,
                          place_doubtful=settings.place_doubtful)
    return EmbedJob(path(settings.photos_dir), path(settings.pose_file), python, checkpoint,
                    path(settings.tiles_dir), tuned)


def embed(scene, job, report) -> None:
    """Place the finished ``job``'s inventory in ``scene`` (checked first: on error, unchanged)."""
    from .placement import place_signs

    place_signs(scene, job.to_place(), report=report)
    for note in job.notes:
        report({'WARNING'}, note)


class ModalRun:
    """The modal operator's state and event handling, apart from the operator so that it can be
    driven (and tested) without Blender's event loop. ``handle`` answers one event with the
    operator's return set."""

    def __init__(self, context, job, report):
        self.job, self.report = job, report
        self.window_manager = context.window_manager
        self.workspace = getattr(context, "workspace", None)
        self.timer = None
        self.window = getattr(context, "window", None)
        if self.window is not None:
            self.timer = self.window_manager.event_timer_add(TIMER_S, window=self.window)
        self.window_manager.progress_begin(0.0, 1.0)
        self._show()

    def handle(self, context, event_type: str, event_value: str = 'NOTHING') -> set:
        if event_type in {'ESC', 'RIGHTMOUSE'} and event_value == 'PRESS':
            self.job.cancel()
            self.end()
            self.report({'INFO'}, "Detect & Embed cancelled; the scene is unchanged")
            return {'CANCELLED'}
        if event_type != 'TIMER':
            return {'PASS_THROUGH'}
        try:
            end = time.monotonic() + STEP_BUDGET_S
            while not self.job.step() and time.monotonic() < end:
                pass
            if not self.job.done:
                self._show()
                return {'PASS_THROUGH'}
            self.end()
            embed(context.scene, self.job, self.report)
        except InputError as error:
            self.job.cancel()
            self.end()
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        except InterruptedError:
            self.end()
            return {'CANCELLED'}
        except Exception as error:   # a bug, not bad input: still one message, the worker stopped
            self.job.cancel()
            self.end()
            self.report({'ERROR'}, f"Detect & Embed failed: {type(error).__name__}: {error}")
            return {'CANCELLED'}
        return {'FINISHED'}

    def _show(self) -> None:
        self.window_manager.progress_update(self.job.fraction)
        if self.workspace is not None:
            self.workspace.status_text_set(f"Detect & Embed: {100 * self.job.fraction:.0f}% "
                                           f"{self.job.message} (Esc to cancel)")

    def end(self) -> None:
        if self.timer is not None:
            self.window_manager.event_timer_remove(self.timer)
            self.timer = None
        self.window_manager.progress_end()
        if self.workspace is not None:
            self.workspace.status_text_set(None)


class ROADSIGN_OT_detect_embed(bpy.types.Operator):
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
        return context.scene is not None and hasattr(context.scene, "roadsign_job")

    def _job(self, context):
        python, checkpoint = detector_paths(context, self.python, self.checkpoint)
        return job_from_settings(context.scene.roadsign_job, python, checkpoint)

    def execute(self, context):
        """The whole job at once (background mode, scripts): blocks until placed."""
        job = self._job(context)
        try:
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
        self._run = ModalRun(context, self._job(context), self.report)
        context.window_manager.modal_handler_add(self)
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        return self._run.handle(context, event.type, event.value)

    def cancel(self, context):
        # Blender ends a modal operator this way when its window closes.
        self._run.job.cancel()
        self._run.end()


class ROADSIGN_PT_detect_embed(bpy.types.Panel):
    bl_label = "Detect & Embed"
    bl_idname = "ROADSIGN_PT_detect_embed"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Road Signs"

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
        column.prop(job, "tiles_dir")
        column = layout.column(heading="Detector", align=True)
        column.prop(job, "score_threshold")
        column.prop(job, "tile")
        column.prop(job, "device")
        column = layout.column(heading="Localisation", align=True)
        column.prop(job, "method")
        column.prop(job, "min_points")
        column.prop(job, "place_doubtful")
        python, checkpoint = detector_paths(context)
        if not python or not checkpoint:
            layout.label(text="Set the detector in the add-on preferences", icon='ERROR')
        layout.operator(ROADSIGN_OT_detect_embed.bl_idname, icon='PLAY')


classes = (RoadSignJob, ROADSIGN_OT_detect_embed, ROADSIGN_PT_detect_embed)
