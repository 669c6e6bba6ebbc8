"""Detect & Embed in Blender on the rendered ci scene: the real worker, localisation and placement.

The detector is ``tests.truth_detector`` (the scene's true boxes, through the real worker
process). Without Blender's event loop the modal operator is driven through ``ModalRun.handle``
with the events Blender would send (timer ticks, Esc); ``bpy.ops.roadsign.detect_embed`` runs
the execute path that background mode uses.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import time

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from roadsign_addon.blender import detect_embed  # noqa: E402
from roadsign_addon.blender.detect_embed import ModalRun, job_from_settings  # noqa: E402
from roadsign_addon.core import templates as catalogue  # noqa: E402
from roadsign_addon.core.sign_transform import sign_matrix  # noqa: E402
from tests.detector_pythons import python_without_torch  # noqa: E402
from tests.registered_addon import registered_addon  # noqa: E402
from tests.truth_detector import save_truth_checkpoint  # noqa: E402

if not catalogue.TEMPLATES_BLEND.is_file():
    pytest.skip("templates.blend has not been built", allow_module_level=True)


@pytest.fixture(scope="module")
def files(tmp_path_factory, ci_scene):
    tmp = tmp_path_factory.mktemp("embed")
    save_truth_checkpoint(ci_scene, tmp / "truth.pt")
    save_truth_checkpoint(ci_scene, tmp / "truth-slow.pt", seconds_per_tile=0.1)
    (tmp / "not-a-checkpoint.pt").write_bytes(b"PK\x03\x04 not torch")
    return tmp


class Reports(list):
    def __call__(self, kinds, message):
        self.append((set(kinds), message))


def the_ci_job(ci_scene):
    """The current scene, its Detect & Embed settings pointing at the ci scene's files."""
    scene = bpy.context.scene
    job = scene.roadsign_job
    job.photos_dir, job.pose_file, job.tiles_dir = (str(ci_scene / "photos"), str(ci_scene / "cameras.xml"),
                                                    str(ci_scene / "mesh"))
    return scene


@pytest.fixture
def scene(ci_scene):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with registered_addon():
        scene = the_ci_job(ci_scene)
        user = bpy.data.objects.new("user's empty", None)
        scene.collection.objects.link(user)
        user["note"] = "mine"
        yield scene


def snapshot(local_only: bool = False) -> dict:
    """Everything a run may change: objects, collections, libraries, custom properties
    (``local_only``: not the data linked from libraries)."""
    def props(idb):
        return {k: (v.to_dict() if hasattr(v, "to_dict") else v.to_list() if hasattr(v, "to_list") else v)
                for k, v in idb.items() if k != "roadsign_job"}

    return {"objects": sorted((o.name, o.type, tuple(np.round(np.array(o.matrix_world), 9).ravel()),
                               o.instance_collection.name if o.instance_collection else None,
                               json.dumps(props(o), sort_keys=True, default=str)) for o in bpy.data.objects
                              if not (local_only and o.library)),
            "collections": sorted((c.name, tuple(sorted(o.name for o in c.objects)),
                                   tuple(sorted(k.name for k in c.children))) for c in bpy.data.collections
                                  if not (local_only and c.library)),
            "libraries": sorted(lib.filepath for lib in bpy.data.libraries),
            "scene": json.dumps(props(bpy.context.scene), sort_keys=True, default=str)}


def modal_run(scene, checkpoint, reports):
    job = job_from_settings(scene.roadsign_job, sys.executable, str(checkpoint))
    return ModalRun(bpy.context, job, reports)


def tick_until(run, condition, limit=3000):
    """Timer events as Blender sends them, until the run ends or ``condition(job)``."""
    for _ in range(limit):
        time.sleep(0.01)
        result = run.handle(bpy.context, 'TIMER')
        if result != {'PASS_THROUGH'} or condition(run.job):
            return result
    raise AssertionError(f"still at {run.job.fraction:.2f} {run.job.message}")


