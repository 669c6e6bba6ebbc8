"""The extension: its manifest passes Blender's validator, it registers cleanly, its georeference
operator works, and the linux-x64 zip installs into Blender and runs on its bundled wheels.

The install test builds the zip from wheels cached in ``${XDG_CACHE_HOME:-~/.cache}/roadsign/wheels``;
on the first run on a machine that means downloading about 100 MB from PyPI (marked ``registry``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import tomllib
import zipfile
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")

import roadsign_addon  # noqa: E402
from roadsign_addon.blender import extension_build  # noqa: E402
from roadsign_addon.blender.scene_georef import ORIGIN_KEY  # noqa: E402

REPO = Path(__file__).parents[1]
REALDATA = Path(__file__).parents[2] / "shared" / "realdata"
METADATA_XML = """<?xml version="1.0" encoding="utf-8"?>
<ModelMetadata version="1">
  <SRS>EPSG:32632</SRS>
  <SRSOrigin>512345.678,5403712.345,101.125</SRSOrigin>
</ModelMetadata>
"""
METADATA_ORIGIN = [512345.678, 5403712.345, 101.125]


def write_metadata(folder: Path, text: str = METADATA_XML) -> Path:
    path = folder / "metadata.xml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.blender_versions
def test_manifest_passes_blenders_validator():
    output = extension_build.validate_source_manifest()
    assert "Success parsing TOML" in output
    manifest = tomllib.loads((REPO / "blender_manifest.toml").read_text(encoding="utf-8"))
    assert manifest["id"] == "roadsign" and manifest["type"] == "add-on"
    assert manifest["platforms"] == ["linux-x64", "windows-x64", "macos-arm64"]
    # Table form with a reason per permission; the network only for Set Up Detector (pip, and the
    # weights of a zip built without them).
    assert list(manifest["permissions"]) == ["files", "network"]
    assert "Set Up Detector" in manifest["permissions"]["network"]
    assert "/blender/extension_build.py" in manifest["build"]["paths_exclude_pattern"]


def test_staged_manifest_lists_the_wheels_for_the_chosen_platforms():
    source = (REPO / "blender_manifest.toml").read_text(encoding="utf-8")
    wheels = ["./wheels/a-1.0-cp311-cp311-win_amd64.whl", "./wheels/b-2.0-cp37-abi3-win_amd64.whl"]
    staged = tomllib.loads(extension_build.staged_manifest(source, wheels, ["windows-x64"]))
    original = tomllib.loads(source)
    assert staged["wheels"] == wheels
    assert staged["platforms"] == ["windows-x64"]
    assert staged["permissions"] == original["permissions"]
    assert staged["build"] == original["build"]
    with pytest.raises(extension_build.BuildError, match="declares wheels itself"):
        extension_build.staged_manifest(extension_build.staged_manifest(source, wheels, ["windows-x64"]),
                                        wheels, ["windows-x64"])


def fake_wheel(folder: Path, requires: list[str]) -> Path:
    wheel = folder / "fake-1.0-cp311-cp311-win_amd64.whl"
    with zipfile.ZipFile(wheel, "w") as archive:
        archive.writestr("fake-1.0.dist-info/METADATA", "Metadata-Version: 2.1\nName: fake\nVersion: 1.0\n"
                         + "".join(f"Requires-Dist: {r}\n" for r in requires))
    return wheel


def test_wheels_that_exclude_blenders_numpy_are_refused(tmp_path):
    accepted = fake_wheel(tmp_path, ['numpy<2.7,>=1.26.4', 'numpy>=2.1; platform_system == "Darwin"',
                                     'numpy>=3; extra == "test"'])
    extension_build.check_numpy_requirement(accepted, "windows-x64")
    with pytest.raises(extension_build.BuildError, match="requires numpy>=2.1.*ships numpy 1.26.4"):
        extension_build.check_numpy_requirement(accepted, "macos-arm64")
    (tmp_path / "numpy2").mkdir()
    with pytest.raises(extension_build.BuildError, match="ships numpy 1.26.4"):
        extension_build.check_numpy_requirement(fake_wheel(tmp_path / "numpy2", ["numpy>=2.0"]), "linux-x64")


@pytest.fixture
def registered():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    roadsign_addon.register()
    yield bpy.context.scene
    roadsign_addon.unregister()


@pytest.mark.blender_versions
def test_register_and_unregister_twice():
    for _ in range(2):
        roadsign_addon.register()
        assert bpy.ops.roadsign.read_georeference.idname() == "ROADSIGN_OT_read_georeference"
        assert hasattr(bpy.types, "ROADSIGN_PT_georeference")
        roadsign_addon.unregister()
        assert not hasattr(bpy.types, "ROADSIGN_PT_georeference")
        assert not hasattr(bpy.types, "ROADSIGN_OT_read_georeference")


@pytest.mark.blender_versions
def test_the_detector_is_the_preferences_then_the_set_up_environment_then_the_checkout_venv(tmp_path, monkeypatch):
    import addon_utils

    from roadsign_addon.blender import detector_setup
    from roadsign_addon.blender.preferences import ADDON_PACKAGE, addon_preferences
    from roadsign_addon.core import detector_env
    from roadsign_addon.core.worker_client import default_checkpoint

    monkeypatch.setattr(detector_setup, "detector_home", lambda: tmp_path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert ADDON_PACKAGE == "roadsign_addon"
    assert addon_preferences(bpy.context) is None
    addon_utils.enable(ADDON_PACKAGE, default_set=True, handle_error=None)
    try:
        prefs = addon_preferences(bpy.context)
        assert prefs.detector_python == "" and prefs.checkpoint == ""
        venv_python = REPO / ".venv" / "bin" / "python"
        active = detector_setup.active_detector(bpy.context)
        assert (active.python, active.checkpoint, active.problem) == (str(venv_python), default_checkpoint(), None)
        assert active.source == "checkout" and default_checkpoint().endswith("detector/weights/default.pt")
        # An environment Set Up Detector finished comes before the checkout's.
        env = tmp_path / "env-1"
        detector_env.venv_python(env).parent.mkdir(parents=True)
        detector_env.venv_python(env).write_text("")
        (env / detector_env.STAMP_NAME).write_text(json.dumps(
            {"format": detector_env.STAMP_FORMAT, "requirements": list(detector_env.REQUIREMENTS)}))
        (tmp_path / detector_env.CURRENT_NAME).write_text('{"env": "env-1"}')
        active = detector_setup.active_detector(bpy.context)
        assert (active.python, active.source) == (str(detector_env.venv_python(env)), "set up")
        # The preferences' Detector Python and Weights come before both.
        prefs.detector_python, prefs.checkpoint = "/opt/py/bin/python", "/data/w.pt"
        active = detector_setup.active_detector(bpy.context)
        assert (active.python, active.checkpoint, active.source) == ("/opt/py/bin/python", "/data/w.pt", "preferences")
        # A Ray Cluster set in the preferences sends Detect & Embed's photos to that cluster.
        from roadsign_addon.blender import detect_embed
        from roadsign_addon.ray_cluster import ACTOR_THREADS

        assert prefs.ray_cluster == "" and prefs.ray_threads == ACTOR_THREADS
        assert detect_embed.job_for_scene(bpy.context).ray is None
        prefs.ray_cluster, prefs.ray_threads = " 10.0.0.5:6379 ", 8
        job = detect_embed.job_for_scene(bpy.context)
        assert (job.ray, job.ray_threads) == ("10.0.0.5:6379", 8)
    finally:
        addon_utils.disable(ADDON_PACKAGE, default_set=True, handle_error=None)
    assert addon_preferences(bpy.context) is None


def test_read_georeference_operator_stores_the_metadata_origin(registered, tmp_path):
    assert bpy.ops.roadsign.read_georeference(filepath=str(write_metadata(tmp_path))) == {'FINISHED'}
    scene = registered
    assert scene["crs"] == "EPSG:32632"
    assert scene["crs x"] == METADATA_ORIGIN[0] and scene["crs y"] == METADATA_ORIGIN[1]
    assert scene[ORIGIN_KEY].to_list() == METADATA_ORIGIN


def test_read_georeference_operator_reads_a_real_wkt_metadata(registered):
    path = REALDATA / "contextcapture-metadata-wkt.xml"
    if not path.is_file():
        pytest.skip(f"{path} not present")
    assert bpy.ops.roadsign.read_georeference(filepath=str(path)) == {'FINISHED'}
    scene = registered
    assert scene["crs"].lstrip().startswith('PROJCS["LOCAL0 / 3-degree Gauss-Kruger CM 113.36E"')
    assert scene[ORIGIN_KEY].to_list() == [501027.524, 2488718.808, 0.0]


def test_read_georeference_error_is_reported_and_leaves_the_scene(registered, tmp_path):
    scene = registered
    assert bpy.ops.roadsign.read_georeference(filepath=str(write_metadata(tmp_path))) == {'FINISHED'}
    (tmp_path / "broken").mkdir()
    broken = write_metadata(tmp_path / "broken", METADATA_XML.replace("</SRSOrigin>", "</SRSOrigin"))
    # bpy.ops turns an operator's ERROR report into a RuntimeError carrying the message.
    with pytest.raises(RuntimeError, match="metadata.xml"):
        bpy.ops.roadsign.read_georeference(filepath=str(broken))
    assert scene["crs"] == "EPSG:32632" and scene[ORIGIN_KEY].to_list() == METADATA_ORIGIN


# Runs in a Python that sees only bpy and numpy, as Blender's own Python does: OpenCV and SciPy
# can come only from the extension's bundled wheels.
INSTALL_SCRIPT = textwrap.dedent("""
    import json, sys
    import bpy

    zip_path, metadata, out = sys.argv[1:4]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = {"install": sorted(bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True))}
    module = "bl_ext.user_default.roadsign"
    result["enabled"] = module in bpy.context.preferences.addons
    result["detector_python"] = bpy.context.preferences.addons[module].preferences.detector_python
    addon = sys.modules[module]
    result["addon_dir"] = str(addon.ADDON_DIR)
    result["templates"] = None if addon.templates_blend_path() is None else str(addon.templates_blend_path())
    result["operator"] = sorted(bpy.ops.roadsign.read_georeference(filepath=metadata))
    scene = bpy.context.scene
    result["crs"] = scene["crs"]
    result["origin"] = scene["roadsign_origin"].to_list()
    import cv2, numpy, scipy.spatial
    sift = cv2.SIFT_create()
    keypoints = sift.detect(numpy.zeros((64, 64), numpy.uint8), None)
    tree = scipy.spatial.cKDTree(numpy.eye(3))
    result.update(cv2=cv2.__file__, cv2_version=cv2.__version__, contrib=hasattr(cv2, "xfeatures2d"),
                  scipy=scipy.__file__, scipy_version=scipy.__version__, numpy=numpy.__file__,
                  numpy_version=numpy.__version__, nearest=int(tree.query([0.9, 0.1, 0.0])[1]),
                  keypoints=len(keypoints))
    # Installed in a fresh user folder, nothing is set up: Detect & Embed's poll says what to do.
    city = bpy.data.scenes.new("city")
    job = city.roadsign_job
    job.photos_dir, job.pose_file, job.tiles_dir = [sys.argv[6] + p for p in ("/photos", "/cameras.xml", "/mesh")]
    with bpy.context.temp_override(scene=city):
        result["poll"] = bpy.ops.roadsign.detect_embed.poll()
        result["why"] = sys.modules[module + ".blender.detect_embed"].why_it_cannot_start(bpy.context)
    # Detect & Embed from the installed add-on, on the scene's true boxes kept as detections of
    # the weights set in the preferences (the detector itself is the set-up test's).
    python, checkpoint, scene_dir, truth = sys.argv[4:8]
    prefs = bpy.context.preferences.addons[module].preferences
    prefs.detector_python, prefs.checkpoint = python, checkpoint
    detect_embed = sys.modules[module + ".blender.detect_embed"]
    import importlib
    store_module = importlib.import_module(module + ".core.detection_store")
    with bpy.context.temp_override(scene=city):
        planned = detect_embed.job_for_scene(bpy.context)
    store = store_module.DetectionStore(detect_embed.detections_folder(), planned.checkpoint,
                                        planned.settings.worker_options())
    import os
    for name, boxes in json.load(open(truth)).items():
        store.put(store_module.file_key(os.path.join(scene_dir, "photos", name)), name,
                  [{"box": box, "class": cls, "score": 0.9} for cls, box in boxes])
    with bpy.context.temp_override(scene=city):
        result["detect_embed"] = sorted(bpy.ops.roadsign.detect_embed())
    result["placed"] = len([o for o in city.objects if o.get("roadsign_id")])
    with open(out, "w") as f:
        json.dump(result, f)
