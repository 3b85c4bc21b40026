"""Grounding: colour terms of known sRGB values, size and room attributes, ambiguity errors."""

from __future__ import annotations

import numpy as np
import pytest

from traj_vln_mj.errors import EpisodeError
from traj_vln_mj.grounding import (
    AmbiguousGroundingError,
    ColourTerm,
    colour_term,
    ground_instruction,
    grounding_record,
    object_attributes,
    srgb_to_lab,
)
from traj_vln_mj.scene import load_scene
from traj_vln_mj.scene.objects import Room, SemanticObject


def test_srgb_to_lab_matches_reference_values():
    # CIELAB (D65) of sRGB white, red and mid grey (published conversions)
    np.testing.assert_allclose(srgb_to_lab((255, 255, 255)), (100.0, 0.0, 0.0), atol=0.01)
    np.testing.assert_allclose(srgb_to_lab((255, 0, 0)), (53.24, 80.09, 67.20), atol=0.02)
    np.testing.assert_allclose(srgb_to_lab((128, 128, 128)), (53.59, 0.0, 0.0), atol=0.02)


@pytest.mark.parametrize(
    ("rgb", "term"),
    [
        ((0, 0, 0), "black"),
        ((255, 255, 255), "white"),
        ((128, 128, 128), "grey"),
        ((192, 192, 192), "grey"),
        ((255, 0, 0), "red"),
        ((128, 0, 0), "red"),  # maroon
        ((0, 128, 0), "green"),
        ((34, 139, 34), "green"),  # forest green
        ((255, 255, 0), "yellow"),
        ((0, 0, 255), "blue"),
        ((0, 0, 128), "blue"),  # navy
        ((70, 130, 180), "blue"),  # steel blue
        ((139, 69, 19), "brown"),  # saddle brown
        ((210, 180, 140), "brown"),  # tan
        ((255, 165, 0), "orange"),
        ((255, 192, 203), "pink"),
        ((255, 105, 180), "pink"),  # hot pink
        ((128, 0, 128), "purple"),
        ((75, 0, 130), "purple"),  # indigo
        ((120, 140, 170), "blue"),  # plain_room's desaturated blue box
        ((170, 120, 110), "red"),  # plain_room's dusty red box
    ],
)
def test_colour_term_of_known_srgb_values(rgb, term):
    assert colour_term(rgb) is ColourTerm(term)


def _box(x, y, extent, color=None, room=None, label="box"):
    return SemanticObject(label, (x, y, extent[2] / 2), extent, room, color)


def test_size_words_pick_the_largest_or_smallest_of_a_label():
    small = _box(1.0, 1.0, (0.4, 0.4, 0.4))
    mid = _box(2.0, 1.0, (0.6, 0.6, 0.6))
    large = _box(3.0, 1.0, (1.0, 0.6, 0.8))
    sofa = _box(5.0, 1.0, (2.0, 0.9, 0.85), label="sofa")
    objects = [mid, large, small, sofa]
    attrs = object_attributes(objects)
    assert [a.size for a in attrs] == [None, "largest", "smallest", None]  # one sofa: no size
    assert attrs[1].volume == pytest.approx(0.48)
    for words, want in (("big", large), ("large", large), ("small", small), ("little", small)):
        assert ground_instruction(f"walk to the {words} box", objects) == [want]
    assert ground_instruction("walk to the big sofa", objects) == [sofa]  # the only sofa
    twin = _box(4.0, 1.0, (1.0, 0.6, 0.8))  # ties with the largest
    with pytest.raises(AmbiguousGroundingError, match=r"\(3\.00, 1\.00\).*\(4\.00, 1\.00\)"):
        ground_instruction("walk to the big box", [*objects, twin])


