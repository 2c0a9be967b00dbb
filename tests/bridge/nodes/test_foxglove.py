"""The live view (``lfh run foxglove``) and the scene converter of recordings.

Live: the bundled simulated rig runs (``lfh up``, own port and robot id), the
viewer runs as its own process (``lfh run foxglove``), and a WebSocket
client written here with ``websockets`` speaks the Foxglove protocol
(``subscribe``, binary message-data frames), decodes every message with the
schema the server advertised (protobuf descriptors, JSON schemas) and
compares it with the world and with the bus force seen by a Zenoh subscriber
of its own. Recordings: the converter's MCAP is read back with the ``mcap``
library and decoded with the schemas stored in it.
"""

from __future__ import annotations

import asyncio
import base64
import json
import math
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("foxglove")
zenoh = pytest.importorskip("zenoh")
websockets = pytest.importorskip("websockets")
protobuf = pytest.importorskip("google.protobuf")

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from bridge.nodes import foxglove_scene as S  # noqa: E402
from lfh_casadi.cli.rig import load_rig, sim_rig_path  # noqa: E402
from lfh_casadi.constraints.primitives import Box, Cylinder, Sphere  # noqa: E402
from lfh_casadi.constraints.rigid import RigidPose, quaternion_to_matrix  # noqa: E402
from lfh_casadi.errors import ValidationError  # noqa: E402
from lfh_casadi.scripted.synthetic import FlightConfig, make_world  # noqa: E402
from tests.support import REPO_ROOT  # noqa: E402
from tests.support.net import free_tcp_port, loopback_endpoint, wait_until  # noqa: E402
from tests.support.processes import interrupt_all  # noqa: E402

ROBOT = "fxtest"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def lfh(*args: str) -> list[str]:
    return [sys.executable, "-m", "lfh_casadi.cli.main", *args]


# ------------------------------------------------------------------ decoding helpers


class SchemaDecoder:
    """Decodes a channel's messages with the schema it was advertised with."""

    def __init__(self, schema_name: str, encoding: str, schema: bytes) -> None:
        self.encoding = encoding
        if encoding == "protobuf":
            fds = descriptor_pb2.FileDescriptorSet.FromString(schema)
            pool = descriptor_pool.DescriptorPool()
            for f in fds.file:
                pool.Add(f)
            self.cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
        elif encoding == "json":
            self.schema = json.loads(schema) if schema else {}
        else:
            raise AssertionError(f"unexpected encoding {encoding!r}")

    def decode(self, data: bytes):
        if self.encoding == "protobuf":
            return self.cls.FromString(data)
        msg = json.loads(data)
        check_json(msg, self.schema)
        return msg


def check_json(value, schema: dict, where: str = "$") -> None:
    """A small JSON-schema check: types, required keys, nested objects."""
    types = {"object": dict, "number": (int, float), "integer": int, "string": str}
    t = schema.get("type")
    if t is not None:
        assert isinstance(value, types[t]), f"{where}: {value!r} is not {t}"
    if t == "object":
        for k in schema.get("required", []):
            assert k in value, f"{where}: missing {k!r}"
        for k, v in value.items():
            sub = schema.get("properties", {}).get(k) or schema.get("additionalProperties")
            if isinstance(sub, dict):
                check_json(v, sub, f"{where}.{k}")


async def collect(port: int, topics: set[str], seconds: float) -> dict:
    """Subscribe to ``topics`` and decode what arrives for ``seconds``."""
    out: dict = {"advertised": {}, "messages": {t: [] for t in topics}}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                  max_size=None) as ws:
        out["subprotocol"] = ws.subprotocol
        chans: dict[int, tuple[str, SchemaDecoder]] = {}
        subscribed = False
        loop = asyncio.get_running_loop()
        t_end = loop.time() + seconds
        while loop.time() < t_end:
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.01, t_end - loop.time()))
            except asyncio.TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    subs = []
                    for c in msg["channels"]:
                        out["advertised"][c["topic"]] = c
                        if c["topic"] in topics:
                            raw = c["schema"].encode()
                            schema = base64.b64decode(raw) if c["encoding"] == "protobuf" else raw
                            chans[c["id"]] = (c["topic"], SchemaDecoder(c["schemaName"],
                                                                        c["encoding"], schema))
                            subs.append({"id": c["id"], "channelId": c["id"]})
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        subscribed = True
                continue
            op, sub_id, log_ns = struct.unpack_from("<BIQ", frame)
            assert op == 1 and subscribed
            topic, dec = chans[sub_id]
            out["messages"][topic].append((log_ns, dec.decode(frame[13:])))
    return out


