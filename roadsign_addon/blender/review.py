"""Reviewing placed signs by hand: the sign list, the photo crops, the review buttons, the
hand-edit marker and the export buttons (3D View > Sidebar > Road Signs > Review Signs).

What a review leaves on a placed sign (placement's properties are described in ``placement``):

- ``roadsign_reviewed``: accepted by the reviewer; accepting also moves the localisation's
  ``quality`` flags to ``quality_before_review`` and may lock the sign (``roadsign_locked``);
- ``roadsign_edited``: its matrix is not the one placement gave it (moved, turned or scaled by
  hand, snapped upright or re-fitted); kept up to date by a depsgraph handler;
- a swapped template (``template`` differs from ``roadsign_placed_template``).

Rejecting deletes the sign and remembers it in ``scene["roadsign_rejections"]`` just as placement
remembers a sign deleted by hand, so a re-run does not bring it back. Every change here is one
operator, one undo step. A re-run of placement keeps edited, swapped and locked signs as they are;
an accepted sign that is not locked is updated by a re-run like any untouched one.

The photo crops are ``bpy.data`` images with no users (so never saved in the .blend), one per
slot, reused from sign to sign.
"""

from __future__ import annotations

import os
import re
from fnmatch import translate
from pathlib import Path

import bpy
import numpy as np
from bpy.app.handlers import persistent
from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper

from ..core import templates as catalogue
from ..core.errors import InputError
from ..core.reconcile import PlacedSign
from ..core.sign_transform import hand_edits, sign_from_matrix, sign_matrices
from . import placement
from .placement import (ID_KEY, LOCKED_KEY, PART_KEY, PLACED_CENTER_KEY, PLACED_CLASS_KEY, PLACED_KEY,
                        PLACED_MATRIX_KEY, PLACED_TEMPLATE_KEY, POLE_EXTENSION, REJECTIONS_KEY)

REVIEWED_KEY = "roadsign_reviewed"
EDITED_KEY = "roadsign_edited"
QUALITY_BEFORE_KEY = "quality_before_review"
INDEX_PROPERTY = "roadsign_review_index"
CROP_IMAGE = "Road sign crop {}"
CROP_OF_KEY = "roadsign_crop_of"
CROP_PHOTO_KEY = "roadsign_crop_photo"
MAX_CROPS = 6
# The lowest surface within this far above the plate still counts as ground below it (the
# city mesh's melted copy of the sign wraps the plate).
GROUND_SEARCH_ABOVE_M = 1.0
MAX_RAY_HITS = 64

# Cache key generation for the sign list: bumped whenever signs were (re)written.
_generation = 0
# The last crop problem per sign id, shown in the panel instead of the crops.
_crop_messages: dict[str, str] = {}


def bump() -> None:
    """Tell the sign list its cached table is out of date."""
    global _generation
    _generation += 1


# --- which object is a sign ---

def is_sign(obj) -> bool:
    return obj is not None and obj.library is None and ID_KEY in obj and PLACED_MATRIX_KEY in obj


def active_sign(context):
    """The active object when it is a placed sign, else None."""
    obj = getattr(context, "active_object", None)
    return obj if is_sign(obj) else None


