"""A Cycles picture of the city from one oblique viewpoint: the demo's before / after images.

The view looks down at 40 degrees onto the middle of the signs (or any point), from far enough
that they all fit; the light is a sun and a pale sky, so a city mesh whose materials are plain
image textures (what photogrammetry delivers) reads as it would in the photos.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import bpy
import numpy as np

VIEW_CAMERA = "Road Signs Overview"
VIEW_SUN = "Road Signs Overview Sun"


def frame_points(scene: bpy.types.Scene, points: np.ndarray, elevation_deg: float = 40.0,
                 azimuth_deg: float = 200.0, lens_mm: float = 35.0, margin: float = 1.25):
    """Add (or move) the overview camera so every point ``[N, 3]`` (local frame) is in view;
    it becomes the scene's camera. Returns the camera object."""
    from mathutils import Matrix, Vector

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    target = points.mean(axis=0)
    radius = max(float(np.linalg.norm(points - target, axis=1).max()), 2.0) * margin
    obj = bpy.data.objects.get(VIEW_CAMERA)
    if obj is None:
        obj = bpy.data.objects.new(VIEW_CAMERA, bpy.data.cameras.new(VIEW_CAMERA))
        scene.collection.objects.link(obj)
    obj.data.lens, obj.data.sensor_width, obj.data.sensor_fit = lens_mm, 36.0, 'HORIZONTAL'
    obj.data.clip_start, obj.data.clip_end = 0.1, 10_000.0
    # Distance at which a sphere of the radius fits the narrower field of view.
    r = scene.render
    aspect = r.resolution_y / max(r.resolution_x, 1)
    half_fov = math.atan(0.5 * 36.0 * min(1.0, aspect) / lens_mm)
    distance = radius / math.sin(half_fov)
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    eye = target + distance * np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    rot = Vector((target - eye).tolist()).to_track_quat('-Z', 'Y').to_matrix().to_4x4()
    obj.matrix_world = Matrix.Translation(Vector(eye.tolist())) @ rot
    scene.camera = obj
    return obj


def light_scene(scene: bpy.types.Scene, sun_elevation_deg: float = 50.0, sun_azimuth_deg: float = 150.0) -> None:
    """A sun and a sky colour, unless the scene already has a world and lights of its own."""
    from mathutils import Vector

    if not any(o.type == 'LIGHT' for o in scene.objects):
        sun = bpy.data.objects.new(VIEW_SUN, bpy.data.lights.new(VIEW_SUN, 'SUN'))
        scene.collection.objects.link(sun)
        sun.data.energy = 3.5
        sun.data.angle = math.radians(2.0)
        el, az = math.radians(sun_elevation_deg), math.radians(sun_azimuth_deg)
        towards = Vector((math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)))
        sun.rotation_mode = 'QUATERNION'
        sun.rotation_quaternion = (-towards).to_track_quat('-Z', 'Y')
    if scene.world is None:
        world = bpy.data.worlds.new(VIEW_SUN)   # Blender 5 gives a new world its node tree
        bg = world.node_tree.nodes["Background"]
        bg.inputs["Color"].default_value = (0.62, 0.72, 0.86, 1.0)
        bg.inputs["Strength"].default_value = 0.8
        scene.world = world


def render_png(scene: bpy.types.Scene, path: str | os.PathLike, width: int = 960, height: int = 640,
               samples: int = 24, threads: int = 0) -> Path:
    """Render the scene's camera with Cycles on the CPU into a PNG (written whole or not at all)."""
    path = Path(path)
    r = scene.render
    r.engine = 'CYCLES'
    r.resolution_x, r.resolution_y, r.resolution_percentage = width, height, 100
    if threads:
        r.threads_mode, r.threads = 'FIXED', threads
    c = scene.cycles
    c.device = 'CPU'
    c.samples = samples
    c.use_denoising = True
    c.denoiser = 'OPENIMAGEDENOISE'
    scene.view_settings.view_transform = 'Standard'
    r.image_settings.file_format = 'PNG'
    partial = path.with_name(f".{path.stem}.part-{os.getpid()}.png")
    try:
        bpy.ops.render.render(write_still=False)
        bpy.data.images["Render Result"].save_render(str(partial), scene=scene)
        os.replace(partial, path)
    finally:
        if partial.exists():
            partial.unlink()
    return path