# ------------------------------------------------------------------ geometry (no server)


def test_an_arrow_quaternion_turns_x_onto_the_vector():
    rng = np.random.default_rng(3)
    vs = list(rng.normal(size=(200, 3))) + [np.array([-1.0, 0, 0]), np.array([1.0, 0, 0]),
                                            np.array([-1.0, 1e-12, 0])]
    for v in vs:
        q = S.arrow_quat_xyzw(v)
        r = quaternion_to_matrix(np.array(q), "xyzw")
        np.testing.assert_allclose(r @ [1.0, 0, 0], v / np.linalg.norm(v), atol=1e-9)
        assert abs(np.linalg.norm(q) - 1) < 1e-12


def test_a_rows_boundary_point_lies_d_safe_from_its_obstacle():
    # closed form: along the distance gradient the distance falls linearly to the surface
    cfg = FlightConfig()
    world = make_world(0)
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(300):
        x_p = world.waypoints[rng.integers(len(world.waypoints))] + rng.normal(scale=1.0, size=3)
        rows = world.constraints(x_p, cfg.d_safe, cfg.activation)
        b = S.boundary_points(rows, x_p)
        for i in range(rows.m):
            dists = [ob.shape.distance(b[i][None])[0][0] for ob in world.obstacles
                     if ob.group == rows.group[i]]
            if rows.h[i] + cfg.d_safe > 0:  # outside the obstacle
                assert min(abs(d - cfg.d_safe) for d in dists) < 1e-6
                checked += 1
    assert checked > 50


def test_a_rotated_obstacle_is_placed_as_its_pose_says():
    pose = RigidPose.from_yaw(0.7, [1.0, -2.0, 0.5])
    box = Box((0.3, 0.1, 0.75), (2.1, 0.9, 0.75))
    q = np.array([0.0, 0.0, math.sin(0.35), math.cos(0.35)])
    ob = S.SceneObstacle.from_shape("car", 1, box, pose.translation, q)
    np.testing.assert_allclose(ob.center_m, pose.to_world(np.array(box.center)), atol=1e-12)
    np.testing.assert_allclose(ob.size_m, [4.2, 1.8, 1.5])
    cyl = S.SceneObstacle.from_shape("tree", 2, Cylinder((0, 0, 0), 0.4), max_height_m=6.0)
    assert cyl.kind == "cylinder" and cyl.size_m == (0.8, 0.8, 6.0)
    assert S.SceneObstacle.from_shape("p", 0, Sphere((1.0, 2.0), 0.5)).center_m == (1, 2, 0)


@pytest.mark.parametrize(("field", "value"), [("port", 70000), ("rate_hz", 0.0),
                                              ("host", ""), ("force_scale_m_per_n", -1.0),
                                              ("image_hz", -1.0)])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValidationError, match=field):
        S.FoxgloveSettings(**{field: value})


def test_an_unknown_setting_in_a_table_is_named():
    with pytest.raises(ValidationError, match="colour"):
        S.FoxgloveSettings.from_mapping({"colour": 1})


def test_a_port_in_use_is_a_clear_error():
    import socket

    from bridge.nodes.foxglove import FoxgloveNode

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        node = FoxgloveNode(Keys(ROBOT), S.FoxgloveSettings(port=s.getsockname()[1]),
                            BusSettings())
        with pytest.raises(ValidationError, match="port"):
            node.start()
        assert node.session is None