def _placed_matrix(obj) -> np.ndarray | None:
    value = obj.get(PLACED_MATRIX_KEY)
    values = value.to_list() if hasattr(value, "to_list") else value
    try:
        M = np.array(values, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        return None
    return M if np.isfinite(M).all() else None


def mark_hand_edit(obj) -> bool:
    """Set ``roadsign_edited`` to whether ``obj`` now stands elsewhere than placement put it
    (moved, turned or scaled; ``sign_transform.hand_edits``); returns the flag. Writes only on a
    change (ID properties send no depsgraph update, so the handler cannot loop on it)."""
    placed = _placed_matrix(obj)
    if placed is None:
        return bool(obj.get(EDITED_KEY, False))
    moved, scaled = hand_edits(placement.world_matrix(obj), placed)
    edited = moved or scaled
    if bool(obj.get(EDITED_KEY, False)) != edited:
        obj[EDITED_KEY] = edited
    return edited


@persistent
def _on_depsgraph_update(scene, depsgraph) -> None:
    """Mark signs the user moved. Only the objects this update touched are looked at."""
    for update in depsgraph.updates:
        obj = update.id
        if not isinstance(obj, bpy.types.Object):
            continue
        obj = obj.original
        if not is_sign(obj):
            continue
        if update.is_updated_transform:
            placed = _placed_matrix(obj)
            if placed is not None and not mark_hand_edit(obj):
                bump()  # back at its placed matrix: placement (re)wrote it, its values may be new
        else:
            bump()


@persistent
def _on_load(_) -> None:
    bump()
    _crop_messages.clear()


def register_handlers() -> None:
    """The hand-edit handler, the file-load handler and the Scene property holding the sign
    list's active row; call after registering ``classes``."""
    bpy.types.Scene.roadsign_review_index = IntProperty(
        name="Sign", default=-1, options={'SKIP_SAVE'}, update=_on_row_selected,
        description="The sign selected in the review list")
    for handlers, function in ((bpy.app.handlers.depsgraph_update_post, _on_depsgraph_update),
                               (bpy.app.handlers.load_post, _on_load)):
        if function not in handlers:
            handlers.append(function)


def unregister_handlers() -> None:
    for handlers, function in ((bpy.app.handlers.depsgraph_update_post, _on_depsgraph_update),
                               (bpy.app.handlers.load_post, _on_load)):
        while function in handlers:
            handlers.remove(function)
    if hasattr(bpy.types.Scene, INDEX_PROPERTY):
        del bpy.types.Scene.roadsign_review_index


# --- selecting a row ---

def _on_row_selected(scene, context) -> None:
    index = getattr(scene, INDEX_PROPERTY)
    if not 0 <= index < len(scene.objects):
        return
    obj = scene.objects[index]
    if not is_sign(obj):
        return
    select_sign(context, obj)
    try:
        show_crops(scene, obj)
    except InputError as error:
        _crop_messages[str(obj[ID_KEY])] = str(error)


def select_sign(context, obj) -> None:
    """Make ``obj`` the only selected object and the active one, and frame it in a 3D view
    (the one the panel is in, else the first there is; none in background mode)."""
    view_layer = context.view_layer
    for other in view_layer.objects.selected:
        other.select_set(False)
    if obj.name not in view_layer.objects:
        view_layer.update()  # objects added by a script since the view layer last synced
    if obj.name in view_layer.objects:
        obj.select_set(True)
        view_layer.objects.active = obj
    area = context.area if context.area is not None and context.area.type == 'VIEW_3D' else None
    window = context.window
    if area is None and context.window_manager is not None:
        for window in context.window_manager.windows:
            area = next((a for a in window.screen.areas if a.type == 'VIEW_3D'), None)
            if area is not None:
                break
    if area is None or window is None:
        return
    region = next((r for r in area.regions if r.type == 'WINDOW'), None)
    with context.temp_override(window=window, area=area, region=region):
        bpy.ops.view3d.view_selected()


# --- the sign list ---

_CLASS_CODES = {c: k for k, c in enumerate(catalogue.SIGN_CLASSES)}
_table_cache: dict = {}


def _sign_table(scene, objects) -> dict:
    """One row per object of ``objects`` (the list's items, in their order): whether it is a
    sign, class code (-1: none), score, number of quality flags, low support, name. Recomputed
    only when signs were written since (see ``bump``) or objects were added or removed."""
    key = (scene.as_pointer(), len(objects), _generation)
    if _table_cache.get("key") == key:
        return _table_cache["table"]
    n = len(objects)
    sign = np.zeros(n, bool)
    code = np.full(n, -1, np.int64)
    score = np.zeros(n)
    flags = np.zeros(n, np.int64)
    low = np.zeros(n, bool)
    names = []
    for k, obj in enumerate(objects):
        names.append(obj.name)
        if ID_KEY not in obj:
            continue
        sign[k] = True
        code[k] = _CLASS_CODES.get(obj.get("class"), -1)
        value = obj.get("score", 0.0)
        score[k] = value if isinstance(value, (int, float)) else 0.0
        quality = obj.get("quality", ())
        flags[k] = len(quality)
        low[k] = "low_support" in quality
    table = {"sign": sign, "class": code, "score": score, "flags": flags, "low": low,
             "names": names, "name_filter": {}}
    _table_cache.update(key=key, table=table)
    return table


def _name_matches(table, pattern: str) -> np.ndarray:
    done = table["name_filter"]
    if pattern not in done:
        rx = re.compile(translate(f"*{pattern}*"), re.IGNORECASE)
        done[pattern] = np.fromiter((rx.match(n) is not None for n in table["names"]), bool,
                                    count=len(table["names"]))
    return done[pattern]


def list_order(table, sort_by: str, descending: bool) -> np.ndarray:
    """Item indices in display order. ``QUALITY``: the most doubtful first (low support, then
    more quality flags, then lower score); ``SCORE``: lowest score first; ``NAME``: by name."""
    if sort_by == 'SCORE':
        order = np.argsort(table["score"], kind="stable")
    elif sort_by == 'NAME':
        order = np.argsort(np.array(table["names"], dtype=object), kind="stable")
    else:
        order = np.lexsort((table["score"], -table["flags"], ~table["low"]))
    return order[::-1] if descending else order


def _marker_icon(obj) -> str:
    if obj.get(LOCKED_KEY):
        return 'LOCKED'
    if obj.get(EDITED_KEY) or obj.get("template") != obj.get(PLACED_TEMPLATE_KEY):
        return 'GREASEPENCIL'
    if obj.get(REVIEWED_KEY):
        return 'CHECKMARK'
    if "low_support" in obj.get("quality", ()):
        return 'ERROR'
    return 'DOT'


class ROADSIGN_UL_signs(bpy.types.UIList):
    """The placed signs of the scene: name, class, size, score, quality flags; the icon marks
    locked, edited or swapped, accepted, and low support signs"""

    sort_by: EnumProperty(name="Sort", default='QUALITY', items=(
        ('QUALITY', "Quality", "The most doubtful signs first: low support, more quality flags, lower score"),
        ('SCORE', "Score", "Lowest detection score first"),
        ('NAME', "Name", "By object name")))
    descending: BoolProperty(name="Reverse", default=False, description="Reverse the order")
    sign_class: EnumProperty(name="Class", default='ALL', items=(
        ('ALL', "All Classes", "Signs of every class"),
        *((c, c.capitalize(), f"Only {c} signs") for c in catalogue.SIGN_CLASSES)))

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        if ID_KEY not in item:
            layout.label(text=item.name)
            return
        row = layout.row(align=True)
        row.label(text=item.name, icon=_marker_icon(item))
        row.label(text=str(item.get("class", "?")))
        size = item.get("size_m")
        row.label(text=f"{size:.2f} m" if isinstance(size, (int, float)) else "?")
        score = item.get("score")
        row.label(text=f"{score:.2f}" if isinstance(score, (int, float)) else "?")
        row.label(text=" ".join(str(q) for q in item.get("quality", ())) or "-")

    def draw_filter(self, context, layout):
        row = layout.row(align=True)
        row.prop(self, "filter_name", text="")
        row.prop(self, "sign_class", text="")
        row = layout.row(align=True)
        row.prop(self, "sort_by", expand=True)
        row.prop(self, "descending", text="", icon='SORT_DESC' if self.descending else 'SORT_ASC')

    def filter_items(self, context, data, propname):
        objects = getattr(data, propname)
        table = _sign_table(data, objects)
        shown = table["sign"].copy()
        if self.sign_class != 'ALL':
            shown &= table["class"] == _CLASS_CODES[self.sign_class]
        if self.filter_name:
            match = _name_matches(table, self.filter_name)
            shown &= ~match if self.use_filter_invert else match
        flags = np.where(shown, self.bitflag_filter_item, 0).astype(np.int64)
        order = list_order(table, self.sort_by, self.descending)
        new_order = np.empty(len(order), np.int64)
        new_order[order] = np.arange(len(order))
        return flags.tolist(), new_order.tolist()


# --- accept, reject ---

def accept_sign(obj, lock: bool = False) -> None:
    """Accept a sign as it stands: its quality flags are cleared (kept in
    ``quality_before_review``), it is marked reviewed, and locked when ``lock``."""
    quality = [str(q) for q in obj.get("quality", ())]
    if quality or QUALITY_BEFORE_KEY not in obj:
        obj[QUALITY_BEFORE_KEY] = quality
    obj["quality"] = []
    obj[REVIEWED_KEY] = True
    if lock:
        obj[LOCKED_KEY] = True
    bump()


def reject_sign(scene, obj) -> bool:
    """Delete a placed sign (and its pole extension) and remember it as rejected, so placement
    does not bring it back; returns False when a copy of it (same ``roadsign_id``, made by the
    user) stays in the scene: that copy then stands for the sign and nothing is remembered."""
    sign_id = str(obj[ID_KEY])
    copies = [o for o in scene.objects if o != obj and o.get(ID_KEY) == sign_id]
    register = placement.remembered_signs(scene, PLACED_KEY)        # both checked before any change
    rejections = placement.remembered_signs(scene, REJECTIONS_KEY)
    entry = next((r for r in register if r.id == sign_id), None)
    if entry is not None:
        sign_class, position = entry.sign_class, entry.placed_position
    else:
        error = lambda message: placement.object_error(obj, PLACED_CENTER_KEY, message)  # noqa: E731
        position = placement.numbers_property(error, obj.get(PLACED_CENTER_KEY), 3)
        sign_class = placement.text_property(lambda m: placement.object_error(obj, PLACED_CLASS_KEY, m),
                                     obj.get(PLACED_CLASS_KEY))
    extensions = [o for o in obj.children if o.get(PART_KEY) == POLE_EXTENSION]
    bpy.data.batch_remove([obj, *extensions])
    bump()
    _crop_messages.pop(sign_id, None)
    if copies:
        return False
    if all(r.id != sign_id for r in rejections):
        rejections.append(PlacedSign(id=sign_id, sign_class=sign_class, placed_position=position))
    scene[REJECTIONS_KEY] = placement.remembered_property(
        [(r.id, r.sign_class, r.placed_position) for r in rejections])
    scene[PLACED_KEY] = placement.remembered_property(
        [(r.id, r.sign_class, r.placed_position) for r in register if r.id != sign_id])
    return True


# --- swap template ---

def _size_text(t) -> str:
    return f"radius {t.size_m:.2f} m" if t.shape == "circle" else f"{t.size_m:.2f} m"


TEMPLATE_ITEMS = tuple(
    (t.id, f"{t.sign_class.capitalize()} {_size_text(t)}, {t.variant.replace('_', ' ')}",
     f"{t.shape} plate, {_size_text(t)}, artwork {t.variant} ({t.id})")
    for t in catalogue.catalogue())


def _templates_file(obj) -> Path:
    """The templates file the sign's collection is linked from (the shipped one otherwise)."""
    col = obj.instance_collection
    if col is not None and col.library is not None:
        return Path(bpy.path.abspath(col.library.filepath, library=col.library.library)).resolve()
    return Path(catalogue.TEMPLATES_BLEND).resolve()


def swap_template(scene, obj, template_id: str) -> None:
    """Show template ``template_id`` (any class, size or artwork) on ``obj``: its collection
    linked from the same templates file (linked now where it is not yet), the sign's class,
    template, texture and size properties, its class collection and pole extension to match.
    Reconcile then counts the sign as swapped and keeps it."""
    tpl = catalogue.template(template_id)
    path = _templates_file(obj)
    if not path.is_file():
        raise InputError(path, None, "the templates file the sign's template came from is gone")
    with bpy.data.libraries.load(str(path), link=True) as (data_from, _):
        if template_id not in data_from.collections:
            raise InputError(path, f'collection "{template_id}"', "the template is not in this file; rebuild it")
    collection = placement.link_templates(path, {template_id})[template_id]
    length = float(obj.get("pole_length_m", catalogue.MOUNT_HEIGHT_M))
    obj.instance_type = 'COLLECTION'
    obj.instance_collection = collection
    for key, value in (("class", tpl.sign_class), ("template", tpl.id), ("texture", tpl.texture),
                       ("size_m", float(tpl.size_m))):
        obj[key] = value
    home = placement.class_collections(scene)(tpl.sign_class)
    for col in list(obj.users_collection):
        if col != home and col.get(placement.ROLE_KEY) in catalogue.SIGN_CLASSES:
            col.objects.unlink(obj)
    if obj.name not in home.objects:
        home.objects.link(obj)
    _set_pole_length(obj, length)
    bump()


def _set_pole_length(obj, length: float) -> None:
    """The sign's pole reaches ``length`` below its centre (placement's pole extension rule)."""
    extensions = [o for o in obj.children if o.get(PART_KEY) == POLE_EXTENSION]
    home = obj.users_collection[0] if obj.users_collection else bpy.context.scene.collection
    col = obj.instance_collection
    pole = placement.template_pole(col) if col is not None else None
    placement.fit_pole(obj, pole, length, extensions, home)
    obj["pole_length_m"] = float(length)


# --- snap upright, re-fit ---

def _upright(M: np.ndarray) -> np.ndarray:
    """``M`` [4, 4] without tilt or scale: the same centre and yaw, +Z up."""
    pose = sign_from_matrix(M)
    x = M[:3, 0]
    fallback_yaw = np.degrees(np.arctan2(-x[0], x[1]))  # a face turned straight up or down
    return sign_matrices(pose.center, pose.normal, fallback_yaw)[0]


def ground_below(scene, xy, top_z: float, depsgraph=None) -> float | None:
    """The lowest surface of the scene's own mesh objects (the city mesh; not the signs' parts)
    on the vertical line through ``xy`` below ``top_z``, or None where there is none."""
    depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
    x, y = float(xy[0]), float(xy[1])
    lowest = None
    for obj in scene.objects:
        if obj.type != 'MESH' or obj.get(PART_KEY) or not obj.visible_get():
            continue
        M = np.array(obj.matrix_world, dtype=np.float64)
        corners = np.c_[np.array(obj.bound_box, dtype=np.float64), np.ones(8)] @ M.T
        lo, hi = corners[:, :3].min(axis=0), corners[:, :3].max(axis=0)
        if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]) or lo[2] > top_z:
            continue
        inverse = np.linalg.inv(M)
        start = inverse @ [x, y, min(hi[2], top_z) + 1e-3, 1.0]
        direction = inverse[:3, :3] @ [0.0, 0.0, -1.0]
        direction /= np.linalg.norm(direction)
        evaluated = obj.evaluated_get(depsgraph)
        origin = start[:3]
        for _ in range(MAX_RAY_HITS):  # every surface down the line; the ground is the lowest
            hit, location, _, _ = evaluated.ray_cast(origin.tolist(), direction.tolist())
            if not hit:
                break
            z = float((M @ [*location, 1.0])[2])
            lowest = z if lowest is None else min(lowest, z)
            origin = np.array(location) + 1e-4 * direction
    return lowest