def test_room_membership_from_the_object_or_the_room_footprints():
    rooms = (Room("kitchen", (5.0, 0.0), (9.0, 5.0)), Room("living room", (0.0, 0.0), (5.0, 5.0)))
    in_kitchen = _box(7.0, 2.0, (0.45, 0.45, 1.1), label="plant")  # no room set: footprint
    in_living = _box(1.0, 1.0, (0.45, 0.45, 1.1), label="plant", room="living room")
    outside = _box(20.0, 1.0, (0.45, 0.45, 1.1), label="plant")
    objects = [in_kitchen, in_living, outside]
    assert [a.room for a in object_attributes(objects, rooms)] == ["kitchen", "living room", None]
    assert ground_instruction("stop by the plant in the kitchen", objects, rooms) == [in_kitchen]
    assert ground_instruction("go to the living room plant", objects, rooms) == [in_living]
    # a room word that is not where any candidate stands does not help
    with pytest.raises(AmbiguousGroundingError, match="3 objects equally"):
        ground_instruction("walk to the plant", objects, rooms)


def test_ambiguity_error_lists_every_candidate_with_its_position_and_attributes():
    objects = [
        _box(1.5, 1.5, (0.6, 0.6, 0.6), (170, 150, 120), "room"),
        _box(4.5, 2.0, (0.8, 0.5, 0.7), (120, 140, 170), "room"),
    ]
    with pytest.raises(AmbiguousGroundingError) as err:
        ground_instruction("walk to the box", objects)
    msg = str(err.value)
    assert "'box' matches 2 objects equally" in msg
    assert "brown box at (1.50, 1.50) in room, smallest" in msg
    assert "blue box at (4.50, 2.00) in room, largest" in msg
    assert "\n" not in msg and isinstance(err.value, EpisodeError)
    with pytest.raises(AmbiguousGroundingError, match=r"\(green\) matches none of the 2"):
        ground_instruction("walk to the green box", objects)


def test_walk_to_the_blue_box_in_the_plain_room_picks_the_blue_box():
    scene = load_scene("plain_room")
    (blue,) = ground_instruction("walk to the blue box", scene.objects, scene.rooms)
    np.testing.assert_allclose(blue.position[:2], [4.5, 2.0])
    red, small = ground_instruction("walk past the red box to the small box", scene.objects)
    np.testing.assert_allclose(red.position[:2], [3.0, 4.5])
    np.testing.assert_allclose(small.position[:2], [1.5, 1.5])
    (record,) = grounding_record([blue], scene.objects, scene.rooms)
    assert record == {
        "label": "box",
        "position": [4.5, 2.0, 0.35],
        "colour": "blue",
        "size": None,
        "room": "room",
        "description": "blue box at (4.50, 2.00) in room",
    }


def test_full_labels_win_over_head_nouns_after_attributes():
    rug = _box(2.5, 2.3, (2.2, 1.4, 0.01), (150, 40, 45), "living room", label="rug")
    runner = _box(5.0, 5.75, (3.0, 0.8, 0.01), (60, 80, 120), "hallway", label="runner rug")
    counter = _box(8.0, 0.4, (2.4, 0.6, 0.9), label="kitchen counter")
    objects = [rug, runner, counter]
    assert ground_instruction("stand on the rug", objects) == [rug]
    assert ground_instruction("walk along the hallway rug", objects) == [runner]
    assert ground_instruction("walk over the boxes to the counter", objects) == [counter]


def test_scene_toml_objects_take_a_colour(tmp_path):
    from traj_vln_mj.errors import ConfigError
    from traj_vln_mj.scene.config import parse_config

    base = {"name": "t", "procedural": {"rooms": [{"name": "r", "min": [0, 0], "max": [4, 4]}]}}
    obj = {"label": "vase", "position": [1.0, 1.0, 0.3], "color": [0, 0, 200]}
    (vase,) = parse_config({**base, "objects": [obj]}, tmp_path).objects
    assert vase.color == (0, 0, 200) and object_attributes([vase])[0].colour is ColourTerm.BLUE
    for bad in ([0, 0, 300], [0.5, 0, 0], [1, 2]):
        with pytest.raises(ConfigError, match="color"):
            parse_config({**base, "objects": [{**obj, "color": bad}]}, tmp_path)