def test_the_shipped_layout_is_the_generated_one_and_names_served_topics():
    from bridge.nodes.foxglove_layout import layout_json

    shipped = (REPO_ROOT / "lfh_casadi" / "data" / "foxglove-layout.json").read_text()
    assert json.loads(shipped) == json.loads(layout_json())
    topics = set()

    def walk(x):
        if isinstance(x, dict):
            for k, v in x.items():
                if k == "topics" and isinstance(v, dict):
                    topics.update(v)
                elif k in ("value", "imageTopic", "topicPath") and isinstance(v, str):
                    topics.add(v.split(".")[0].split("{")[0])
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)

    walk(json.loads(shipped))
    served = {S.TOPIC_TF, S.TOPIC_DRONE, S.TOPIC_CONSTRAINTS, S.TOPIC_OBSTACLES, S.TOPIC_FORCE,
              S.TOPIC_WATCHDOG, S.TOPIC_REPLAY}
    assert topics, "the layout names no topic"
    assert {t for t in topics if not t.startswith(S.IMAGE_TOPIC_PREFIX)} <= served
    assert {S.TOPIC_DRONE, S.TOPIC_FORCE, S.TOPIC_OBSTACLES, S.TOPIC_REPLAY} <= topics


# ------------------------------------------------------------------ the live rig


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """The bundled rig (recorded) with ``lfh run foxglove`` attached; a Zenoh force log."""
    tmp = tmp_path_factory.mktemp("fox")
    port = free_tcp_port()
    text = sim_rig_path().read_text()
    text = text.replace('robot = "sim1"', f'robot = "{ROBOT}"')
    text = text.replace('endpoint = "tcp/127.0.0.1:7448"',
                        f'endpoint = "{loopback_endpoint(port)}"')
    rig_file = tmp / "rig.toml"
    rig_file.write_text(text)
    rig = load_rig(rig_file)
    out = tmp / "flight"
    ws_port = free_tcp_port()
    up = subprocess.Popen(lfh("up", str(rig_file), "--out", str(out)), cwd=tmp,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    viewer = subprocess.Popen(lfh("run", "foxglove", "--rig", str(rig_file), "--connect",
                                  rig.endpoint, "--port", str(ws_port)), cwd=tmp,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    logs: dict[str, list[str]] = {"up": [], "viewer": []}
    for name, p in (("up", up), ("viewer", viewer)):
        threading.Thread(target=lambda p=p, n=name: logs[n].extend(p.stdout),
                         daemon=True).start()
    forces: dict[int, np.ndarray] = {}
    lock = threading.Lock()

    def on_force(s):
        msg = M.decode_force(s.payload.to_bytes())
        with lock:
            forces[msg.stamp_ns] = msg.force_n

    try:
        with open_session(BusSettings(connect=(rig.endpoint,)).to_zenoh()) as session:
            sub = session.declare_subscriber(Keys(ROBOT).force.key, on_force)
            import socket

            def ws_up():
                try:
                    with socket.create_connection(("127.0.0.1", ws_port), timeout=0.2):
                        return True
                except OSError:
                    return False

            assert wait_until(ws_up, 90, 0.2), "".join(logs["viewer"])
            assert wait_until(lambda: len(forces) > 500, 60, 0.1), "".join(logs["up"])
            topics = {S.TOPIC_DRONE, S.TOPIC_OBSTACLES, S.TOPIC_CONSTRAINTS, S.TOPIC_FORCE,
                      S.TOPIC_TF, S.TOPIC_WATCHDOG}
            got = asyncio.run(collect(ws_port, topics, 6.0))
            time.sleep(0.3)
            sub.undeclare()
            with lock:
                got["bus_forces"] = dict(forces)
    finally:
        interrupt_all(viewer, up)
    got.update(rig=rig, rig_file=rig_file, out=out, logs=logs, codes=(viewer.returncode,
                                                                      up.returncode))
    return got


def test_the_viewer_advertises_the_scene_with_foxglove_schemas(live):
    adv = live["advertised"]
    assert live["subprotocol"] == "foxglove.sdk.v1"
    assert adv[S.TOPIC_DRONE]["schemaName"] == "foxglove.SceneUpdate"
    assert adv[S.TOPIC_OBSTACLES]["schemaName"] == "foxglove.SceneUpdate"
    assert adv[S.TOPIC_CONSTRAINTS]["schemaName"] == "foxglove.SceneUpdate"
    assert adv[S.TOPIC_TF]["schemaName"] == "foxglove.FrameTransforms"
    assert adv[S.TOPIC_FORCE]["encoding"] == "json"
    for t in (S.TOPIC_DRONE, S.TOPIC_OBSTACLES, S.TOPIC_FORCE, S.TOPIC_TF, S.TOPIC_CONSTRAINTS):
        assert len(live["messages"][t]) >= 1, t


def test_the_scene_obstacles_are_the_worlds(live):
    world = make_world(live["rig"].sim.seed)
    msgs = live["messages"][S.TOPIC_OBSTACLES]
    _, upd = msgs[-1]
    by_id = {e.id: e for e in upd.entities}
    assert set(by_id) == {f"obstacle/{o.name}" for o in world.obstacles}
    for o in world.obstacles:
        e = by_id[f"obstacle/{o.name}"]
        prims = list(e.spheres) + list(e.cubes) + list(e.cylinders)
        assert len(prims) == 1
        p = prims[0].pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], o.shape.center, atol=1e-9)
        size = prims[0].size
        if isinstance(o.shape, Sphere):
            assert len(e.spheres) == 1
            np.testing.assert_allclose([size.x, size.y, size.z], [2 * o.shape.radius] * 3)
        elif isinstance(o.shape, Box):
            assert len(e.cubes) == 1
            np.testing.assert_allclose([size.x, size.y, size.z], 2 * np.array(o.shape.half))
        else:
            assert len(e.cylinders) == 1
            np.testing.assert_allclose([size.x, size.z], [2 * o.shape.radius,
                                                          2 * o.shape.half_height])
        assert dict((kv.key, kv.value) for kv in e.metadata)["group"] == \
            world.group_names[o.group]


