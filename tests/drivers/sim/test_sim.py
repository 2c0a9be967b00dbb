"""The MuJoCo simulator: rendered geometry, labels, FPV vs SDF rows, dynamics, operator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim import render as render_mod

render_mod.use_egl()    # before mujoco is first imported, as the simulator does
pytest.importorskip("mujoco")

from drivers.sim.base import DroneSim, SimState  # noqa: E402
from drivers.sim.mujoco_sim import MujocoDroneSim, SafetySettings, SimSettings  # noqa: E402
from drivers.sim.world import ObstacleSpec, WorldSpec, default_world  # noqa: E402
from lfh_casadi.constraints.primitives import Box, Cylinder  # noqa: E402
from lfh_casadi.constraints.rigid import RigidPose  # noqa: E402
from lfh_casadi.constraints.sdf import SdfSceneSettings  # noqa: E402
from lfh_casadi.errors import ValidationError  # noqa: E402
from lfh_casadi.scripted.operator import ScriptedOperator, StylusSettings, record_flight  # noqa: E402
from tests.support import REPO_ROOT  # noqa: E402

Z = 1.2
GROUPS = ("person", "car", "tree", "building")
EXACT = SimSettings(start_jitter=0.0)


def at(x: float, y: float, yaw_deg: float = 0.0) -> RigidPose:
    return RigidPose.from_yaw(math.radians(yaw_deg), [x, y, 0.0])


def facing_x(*obstacles: ObstacleSpec) -> WorldSpec:
    """A world whose drone starts at (0, 0, Z) looking along +x."""
    return WorldSpec(tuple(obstacles), GROUPS, np.array([[0.0, 0.0, Z], [20.0, 0.0, Z]]))


WALL_X = 2.5   # the near face of the wall is 2.5 m ahead (within the activation range)
WALL = ObstacleSpec("wall", "building", Box((0.0, 0.0, 3.0), (0.5, 6.0, 3.0)),
                    at(WALL_X + 0.5, 0.0))


@pytest.fixture(scope="module")
def wall_sim():
    with MujocoDroneSim(facing_x(WALL), "fpv", EXACT) as sim:
        sim.reset(0)
        yield sim


def pixel_depth_tolerance(sim: MujocoDroneSim, distance: float) -> float:
    """A pixel's worth of depth: the lateral size of one pixel at ``distance``."""
    return distance / sim.intrinsics.fx


def test_the_simulator_implements_the_drone_sim_interface(wall_sim):
    assert isinstance(wall_sim, DroneSim)
    s = wall_sim.state()
    assert isinstance(s, SimState)
    np.testing.assert_allclose(s.x_p, [0.0, 0.0, Z], atol=1e-12)
    np.testing.assert_allclose(s.R_wb, np.eye(3), atol=1e-12)
    img = wall_sim.render()
    h, w = wall_sim.settings.camera.height, wall_sim.settings.camera.width
    assert img["rgb"].shape == (h, w, 3) and img["rgb"].dtype == np.uint8
    assert img["depth"].shape == (h, w) and img["depth"].dtype == np.float32
    assert img["labels"].shape == (h, w) and img["labels"].dtype == np.int32


