"""Scoring placed signs against the truth: same class within 0.5 m, each true sign found once."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from roadsign_addon.core.georef import Georeference
from training.bench.scoring import match_signs, sign_errors

GEOREF = Georeference("EPSG:32632", np.array([500000.0, 5400000.0, 0.0]))
TRUTH = {"signs": [
    {"class": "warning", "center": [500010.0, 5400020.0, 2.0], "normal": [0.0, -1.0, 0.0], "size_m": 0.9,
     "variant": "curve", "template": "warning-090-curve"},
    {"class": "mandatory", "center": [500030.0, 5400020.0, 2.0], "normal": [1.0, 0.0, 0.0], "size_m": 0.6,
     "variant": "bicycle", "template": "mandatory-060-bicycle"},
]}


def sign(cls, xyz, normal=(0.0, -1.0, 0.0), size=0.9, template="warning-090-curve"):
    return SimpleNamespace(sign_class=cls, center=np.array(xyz, float), normal=np.array(normal, float),
                           size_m=size, template=template, texture=template.split("-")[-1])


def test_nearest_estimate_of_the_same_class_wins_and_a_second_one_is_a_false_positive():
    signs = [sign("warning", [10.3, 20.0, 2.0]),                    # 30 cm off sign 0
             sign("warning", [10.1, 20.0, 2.0], normal=(np.sin(0.1), -np.cos(0.1), 0.0)),  # 10 cm: wins
             sign("warning", [30.0, 20.0, 2.0]),                    # at sign 1 but the wrong class
             sign("mandatory", [30.0, 20.6, 2.0], template="mandatory-060-bicycle", size=0.6)]  # 60 cm: too far
    assert match_signs(signs, TRUTH, GEOREF) == [(1, 0, pytest.approx(0.1))]
    e = sign_errors(signs, TRUTH, GEOREF)
    assert e["recall"] == 0.5 and e["precision"] == 0.25 and e["missed"] == [1]
    assert e["centre_error_cm"]["median"] == pytest.approx(10.0)
    assert e["orientation_error_deg"]["median"] == pytest.approx(np.degrees(0.1))
    assert e["template_accuracy"] == 1.0
    # Recall counts over the signs a method could find.
    assert sign_errors(signs, TRUTH, GEOREF, findable=[0])["recall"] == 1.0


def test_nothing_placed_is_no_recall_and_no_precision():
    e = sign_errors([], TRUTH, GEOREF)
    assert e["recall"] == 0.0 and e["precision"] is None and e["missed"] == [0, 1]