def _arrow_vector(a) -> np.ndarray:
    q = a.pose.orientation
    r = quaternion_to_matrix(np.array([q.x, q.y, q.z, q.w]), "xyzw")
    return (a.shaft_length + a.head_length) * (r @ [1.0, 0.0, 0.0])


def test_the_force_arrow_equals_the_bus_force(live):
    scale = S.FoxgloveSettings().force_scale_m_per_n
    bus = live["bus_forces"]
    checked = nonzero = 0
    for _, upd in live["messages"][S.TOPIC_DRONE]:
        (e,) = upd.entities
        meta = {kv.key: kv.value for kv in e.metadata}
        stamp = int(meta["force_stamp_ns"])
        if stamp not in bus:
            continue
        f = bus[stamp]
        names = meta["arrows"].split(",") if meta["arrows"] else []
        np.testing.assert_allclose([float(v) for v in meta["force_n"].split()], f, atol=1e-9)
        if np.linalg.norm(f) * scale > 1e-6:
            arrow = e.arrows[names.index("force")]
            np.testing.assert_allclose(_arrow_vector(arrow), scale * f, atol=1e-6)
            p = arrow.pose.position
            s = e.spheres[0].pose.position
            assert (p.x, p.y, p.z) == (s.x, s.y, s.z)  # drawn at the drone
            nonzero += 1
        else:
            assert "force" not in names
        checked += 1
    assert checked >= 20 and nonzero >= 1, (checked, nonzero)


def test_the_force_series_equals_the_bus_force_and_u_cbf_is_u_ref_plus_f_over_k_f(live):
    bus = live["bus_forces"]
    k_f = live["rig"].haptic.k_f
    checked = with_sample = 0
    for _, msg in live["messages"][S.TOPIC_FORCE]:
        if msg["stamp_ns"] in bus:
            f = bus[msg["stamp_ns"]]
            np.testing.assert_allclose([msg["force_n"][a] for a in "xyz"], f, atol=1e-9)
            assert msg["norm_n"] == pytest.approx(float(np.linalg.norm(f)), abs=1e-9)
            checked += 1
        if "u_ref" in msg and msg["sample_stamp_ns"] in bus:
            u_ref = np.array([msg["u_ref"][a] for a in "xyz"])
            u_cbf = np.array([msg["u_cbf"][a] for a in "xyz"])
            # the sample's step published this force (same stamp)
            np.testing.assert_allclose(k_f * (u_cbf - u_ref), bus[msg["sample_stamp_ns"]],
                                       atol=1e-6)
            with_sample += 1
    assert checked >= 20 and with_sample >= 20