def snap_upright(scene, obj) -> float | None:
    """Stand ``obj`` upright (keep its centre and yaw, +Z up, no scale) and, where the scene's
    mesh has ground below it, make its pole reach that ground; returns the ground height or None."""
    from mathutils import Matrix

    M = _upright(placement.world_matrix(obj))
    obj.matrix_world = Matrix(M.tolist())
    centre = M[:3, 3]
    ground = ground_below(scene, centre[:2], centre[2] + GROUND_SEARCH_ABOVE_M)
    if ground is not None and ground < centre[2]:
        _set_pole_length(obj, centre[2] - ground)
    else:
        ground = None
    mark_hand_edit(obj)
    return ground


_pose_cache: dict = {}


def _poses(path: str):
    """The pose file's ``PoseSet``, read once per file version."""
    from ..core.poses import read_poses

    stat = os.stat(path)
    key = (os.path.realpath(path), stat.st_mtime_ns, stat.st_size)
    if _pose_cache.get("key") != key:
        _pose_cache.update(key=key, poses=read_poses(path))
    return _pose_cache["poses"]


def job_path(scene, name: str) -> str:
    """An absolute path from the Detect & Embed settings (``scene.roadsign_job``), "" if unset."""
    job = getattr(scene, "roadsign_job", None)
    value = getattr(job, name, "") if job is not None else ""
    return bpy.path.abspath(value) if value else ""


