"""Set Up Detector and Check Detector: the detector's Python environment, from the preferences.

Which detector a run uses is decided here, once (:func:`active_detector`): the interpreter the
preferences name, else the environment Set Up Detector made in the extension's user folder, else
a checkout's ``.venv`` (developers); the weights the preferences name, else the default weights
shipped in the extension.
"""

from __future__ import annotations

import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import bpy

from ..core.default_weights import default_weights, weights_source
from ..core.detector_check import DetectorCheck, last_check, save_check
from ..core.detector_env import EnvSetup, SetupChoice, env_status
from ..core.errors import InputError
from ..core.worker_client import PACKAGE_DIR, default_detector_python
from .preferences import ADDON_PACKAGE, addon_preferences
from .timer_run import TimerOperator, TimerRun


def detector_home() -> Path:
    """The detector's folder in the extension's user folder (kept across upgrades of the
    extension); for an add-on run from a checkout, one in Blender's user config. Not created
    here: Set Up Detector makes it."""
    try:
        return Path(bpy.utils.extension_path_user(ADDON_PACKAGE, path="detector", create=False))
    except ValueError:   # not installed as an extension
        return Path(bpy.utils.user_resource('CONFIG', path="roadsign_detector", create=False))


def extension_version() -> str:
    """This extension's version, from its manifest (the package's, or the checkout's beside it)."""
    for folder in (PACKAGE_DIR, PACKAGE_DIR.parent):
        try:
            return tomllib.loads((folder / "blender_manifest.toml").read_text(encoding="utf-8"))["version"]
        except (OSError, KeyError, tomllib.TOMLDecodeError):
            continue
    return "unknown"


def bundled_wheels() -> str | None:
    """The installed extension's wheel folder (OpenCV for this platform), which the detector's
    environment installs from too, so that it needs only torch from the network."""
    folder = PACKAGE_DIR / "wheels"
    return str(folder) if folder.is_dir() else None


@dataclass(frozen=True)
class ActiveDetector:
    python: str
    checkpoint: str
    source: str          # "preferences" | "set up" | "checkout" | ""
    problem: str | None  # why there is no usable detector, else None


def active_detector(context, python: str = "", checkpoint: str = "") -> ActiveDetector:
    """The detector interpreter and weights a run uses: given ones, else the preferences', else
    the set-up environment, else the checkout's ``.venv``; with why none is usable."""
    prefs = addon_preferences(context)
    chosen = python or (prefs.detector_python if prefs else "")
    status = env_status(detector_home())
    if chosen:
        python, source = bpy.path.abspath(chosen), "preferences"
    elif status.ready:
        python, source = status.python, "set up"
    else:
        python = default_detector_python()
        source = "checkout" if python else ""
    weights = checkpoint or (prefs.checkpoint if prefs else "")
    try:
        weights = bpy.path.abspath(weights) if weights else default_weights(PACKAGE_DIR, detector_home())
        fetchable = weights_source(PACKAGE_DIR) is not None
    except InputError as error:   # the extension's weights source is damaged
        return ActiveDetector(python, "", source, str(error))
    problem = None
    if not python:
        problem = status.message[0].upper() + status.message[1:]
    elif not weights and fetchable:
        problem = ("The default detector weights are not fetched yet: press Set Up Detector in the add-on "
                   "preferences (or set Detector Weights)")
    elif not weights:
        problem = ("No detector weights: the extension's default weights are missing; set Detector Weights in "
                   "the add-on preferences")
    return ActiveDetector(python, weights, source, problem)


class _PreferencesRun(TimerRun):
    """A run started from the preferences: it redraws the preferences window as it goes."""

    current = None

    def redraw(self) -> None:
        super().redraw()
        for window in self.window_manager.windows:
            for area in window.screen.areas if window.screen else ():
                if area.type == 'PREFERENCES':
                    area.tag_redraw()


