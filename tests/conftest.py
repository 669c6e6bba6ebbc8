"""Fixtures shared across test files: the rendered ci scene (cached across runs, rendered once)."""

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def ci_scene() -> Path:
    from training.synth_city import scene

    return scene.synth_scene("ci", 0, progress=False)


@pytest.fixture(scope="session")
def ci_vienna_scene() -> Path:
    """The ci scene's city with its signs in the Vienna Convention's style."""
    from training.synth_city import scene

    return scene.synth_scene("ci", 0, progress=False, style="vienna")


@pytest.fixture(scope="session")
def ci_sign_free_scene() -> Path:
    """The ci scene's city from the same photos with no sign in it."""
    from training.synth_city import scene

    return scene.synth_scene("ci", 0, progress=False, signs=False)


@pytest.fixture(scope="session")
def ci_sign_counts(ci_scene) -> dict[str, int]:
    """Boxes per class in the ci scene's whole-photo COCO file, counted from the file itself."""
    import json

    coco = json.loads((ci_scene / "coco" / "full.json").read_text())
    names = {c["id"]: c["name"] for c in coco["categories"]}
    counts = {name: 0 for name in names.values()}
    for a in coco["annotations"]:
        if not a.get("iscrowd") and not a.get("ignore"):
            counts[names[a["category_id"]]] += 1
    return counts


@pytest.fixture(scope="session", autouse=True)
def _kept_detections_of_the_session(tmp_path_factory):
    """Detect & Embed keeps each photo's detections in the user's cache: a test session keeps them
    in a folder of its own (for fixtures that run the job once for a whole module)..."""
    with pytest.MonkeyPatch.context() as patch:
        _keep_detections_in(patch, tmp_path_factory.mktemp("detections"))
        yield


@pytest.fixture(autouse=True)
def _kept_detections_of_the_test(_kept_detections_of_the_session, tmp_path, monkeypatch):
    """...and each test in its own, so that no test finds the detections of another."""
    _keep_detections_in(monkeypatch, tmp_path / "detections")


def _keep_detections_in(patch, folder) -> None:
    from roadsign_addon.core import detection_store

    patch.setattr(detection_store, "default_folder", lambda: folder)
    try:
        from roadsign_addon.blender import detect_embed
    except ImportError:   # no bpy: nothing runs Detect & Embed
        return
    patch.setattr(detect_embed, "detections_folder", lambda: str(folder))
