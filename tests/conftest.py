"""Fixtures shared across test files: the rendered ci scene (cached across runs, rendered once)."""

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def ci_scene() -> Path:
    from training.synth_city import scene

    return scene.synth_scene("ci", 0, progress=False)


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
