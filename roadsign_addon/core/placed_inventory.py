"""The inventory of the signs as they stand in a reviewed scene, for export to GeoJSON and CSV.

A placed sign (see ``blender.placement``) is its world matrix and its custom properties; the
matrix, with every hand edit, says where it is and which way it faces, the properties what it
is. This module turns those plain values into inventory ``Sign``\\ s (local frame, as all of
``Inventory``), so the exported files are the scene, not the run that first placed it.

The review shows in each sign's ``quality`` list after the localisation's own flags:
``reviewed`` (accepted), ``hand_edited`` (moved, turned, snapped or re-fitted by hand),
``swapped`` (its template changed by hand) and ``locked``.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import InputError
from .inventory import Sign
from .sign_transform import sign_from_matrix

REVIEWED, HAND_EDITED, SWAPPED, LOCKED = "reviewed", "hand_edited", "swapped", "locked"


def placed_sign(props: dict, matrix, where: str = "sign", blend=None) -> Sign:
    """The inventory ``Sign`` of a placed sign with custom properties ``props`` (plain values)
    and world ``matrix`` [4, 4] (local frame). ``where`` names it (``object "S0001"``) and
    ``blend`` its file in the InputError for a missing or malformed property."""

    def error(key, message):
        return InputError(blend, f'{where} property "{key}"', message)

    def text(key, default=None):
        value = props.get(key, default)
        if not isinstance(value, str):
            raise error(key, f"expected text, found {value!r}" if key in props else "missing")
        return value

    def number(key, default=None):
        value = props.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise error(key, f"expected a finite number, found {value!r}" if key in props else "missing")
        return float(value)

    def texts(key):
        value = props.get(key, [])
        if isinstance(value, str) or not all(isinstance(v, str) for v in value):
            raise error(key, f"expected a list of text, found {value!r}")
        return list(value)

    M = np.asarray(matrix, dtype=np.float64).reshape(4, 4)
    if not np.isfinite(M).all():
        raise InputError(blend, f"{where} matrix", "not finite")
    pose = sign_from_matrix(M)
    photos = texts("source")
    flat = np.asarray(props.get("source_boxes", [math.nan] * 4 * len(photos)), dtype=np.float64).ravel()
    if flat.size != 4 * len(photos):
        raise error("source_boxes", f"expected 4 numbers for each of the {len(photos)} photos, found {flat.size}")
    source = [{"photo": p, "box": b.tolist()} if np.isfinite(b).all() else {"photo": p}
              for p, b in zip(photos, flat.reshape(-1, 4))]

    quality = texts("quality")
    swapped = props.get("template") != props.get("roadsign_placed_template", props.get("template"))
    for flag, on in ((REVIEWED, props.get("roadsign_reviewed")), (HAND_EDITED, props.get("roadsign_edited")),
                     (SWAPPED, swapped), (LOCKED, props.get("roadsign_locked"))):
        if on and flag not in quality:
            quality.append(flag)
    pole_length = number("pole_length_m")
    return Sign(
        id=text("roadsign_id"), sign_class=text("class"), template=text("template"),
        texture=text("texture", ""), center=pose.center, normal=pose.normal, yaw_deg=pose.yaw_deg,
        size_m=number("size_m"), score=number("score", 0.0), views=texts("views"),
        n_points=int(number("n_points", 0)), residual_m=number("residual_m", 0.0), quality=quality,
        pole_base=pose.center - [0.0, 0.0, pole_length], source=source,
        box_rms_px=number("box_rms_px") if "box_rms_px" in props else None)
