"""Localisation's ground cells (``core.ground_cells``) as Ray tasks, one task a cell.

The poses and the localisation settings (the ground with its tile index among them) go into the
object store once and every task reads them from there; a task gets only its own cell's
detections and reads its photos from the same path as the driver. Results come back as tasks
finish and ``locate_by_cells`` gathers them in cell order, so the inventory is the one of a
single process. A cancel (Ctrl-C, or the progress callback as a cell finishes) cancels the tasks
not yet done.
"""

from __future__ import annotations

from .ray_cluster import import_ray


def _locate_cell(poses, photos_dir, detections, settings):
    from .core.localize import locate_signs

    return locate_signs(poses, photos_dir, detections, settings)


def locate_cells_on_ray(poses, photos_dir, parts, settings):
    """``(index, Inventory)`` of each part, located as Ray tasks of the connected cluster, in the
    order they finish (``core.ground_cells.locate_by_cells``' ``locate_cells``)."""
    ray = import_ray()
    task = ray.remote(num_cpus=1)(_locate_cell)
    poses_ref, settings_ref = ray.put(poses), ray.put(settings)
    pending = {task.remote(poses_ref, str(photos_dir), part, settings_ref): k for k, part in enumerate(parts)}
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                index = pending.pop(ref)
                try:
                    part = ray.get(ref)
                except ray.exceptions.RayTaskError as e:
                    raise e.as_instanceof_cause() from None   # the task's own error, an InputError as such
                yield index, part
    finally:
        for ref in pending:   # cancelled or failed: the rest is not wanted
            ray.cancel(ref, force=True)
