"""Procedural apartments: every furniture kind builds, GLB is y-up with node transforms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from traj_vln_mj.errors import ConfigError, UnknownNameError
from traj_vln_mj.scene.config import load_config
from traj_vln_mj.scene.loader import scenes_dir
from traj_vln_mj.scene.procedural import (
    FURNITURE,
    YUP_T_ZUP,
    ApartmentSpec,
    DoorwaySpec,
    FurnitureSpec,
    RoomSpec,
    build_apartment,
    generate_glb,
)
from traj_vln_mj.scene.textures import TEXTURES, make_texture


def test_textures_are_not_flat():
    for name in TEXTURES:
        img = make_texture(name, (150, 120, 90), seed=1, size=64)
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8
        assert img.astype(float).std() > 3, name
    with pytest.raises(UnknownNameError, match="wood"):
        make_texture("marble", (1, 2, 3))


def test_every_furniture_kind_builds_inside_its_footprint():
    room = RoomSpec("room", (0, 0), (25, 4))
    furn = tuple(
        FurnitureSpec(k, (1.5 + 1.1 * i, 2.0), yaw=0.3 * i) for i, k in enumerate(FURNITURE)
    )
    builder, objects = build_apartment(ApartmentSpec((room,), furniture=furn))
    assert len(objects) == len(FURNITURE)
    for o in objects:
        assert o.room == "room" and np.all(o.extent > 0)


def test_placed_objects_carry_their_main_material_colour():
    """The spec's colour override, else the kind's default, is the colour the builder painted."""
    room = RoomSpec("room", (0, 0), (6, 4))
    furn = (FurnitureSpec("box", (1.0, 1.0), color=(120, 140, 170)), FurnitureSpec("box", (3, 1)))
    builder, (blue, plain) = build_apartment(ApartmentSpec((room,), furniture=furn))
    assert blue.color == (120, 140, 170) and plain.color == FURNITURE["box"][2]
    painted = {m.color for m in builder.materials.values()}
    assert {blue.color, plain.color} <= painted


def test_glb_is_yup_with_node_transforms(tmp_path):
    spec = ApartmentSpec(
        rooms=(RoomSpec("a", (0, 0), (4, 4)), RoomSpec("b", (4, 0), (8, 4), floor="tiles")),
        doorways=(DoorwaySpec((4, 2)),),
        furniture=(FurnitureSpec("sofa", (2, 1)), FurnitureSpec("plant", (6, 3))),
    )
    glb = generate_glb(spec, tmp_path)
    assert generate_glb(spec, tmp_path) == glb  # cached by spec digest
    sc = trimesh.load(glb, force="scene")
    for node in sc.graph.nodes_geometry:
        np.testing.assert_allclose(sc.graph[node][0], YUP_T_ZUP, atol=1e-9)
    lo, hi = sc.bounds
    np.testing.assert_allclose([lo[1], hi[1]], [0.0, 2.6], atol=1e-6)  # height along +y


def test_bad_layouts():
    with pytest.raises(ConfigError, match="max"):
        build_apartment(ApartmentSpec((RoomSpec("r", (0, 0), (0, 3)),)))
    with pytest.raises(UnknownNameError, match="sofa"):
        build_apartment(
            ApartmentSpec(
                (RoomSpec("r", (0, 0), (3, 3)),), furniture=(FurnitureSpec("spaceship", (1, 1)),)
            )
        )


def test_shipped_configs_parse():
    for name in ("plain_room", "apartment_1", "apartment_2", "apartment_3"):
        cfg = load_config(scenes_dir() / name)
        assert cfg.procedural is not None and cfg.episodes is not None
        assert len(cfg.episode_specs) >= 5
        assert cfg.start is not None and -math.pi <= cfg.start[2] <= math.pi


def test_config_errors(tmp_path):
    p = tmp_path / "scene.toml"
    p.write_text('name = "x"\n[mesh]\npath = "a.glb"\n[procedural]\nrooms = []\n')
    with pytest.raises(ConfigError, match="exactly one"):
        load_config(p)
    p.write_text('name = "x"\nbogus = 1\n[mesh]\npath = "a.glb"\n')
    with pytest.raises(ConfigError, match="unknown keys"):
        load_config(p)
    p.write_text('[mesh]\npath = "a.glb"\nup_axis = "q"\n')
    with pytest.raises(ConfigError, match="valid: x, y, z"):
        load_config(p)