class SetupRun(_PreferencesRun):
    """Set Up Detector in progress: a timer polls the setup's processes."""

    def __init__(self, context, setup: EnvSetup, report):
        super().__init__(context, regions=())
        self.setup, self.report = setup, report
        self.status = "Set Up Detector: starting"
        self.cancel_requested = False
        _PreferencesRun.current = self

    def handle(self, context, event_type: str, event_value: str = 'NOTHING') -> set:
        if self.cancel_requested or (event_type == 'ESC' and event_value == 'PRESS'):
            self.cancel_requested = False
            self.setup.cancel()
        if event_type != 'TIMER' and event_type != 'ESC':
            return {'PASS_THROUGH'}
        for event in self.setup.poll():
            if event.kind == "step":
                self.status = f"Set Up Detector ({event.step}/{event.steps}): {event.text} (Esc cancels)"
            elif event.kind == "line" and event.text.strip():
                self.status = f"Set Up Detector ({event.step}/{event.steps}): {event.text.strip()[:120]}"
        if self.setup.state == "running":
            self.show(self.status)
            return {'RUNNING_MODAL'}
        return self.finish()

    def finish(self) -> set:
        self.end()
        _PreferencesRun.current = None
        if self.setup.state == "done":
            self.report({'INFO'}, self.setup.message)
            return {'FINISHED'}
        self.report({'ERROR'} if self.setup.state == "failed" else {'WARNING'}, self.setup.message)
        return {'CANCELLED'}

    def abandon(self) -> None:
        self.setup.cancel()
        self.setup.wait(timeout=30)
        self.end()
        _PreferencesRun.current = None


class CheckRun(_PreferencesRun):
    """Check Detector in progress: the worker starts, says hello, detects one tile."""

    def __init__(self, context, check: DetectorCheck, report):
        super().__init__(context, regions=())
        self.check, self.report = check, report
        self.cancel_requested = False
        _PreferencesRun.current = self

    def handle(self, context, event_type: str, event_value: str = 'NOTHING') -> set:
        if self.cancel_requested or (event_type == 'ESC' and event_value == 'PRESS'):
            self.abandon()
            self.report({'WARNING'}, "Check Detector cancelled")
            return {'CANCELLED'}
        if event_type != 'TIMER':
            return {'PASS_THROUGH'}
        if not self.advance(lambda: self.check.step(0.0)):
            self.show(f"Check Detector: {self.check.stage} (Esc cancels)")
            return {'RUNNING_MODAL'}
        return self.finish()

    def finish(self) -> set:
        self.end()
        _PreferencesRun.current = None
        return report_check(self.check, self.report)

    def abandon(self) -> None:
        self.check.close()
        self.end()
        _PreferencesRun.current = None


def cluster_preferences(context) -> tuple[str | None, int | None]:
    """``(Ray cluster address, threads per actor)`` from the preferences; ``(None, None)`` for none."""
    prefs = addon_preferences(context)
    if prefs is None or not prefs.ray_cluster.strip():
        return None, None
    return prefs.ray_cluster.strip(), prefs.ray_threads


def report_check(check: DetectorCheck, report) -> set:
    if check.error is not None:
        report({'ERROR'}, f"Check Detector: {check.error}")
        return {'CANCELLED'}
    save_check(detector_home(), check.result, extension_version(), check.ray or "")
    report({'INFO'}, f"Check Detector: {check.result.summary()}")
    return {'FINISHED'}


def running():
    """Set Up Detector's or Check Detector's run in progress, or None."""
    return _PreferencesRun.current


def why_busy() -> str | None:
    if _PreferencesRun.current is not None:
        return "Set Up Detector or Check Detector is running (Esc or Cancel stops it)"
    return None


class ROADSIGN_OT_setup_detector(TimerOperator, bpy.types.Operator):
    """Create the detector's Python environment in the extension's user folder and install
    PyTorch into it (from the package index, or offline from a wheel folder)"""
    bl_idname = "roadsign.setup_detector"
    bl_label = "Set Up Detector"

    @classmethod
    def poll(cls, context):
        from .detect_embed import ModalRun

        why = why_busy()
        if why is None and ModalRun.current is not None:
            # A new environment replaces the one the running job's detector runs from.
            why = "Detect & Embed is running: set up the detector when it has finished"
        if why is not None:
            cls.poll_message_set(why)
        return why is None

    def _setup(self, context) -> EnvSetup:
        """The setup, started; a SetupError (InputError) before anything is written."""
        prefs = addon_preferences(context)
        base = bpy.path.abspath(prefs.base_python) if prefs and prefs.base_python else sys.executable
        wheels = bpy.path.abspath(prefs.wheel_folder) if prefs and prefs.wheel_folder else None
        choice = SetupChoice(detector_home(), base, prefs.setup_device.lower() if prefs else "cpu", wheels,
                             bundled_wheels(), online=bpy.app.online_access, extension_version=extension_version(),
                             weights=weights_source(PACKAGE_DIR), cluster=bool(prefs and prefs.ray_cluster.strip()))
        setup = EnvSetup(choice)
        setup.start()
        return setup

    def execute(self, context):
        """Blocking (background mode, scripts)."""
        try:
            setup = self._setup(context)
        except InputError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        state = setup.wait(on_event=lambda e: print(f"roadsign setup: {e.text}") if e.kind == "step" else None)
        self.report({'INFO'} if state == "done" else {'ERROR'}, setup.message)
        return {'FINISHED'} if state == "done" else {'CANCELLED'}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            setup = self._setup(context)
        except InputError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        return self.run_modal(context, SetupRun(context, setup, self.report))


