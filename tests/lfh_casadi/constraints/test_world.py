"""World files: parsing, rows of fixed and body-bound obstacles, grids moved not recomputed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lfh_casadi.constraints import sdf_grid
from lfh_casadi.constraints.rigid import RigidPose
from lfh_casadi.constraints.sdf import SdfSceneSettings
from lfh_casadi.constraints.world import parse_world
from lfh_casadi.errors import ValidationError

GROUPS = ("person", "tree", "building")
SETTINGS = SdfSceneSettings(d_safe=0.3, activation_distance=1.0)


def world_doc() -> dict:
    return {
        "format": "lfh-world", "version": 1, "spacing": 0.05,
        "obstacles": [
            {"name": "post", "group": "tree", "shape": "sphere", "radius": 0.5,
             "position": [2.0, 0.0, 1.0]},
            {"name": "person_1", "group": "person", "body": "person_1", "shape": "box",
             "half": [0.2, 0.3, 0.9], "center": [0.0, 0.0, -0.9]},
        ],
    }


def test_rows_of_a_fixed_and_a_moving_obstacle_have_the_analytic_distance() -> None:
    world = parse_world(world_doc(), GROUPS)
    assert world.bodies == ("person_1",)
    scene = world.build(SETTINGS)
    assert scene.unplaced == ("person_1",)
    x = np.array([2.0, 1.2, 1.0])                            # 1.2 m from the post's centre
    rows, names = scene.rows(x)
    assert names == ("post",)                                # the person has no pose yet
    assert rows.h[0] == pytest.approx(1.2 - 0.5 - 0.3, abs=2e-3)
    assert rows.group[0] == GROUPS.index("tree")
    np.testing.assert_allclose(rows.grad[0], [0.0, 1.0, 0.0], atol=1e-3)
    # the person's markers at (2.0, 2.0, 1.8), turned 90 deg: box half extents (0.3, 0.2) in x, y
    scene.set_body_pose("person_1", RigidPose.from_yaw(math.pi / 2, [2.0, 2.0, 1.8]))
    rows, names = scene.rows(x)
    assert names == ("post", "person_1")
    # the box spans x in [1.7, 2.3], y in [1.8, 2.2], z in [0, 1.8]: 0.6 m away along y
    assert rows.h[1] == pytest.approx(2.0 - 0.2 - 1.2 - 0.3, abs=2e-3)
    assert rows.group[1] == GROUPS.index("person")
    np.testing.assert_allclose(rows.grad[1], [0.0, -1.0, 0.0], atol=1e-3)


def test_moving_a_body_moves_its_grid_without_recomputing_it(monkeypatch) -> None:
    scene = parse_world(world_doc(), GROUPS).build(SETTINGS)
    built = []
    original = sdf_grid.SdfGrid.__post_init__
    monkeypatch.setattr(sdf_grid.SdfGrid, "__post_init__",
                        lambda self: (built.append(1), original(self))[1])
    grid = scene.obstacle("person_1").grid
    for k in range(50):
        scene.set_body_pose("person_1", RigidPose.from_yaw(0.1 * k, [2.0 + 0.01 * k, 2.0, 1.8]))
        scene.rows(np.array([2.0, 1.0, 1.0]))
    assert built == []
    assert scene.obstacle("person_1").grid is grid
    np.testing.assert_allclose(scene.obstacle("person_1").pose.translation,
                               [2.49, 2.0, 1.8 - 0.0], atol=1e-12)


def test_an_inline_occupancy_grid_gives_the_distance_to_its_cells() -> None:
    cells = np.zeros((4, 4, 4), dtype=int)
    cells[1:3, 1:3, 1:3] = 1                                 # a 0.2 m cube of 0.1 m cells
    doc = {"obstacles": [{"name": "crate", "group": "building", "shape": "occupancy",
                          "cell": 0.1, "cells": cells.tolist(), "position": [5.0, 0.0, 0.0]}]}
    scene = parse_world(doc, GROUPS).build(SETTINGS)
    # occupied cell centres 0.1 and 0.2, faces at 0.05 and 0.25 (local), so x = 5.25 + 0.6
    rows, _ = scene.rows(np.array([5.85, 5.15 - 5.0, 0.15]))
    assert rows.h[0] == pytest.approx(0.6 - 0.3, abs=0.02)


def test_an_occupancy_file_goes_through_the_given_loader() -> None:
    cells = np.zeros((5, 5, 5), dtype=bool)
    cells[2, 2, 2] = True
    asked = []
    doc = {"obstacles": [{"name": "shelf", "group": "building", "shape": "occupancy",
                          "cell": 0.1, "file": "shelf.npy"}]}
    world = parse_world(doc, GROUPS, lambda name: (asked.append(name), cells)[1])
    assert asked == ["shelf.npy"] and world.obstacles[0].shape.sum() == 1
    with pytest.raises(ValidationError, match=r"obstacles\[0\] \(shelf\)\.file"):
        parse_world(doc, GROUPS)


@pytest.mark.parametrize("change, field", [
    ({"group": "car"}, r"obstacles\[0\] \(post\)\.group"),
    ({"radius": -1.0}, r"obstacles\[0\] \(post\)\.radius"),
    ({"shape": "cone"}, r"obstacles\[0\] \(post\)\.shape"),
    ({"colour": "red"}, r"obstacles\[0\] \(post\)\.colour"),
    ({"position": [1.0, 2.0]}, r"obstacles\[0\] \(post\)\.position"),
    ({"yaw_deg": 10.0, "quat_xyzw": [0, 0, 0, 1]}, r"obstacles\[0\] \(post\)\.yaw_deg"),
])
def test_a_bad_obstacle_names_its_field(change: dict, field: str) -> None:
    doc = world_doc()
    doc["obstacles"][0].update(change)
    with pytest.raises(ValidationError, match=field):
        parse_world(doc, GROUPS, source="w.toml")


def test_repeated_names_and_unknown_top_level_keys_are_refused() -> None:
    doc = world_doc()
    doc["obstacles"][1]["name"] = "post"
    with pytest.raises(ValidationError, match="unique"):
        parse_world(doc, GROUPS)
    with pytest.raises(ValidationError, match="walls"):
        parse_world({**world_doc(), "walls": []}, GROUPS)


def test_the_fast_body_pose_is_the_checked_one() -> None:
    from lfh_casadi.constraints.world import body_pose

    rng = np.random.default_rng(4)
    for _ in range(20):
        q, t = rng.normal(size=4), rng.normal(size=3)
        fast, checked = body_pose(q, t), RigidPose.from_quaternion(q, t, order="xyzw")
        np.testing.assert_allclose(fast.rotation, checked.rotation, atol=1e-12)
        np.testing.assert_allclose(fast.translation, checked.translation, atol=0)
        assert np.abs(fast.rotation.T @ fast.rotation - np.eye(3)).max() < 1e-12
    with pytest.raises(ValidationError, match="pos_m"):
        body_pose(np.array([0.0, 0.0, 0.0, 1.0]), np.array([0.0, np.inf, 0.0]))
    for bad in ([0.0, 0.0, 0.0, 0.0], [0.0, np.nan, 0.0, 1.0]):
        with pytest.raises(ValidationError, match="quaternion"):
            body_pose(np.array(bad), np.zeros(3))
