"""The FPV constraint node over Zenoh on 127.0.0.1: images and camera pose published here.

A sphere rendered analytically (ray-sphere intersection) in front of a
camera: the node's rows equal :class:`FpvConstraintSource` evaluated
directly on the same images, and both equal the sphere's closed form
(distance to its surface, gradient pointing from it to the camera). Garbage
frames are dropped with a WARN, no frames at all trip the status.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from bridge.nodes.fpv_constraints import FpvConstraintNode, FpvNodeSettings  # noqa: E402
from drivers.frames import matrix_to_quat_xyzw  # noqa: E402
from lfh_casadi.constraints.fpv import CameraIntrinsics, FpvConstraintSource  # noqa: E402
from lfh_casadi.constraints.rigid import RigidPose, quaternion_to_matrix  # noqa: E402
from lfh_casadi.errors import ValidationError  # noqa: E402
from tests.support.net import free_tcp_port, wait_until  # noqa: E402

pytestmark = pytest.mark.timeout(60)

W, H, HFOV = 81, 61, 70.0
D_SAFE = 0.5


def yaw_optical(yaw: float) -> np.ndarray:
    """R_WC of an optical camera looking along world (cos yaw, sin yaw, 0), z up."""
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    return np.column_stack([right, down, fwd])


def sphere_frame(cam: np.ndarray, r_wc: np.ndarray, centre: np.ndarray,
                 radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Planar depth [m] and labels (1 on the sphere) by ray-sphere intersection."""
    k = CameraIntrinsics.from_fov(W, H, HFOV)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, float)], -1)
    dirs = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    c = r_wc.T @ (centre - cam)                       # centre in the optical frame
    b = dirs @ c
    disc = b * b - (c @ c - radius * radius)
    hit = disc >= 0
    t = np.where(hit, b - np.sqrt(np.maximum(disc, 0.0)), np.inf)   # range along the ray
    depth = np.where(hit, t * dirs[..., 2], np.inf).astype(np.float32)
    return depth, hit.astype(np.uint8)


def publish_frame(pubs: dict, stamp: int, depth: np.ndarray, labels: np.ndarray,
                  cam: np.ndarray, r_wc: np.ndarray) -> None:
    pubs["pose"].put(M.encode(M.Pose(cam, matrix_to_quat_xyzw(r_wc), stamp)))
    pubs["depth"].put(M.encode(M.Image.from_array(depth, "32FC1", stamp, "camera_depth")))
    pubs["labels"].put(M.encode(M.Image.from_array(labels, "mono8", stamp, "camera_labels")))


def test_rows_equal_the_fpv_source_and_the_sphere_in_view() -> None:
    keys = Keys("fpvt")
    port = free_tcp_port()
    settings = FpvNodeSettings(camera="cam", hfov_deg=HFOV, label_groups={1: "tree"},
                               d_safe=D_SAFE, percentile=0.0, min_pixels=4, image_stale_s=0.3)
    node = FpvConstraintNode(keys, settings, ("person", "tree"), BusSettings(listen=port))
    direct = FpvConstraintSource(CameraIntrinsics.from_fov(W, H, HFOV), node.fpv_settings)
    got: list[M.ConstraintArray] = []
    cam = np.array([1.0, -2.0, 1.5])
    with node, open_session(BusSettings(connect=(f"tcp/127.0.0.1:{port}",))) as s:
        s.declare_subscriber(keys.constraints.key, lambda x: got.append(
            M.decode(keys.constraints.ros_type, x.payload.to_bytes())))
        pubs = {"pose": s.declare_publisher(keys.pose("cam").key),
                "depth": s.declare_publisher(keys.image("depth").key),
                "labels": s.declare_publisher(keys.image("labels").key)}
        time.sleep(0.3)
        for i, (yaw, dist) in enumerate([(0.3, 3.0), (1.2, 2.2), (-0.4, 1.6)]):
            r_wc = yaw_optical(yaw)
            centre = cam + dist * r_wc[:, 2]                    # on the optical axis
            radius = 0.6
            depth, labels = sphere_frame(cam, r_wc, centre, radius)
            stamp = 1_000_000_000 + i * 33_000_000
            n = len(got)
            frame = (pubs, stamp, depth, labels, cam, r_wc)
            assert wait_until(lambda n=n: len(got) > n, timeout_s=5.0,
                              each=lambda f=frame: publish_frame(*f))
            msg = got[n]
            assert msg.stamp_ns == stamp
            rows = msg.constraints
            sent = quaternion_to_matrix(matrix_to_quat_xyzw(r_wc), "xyzw")   # as on the wire
            want = direct.constraints(depth, labels, RigidPose(sent, cam))
            np.testing.assert_array_equal(rows.h, want.h)
            np.testing.assert_array_equal(rows.grad, want.grad)
            np.testing.assert_array_equal(rows.group, [1])
            # closed form: the nearest surface point is on the axis, dist - radius away,
            # and the clearance grows away from the centre
            assert rows.h[0] == pytest.approx(dist - radius - D_SAFE, abs=1e-5)
            np.testing.assert_allclose(rows.grad[0], -(centre - cam) / dist, atol=1e-9)
        assert node.status().watchdog == M.WATCHDOG_OK

        # garbage: labels of another size -> dropped, counted, WARN; the node keeps running
        r_wc = yaw_optical(0.0)
        depth, labels = sphere_frame(cam, r_wc, cam + 2.0 * r_wc[:, 2], 0.5)
        publish_frame(pubs, 2_000_000_000, depth, labels[:-1], cam, r_wc)
        assert wait_until(lambda: node.counters.get("dropped/frame/garbage") >= 1, timeout_s=5.0)
        st = node.status()
        assert st.watchdog == M.WATCHDOG_WARN and "aligned" in st.message
        n = len(got)
        assert wait_until(lambda: len(got) > n, timeout_s=5.0,
                          each=lambda: publish_frame(pubs, 2_100_000_000, depth, labels, cam,
                                                     r_wc))
        assert node.running

        # an image without a camera pose produces no rows; nothing at all trips the status
        n = len(got)
        pubs["depth"].put(M.encode(M.Image.from_array(depth, "32FC1", 2_200_000_000)))
        pubs["labels"].put(M.encode(M.Image.from_array(labels, "mono8", 2_200_000_000)))
        time.sleep(0.4)
        assert len(got) == n
        st = node.status()
        assert st.watchdog == M.WATCHDOG_TRIPPED and "pose" in st.message


def test_settings_name_the_bad_field() -> None:
    with pytest.raises(ValidationError, match="fpv.label_group"):
        FpvNodeSettings.from_mapping({"label_group": {}})
    with pytest.raises(ValidationError, match="fpv.d_safe"):
        FpvNodeSettings.from_mapping({"d_safe": -1.0})
    with pytest.raises(ValidationError, match="not in the rig"):
        FpvNodeSettings(label_groups={"1": "wall"}).source_settings(("tree",))
    s = FpvNodeSettings.from_mapping({"label_groups": {"3": "tree", "4": 0}})
    assert s.source_settings(("person", "tree")).label_groups == {3: 1, 4: 0}