class ROADSIGN_OT_check_detector(TimerOperator, bpy.types.Operator):
    """Start the detector, show its handshake (device, model, classes) and time one tile"""
    bl_idname = "roadsign.check_detector"
    bl_label = "Check Detector"

    @classmethod
    def poll(cls, context):
        why = why_busy()
        if why is None and active_detector(context).problem is not None:
            why = active_detector(context).problem
        if why is not None:
            cls.poll_message_set(why)
        return why is None

    def _check(self, context) -> DetectorCheck:
        detector = active_detector(context)
        job = getattr(context.scene, "roadsign_job", None) if context.scene else None
        tile = job.tile if job is not None else 1024
        device = job.device if job is not None else "auto"
        ray, threads = cluster_preferences(context)
        return DetectorCheck(detector.python, detector.checkpoint, device, tile, ray, threads)

    def execute(self, context):
        check = self._check(context)
        while not check.step(0.5):
            pass
        return report_check(check, self.report)

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        return self.run_modal(context, CheckRun(context, self._check(context), self.report))


class ROADSIGN_OT_cancel_detector_setup(bpy.types.Operator):
    """Stop Set Up Detector or Check Detector; the environment in use stays as it was"""
    bl_idname = "roadsign.cancel_detector_setup"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return _PreferencesRun.current is not None

    def execute(self, context):
        _PreferencesRun.current.cancel_requested = True
        return {'FINISHED'}


def draw_detector_settings(prefs, layout, context) -> None:
    """The preferences' Detector box: what is set up, whether it works, and the buttons."""
    home = detector_home()
    status = env_status(home)
    detector = active_detector(context)
    box = layout.box()
    box.label(text="Detector", icon='VIEWZOOM')
    if detector.problem is None:
        where = {"preferences": "Detector Python (set below)", "set up": "the environment Set Up Detector made",
                 "checkout": "the checkout's .venv"}[detector.source]
        box.label(text=f"Uses {where}: {detector.python}", icon='CHECKMARK')
    else:
        box.label(text=detector.problem, icon='ERROR')
    box.label(text=f"Environment: {status.message}", icon='CHECKMARK' if status.ready else 'INFO')
    checked = (last_check(home, detector.python, detector.checkpoint, extension_version(),
                          cluster_preferences(context)[0] or "")
               if detector.problem is None else None)
    if checked is not None:
        box.label(text=f"Checked {checked.get('checked', '')}: {checked.get('summary', '')}", icon='CHECKMARK')
    elif detector.problem is None:
        box.label(text="Not checked with these weights and this version yet: press Check Detector", icon='QUESTION')
    running = _PreferencesRun.current
    if running is not None:
        row = box.row()
        row.label(text=getattr(running, "status", "Check Detector running"), icon='TIME')
        row.operator(ROADSIGN_OT_cancel_detector_setup.bl_idname, icon='CANCEL')
    column = box.column()
    column.use_property_split = True
    column.prop(prefs, "setup_device")
    column.prop(prefs, "base_python")
    column.prop(prefs, "wheel_folder")
    row = box.row()
    row.operator(ROADSIGN_OT_setup_detector.bl_idname, icon='IMPORT')
    row.operator(ROADSIGN_OT_check_detector.bl_idname, icon='PLAY')
    box.label(text=f"Setup log: {home / 'setup.log'}")


classes = (ROADSIGN_OT_setup_detector, ROADSIGN_OT_check_detector, ROADSIGN_OT_cancel_detector_setup)
