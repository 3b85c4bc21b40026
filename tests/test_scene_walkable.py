"""Walkable grid: rasterisation, inflation, FMM geodesics vs analytic, paths, segment checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from _scene_fixtures import room_mesh

from traj_vln_mj.scene.errors import NoWalkableFloorError, StartPoseError, UnreachableGoalError
from traj_vln_mj.scene.walkable import WalkableParams, build_walkable


def tris(mesh: trimesh.Trimesh) -> np.ndarray:
    return np.asarray(mesh.vertices)[mesh.faces]


@pytest.fixture(scope="module")
def empty_room():
    return build_walkable(tris(room_mesh(6.0, box=False)), 0.0)


@pytest.fixture(scope="module")
def wall_room():
    """6 x 6 room with an interior wall x = 3, y in [0, 4] (gap at the top)."""
    m = room_mesh(6.0, box=False)
    wall = trimesh.creation.box(
        (0.1, 4.0, 2.0), trimesh.transformations.translation_matrix((3, 2, 1))
    )
    return build_walkable(tris(trimesh.util.concatenate([m, wall])), 0.0)


def test_free_is_inflated_by_radius(empty_room):
    g = empty_room
    assert g.is_free((3, 3)) and g.is_free((0.35, 3))
    assert not g.is_free((0.2, 3)) and not g.is_free((-1, 3))
    pts = np.array([[3, 3], [0.1, 0.1], [5.7, 5.7]])
    np.testing.assert_array_equal(g.is_free(pts), [True, False, True])
    ij = g.world_to_cell((3.0, 2.0))
    np.testing.assert_allclose(g.cell_to_world(ij), (3.0, 2.0), atol=g.resolution / 2)


def test_geodesic_equals_euclid_in_empty_room(empty_room):
    g = empty_room
    for a, b in (((1, 1), (5, 5)), ((1, 3), (5, 3)), ((2, 4.5), (4.6, 1.2))):
        d = g.geodesic_distance(a, b)
        assert d == pytest.approx(math.dist(a, b), rel=0.02, abs=0.05)


def _around_disc(p, c, r, top) -> float:
    """Length of tangent segment from p to a disc (c, r) plus the arc up to the point ``top``."""
    d = math.dist(p, c)
    beta = math.atan2(p[1] - c[1], p[0] - c[0])
    psi = beta - math.acos(r / d)  # tangent point on the side facing the top
    phi_top = math.atan2(top[1] - c[1], top[0] - c[0])
    arc = abs((psi - phi_top + math.pi) % (2 * math.pi) - math.pi)
    return math.sqrt(d * d - r * r) + r * arc


def test_geodesic_around_wall_matches_analytic(wall_room):
    g = wall_room
    a, b = (2.0, 1.0), (4.0, 1.0)
    # obstacle = wall end (x in [2.95, 3.05], y <= 4) inflated by r (+ one cell of rasterisation)
    r = g.robot_radius + g.resolution
    left = _around_disc(a, (2.95, 4.0), r, (2.95, 4.0 + r))
    right = _around_disc((2.0, 1.0), (2.95, 4.0), r, (2.95, 4.0 + r))  # mirror image of b
    analytic = left + 0.1 + right
    d = g.geodesic_distance(a, b)
    assert d == pytest.approx(analytic, rel=0.02)
    assert d > math.dist(a, b) + 5


def test_path_is_smooth_free_and_spaced(wall_room):
    g = wall_room
    path = g.shortest_path((2.0, 1.0), (4.0, 1.0))
    np.testing.assert_allclose(path[0], (2.0, 1.0))
    np.testing.assert_allclose(path[-1], (4.0, 1.0))
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= 0.2 + 1e-9 and steps.min() > 0.01
    assert all(g.segment_free(p, q) for p, q in zip(path[:-1], path[1:], strict=True))
    length = steps.sum()
    assert length == pytest.approx(g.geodesic_distance((2.0, 1.0), (4.0, 1.0)), rel=0.05)
    headings = np.arctan2(*np.diff(path, axis=0).T[::-1])
    turns = np.abs(np.angle(np.exp(1j * np.diff(headings))))
    assert (turns > 1e-3).sum() <= 4  # shortcut: a few corners, not a staircase


def test_segment_free(wall_room):
    g = wall_room
    assert g.segment_free((1, 1), (1, 5))
    assert not g.segment_free((2, 1), (4, 1))  # through the wall
    assert not g.segment_free((1, 1), (-1, 1))  # off the floor


def test_snap_and_unreachable():
    m = room_mesh(6.0, box=False)
    wall = trimesh.creation.box(
        (0.1, 6.0, 2.0), trimesh.transformations.translation_matrix((3, 3, 1))
    )
    g = build_walkable(tris(trimesh.util.concatenate([m, wall])), 0.0)
    s = g.snap((3.0, 3.0))
    assert g.is_free(s) and abs(s[0] - 3.0) == pytest.approx(0.35, abs=0.06)
    assert math.isinf(g.geodesic_distance((1, 3), (5, 3)))
    with pytest.raises(UnreachableGoalError, match="unreachable") as info:
        g.shortest_path((1, 3), (5, 3))
    assert isinstance(info.value, ValueError)  # still caught where a ValueError was
    with pytest.raises(StartPoseError, match="no free cell within 0.01 m"):
        g.snap((3.0, 3.0), max_distance=0.01)


def test_height_band_ignores_low_and_high_geometry():
    m = room_mesh(6.0, box=False)
    move = trimesh.transformations.translation_matrix
    rug = trimesh.creation.box((2, 2, 0.02), move((3, 3, 0.01)))
    lamp = trimesh.creation.box((1, 1, 0.2), move((3, 3, 2.0)))
    g = build_walkable(tris(trimesh.util.concatenate([m, rug, lamp])), 0.0)
    assert g.is_free((3, 3))
    g2 = build_walkable(
        tris(trimesh.util.concatenate([m, lamp])), 0.0, WalkableParams(height_band=(0.05, 2.5))
    )
    assert not g2.is_free((3, 3))


def test_to_image_and_pixels(empty_room):
    g = empty_room
    img = g.to_image()
    assert img.shape == g.shape + (3,) and img.dtype == np.uint8
    u, v = g.world_to_pixel((3.0, 3.0)).round().astype(int)
    assert img[v, u].tolist() == [235, 235, 235]
    u0, v0 = g.world_to_pixel((3.0, 5.0))
    assert v0 < v  # north (+y) is up in the image


def test_no_floor_raises():
    wall_only = room_mesh(4.0, box=False)
    t = tris(wall_only)[2:]  # drop the floor quad
    with pytest.raises(NoWalkableFloorError, match="up_axis"):
        build_walkable(t, 0.0)
    with pytest.raises(NoWalkableFloorError, match="clearance"):
        build_walkable(tris(room_mesh(0.4, box=False)), 0.0)


def test_safe_path_keeps_clear_of_walls_it_runs_along(empty_room):
    g = empty_room
    a, b = (0.3, 1.0), (0.3, 5.0)  # both 5 cm from the inflated wall x = 0
    tight = g.shortest_path(a, b)
    safe = g.safe_path(a, b, clearance=0.3)
    np.testing.assert_allclose(safe[-1], b)
    assert all(g.segment_free(p, q) for p, q in zip(safe[:-1], safe[1:], strict=True))

    def clearance_at_middle(path):
        i, j = g.world_to_cell(path[np.argmin(np.abs(path[:, 1] - 3.0))])
        return g.clearance[i, j]

    assert clearance_at_middle(tight) <= 0.1
    assert clearance_at_middle(safe) >= 0.25
    length = lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).sum()  # noqa: E731
    assert length(tight) < length(safe) < 1.1 * length(tight)
    assert g.safe_path(a, b, clearance=0.0).shape == tight.shape  # clearance 0 = shortest


def test_safe_path_goes_through_a_narrow_door_in_the_middle():
    m = room_mesh(6.0, box=False)
    # a wall at x = 3 with a 0.8 m door centred at y = 3: free width 0.8 - 2 r = 0.3 m
    parts = [m]
    for y0, y1 in ((0.0, 2.6), (3.4, 6.0)):
        t = trimesh.transformations.translation_matrix((3.0, (y0 + y1) / 2, 1.0))
        parts.append(trimesh.creation.box((0.1, y1 - y0, 2.0), t))
    g = build_walkable(tris(trimesh.util.concatenate(parts)), 0.0)
    path = g.safe_path((1.0, 1.0), (5.0, 5.0), clearance=0.3)
    at_door = path[np.argmin(np.abs(path[:, 0] - 3.0))]
    assert abs(at_door[1] - 3.0) < 0.1


def test_closed_box_inside_is_free_but_not_reachable():
    """The floor inside a tall closed box is free (clearance > radius) yet another component:
    reachable_from excludes it, reachable() and geodesic_distance agree, snap_reachable picks
    the nearest reachable cell (outside the box wall)."""
    from _scene_scans import slab_with_table_and_box

    g = build_walkable(tris(slab_with_table_and_box()), 0.0)
    start, inside = (1.0, 1.0), (4.0, 3.0)
    assert g.is_free(inside) and g.is_free(start)
    mask = g.reachable_from(start)
    assert mask.any() and not mask[tuple(g.world_to_cell(inside))]
    assert g.component_at(inside) not in (0, g.component_at(start))
    assert not g.reachable(start, inside) and g.reachable(start, (5.5, 5.5))
    assert math.isinf(g.geodesic_distance(start, inside))
    assert math.isfinite(g.geodesic_distance(start, (5.5, 5.5)))
    snapped = g.snap_reachable(start, inside)
    assert snapped is not None and mask[tuple(g.world_to_cell(snapped))]
    # outside the box: 0.8 m half-side + 0.25 m radius from its centre, along x or y
    assert np.max(np.abs(snapped - inside)) == pytest.approx(0.8 + 0.25, abs=0.1)
    assert g.snap_reachable(start, inside, max_distance=0.5) is None
    assert not g.reachable_from((4.0, 3.8)).any()  # a start on the box wall reaches nothing
    assert g.largest_component[tuple(g.world_to_cell(start))]


def test_components_are_4_connected_like_the_paths():
    """Two free cells touching only at a corner are not connected: the paths never cut it."""
    from traj_vln_mj.scene.walkable import WalkableGrid

    free = np.zeros((40, 40), bool)
    free[:20, :20] = True
    free[20:, 20:] = True
    g = WalkableGrid(resolution=0.1, origin=np.zeros(2), free=free)
    assert not g.reachable((0.5, 0.5), (3.5, 3.5)) and g.reachable((0.5, 0.5), (1.9, 1.9))
    assert math.isinf(g.geodesic_distance((1.9, 1.9), (2.0, 2.0)))  # diagonal neighbours
    assert g.geodesic_distance((0.5, 0.5), (1.5, 0.5)) == pytest.approx(1.0, abs=0.05)