""")


@pytest.mark.blender_versions
@pytest.mark.slow
@pytest.mark.registry
def test_linux_zip_installs_into_blender_and_runs_on_bundled_wheels(tmp_path, ci_scene):
    from tests.blender_like import blender_like_path
    from tests.truth_detector import save_truth_checkpoint

    templates_in_repo = (REPO / "templates.blend").is_file()
    zips = extension_build.build_extension(tmp_path / "dist", ["linux-x64"], stage_dir=tmp_path / "stage")
    assert [z.name for z in zips] == ["roadsign-0.1.0-linux_x64.zip"]
    with zipfile.ZipFile(zips[0]) as archive:
        names = set(archive.namelist())
    assert {"__init__.py", "blender_manifest.toml", "core/georef.py", "blender/operators.py"} <= names
    # The detector runtime and its default weights ride inside; training does not.
    assert {"detector/worker.py", "detector/model.py", "detector/checkpoint.py", "detector/weights/default.pt"} <= names
    assert not [n for n in names if n.startswith(("training/", "tests/"))]
    assert ("templates.blend" in names) == templates_in_repo
    assert sorted(n for n in names if n.startswith("wheels/")) == [
        "wheels/certifi-2026.10.19.post1-py3-none-any.whl",
        "wheels/opencv_contrib_python_headless-4.11.0.86-cp37-abi3-manylinux_2_17_x86_64.manylinux2014_x86_64.whl",
        "wheels/pyproj-3.7.2-cp311-cp311-manylinux_2_28_x86_64.whl",
        "wheels/scipy-1.17.1-cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl"]
    assert not names & {"blender/extension_build.py", "blender/build_templates.py"}
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]

    user = tmp_path / "blender-user"
    script = tmp_path / "install.py"
    script.write_text(INSTALL_SCRIPT, encoding="utf-8")
    out = tmp_path / "result.json"
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(user), "PYTHONPATH": str(blender_like_path(tmp_path))}
    checkpoint = tmp_path / "truth.pt"
    truth = tmp_path / "truth.json"
    truth.write_text(json.dumps(save_truth_checkpoint(ci_scene, checkpoint)))
    completed = subprocess.run(
        [sys.executable, "-S", str(script), str(zips[0]), str(write_metadata(tmp_path)), str(out),
         sys.executable, str(checkpoint), str(ci_scene), str(truth)],
        env=env, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    result = json.loads(out.read_text())

    extensions = user / "extensions"
    assert result["install"] == ["FINISHED"] and result["enabled"]
    assert result["addon_dir"] == str(extensions / "user_default" / "roadsign")
    # Installed, the add-on is not in a checkout: no venv to default to, nothing set up yet.
    assert result["detector_python"] == ""
    assert not result["poll"] and result["why"].startswith("No detector environment is set up; press Set Up "
                                                           "Detector in the add-on preferences")
    assert result["templates"] == (str(extensions / "user_default" / "roadsign" / "templates.blend")
                                   if templates_in_repo else None)
    assert result["operator"] == ["FINISHED"]
    assert result["crs"] == "EPSG:32632" and result["origin"] == METADATA_ORIGIN
    assert result["detect_embed"] == ["FINISHED"] and result["placed"] == 8

    wheels_site = extensions / ".local" / "lib" / "python3.11" / "site-packages"
    assert Path(result["cv2"]).is_relative_to(wheels_site) and result["cv2_version"] == "4.11.0"
    assert result["contrib"]
    assert Path(result["scipy"]).is_relative_to(wheels_site) and result["scipy_version"] == "1.17.1"
    assert result["nearest"] == 0 and result["keypoints"] == 0
    # numpy is Blender's own, never a bundled copy.
    assert not Path(result["numpy"]).resolve().is_relative_to(wheels_site)
    assert result["numpy_version"] == extension_build.BLENDER_NUMPY
    assert not list(wheels_site.glob("numpy*"))


def test_the_preferences_show_what_is_set_up_and_whether_it_was_checked(tmp_path, monkeypatch):
    import addon_utils

    from roadsign_addon.blender import detector_setup
    from roadsign_addon.blender.preferences import ADDON_PACKAGE, addon_preferences
    from roadsign_addon.core import detector_check, detector_env
    from tests.test_detect_embed import Layout

    def drawn() -> list[str]:
        """The preferences' Detector box as drawn: each call's arguments, one line each."""
        calls = []
        detector_setup.draw_detector_settings(addon_preferences(bpy.context), Layout(calls), bpy.context)
        return [" ".join(str(v) for v in (*c[1][1:], *c[2].values())) if c[0] == "prop" else
                " ".join(str(v) for v in (*c[1], *c[2].values())) for c in calls]

    monkeypatch.setattr(detector_setup, "detector_home", lambda: tmp_path)
    monkeypatch.setattr(detector_setup, "default_detector_python", lambda: "")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable(ADDON_PACKAGE, default_set=True, handle_error=None)
    try:
        nothing = drawn()
        assert "No detector environment is set up; press Set Up Detector in the add-on preferences ERROR" in nothing
        assert "roadsign.setup_detector IMPORT" in nothing and "roadsign.check_detector PLAY" in nothing
        env = tmp_path / "env-1"
        detector_env.venv_python(env).parent.mkdir(parents=True)
        detector_env.venv_python(env).write_text("")
        (env / detector_env.STAMP_NAME).write_text(json.dumps(
            {"format": detector_env.STAMP_FORMAT, "requirements": list(detector_env.REQUIREMENTS), "device": "cpu",
             "versions": {"torch": "2.14.1"}}))
        (tmp_path / detector_env.CURRENT_NAME).write_text('{"env": "env-1"}')
        python = str(detector_env.venv_python(env))
        ready = drawn()
        assert f"Uses the environment Set Up Detector made: {python} CHECKMARK" in ready
        assert "Not checked with these weights and this version yet: press Check Detector QUESTION" in ready
        weights = detector_setup.active_detector(bpy.context).checkpoint
        result = detector_check.CheckResult(python, weights, "cpu", {"kwargs": {"variant": "bl", "depth": 18},
                                            "classes": ["warning"]}, 1024, 2.5, 7.0, 0)
        detector_check.save_check(tmp_path, result, detector_setup.extension_version())
        checked = [line for line in drawn() if line.startswith("Checked ")]
        assert len(checked) == 1 and checked[0].endswith("cpu, bl-18, classes warning; one 1024 px tile in 2.50 s "
                                                         "(started in 7.0 s) CHECKMARK")
    finally:
        addon_utils.disable(ADDON_PACKAGE, default_set=True, handle_error=None)
