"""World files: parsing, rows of fixed and body-bound obstacles, grids moved not recomputed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lfh_casadi.constraints import sdf_grid
from lfh_casadi.constraints.rigid import RigidPose, quaternion_to_matrix
from lfh_casadi.constraints.sdf import SdfSceneSettings
from lfh_casadi.constraints.world import body_pose, body_rotations, parse_world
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


def many_bodies_doc() -> dict:
    """Five bodies: four carry one obstacle at their origin, one two with offsets; a post."""
    obstacles = [{"name": "post", "group": "tree", "shape": "sphere", "radius": 0.3,
                  "position": [0.0, 0.0, 0.0]}]
    for i in range(4):
        obstacles.append({"name": f"ball{i}", "group": GROUPS[i % 3], "body": f"b{i}",
                          "shape": ("sphere", "box")[i % 2],
                          **({"radius": 0.2} if i % 2 == 0 else {"half": [0.1, 0.2, 0.3]})})
    obstacles.append({"name": "arm", "group": "person", "body": "b4", "shape": "cylinder",
                      "radius": 0.1, "half_height": 0.3, "position": [0.2, 0.0, 0.1],
                      "yaw_deg": 30.0})
    obstacles.append({"name": "head", "group": "person", "body": "b4", "shape": "box",
                      "half": [0.1, 0.1, 0.1], "center": [0.0, 0.0, 0.3],
                      "quat_xyzw": [0.0, 0.3826834, 0.0, 0.9238795]})
    return {"spacing": 0.05, "obstacles": obstacles}


def random_body_poses(rng: np.random.Generator, bodies: list[str]
                      ) -> tuple[np.ndarray, np.ndarray]:
    q = rng.normal(size=(len(bodies), 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    return q, rng.uniform(-0.6, 0.6, (len(bodies), 3))


def test_moving_all_bodies_at_once_gives_the_rows_of_moving_them_one_by_one() -> None:
    world = parse_world(many_bodies_doc(), GROUPS)
    settings = SdfSceneSettings(d_safe=0.1, activation_distance=0.8)
    fast, slow = world.build(settings), world.build(settings)
    rng = np.random.default_rng(4)
    bodies = list(world.bodies)
    for k in range(40):
        # some updates carry a subset of the bodies (in another order), the first a new body
        some = bodies if k % 3 else [b for b in reversed(bodies) if rng.random() < 0.6]
        if k == 0:
            some = ["b2"]
        q, p = random_body_poses(rng, some)
        assert fast.set_body_poses(some, q, p) == sum(2 if b == "b4" else 1 for b in some)
        for b, qb, pb in zip(some, q, p, strict=True):
            slow.set_body_pose(b, body_pose(qb, pb))
        assert fast.unplaced == slow.unplaced
        for x in rng.uniform(-0.7, 0.7, (5, 3)):
            (rf, nf), (rs, ns) = fast.rows(x), slow.rows(x)
            assert nf == ns
            # bodies at their origin: the same bits; offsets: one batched product
            np.testing.assert_allclose(rf.h, rs.h, rtol=0, atol=1e-14)
            np.testing.assert_allclose(rf.grad, rs.grad, rtol=0, atol=1e-12)
            np.testing.assert_allclose(rf.hess, rs.hess, rtol=0, atol=1e-10)
            np.testing.assert_array_equal(rf.group, rs.group)
            at_origin = [i for i, n in enumerate(nf) if n.startswith("ball") or n == "post"]
            np.testing.assert_array_equal(rf.h[at_origin], rs.h[at_origin])
        for name in ("ball1", "arm", "head"):              # the obstacles report their pose
            if name not in fast.unplaced:
                np.testing.assert_allclose(fast.obstacle(name).pose.rotation,
                                           slow.obstacle(name).pose.rotation, atol=1e-15)
                np.testing.assert_allclose(fast.obstacle(name).pose.translation,
                                           slow.obstacle(name).pose.translation, atol=1e-15)


def test_a_moving_sphere_has_its_analytic_distance_after_a_batched_move() -> None:
    world = parse_world(many_bodies_doc(), GROUPS)
    scene = world.build(SdfSceneSettings(d_safe=0.1, activation_distance=0.8))
    bodies = list(world.bodies)
    rng = np.random.default_rng(5)
    for _ in range(5):
        q, p = random_body_poses(rng, bodies)
        scene.set_body_poses(bodies, q, p)
        x = p[0] + np.array([0.0, 0.45, 0.0])                # 0.45 m from ball0's centre
        rows, names = scene.rows(x)
        assert rows.h[names.index("ball0")] == pytest.approx(0.45 - 0.2 - 0.1, abs=2e-3)


def test_body_rotations_are_the_bits_of_body_pose() -> None:
    rng = np.random.default_rng(6)
    q = rng.normal(size=(30, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    r = body_rotations(q)
    for qk, rk in zip(q, r, strict=True):
        np.testing.assert_array_equal(rk, body_pose(qk, np.zeros(3)).rotation)
        np.testing.assert_allclose(rk, quaternion_to_matrix(qk, "xyzw"), atol=1e-15)