def _sign_boxes(obj) -> tuple[list[str], np.ndarray]:
    from ..core.refit import sign_boxes

    boxes = obj.get("source_boxes", [])
    return sign_boxes(obj.get("source", []), boxes.to_list() if hasattr(boxes, "to_list") else boxes,
                      f'object "{obj.name}" properties "source" and "source_boxes"')


def refit_placed_sign(scene, obj, pose_file: str):
    """Fit ``obj`` anew to its boxes in the photos (``core.refit``), starting from where it
    stands now; the new transform is written, the pole keeps its foot. Returns the ``Refit``."""
    from mathutils import Matrix

    from ..core.refit import refit_sign
    from .scene_frame import scene_shift

    if not pose_file:
        raise InputError(None, "Detect & Embed settings", "no pose file set: the re-fit needs the cameras "
                         "of the photos the sign was detected in")
    if not os.path.exists(pose_file):
        raise InputError(pose_file, None, "no such pose file")
    poses = _poses(pose_file)
    shift, _ = scene_shift(scene, poses.georef, pose_file, "georeference", "the cameras")
    offset = shift[:3, 3]                               # the pose file's local frame -> the scene's
    photos, boxes = _sign_boxes(obj)
    M = placement.world_matrix(obj)
    pose = sign_from_matrix(M)
    cameras = {c.name: c for c in poses.cameras}
    fit = refit_sign(str(obj.get("class")), cameras, photos, boxes, pose.center - offset, pose.yaw_deg,
                     pose_file=pose_file)
    centre = fit.center + offset
    foot = M[2, 3] - float(obj.get("pole_length_m", catalogue.MOUNT_HEIGHT_M))
    new = sign_matrices(centre, fit.normal)[0]
    obj.matrix_world = Matrix(new.tolist())
    _set_pole_length(obj, max(centre[2] - foot, 0.0))
    obj["size_estimate_m"] = float(fit.size_estimate_m)
    obj["refit_rms_px"] = float(fit.rms_px)
    mark_hand_edit(obj)
    return fit