def test_rendered_depth_of_a_wall_face_is_its_distance(wall_sim):
    depth = wall_sim.render()["depth"]
    h, w = depth.shape
    centre = depth[h // 2 - 5:h // 2 + 5, w // 2 - 5:w // 2 + 5]
    # planar depth: every pixel on a face parallel to the image plane reads its distance
    np.testing.assert_allclose(centre, WALL_X, atol=pixel_depth_tolerance(wall_sim, WALL_X))
    assert np.max(np.abs(centre - WALL_X)) < 5e-3          # and in fact to a few mm


def test_rendered_depth_of_a_cylinder_is_its_distance():
    tree = ObstacleSpec("tree", "tree", Cylinder((0.0, 0.0, 2.5), 0.4, 2.5), at(4.0, 0.0))
    with MujocoDroneSim(facing_x(tree), "fpv", EXACT) as sim:
        sim.reset(0)
        depth = sim.render()["depth"]
    h, w = depth.shape
    # the two central columns straddle the axis: half a pixel off it
    near = 4.0 - 0.4
    got = depth[h // 2, w // 2 - 1:w // 2 + 1]
    np.testing.assert_allclose(got, near, atol=pixel_depth_tolerance(sim, near))


def test_segmentation_labels_map_to_the_obstacle_groups():
    person = ObstacleSpec("person", "person", Cylinder((0.0, 0.0, 0.9), 0.3, 0.9), at(4.0, 1.2))
    car = ObstacleSpec("car", "car", Box((0.0, 0.0, 0.75), (0.9, 0.9, 0.75)), at(5.0, -1.5))
    with MujocoDroneSim(facing_x(person, car), "fpv", EXACT) as sim:
        sim.reset(0)
        img = sim.render()
    labels, inst = img["labels"], img["instances"]
    h, w = labels.shape
    left, right = labels[:, : w // 2], labels[:, w // 2:]
    # +y is to the left of a camera looking along +x
    assert set(np.unique(left)) == {-1, GROUPS.index("person")}
    assert set(np.unique(right)) == {-1, GROUPS.index("car")}
    assert set(np.unique(inst)) == {-1, 0, 1}
    # the ground and the sky are unlabelled, and labelled pixels have a depth
    assert labels[0, 0] == -1 and labels[-1, 0] == -1
    assert np.all(img["depth"][labels >= 0] > 0)


def test_fpv_rows_from_a_rendered_frame_agree_with_the_sdf(wall_sim):
    """FPV h within 2 % + 1 pixel's worth of the SDF h of the same obstacle; n along the ray.

    For a wall filling the ROI the 5th-percentile range exceeds the distance
    by the ROI's obliquity (under 1.5 % here); the SDF grid error is O(h^2).
    """
    rows = wall_sim.constraints()
    assert rows.m == 1 and rows.group[0] == GROUPS.index("building")
    safety = wall_sim.safety
    scene = wall_sim.world.sdf_scene(SdfSceneSettings(safety.d_safe, safety.activation_distance))
    sdf_rows = scene.constraints(wall_sim.state().x_p)
    assert sdf_rows.m == 1
    tol = 0.02 * WALL_X + pixel_depth_tolerance(wall_sim, WALL_X)
    assert abs(rows.h[0] - sdf_rows.h[0]) < tol
    assert rows.h[0] >= sdf_rows.h[0] - 5e-3                 # a percentile, never below the minimum
    np.testing.assert_allclose(sdf_rows.grad[0], [-1.0, 0.0, 0.0], atol=1e-6)
    # the closest pixel is next to the optical axis: half a pixel of angle per axis
    angle = math.degrees(math.acos(np.clip(rows.grad[0] @ sdf_rows.grad[0], -1, 1)))
    assert angle < math.degrees(math.sqrt(2) * 0.5 / wall_sim.intrinsics.fx) + 0.1


def test_fpv_rows_of_a_person_agree_with_its_distance():
    person = ObstacleSpec("person", "person", Cylinder((0.0, 0.0, 0.9), 0.3, 0.9), at(2.5, 0.0))
    with MujocoDroneSim(facing_x(person), "fpv", EXACT,
                        SafetySettings(fpv_percentile=5.0)) as sim:
        sim.reset(0)
        rows = sim.constraints()
        exact = person.distance(sim.state().x_p)[0] - sim.safety.d_safe
    assert rows.m == 1 and rows.group[0] == GROUPS.index("person")
    assert abs(rows.h[0] - exact) < 0.02 * 2.2 + pixel_depth_tolerance(sim, 2.2)


def test_fpv_rows_are_held_between_frames_with_the_motion_correction():
    held = SimSettings(start_jitter=0.0, camera_every=1000)
    with MujocoDroneSim(facing_x(WALL), "fpv", held) as sim:
        x0 = sim.reset(0).x_p
        row = sim.constraints()
        for _ in range(20):
            s = sim.step(np.array([1.0, 0.0, 0.0]))
        assert sim.frames_rendered == 1 and s.x_p[0] > 0.05
        np.testing.assert_allclose(sim.constraints().h[0], row.h[0] + row.grad[0] @ (s.x_p - x0),
                                   rtol=1e-12)


def test_the_dynamics_track_a_constant_commanded_velocity():
    settings = SimSettings(start_jitter=0.0)
    tau, drag = settings.dynamics.tau_v, settings.dynamics.drag
    cmd = np.array([1.2, -0.6, 0.3])
    with MujocoDroneSim(facing_x(WALL), "sdf", settings) as sim:
        sim.reset(0)
        for k in range(1, 301):
            s = sim.step(cmd)
            if k in (25, 50, 100, 300):
                rate = 1 / tau + drag
                v_ss = cmd / (1 + tau * drag)
                expect = v_ss * (1 - math.exp(-rate * s.t))
                np.testing.assert_allclose(s.x_v, expect, atol=2e-3 * np.linalg.norm(cmd))
    np.testing.assert_allclose(s.x_v, cmd / (1 + tau * drag), rtol=1e-3)
    # the nose follows the direction of flight
    heading = math.atan2(s.R_wb[1, 0], s.R_wb[0, 0])
    assert abs(heading - math.atan2(cmd[1], cmd[0])) < 0.02


def test_the_scripted_operator_flies_a_lap_through_every_waypoint():
    world = default_world()
    with MujocoDroneSim(world, "sdf", SimSettings(dt=0.02, physics_substeps=10)) as sim:
        state = sim.reset(0)
        op = ScriptedOperator(world.waypoints, StylusSettings(), seed=0)
        theta = np.tile([[1.0, 2.0]], (len(world.group_names), 1))
        s = record_flight(sim, state, op, theta, 2000, dt=sim.dt, dt_ref=0.5, k_f=1.0, m_max=8,
                          group_names=world.group_names)
    assert op.reached >= len(world.waypoints)
    reach = op.settings.reach_radius
    for wp in world.waypoints[1:]:
        assert np.linalg.norm(s.x_p - wp, axis=1).min() < reach + 0.05
    # the force advised the operator away from the obstacles: no collision
    assert world.clearance(s.x_p).min() > 0.0
    assert np.abs(s.x_p[:, 2] - 1.2).max() < 0.5


def test_the_synthetic_sessions_still_reproduce_the_bundled_example(tmp_path):
    # the shared operator loop flies synthetic sessions as before (to rounding: the QP
    # code may change in the last bit)
    from lfh_casadi.scripted.synthetic import make_session
    from lfh_casadi.session import model as session_mod

    example = REPO_ROOT / "lfh_casadi" / "data" / "example.lfhs"
    want = session_mod.to_arrays(session_mod.load(example))
    session_mod.save(make_session(600, seed=1)[0], tmp_path / "again.lfhs")
    got = session_mod.to_arrays(session_mod.load(tmp_path / "again.lfhs"))
    assert set(want) == set(got)
    for k in want:
        if np.asarray(want[k]).dtype.kind == "f":
            np.testing.assert_allclose(got[k], want[k], rtol=1e-9, atol=1e-12, err_msg=k)
        else:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_a_world_with_an_unknown_group_is_refused():
    bad = ObstacleSpec("x", "dog", Box((0.0, 0.0, 1.0), (1.0, 1.0, 1.0)))
    with pytest.raises(ValidationError, match="dog"):
        facing_x(bad)
    with pytest.raises(ValidationError, match="half_height"):
        ObstacleSpec("x", "tree", Cylinder((0.0, 0.0, 1.0), 0.3))


def test_missing_egl_libraries_are_named_with_their_debian_packages(monkeypatch):
    assert render_mod.missing_egl_packages() == ()
    monkeypatch.setattr(render_mod.ctypes.util, "find_library",
                        lambda name: None if name == "EGL_mesa" else "lib.so")
    with pytest.raises(render_mod.RenderingUnavailable, match="libegl-mesa0") as err:
        render_mod.check_egl()
    assert err.value.missing == ("libegl-mesa0",)


def test_an_unknown_safety_source_is_refused():
    with pytest.raises(ValidationError, match="source"):
        MujocoDroneSim(facing_x(WALL), "lidar")  # type: ignore[arg-type]


def current_egl_context():
    from mujoco.egl import EGL

    return EGL.eglGetCurrentContext()


def test_a_simulator_reset_in_one_thread_renders_in_another():
    """The rig's sim node: built and reset (a frame) in the main thread, stepped in its own."""
    import threading

    with MujocoDroneSim(facing_x(WALL), "fpv", EXACT) as sim:
        sim.reset(0)
        assert not current_egl_context()               # no context left current here
        here = sim.render()
        there: dict = {}

        def fly() -> None:
            try:
                for _ in range(2 * sim.settings.camera_every):
                    sim.step(np.zeros(3))
                there["img"] = sim.render()
                there["rows"] = sim.constraints()
                there["left_current"] = bool(current_egl_context())
            except Exception as exc:  # noqa: BLE001 - reported below
                there["error"] = exc

        worker = threading.Thread(target=fly)
        worker.start()
        worker.join(30)
        assert "error" not in there, there.get("error")
        assert sim.camera_failures == 0 and sim.frames_rendered == 3
        assert not there["left_current"]
        for name in ("rgb", "depth", "labels"):     # at rest: the same images
            np.testing.assert_array_equal(there["img"][name], here[name], err_msg=name)
        assert there["rows"].m == 1
        np.testing.assert_array_equal(sim.render()["rgb"], here["rgb"])   # and here again


def test_a_renderer_restores_the_threads_previous_context():
    with MujocoDroneSim(facing_x(WALL), "fpv", EXACT) as a, \
            MujocoDroneSim(facing_x(WALL), "fpv", EXACT) as b:
        a.reset(0)
        b.reset(0)
        with a.renderer.current():
            mine = current_egl_context()
            assert mine
            b.render()                                  # binds its own, gives ours back
            assert current_egl_context().address == mine.address
            with a.renderer.current():                  # reentrant
                a.render()
            assert current_egl_context().address == mine.address
        assert not current_egl_context()


def test_a_failing_camera_does_not_stop_the_drone_and_its_rows_are_refused(monkeypatch):
    settings = SimSettings(start_jitter=0.0, camera_every=2)
    with MujocoDroneSim(facing_x(WALL), "fpv", settings) as sim:
        sim.reset(0)
        assert sim.constraints().m == 1
        ok = sim.renderer.depth_and_geoms

        def broken(data):
            raise render_mod.RenderError("camera unplugged", "test")

        monkeypatch.setattr(sim.renderer, "depth_and_geoms", broken)
        for _ in range(4):
            s = sim.step(np.array([1.0, 0.0, 0.0]))        # physics goes on
        assert s.x_p[0] > 0.0 and sim.camera_failures == 2 and sim.frames_rendered == 1
        with pytest.raises(render_mod.RenderError, match="camera unplugged"):
            sim.constraints()                          # rows of an old frame would look current
        with pytest.raises(render_mod.RenderError):
            sim.render()
        monkeypatch.setattr(sim.renderer, "depth_and_geoms", ok)
        sim.step(np.zeros(3))
        sim.step(np.zeros(3))
        assert sim.camera_error is None and sim.frames_rendered == 2
        assert sim.constraints().m == 1


def test_a_closed_renderer_refuses_to_render():
    sim = MujocoDroneSim(facing_x(WALL), "fpv", EXACT)
    sim.reset(0)
    renderer = sim.renderer
    sim.close()
    renderer.close()                                   # idempotent
    with pytest.raises(render_mod.RenderError, match="closed"):
        renderer.rgb(sim.data)