def test_the_constraint_rows_sit_d_safe_from_an_obstacle_of_their_group(live):
    world = make_world(live["rig"].sim.seed)
    d_safe = FlightConfig().d_safe
    from drivers.sim.world import GROUP_RGBA

    colors = S.group_colors(world.group_names, GROUP_RGBA)
    rows = 0
    errors = []
    for _, upd in live["messages"][S.TOPIC_CONSTRAINTS]:
        for e in upd.entities:
            meta = {kv.key: kv.value for kv in e.metadata}
            for i, a in enumerate(e.arrows):
                group = int(meta[f"row{i}"].split()[0].split("=")[1])
                h = float(meta[f"row{i}"].split()[1].split("=")[1])
                if h + d_safe <= 0:
                    continue
                b = np.array([a.pose.position.x, a.pose.position.y, a.pose.position.z])
                dists = [ob.shape.distance(b[None])[0][0] for ob in world.obstacles
                         if ob.group == group]
                errors.append(min(abs(d - d_safe) for d in dists))
                c = a.color
                assert (c.r, c.g, c.b) == pytest.approx(colors[group][:3], abs=1e-6)
                rows += 1
    assert rows >= 1
    # drawn from the state with the rows' stamp: exact, unless that state was lost or came
    # after the rows on a loaded machine (then the newest one before it: off by the drone's
    # motion in the meantime, a few mm at 1.5 m/s)
    errors = np.asarray(errors)
    assert np.mean(errors < 1e-6) >= 0.8 and errors.max() < 0.05, errors


def test_the_drone_transform_and_the_watchdog_arrive(live):
    tfs = [m for _, m in live["messages"][S.TOPIC_TF]]
    assert any(t.child_frame_id == "base_link" and t.parent_frame_id == "world"
               for m in tfs for t in m.transforms)
    nodes = set()
    for _, m in live["messages"][S.TOPIC_WATCHDOG]:
        nodes |= set(m["nodes"])
    assert {"haptic", "sim", "stylus"} <= nodes


def test_the_viewer_and_the_rig_stop_cleanly(live):
    assert live["codes"][0] == 0, "".join(live["logs"]["viewer"])
    assert live["codes"][1] == 0, "".join(live["logs"]["up"])


# ------------------------------------------------------------------ recordings