# --- photo crops ---

def crop_images(sign_id: str) -> list:
    """The crop images currently showing sign ``sign_id``, in slot order."""
    out = []
    for k in range(MAX_CROPS):
        image = bpy.data.images.get(CROP_IMAGE.format(k + 1))
        if image is None or image.get(CROP_OF_KEY) != sign_id:
            break
        out.append(image)
    return out


def show_crops(scene, obj, photos_dir: str | None = None) -> list:
    """Cut the photos ``obj`` was detected in around its boxes (at most ``MAX_CROPS``, the
    largest boxes first) into the crop images, the box outlined; returns the images."""
    from ..core.localize import load_photo
    from ..core.poses import photo_path
    from ..core.sign_crops import CROP_PX, sign_crop

    sign_id = str(obj[ID_KEY])
    _crop_messages.pop(sign_id, None)
    photos_dir = photos_dir if photos_dir is not None else job_path(scene, "photos_dir")
    if not photos_dir:
        raise InputError(None, "Detect & Embed settings", "no photos folder set: the crops are cut from the photos")
    if not os.path.isdir(photos_dir):
        raise InputError(photos_dir, None, "the photos folder does not exist")
    photos, boxes = _sign_boxes(obj)
    order = np.argsort(-(boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), kind="stable")[:MAX_CROPS]
    crops = [(photos[k], sign_crop(load_photo(photo_path(photos_dir, photos[k])), boxes[k])) for k in order]
    images = []
    for k, (photo, crop) in enumerate(crops):
        image = _slot_image(k, CROP_PX)
        rgba = (crop.pixels[::-1].astype(np.float32) / 255.0).ravel()   # Blender: bottom row first
        image.pixels.foreach_set(rgba)
        image.update()
        preview = image.preview_ensure()
        preview.image_size = (CROP_PX, CROP_PX)
        preview.image_pixels_float.foreach_set(rgba)
        image[CROP_OF_KEY] = sign_id
        image[CROP_PHOTO_KEY] = photo
        images.append(image)
    for k in range(len(crops), MAX_CROPS):  # slots this sign does not need
        image = bpy.data.images.get(CROP_IMAGE.format(k + 1))
        if image is not None:
            bpy.data.images.remove(image)
    return images


