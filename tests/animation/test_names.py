"""Expression-name mapping between ARKit, Live Link Face and ICT spellings."""

from __future__ import annotations

import numpy as np
import pytest

from facefit.animation.names import (
    ARKIT_NAMES,
    ICT_NAMES,
    LIVE_LINK_NAMES,
    NameKey,
    name_key,
    name_map,
    to_arkit,
    to_ict,
    to_live_link,
)
from facefit.errors import InvalidInputError


def test_ict_table_matches_the_ict_light_model(shared_data):
    # The table in names.py was written from this file; it must stay identical, in order.
    with np.load(shared_data / "ict_facekit" / "ict_light.npz") as data:
        names = [str(n) for n in data["expression_names"]]
    assert list(ICT_NAMES) == names
    assert len(names) == 53


def test_arkit_tables_have_52_unique_names():
    assert len(ARKIT_NAMES) == len(set(ARKIT_NAMES)) == 52
    assert len(LIVE_LINK_NAMES) == len(set(LIVE_LINK_NAMES)) == 52
    assert LIVE_LINK_NAMES[0] == "EyeBlinkLeft" and LIVE_LINK_NAMES[-1] == "TongueOut"


@pytest.mark.parametrize(("arkit", "ict"), [
    ("eyeBlinkLeft", ("eyeBlink_L",)),
    ("eyeBlinkRight", ("eyeBlink_R",)),
    ("mouthSmileLeft", ("mouthSmile_L",)),
    ("EyeLookInRight", ("eyeLookIn_R",)),          # Live Link spelling
    ("jawLeft", ("jawLeft",)),                     # a direction, not a side
    ("mouthRight", ("mouthRight",)),
    ("jawOpen", ("jawOpen",)),
    ("browInnerUp", ("browInnerUp_L", "browInnerUp_R")),   # ICT splits it by side
    ("CheekPuff", ("cheekPuff_L", "cheekPuff_R")),
    ("tongueOut", ()),                             # ICT has no tongue shape
])
def test_arkit_to_ict(arkit, ict):
    assert to_ict(arkit) == ict


@pytest.mark.parametrize(("ict", "arkit"), [
    ("eyeBlink_L", "eyeBlinkLeft"), ("mouthSmile_R", "mouthSmileRight"),
    ("noseSneer_L", "noseSneerLeft"), ("jawRight", "jawRight"),
    ("browInnerUp_R", "browInnerUp"), ("mouthClose", "mouthClose"),
])
def test_ict_to_arkit(ict, arkit):
    assert to_arkit(ict) == arkit
    assert to_live_link(ict) == arkit[0].upper() + arkit[1:]


def test_every_ict_name_has_an_arkit_name_and_back():
    assert all(to_arkit(n) in ARKIT_NAMES for n in ICT_NAMES)
    covered = {ict for a in ARKIT_NAMES for ict in to_ict(a)}
    assert covered == set(ICT_NAMES)
    assert [a for a in ARKIT_NAMES if not to_ict(a)] == ["tongueOut"]
    assert [to_arkit(n) for n in LIVE_LINK_NAMES] == list(ARKIT_NAMES)


def test_name_key_ignores_case_and_side_spelling():
    expected = NameKey("eyeblink", "L")
    for spelling in ("eyeBlinkLeft", "EyeBlinkLeft", "eyeBlink_L", "eyeblink_l", "EYEBLINKLEFT"):
        assert name_key(spelling) == expected
    assert name_key("mouthLeft") == NameKey("mouthleft", "")
    assert name_key("expression007") == NameKey("expression007", "")
    assert to_arkit("expression007") is None


def test_name_map_identical_names_is_identity():
    names = ["a", "b_L", "b_R", "c"]
    mapping = name_map(names, names)
    assert mapping.is_identity
    assert mapping.unmapped == [] and mapping.missing == []


def test_name_map_split_and_merge():
    # Live Link (unsplit browInnerUp) -> ICT (split): both sides copy the one curve.
    forward = name_map(["BrowInnerUp", "EyeBlinkLeft", "TongueOut"],
                       ["browInnerUp_L", "browInnerUp_R", "eyeBlink_L", "jawOpen"])
    w = np.array([[0.8, 0.3, 0.5]])
    np.testing.assert_array_equal(forward.apply(w), [[0.8, 0.8, 0.3, 0.0]])
    assert forward.unmapped == ["TongueOut"]
    assert forward.missing == ["jawOpen"]
    # ICT (split) -> ARKit (unsplit): the mean of both sides.
    backward = name_map(["browInnerUp_L", "browInnerUp_R"], ["browInnerUp"])
    np.testing.assert_allclose(backward.apply([[0.2, 0.6]]), [[0.4]], rtol=0, atol=1e-15)


def test_name_map_prefers_the_exact_name():
    mapping = name_map(["eyeBlink_L", "eyeBlinkLeft"], ["eyeBlinkLeft"])
    assert mapping.pairs == [("eyeBlinkLeft", "eyeBlinkLeft")]
    assert mapping.unmapped == ["eyeBlink_L"]


def test_name_map_rejects_duplicates():
    with pytest.raises(InvalidInputError, match="duplicate"):
        name_map(["a", "a"], ["a"])