def test_a_recording_gets_scene_topics_that_decode_with_the_stored_schemas(live, tmp_path):
    from mcap.reader import make_reader

    from bridge.recording.reader import read_messages

    scene = tmp_path / "scene.mcap"
    r = subprocess.run(lfh("run", "foxglove", "--rig", str(live["rig_file"]), "--scene-from",
                           str(live["out"]), "--out", str(scene)),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    recorded = {}  # the force of each step, from its force or its sample message
    keys = Keys(ROBOT)
    for m in read_messages(live["out"]):
        if m.key == keys.force.key:
            f = M.decode_force(m.data)
            recorded.setdefault(f.stamp_ns, f.force_n)
        elif m.key == keys.sample.key:
            smp = M.decode(M.Sample.ros_type, m.data)
            recorded.setdefault(smp.stamp_ns, np.pad(smp.force_n, (0, 3 - smp.dim)))
    decoders: dict[int, tuple[str, SchemaDecoder]] = {}
    got: dict[str, list] = {}
    with open(scene, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            if channel.id not in decoders:
                decoders[channel.id] = (channel.topic, SchemaDecoder(
                    schema.name, channel.message_encoding, schema.data))
            topic, dec = decoders[channel.id]
            got.setdefault(topic, []).append(dec.decode(message.data))
    assert {S.TOPIC_DRONE, S.TOPIC_OBSTACLES, S.TOPIC_FORCE, S.TOPIC_TF} <= set(got)
    world = make_world(live["rig"].sim.seed)
    ids = {e.id for e in got[S.TOPIC_OBSTACLES][0].entities}
    assert ids == {f"obstacle/{o.name}" for o in world.obstacles}
    checked = 0
    for msg in got[S.TOPIC_FORCE]:
        if msg["stamp_ns"] in recorded:
            np.testing.assert_allclose([msg["force_n"][a] for a in "xyz"],
                                       recorded[msg["stamp_ns"]], atol=1e-9)
            checked += 1
    assert checked >= 0.9 * len(got[S.TOPIC_FORCE]) and checked >= 20
    with pytest.raises(ValidationError, match="out"):  # never overwrites
        S.write_scene_mcap(live["out"], scene)


# ------------------------------------------------------------------ the MuJoCo rig: FPV frames


@pytest.fixture(scope="module")
def live_mujoco(tmp_path_factory):
    """The bundled rig with the MuJoCo FPV simulator (no recorder) and the viewer attached."""
    from drivers.sim import render as render_mod

    render_mod.use_egl()
    pytest.importorskip("mujoco")
    if render_mod.missing_egl_packages():
        pytest.skip(f"EGL rendering needs {render_mod.missing_egl_packages()}")
    tmp = tmp_path_factory.mktemp("foxmj")
    robot = "fxmujoco"
    text = sim_rig_path().read_text()
    text = text.replace('robot = "sim1"', f'robot = "{robot}"')
    text = text.replace('endpoint = "tcp/127.0.0.1:7448"',
                        f'endpoint = "{loopback_endpoint(free_tcp_port())}"')
    text = text.replace("[sim]\n", '[sim]\nsimulator = "mujoco-fpv"\n')
    rig_file = tmp / "rig.toml"
    rig_file.write_text(text)
    rig = load_rig(rig_file)
    assert rig.sim.simulator == "mujoco-fpv"
    ws_port = free_tcp_port()
    up = subprocess.Popen(lfh("up", str(rig_file), "--no-record"), cwd=tmp,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    viewer = subprocess.Popen(lfh("run", "foxglove", "--rig", str(rig_file), "--connect",
                                  rig.endpoint, "--port", str(ws_port)), cwd=tmp,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    logs: dict[str, list[str]] = {"up": [], "viewer": []}
    for name, p in (("up", up), ("viewer", viewer)):
        threading.Thread(target=lambda p=p, n=name: logs[n].extend(p.stdout),
                         daemon=True).start()
    images: dict[tuple[str, int], M.Image] = {}
    lock = threading.Lock()
    keys = Keys(robot)

    def on_image(s):
        msg = M.decode(M.Image.ros_type, s.payload.to_bytes())
        with lock:
            images[(str(s.key_expr).rsplit("/", 1)[-1], msg.stamp_ns)] = msg

    try:
        with open_session(BusSettings(connect=(rig.endpoint,)).to_zenoh()) as session:
            sub = session.declare_subscriber(keys.family("image"), on_image)
            import socket

            def ws_up():
                try:
                    with socket.create_connection(("127.0.0.1", ws_port), timeout=0.2):
                        return True
                except OSError:
                    return False

            assert wait_until(ws_up, 90, 0.2), "".join(logs["viewer"])
            assert wait_until(lambda: len(images) > 10, 90, 0.2), "".join(logs["up"])
            topics = {S.IMAGE_TOPIC_PREFIX + "rgb", S.IMAGE_TOPIC_PREFIX + "depth",
                      S.TOPIC_OBSTACLES}
            got = asyncio.run(collect(ws_port, topics, 5.0))
            time.sleep(0.3)
            sub.undeclare()
            with lock:
                got["bus_images"] = dict(images)
    finally:
        interrupt_all(viewer, up)
    got.update(logs=logs, codes=(viewer.returncode, up.returncode))
    return got


def test_the_fpv_frames_are_the_bus_images(live_mujoco):
    bus = live_mujoco["bus_images"]
    for camera, encoding in (("rgb", "rgb8"), ("depth", "32FC1")):
        msgs = live_mujoco["messages"][S.IMAGE_TOPIC_PREFIX + camera]
        assert msgs, camera
        matched = 0
        for _, img in msgs:
            stamp = img.timestamp.seconds * 1_000_000_000 + img.timestamp.nanos
            ref = bus.get((camera, stamp))
            if ref is None:
                continue
            assert (img.width, img.height, img.encoding, img.step) == (
                ref.width, ref.height, encoding, ref.step)
            assert img.data == np.asarray(ref.data).tobytes()
            matched += 1
        assert matched >= 1, camera
    assert live_mujoco["codes"] == (0, 0), live_mujoco["logs"]


def test_the_mujoco_worlds_obstacles_are_drawn_where_they_stand(live_mujoco):
    from drivers.sim.world import default_world

    world = default_world()
    _, upd = live_mujoco["messages"][S.TOPIC_OBSTACLES][-1]
    by_id = {e.id: e for e in upd.entities}
    assert set(by_id) == {f"obstacle/{o.name}" for o in world.obstacles}
    for o in world.obstacles:
        e = by_id[f"obstacle/{o.name}"]
        (prim,) = list(e.cubes) + list(e.cylinders) + list(e.spheres)
        p, q = prim.pose.position, prim.pose.orientation
        np.testing.assert_allclose([p.x, p.y, p.z],
                                   o.pose.to_world(np.array(o.shape.center)), atol=1e-9)
        r = quaternion_to_matrix(np.array([q.x, q.y, q.z, q.w]), "xyzw")
        np.testing.assert_allclose(r, o.pose.rotation, atol=1e-9)


# ------------------------------------------------------------------ a rig without a world


def test_without_a_world_the_view_draws_what_the_bus_says(tmp_path):
    """The MAVLink rig's case: no simulator, so no obstacles; a driver's state, mocap, rows."""
    from bridge.nodes.foxglove import FoxgloveNode
    from lfh_casadi.constraints.rows import ConstraintSet

    keys = Keys("fxbare")
    ep = loopback_endpoint()
    ws_port = free_tcp_port()
    node = FoxgloveNode(keys, S.FoxgloveSettings(port=ws_port), BusSettings(listen=(ep,)),
                        group_names=("wall", "post"))
    x_p = np.array([1.0, 2.0, 1.5])
    d_safe = 0.3
    # a wall x = 5 (h = 5 - x - d_safe, g = -e_x) and a post on the y axis line
    # x = 1, y = 4 (h = 4 - y - d_safe, g = -e_y): boundaries at x = 4.7 and y = 3.7
    rows = ConstraintSet(np.array([5 - x_p[0] - d_safe, 4 - x_p[1] - d_safe]),
                         np.array([[-1.0, 0, 0], [0, -1.0, 0]]), np.zeros((2, 3, 3)),
                         np.array([0, 1]))
    force = np.array([-0.6, -0.2, 0.0])
    with node, open_session(BusSettings(connect=(ep,)).to_zenoh()) as session:
        pubs = {}

        def put(key, msg):
            if key not in pubs:
                pubs[key] = session.declare_publisher(key)
            pubs[key].put(M.encode(msg))

        def publish():
            t = time.time_ns()
            put(keys.state.key, M.State(x_p, [0.5, 0, 0], stamp_ns=t))
            put(keys.constraints.key, M.ConstraintArray(rows, t, "world"))
            put(keys.force.key, M.Force(force, stamp_ns=t))
            put(keys.force.key, M.Force([9.0, 9.0, 9.0], stamp_ns=t + 1, frame_id="odom"))
            put(keys.pose("tree_3").key, M.Pose([7.0, 1.0, 0.0], [0, 0, 0, 1], stamp_ns=t))

        stop = threading.Event()

        def loop():
            while not stop.is_set():
                publish()
                time.sleep(0.01)

        th = threading.Thread(target=loop, daemon=True)
        th.start()
        try:
            got = asyncio.run(collect(ws_port, {S.TOPIC_DRONE, S.TOPIC_CONSTRAINTS,
                                                S.TOPIC_OBSTACLES, S.TOPIC_TF}, 2.5))
        finally:
            stop.set()
            th.join(2)
        assert node.counters.get("dropped/frame") > 0
    assert got["messages"][S.TOPIC_OBSTACLES] == []
    frames = {t.child_frame_id: t for _, m in got["messages"][S.TOPIC_TF] for t in m.transforms}
    assert {"base_link", "tree_3"} <= set(frames)
    tr = frames["tree_3"].translation
    assert (tr.x, tr.y, tr.z) == (7.0, 1.0, 0.0)
    _, upd = got["messages"][S.TOPIC_DRONE][-1]
    (e,) = upd.entities
    names = {kv.key: kv.value for kv in e.metadata}["arrows"].split(",")
    np.testing.assert_allclose(_arrow_vector(e.arrows[names.index("force")]), 0.5 * force,
                               atol=1e-9)  # never the 'odom' force
    _, upd = got["messages"][S.TOPIC_CONSTRAINTS][-1]
    (e,) = upd.entities
    heads = sorted((a.pose.position.x, a.pose.position.y, a.pose.position.z) for a in e.arrows)
    np.testing.assert_allclose(heads, [(1.0, 3.7, 1.5), (4.7, 2.0, 1.5)], atol=1e-12)
    dirs = sorted(tuple(np.round(_arrow_vector(a) / 0.4, 12)) for a in e.arrows)
    assert dirs == [(-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)]


def test_without_the_sdk_the_command_names_the_extra(monkeypatch, capsys):
    import lfh_casadi.cli.main as cli

    monkeypatch.setitem(sys.modules, "foxglove", None)
    assert cli.main(["run", "foxglove", "--seconds", "1"]) == 2
    err = capsys.readouterr().err
    assert "foxglove-sdk" in err and ".[viz]" in err


def test_a_rig_file_can_name_the_viewer_and_its_settings(tmp_path):
    from lfh_casadi.cli.rig import parse_rig
    from lfh_casadi.cli.up import node_command

    doc = {"robot": "r1", "nodes": ["haptic", "sim", "stylus", "foxglove"],
           "gains": {"person": {"k1": 1.0, "k2": 2.0}},
           "foxglove": {"port": 0, "rate_hz": 15.0}}
    rig = parse_rig(doc, tmp_path / "rig.toml")
    assert rig.foxglove == S.FoxgloveSettings(port=0, rate_hz=15.0)
    cmd = node_command("foxglove", rig, None, "tcp/127.0.0.1:7448")
    assert cmd[2:4] == ["lfh_casadi.cli.run", "foxglove"] and "--rig" in cmd
    assert "foxglove" not in parse_rig({k: v for k, v in doc.items() if k != "nodes"}).nodes
    with pytest.raises(ValidationError, match="colour"):
        parse_rig({**doc, "foxglove": {"colour": 1}})


def test_a_replayed_edit_is_plotted_with_the_editors_scale(tmp_path):
    """``lfh annotate --replay``'s Replay messages become the ``/lfh/replay`` series."""
    from bridge.nodes.foxglove import FoxgloveNode
    from bridge.replay import ForceReplay

    keys = Keys("fxreplay")
    ep = loopback_endpoint()
    ws_port = free_tcp_port()
    node = FoxgloveNode(keys, S.FoxgloveSettings(port=ws_port), BusSettings(listen=(ep,)))
    t = 10.0 + np.arange(600) * 0.005                     # 3 s at 200 Hz
    f0 = np.column_stack([2.0 + np.sin(t), np.cos(t), 0.1 * t])
    rho = 0.5 + 0.4 * np.sin(2.0 * t)                      # the editor's scale
    with node, ForceReplay(keys, BusSettings(connect=(ep,))) as replay:
        wait_until(lambda: len(list(replay.session.info.peers_zid())) > 0, 10.0)
        time.sleep(0.3)
        replay.start(t, rho[:, None] * f0, rho_hat=rho, force0_n=f0)
        got = asyncio.run(collect(ws_port, {S.TOPIC_REPLAY}, 3.0))
        replay.stop()
    schema = json.loads(got["advertised"][S.TOPIC_REPLAY]["schema"])
    msgs = [m for _, m in got["messages"][S.TOPIC_REPLAY]]
    assert len(msgs) > 20, len(msgs)          # decimated to the display rate (30 Hz)
    by_stamp = {int(s): j for j, s in enumerate(np.round(t * 1e9).astype(np.int64))}
    for m in msgs:
        check_json(m, schema)
        j = by_stamp[m["stamp_ns"]]
        assert m["t"] == t[j] and m["rho_hat"] == rho[j]
        assert m["norm0_n"] == pytest.approx(np.linalg.norm(f0[j]), rel=1e-12)
        assert m["norm_n"] == pytest.approx(rho[j] * np.linalg.norm(f0[j]), rel=1e-12)
    seen = np.array([m["rho_hat"] for m in msgs])
    assert seen.max() - seen.min() > 0.3      # the series follows the scale, not one value