def _slot_image(k: int, size: int):
    name = CROP_IMAGE.format(k + 1)
    image = bpy.data.images.get(name)
    if image is not None and (image.library is not None or image.source != 'GENERATED'):
        image.name = f"{name} (user's)"  # never overwrite an image of the user's
        image = None
    if image is None:
        image = bpy.data.images.new(name, size, size, alpha=True)
    elif tuple(image.size) != (size, size):
        image.scale(size, size)
    image.use_fake_user = False
    return image


# --- operators ---

class _SignOperator:
    """An operator on the active sign: ``apply(context, obj)`` does the work through one of the
    functions above and returns the report ``(level, message)``; an InputError cancels it."""

    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        if active_sign(context) is None:
            cls.poll_message_set("Select a placed road sign")
            return False
        return True

    def execute(self, context):
        try:
            level, message = self.apply(context, active_sign(context))
        except InputError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        self.report({level}, message)
        return {'FINISHED'}


class ROADSIGN_OT_accept_sign(_SignOperator, bpy.types.Operator):
    """Accept the active sign as it stands: clear its quality flags and mark it reviewed"""

    bl_idname = "roadsign.accept_sign"
    bl_label = "Accept"

    lock: BoolProperty(name="Lock", default=False,
                       description="Also lock the sign, so that no later run of Detect & Embed changes it")

    def apply(self, context, obj):
        accept_sign(obj, self.lock)
        return 'INFO', f'accepted "{obj.name}"' + (" and locked it" if self.lock else "")