@pytest.fixture(scope="module")
def embedded(files, ci_scene, tmp_path_factory):
    """One modal run to the end on the ci scene, saved: (job, reports, saved .blend)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    with registered_addon():
        scene = the_ci_job(ci_scene)
        reports = Reports()
        run = modal_run(scene, files / "truth.pt", reports)
        assert run.handle(bpy.context, 'MOUSEMOVE') == {'PASS_THROUGH'}
        result = tick_until(run, lambda job: False)
        saved = tmp_path_factory.mktemp("saved") / "city.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(saved))
        placed = {o["inventory_id"]: np.array(o.matrix_world) for o in scene.objects if "roadsign_id" in o}
    return result, run.job, reports, saved, placed


def test_the_modal_run_places_every_located_sign_at_its_inventory_matrix(embedded, ci_scene):
    result, job, reports, _, placed = embedded
    assert result == {'FINISHED'}
    assert reports == [({'INFO'}, "Road signs: 8 added, 0 updated, 0 kept, 0 rejected, 0 stale")]
    assert sorted(placed) == sorted(s.id for s in job.inventory.signs) and len(placed) == 8
    for sign in job.inventory.signs:
        want = sign_matrix(sign)
        np.testing.assert_allclose(placed[sign.id][:3, 3], want[:3, 3], atol=1e-3)
        np.testing.assert_allclose(placed[sign.id][:3, :3], want[:3, :3], atol=1e-6)
    # and they are the scene's signs: each within 30 cm of a true sign of its class
    truth = json.loads((ci_scene / "ground_truth.json").read_text())
    for sign in job.inventory.signs:
        gaps = [np.linalg.norm(job.poses.georef.to_crs(sign.center) - np.array(t["center"]))
                for t in truth["signs"] if t["class"] == sign.sign_class]
        assert min(gaps) < 0.3, (sign.id, min(gaps))


def test_saved_and_reopened_the_links_and_properties_are_intact(embedded):
    _, job, _, saved, placed = embedded
    bpy.ops.wm.open_mainfile(filepath=str(saved))
    assert [lib.filepath for lib in bpy.data.libraries] == [bpy.path.relpath(str(catalogue.TEMPLATES_BLEND))]
    signs = {o["inventory_id"]: o for o in bpy.context.scene.objects if "roadsign_id" in o}
    assert sorted(signs) == sorted(placed)
    for sign in job.inventory.signs:
        obj = signs[sign.id]
        assert obj.instance_collection.library is bpy.data.libraries[0]
        assert obj.instance_collection.name == sign.template == obj["template"]
        assert obj["class"] == sign.sign_class and abs(obj["score"] - sign.score) < 1e-6
        assert list(obj["views"]) == list(sign.views)
        np.testing.assert_allclose(np.array(obj.matrix_world), placed[sign.id], atol=1e-6)


def test_esc_mid_detection_stops_the_worker_and_leaves_the_scene_unchanged(scene, files):
    before, reports = snapshot(), Reports()
    run = modal_run(scene, files / "truth-slow.pt", reports)
    tick_until(run, lambda job: job.fraction > 0.2)   # a few photos detected
    worker = run.job.worker
    assert run.handle(bpy.context, 'ESC', 'PRESS') == {'CANCELLED'}
    assert worker._proc.poll() is not None
    assert reports == [({'INFO'}, "Detect & Embed cancelled; the scene is unchanged")]
    assert snapshot() == before


def test_a_killed_worker_is_one_error_and_the_scene_is_unchanged(scene, files):
    before, reports = snapshot(), Reports()
    run = modal_run(scene, files / "truth-slow.pt", reports)
    tick_until(run, lambda job: job.fraction > 0.2)
    os.kill(run.job.worker.pid, signal.SIGKILL)
    assert tick_until(run, lambda job: False) == {'CANCELLED'}
    assert len(reports) == 1 and reports[0][0] == {'ERROR'}
    assert "the detector worker stopped in the middle of detecting (exit status -9)" in reports[0][1]
    assert snapshot() == before


def test_an_unexpected_failure_is_one_error_stops_the_worker_and_leaves_the_scene(scene, files, monkeypatch):
    before, reports = snapshot(), Reports()
    run = modal_run(scene, files / "truth-slow.pt", reports)
    tick_until(run, lambda job: job.fraction > 0.2)
    worker = run.job.worker

    def broken(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(run.job, "step", broken)
    assert run.handle(bpy.context, 'TIMER') == {'CANCELLED'}
    assert reports == [({'ERROR'}, "Detect & Embed failed: RuntimeError: disk on fire")]
    assert worker._proc.wait(timeout=30) is not None
    assert snapshot() == before


def test_the_operator_is_one_undo_step(scene, files):
    bpy.ops.ed.undo_push(message="before Detect & Embed")
    before = snapshot(local_only=True)
    result = bpy.ops.roadsign.detect_embed('EXEC_DEFAULT', True, python=sys.executable,
                                           checkpoint=str(files / "truth.pt"))
    assert result == {'FINISHED'}
    assert sum("roadsign_id" in o for o in bpy.context.scene.objects) == 8
    bpy.ops.ed.undo()
    # Linked library data outlives undo (Blender keeps it, unused, and does not save it); the
    # file's own data is back as it was.
    after = snapshot(local_only=True)
    assert {k: v for k, v in after.items() if k != "libraries"} == {k: v for k, v in before.items() if k != "libraries"}


def _unreadable_photo(tmp, ci_scene):
    photos = tmp / "photos-one-broken"
    shutil.copytree(ci_scene / "photos", photos)
    (photos / "012_north.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    return {"photos_dir": str(photos)}, "012_north.jpg: the detector cannot read this photo"


def _absent_photos(tmp, ci_scene):
    photos = tmp / "photos-two-missing"
    shutil.copytree(ci_scene / "photos", photos)
    (photos / "004_north.jpg").unlink()
    (photos / "076_south.jpg").unlink()
    return {"photos_dir": str(photos)}, "2 of 27 photos are not in"


def _tiles_without_metadata(tmp, ci_scene):
    tiles = tmp / "tiles-no-metadata"
    shutil.copytree(ci_scene / "mesh" / "Data", tiles / "Data")
    return {"tiles_dir": str(tiles)}, f"{tiles}: metadata.xml: mesh tiles folder has no metadata.xml"


@pytest.mark.parametrize("case", ["unreadable photo", "absent photos", "no checkpoint", "no torch", "no metadata"])
def test_bad_input_is_one_clear_error_and_the_scene_is_unchanged(scene, files, ci_scene, tmp_path, case):
    python, checkpoint = sys.executable, str(files / "truth.pt")
    settings = {}
    if case == "unreadable photo":
        settings, message = _unreadable_photo(tmp_path, ci_scene)
    elif case == "absent photos":
        settings, message = _absent_photos(tmp_path, ci_scene)
    elif case == "no metadata":
        settings, message = _tiles_without_metadata(tmp_path, ci_scene)
    elif case == "no checkpoint":
        checkpoint = str(files / "not-a-checkpoint.pt")
        message = f"Detector Weights: cannot be loaded: {checkpoint}"
    else:
        python = str(python_without_torch(tmp_path))
        message = f"the detector Python {python} has no torch; set Detector Python in the add-on preferences"
    for key, value in settings.items():
        setattr(scene.roadsign_job, key, value)
    before = snapshot()
    with pytest.raises(RuntimeError) as caught:   # bpy.ops raises what the operator reports as ERROR
        bpy.ops.roadsign.detect_embed(python=python, checkpoint=checkpoint)
    assert message in str(caught.value)
    assert str(caught.value).count("Error: ") == 1
    assert snapshot() == before


def test_the_panel_and_its_settings_are_registered(scene):
    assert "ROADSIGN_PT_detect_embed" in dir(bpy.types)
    job = scene.roadsign_job
    assert (job.score_threshold, job.tile, job.device, job.method, job.min_points) == (0.5, 1024, 'auto', 'refined', 12)
    settings = job_from_settings(job, "py", "ckpt").settings
    assert (settings.tile, settings.overlap, settings.score_threshold) == (1024, 128, 0.5)


def test_the_default_checkpoint_is_the_checkout_weights_when_present(tmp_path, monkeypatch):
    import roadsign_addon
    from roadsign_addon.core.worker_client import default_checkpoint

    monkeypatch.setattr(roadsign_addon, "checkout_root", lambda: tmp_path)
    assert default_checkpoint() == ""
    weights = tmp_path / "training" / "weights" / "default.pt"
    weights.parent.mkdir(parents=True)
    weights.write_bytes(b"")
    assert default_checkpoint() == str(weights)
    assert detect_embed.detector_paths(bpy.context, "py", "")[1] == str(weights)