class ROADSIGN_OT_reject_sign(_SignOperator, bpy.types.Operator):
    """Delete the active sign and remember it as rejected: later runs do not bring it back"""

    bl_idname = "roadsign.reject_sign"
    bl_label = "Reject"

    def apply(self, context, obj):
        name = obj.name
        if reject_sign(context.scene, obj):
            return 'INFO', f'rejected "{name}"; clear the scene property "{REJECTIONS_KEY}" to forget it'
        return 'WARNING', f'deleted "{name}"; a copy of it stays and now stands for the sign'


class ROADSIGN_OT_swap_template(_SignOperator, bpy.types.Operator):
    """Show another template on the active sign (class, size or artwork); the swap is kept on re-runs"""

    bl_idname = "roadsign.swap_template"
    bl_label = "Swap Template"
    bl_property = "template"

    template: EnumProperty(name="Template", items=TEMPLATE_ITEMS)

    def apply(self, context, obj):
        swap_template(context.scene, obj, self.template)
        return 'INFO', f'"{obj.name}" now shows {self.template}'


class ROADSIGN_OT_snap_upright(_SignOperator, bpy.types.Operator):
    """Stand the active sign upright (same place and heading, no tilt) with its pole on the city mesh below"""

    bl_idname = "roadsign.snap_upright"
    bl_label = "Snap Upright"

    def apply(self, context, obj):
        ground = snap_upright(context.scene, obj)
        if ground is None:
            return 'INFO', f'"{obj.name}" stands upright; no city mesh below it, the pole is unchanged'
        return 'INFO', f'"{obj.name}" stands upright, its pole on the ground at z = {ground:.3f} m'


class ROADSIGN_OT_refit_sign(_SignOperator, bpy.types.Operator):
    """Fit the active sign to its boxes in the photos again, starting from where it stands now
    (nudge it close first); uses the pose file of the Detect & Embed settings"""

    bl_idname = "roadsign.refit_sign"
    bl_label = "Re-fit from Photos"

    @classmethod
    def poll(cls, context):
        if not super().poll(context):
            return False
        if len(active_sign(context).get("source", ())) < 2:
            cls.poll_message_set("The sign was detected in fewer than two photos")
            return False
        return True

    def apply(self, context, obj):
        size = float(obj.get("size_m", 0.0))
        fit = refit_placed_sign(context.scene, obj, job_path(context.scene, "pose_file"))
        message = f'"{obj.name}" re-fitted to {len(fit.views)} photos, box residual {fit.rms_px:.2f} px'
        if abs(fit.size_m - size) > 1e-6:
            return 'WARNING', (f"{message}; the boxes suggest size {fit.size_m:.2f} m (estimate "
                               f"{fit.size_estimate_m:.3f} m): swap the template to change it")
        return 'INFO', message


class ROADSIGN_OT_show_crops(_SignOperator, bpy.types.Operator):
    """Cut the active sign's photo crops (the photos it was detected in, its box outlined)"""

    bl_idname = "roadsign.show_crops"
    bl_label = "Show Photo Crops"
    bl_options = {'REGISTER'}  # the crops are not scene data: nothing to undo

    def apply(self, context, obj):
        try:
            images = show_crops(context.scene, obj)
        except InputError as error:
            _crop_messages[str(obj[ID_KEY])] = str(error)  # shown in the panel too
            raise
        return 'INFO', f"{len(images)} photo crops"


class _ExportInventory(ExportHelper):
    bl_options = {'REGISTER'}

    def execute(self, context):
        from .export_inventory import export_inventory

        try:
            count, georef = export_inventory(context.scene, self.filepath)
        except InputError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        frame = "local frame (the scene has no georeference)" if georef.crs is None else georef.crs
        self.report({'INFO'}, f"{count} signs written to {self.filepath} ({frame})")
        return {'FINISHED'}


class ROADSIGN_OT_export_geojson(_ExportInventory, bpy.types.Operator):
    """Write the placed signs as they stand now (hand edits included) as GeoJSON points in the project CRS"""

    bl_idname = "roadsign.export_geojson"
    bl_label = "Export GeoJSON"
    filename_ext = ".geojson"
    filter_glob: StringProperty(default="*.geojson;*.json", options={'HIDDEN'})


class ROADSIGN_OT_export_csv(_ExportInventory, bpy.types.Operator):
    """Write the placed signs as they stand now (hand edits included) as CSV in the project CRS"""

    bl_idname = "roadsign.export_csv"
    bl_label = "Export CSV"
    filename_ext = ".csv"
    filter_glob: StringProperty(default="*.csv", options={'HIDDEN'})


# --- the panel ---

class ROADSIGN_PT_review(bpy.types.Panel):
    bl_label = "Review Signs"
    bl_idname = "ROADSIGN_PT_review"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "Road Signs"

    def draw(self, context):
        layout = self.layout
        scene = context.scene
        if not hasattr(scene, INDEX_PROPERTY):
            layout.label(text="The review list is not registered", icon='ERROR')
            return
        layout.template_list(ROADSIGN_UL_signs.__name__, "", scene, "objects", scene, INDEX_PROPERTY, rows=8)
        obj = active_sign(context)
        if obj is None:
            layout.label(text="Select a sign to review it", icon='INFO')
        else:
            self._draw_sign(layout, obj)
        row = layout.row(align=True)
        row.operator(ROADSIGN_OT_export_geojson.bl_idname, icon='EXPORT')
        row.operator(ROADSIGN_OT_export_csv.bl_idname, icon='EXPORT')

    def _draw_sign(self, layout, obj):
        box = layout.box()
        column = box.column(align=True)
        column.label(text=f'{obj.name}: {obj.get("template", "?")}', icon=_marker_icon(obj))
        score, residual = obj.get("score"), obj.get("residual_m")
        if isinstance(score, (int, float)) and isinstance(residual, (int, float)):
            column.label(text=f"score {score:.2f}, {len(obj.get('views', ()))} views, residual {residual * 100:.1f} cm")
        quality = " ".join(str(q) for q in obj.get("quality", ()))
        column.label(text=f"quality: {quality}" if quality else "no quality flags")
        states = [s for s, on in (("reviewed", obj.get(REVIEWED_KEY)), ("edited", obj.get(EDITED_KEY)),
                                  ("locked", obj.get(LOCKED_KEY))) if on]
        if states:
            column.label(text=", ".join(states))
        row = box.row(align=True)
        row.operator(ROADSIGN_OT_accept_sign.bl_idname, icon='CHECKMARK').lock = False
        row.operator(ROADSIGN_OT_accept_sign.bl_idname, text="Accept & Lock", icon='LOCKED').lock = True
        row.operator(ROADSIGN_OT_reject_sign.bl_idname, icon='TRASH')
        box.operator_menu_enum(ROADSIGN_OT_swap_template.bl_idname, "template", icon='FILE_REFRESH')
        row = box.row(align=True)
        row.operator(ROADSIGN_OT_snap_upright.bl_idname, icon='ORIENTATION_GLOBAL')
        row.operator(ROADSIGN_OT_refit_sign.bl_idname, icon='MOD_SHRINKWRAP')
        sign_id = str(obj[ID_KEY])
        images = crop_images(sign_id)
        if sign_id in _crop_messages:
            box.label(text=_crop_messages[sign_id], icon='ERROR')
        if not images:
            box.operator(ROADSIGN_OT_show_crops.bl_idname, icon='IMAGE_DATA')
            return
        grid = box.grid_flow(row_major=True, columns=2, even_columns=True, align=True)
        for image in images:
            cell = grid.column(align=True)
            cell.template_icon(icon_value=image.preview.icon_id if image.preview else 0, scale=6.0)
            cell.label(text=str(image.get(CROP_PHOTO_KEY, "")))


classes = (ROADSIGN_UL_signs, ROADSIGN_OT_accept_sign, ROADSIGN_OT_reject_sign, ROADSIGN_OT_swap_template,
           ROADSIGN_OT_snap_upright, ROADSIGN_OT_refit_sign, ROADSIGN_OT_show_crops,
           ROADSIGN_OT_export_geojson, ROADSIGN_OT_export_csv, ROADSIGN_PT_review)
