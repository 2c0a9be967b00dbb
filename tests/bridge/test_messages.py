"""Bus messages: CDR round trips, the shipped .msg files, validation, safe decoding."""

from __future__ import annotations

import dataclasses
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from bridge import decoding as D
from bridge import keys as K
from bridge import messages as M
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError
from tests.support import REPO_ROOT

MSG_PKG = REPO_ROOT / "bridge" / "msg" / "lfh_msgs"

# ------------------------------------------------------------------ builders


def rows(m: int = 4, d: int = 3, seed: int = 0) -> ConstraintSet:
    rng = np.random.default_rng(seed)
    hess = rng.normal(size=(m, d, d))
    return ConstraintSet(rng.uniform(0.1, 2.0, m), rng.normal(size=(m, d)),
                         hess + hess.transpose(0, 2, 1), rng.integers(0, 2, m))


def gains() -> M.Gains:
    return M.Gains(("people", "trees"), [1.5, 0.5], [3.0, 1.0], "nominal", 1_700_000_000_000)


def sample(d: int = 3, m: int = 4, seq: int = 42) -> M.Sample:
    rng = np.random.default_rng(seq)
    return M.Sample(
        stamp_ns=1_700_000_000_123_456_789, t=12.345, x_p=rng.normal(size=d),
        x_v=rng.normal(size=d), x_vd=rng.normal(size=d), u_ref=rng.normal(size=d),
        constraints=M.ConstraintArray(rows(m, d), 1_700_000_000_100_000_000, "world"),
        gains=gains(), k_f=2.0, dt_ref=0.25, force_n=rng.normal(size=d), status=1 | 2,
        seq=seq, f_max=5.0)


def examples() -> list:
    q = np.array([0.0, 0.0, np.sin(0.3), np.cos(0.3)])
    return [
        M.VelocityCommand([0.5, -0.2, 0.1], [0.0, 0.0, 0.3], 123_456_789_012, "world"),
        M.VelocityCommand([0.5, -0.2]),
        M.State([1.0, 2.0, 3.0], [0.4, -0.1, 0.2], q, [0.0, 0.1, 0.2], 5_000_000_001),
        M.ConstraintArray(rows(5), 77, "world"),
        M.ConstraintArray(rows(3, d=2), 78),
        M.ConstraintArray(ConstraintSet.empty(3)),
        M.Force([1.0, -2.0, 0.5], stamp_ns=999),
        sample(),
        sample(d=2, m=0),
        gains(),
        M.Image.from_array(np.arange(12, dtype=np.float32).reshape(3, 4), "32FC1", 10, "fpv"),
        M.Image.from_array(np.arange(24, dtype=np.uint8).reshape(2, 4, 3), "rgb8"),
        M.Image(2, 3, "mono8", bytes(range(8)), step=4),
        M.Pose([0.1, 0.2, 0.3], [0.0, np.sin(0.2), 0.0, np.cos(0.2)], 31, "mocap"),
        M.Status("haptic_loop", {"loop": 998.7, "state": 100.2},
                 {"dropped/lfh/r1/cmd_vel/malformed": 3, "relaxed": 2**40},
                 M.WATCHDOG_WARN, "late state", 11),
        M.Replay(3.25, 0.6, [1.0, -2.0, 0.0], [0.6, -1.2, 0.0], 3_250_000_000, "world"),
        M.ClockOffsets({"operator": (-1_250_000, 310_000), "drone": (2**40, 0)}, 99),
    ]


def same(a, b, path: str = "msg") -> None:
    """Field-by-field equality of two messages (arrays compared exactly)."""
    assert type(a) is type(b), path
    if isinstance(a, ConstraintSet):
        for f in ("h", "grad", "hess", "group"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f"{path}.{f}")
        return
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if dataclasses.is_dataclass(x) or isinstance(x, ConstraintSet):
            same(x, y, f"{path}.{f.name}")
        elif isinstance(a, M.State) and f.name == "vel_m_s":  # rotated to body and back
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-12, err_msg=f"{path}.{f.name}")
        elif isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=f"{path}.{f.name}")
        else:
            assert x == y, f"{path}.{f.name}: {x!r} != {y!r}"


def key_of(msg) -> str:
    return {M.Image: "image", M.Pose: "pose", M.Status: "status"}.get(type(msg), "")


# ------------------------------------------------------------------ round trips


@pytest.mark.parametrize("msg", examples(), ids=lambda m: type(m).__name__)
def test_every_message_type_round_trips_through_cdr(msg) -> None:
    data = M.encode(msg)
    assert isinstance(data, bytes) and data[:4] == b"\x00\x01\x00\x00"  # CDR little endian
    same(msg, M.decode(msg.ros_type, data))


def test_per_type_encode_and_decode_functions_match_the_generic_ones() -> None:
    s = sample()
    assert M.encode_sample(s) == M.encode(s)
    same(s, M.decode_sample(M.encode_sample(s)))
    with pytest.raises(ValidationError) as err:
        M.encode_force(s)
    assert err.value.field == "msg"


def test_every_key_type_has_a_message_class() -> None:
    assert {s.ros_type for s in K.Keys("r1").specs()} == set(M.MESSAGE_TYPES)


def test_state_twist_is_in_the_body_frame_on_the_wire_and_world_frame_in_python() -> None:
    yaw = np.pi / 2
    state = M.State([0, 0, 1], [1.0, 0.0, 0.0], [0, 0, np.sin(yaw / 2), np.cos(yaw / 2)])
    raw = get_typestore(Stores.ROS2_HUMBLE).deserialize_cdr(M.encode(state),
                                                           "nav_msgs/msg/Odometry")
    lin = raw.twist.twist.linear
    np.testing.assert_allclose([lin.x, lin.y, lin.z], [0.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(M.decode_state(M.encode(state)).vel_m_s, [1, 0, 0], atol=1e-12)


def test_image_pixels_survive_a_padded_row_step() -> None:
    img = M.Image(2, 3, "mono8", bytes([1, 2, 3, 0, 4, 5, 6, 0]), step=4)
    np.testing.assert_array_equal(M.decode_image(M.encode(img)).to_array(),
                                  [[1, 2, 3], [4, 5, 6]])


# ------------------------------------------------------------------ the shipped .msg files


def independent_store():
    """A typestore built here from the shipped .msg files, not by bridge.messages."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for path in sorted((MSG_PKG / "msg").glob("*.msg")):
        types.update(get_types_from_msg(path.read_text(), f"lfh_msgs/msg/{path.stem}"))
    store.register(types)
    return store


@pytest.mark.parametrize("msg", [m for m in examples() if m.ros_type.startswith("lfh_msgs/")],
                         ids=lambda m: type(m).__name__)
def test_shipped_msg_files_decode_our_bytes_in_an_independent_typestore(msg) -> None:
    store = independent_store()
    data = M.encode(msg)
    raw = store.deserialize_cdr(data, msg.ros_type)
    # and back: bytes from the independent store decode to the same message
    again = bytes(store.serialize_cdr(raw, msg.ros_type))
    assert again == data
    same(msg, M.decode(msg.ros_type, again))


def test_sample_fields_read_by_name_from_the_independent_typestore() -> None:
    s = sample(d=3, m=2)
    raw = independent_store().deserialize_cdr(M.encode(s), "lfh_msgs/msg/Sample")
    np.testing.assert_array_equal(raw.x_p, s.x_p)
    np.testing.assert_array_equal(raw.constraints.hess,
                                  s.constraints.constraints.hess.reshape(-1))
    assert raw.constraints.dim == 3 and list(raw.gains.group_names) == ["people", "trees"]
    assert raw.status == 3 and raw.seq == 42 and raw.k_f == 2.0 and raw.dt_ref == 0.25
    assert raw.header.stamp.sec == 1_700_000_000 and raw.header.stamp.nanosec == 123_456_789


def test_msg_package_lists_every_msg_file_and_is_a_rosidl_package() -> None:
    files = sorted(p.name for p in (MSG_PKG / "msg").glob("*.msg"))
    assert files == sorted(t.rsplit("/", 1)[1] + ".msg" for t in M.LFH_TYPES)
    cmake = (MSG_PKG / "CMakeLists.txt").read_text()
    assert sorted(re.findall(r'"msg/(\w+\.msg)"', cmake)) == files
    pkg = ET.parse(MSG_PKG / "package.xml").getroot()
    assert pkg.findtext("name") == "lfh_msgs"
    assert pkg.findtext("member_of_group") == "rosidl_interface_packages"
    assert "std_msgs" in [e.text for e in pkg.findall("depend")]


def test_sample_status_constants_match_the_cbf_qp_status_bits() -> None:
    from lfh_casadi.qp.status import Status

    cls = M.typestore().types["lfh_msgs/msg/Sample"]
    for bit in Status:
        assert getattr(cls, f"STATUS_{bit.name}") == int(bit)


# ------------------------------------------------------------------ standard types


@pytest.mark.parametrize("store", [Stores.ROS2_HUMBLE, Stores.LATEST], ids=str)
def test_standard_types_decode_with_rosbags_own_standard_typestore(store) -> None:
    ts = get_typestore(store)
    cmd = ts.deserialize_cdr(M.encode(examples()[0]), "geometry_msgs/msg/TwistStamped")
    assert (cmd.twist.linear.x, cmd.twist.angular.z) == (0.5, 0.3)
    assert (cmd.header.stamp.sec, cmd.header.stamp.nanosec) == (123, 456_789_012)
    force = ts.deserialize_cdr(M.encode(M.Force([1.0, -2.0, 0.5])),
                               "geometry_msgs/msg/WrenchStamped")
    assert (force.wrench.force.x, force.wrench.force.y, force.wrench.force.z) == (1.0, -2.0, 0.5)
    odom = ts.deserialize_cdr(M.encode(examples()[2]), "nav_msgs/msg/Odometry")
    assert (odom.pose.pose.position.z, odom.child_frame_id) == (3.0, "base_link")
    pose = ts.deserialize_cdr(M.encode(examples()[13]), "geometry_msgs/msg/PoseStamped")
    assert (pose.pose.position.x, pose.header.frame_id) == (0.1, "mocap")
    img = ts.deserialize_cdr(M.encode(examples()[10]), "sensor_msgs/msg/Image")
    assert (img.height, img.width, img.encoding, img.step) == (3, 4, "32FC1", 16)
    np.testing.assert_array_equal(img.data.view("<f4"), np.arange(12))
    # and the other way: bytes written by rosbags' store decode with ours
    same(examples()[13], M.decode_pose(bytes(ts.serialize_cdr(pose, pose.__msgtype__))))


# ------------------------------------------------------------------ validation


@pytest.mark.parametrize("build, field", [
    (lambda: M.Gains(("a", "b"), [1.0, -1.0], [1.0, 1.0]), "k1"),
    (lambda: M.Gains(("a", "a"), [1.0, 1.0], [1.0, 1.0]), "group_names"),
    (lambda: M.Gains(("a",), [1.0], [1.0, 2.0]), "k2"),
    (lambda: M.Gains(("a",), [1.0], [np.nan]), "k2"),
    (lambda: M.VelocityCommand([1.0, np.inf, 0.0]), "vel_m_s"),
    (lambda: M.VelocityCommand([1.0, 2.0, 3.0, 4.0]), "vel_m_s"),
    (lambda: M.VelocityCommand([0, 0, 0], stamp_ns=-1), "stamp_ns"),
    (lambda: M.State([0, 0, 0], [0, 0, 0], [0, 0, 0, 2.0]), "quat_xyzw"),
    (lambda: M.Force([0, 0, 0], frame_id=3), "frame_id"),
    (lambda: M.ConstraintArray(ConstraintSet([np.nan], [[1.0, 0, 0]], np.zeros((1, 3, 3)),
                                             [0])), "h"),
    (lambda: M.Image(2, 2, "mono8", bytes(3)), "data"),
    (lambda: M.Image(2, 2, "rgb8", bytes(8), step=4), "step"),
    (lambda: dataclasses.replace(sample(), force_n=[0.0, 1.0]), "force_n"),
    (lambda: dataclasses.replace(sample(), dt_ref=0.0), "dt_ref"),
    (lambda: dataclasses.replace(sample(), status=2**32), "status"),
    (lambda: dataclasses.replace(sample(), gains=M.Gains(("a",), [1.0], [1.0])), "group"),
    (lambda: dataclasses.replace(sample(d=3), x_p=[0.0, 0.0]), "x_v"),
    (lambda: M.Status("bad name"), "node"),
    (lambda: M.Status("n", counters={"c": -1}), "counters[c]"),
    (lambda: M.Status("n", watchdog=7), "watchdog"),
    (lambda: M.ClockOffsets({"h": (1, -1)}), "offsets[h]"),
    (lambda: M.ClockOffsets({"h": "near"}), "offsets[h]"),
    (lambda: M.ClockOffsets([("h", 1, 1)]), "offsets"),
    (lambda: M.Replay(1.0, np.nan, [0, 0, 0], [0, 0, 0]), "rho_hat"),
    (lambda: M.Replay(1.0, 1.0, [0, 0], [0, 0, 0]), "force0_n"),
    (lambda: M.Replay(1.0, 1.0, [0, 0, 0], [0, np.inf, 0]), "force_n"),
])
def test_invalid_messages_raise_validation_error_naming_the_field(build, field) -> None:
    with pytest.raises(ValidationError) as err:
        build()
    assert err.value.field == field


def test_sample_records_non_finite_qp_inputs_as_seen() -> None:
    s = dataclasses.replace(sample(), x_v=[np.nan, 0.0, 0.0], status=4)
    assert np.isnan(M.decode_sample(M.encode(s)).x_v[0])


def wire_constraints(h, grad, hess, group, dim=3) -> bytes:
    ts = M.typestore()
    T = ts.types
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                                   frame_id="world")
    raw = T["lfh_msgs/msg/ConstraintArray"](
        header=hdr, dim=dim, h=np.array(h, float), grad=np.array(grad, float),
        hess=np.array(hess, float), group=np.array(group, np.int32))
    return bytes(ts.serialize_cdr(raw, "lfh_msgs/msg/ConstraintArray"))


@pytest.mark.parametrize("payload, field", [
    (wire_constraints([1.0], [1, 0], np.zeros(9), [0]), "grad"),
    (wire_constraints([1.0], [1, 0, 0], np.zeros(8), [0]), "hess"),
    (wire_constraints([1.0], [1, 0, 0], np.zeros(9), []), "group"),
    (wire_constraints([1.0], [1, 0, 0, 0], np.zeros(16), [0], dim=4), "dim"),
    (wire_constraints([np.inf], [1, 0, 0], np.zeros(9), [0]), "h"),
    (wire_constraints([1.0], [1, 0, 0], np.zeros(9), [-1]), "group"),
    (b"\x00\x01\x00\x00\x01", "payload"),
    (b"", "payload"),
])
def test_inconsistent_wire_messages_fail_decoding_naming_the_field(payload, field) -> None:
    with pytest.raises(ValidationError) as err:
        M.decode_constraints(payload)
    assert err.value.field == field


# ------------------------------------------------------------------ safe decoding


def test_a_sample_recorded_before_f_max_decodes_with_f_max_unknown() -> None:
    new = sample()
    assert new.f_max == 5.0
    data = M.encode(new)
    # the same sample in the old layout: rosbags serializes it with the old definition
    store = M.typestore()
    ros = new._to_ros()
    old_type = store.types[M.SAMPLE_V1]
    fields = {k: getattr(ros, k) for k in old_type.__dataclass_fields__ if k != "__msgtype__"}
    old = bytes(store.serialize_cdr(old_type(**fields), M.SAMPLE_V1))
    assert len(old) == len(data) - 8 and old == data[:-8]
    got = M.decode_sample(old)
    assert got.f_max is None
    same(dataclasses.replace(new, f_max=None), got)
    assert M.decode_sample(data).f_max == 5.0
    with pytest.raises(ValidationError, match="f_max"):
        dataclasses.replace(new, f_max=0.0)


def test_decoder_counts_truncated_payloads_instead_of_raising() -> None:
    keys = K.Keys("r1")
    dec = D.Decoder(keys)
    data = M.encode(sample())
    # the last 3 bytes may be CDR padding; the cut just before f_max, the last field,
    # is a whole sample as recorded before f_max existed (tested on its own below)
    cuts = [n for n in range(0, len(data) - 3, 7) if n != len(data) - 8]
    for n in cuts:
        assert dec.decode(keys.sample.key, data[:n]) is None
    assert dec.decode(keys.sample.key, data + b"\x00" * 16) is None  # trailing garbage
    same(sample(), dec.decode(keys.sample.key, data))
    c = dec.counts()[keys.sample.key]
    assert (c.malformed, c.decoded, c.oversized) == (len(cuts) + 1, 1, 0)
    assert dec.dropped() == len(cuts) + 1


def test_decoder_drops_oversized_payloads_by_key_limit() -> None:
    keys = K.Keys("r1")
    img = M.encode(M.Image.from_array(np.zeros((64, 64), np.float32), "32FC1"))
    dec = D.Decoder(keys, max_bytes={"image": 1024, keys.image("big").key: 10**6})
    assert dec.limit(keys.image("front").key) == 1024
    assert dec.decode(keys.image("front").key, img) is None
    assert isinstance(dec.decode(keys.image("big").key, img), M.Image)
    assert dec.decode(keys.cmd_vel.key, bytes(keys.cmd_vel.max_bytes + 1)) is None
    assert dec.counts()[keys.image("front").key].oversized == 1
    assert dec.counts()[keys.cmd_vel.key].oversized == 1
    assert dec.counters() == {f"dropped/{keys.image('front').key}/oversized": 1,
                              f"dropped/{keys.cmd_vel.key}/oversized": 1}


def test_decoder_counts_unknown_keys_and_caps_how_many_it_tracks() -> None:
    dec = D.Decoder(K.Keys("r1"), max_tracked_keys=3)
    for i in range(10):
        assert dec.decode(f"lfh/r1/nope{i}", b"x") is None
    assert dec.decode("lfh/other/cmd_vel", M.encode(examples()[0])) is None
    counts = dec.counts()
    assert len(counts) == 3 + 1 and counts[D.Decoder.OTHER].unknown == 8
    assert dec.dropped() == 11


def test_safe_decode_returns_none_instead_of_raising() -> None:
    assert D.safe_decode("lfh_msgs/msg/Sample", b"\x00\x01\x00\x00garbage") is None
    assert D.safe_decode("lfh_msgs/msg/NoSuchType", M.encode(sample())) is None
    assert D.safe_decode("lfh_msgs/msg/Sample", M.encode(sample()), max_bytes=10) is None
    assert D.safe_decode("lfh_msgs/msg/Sample", object()) is None
    assert isinstance(D.safe_decode("lfh_msgs/msg/Sample", memoryview(M.encode(sample()))),
                      M.Sample)


SPECS = K.Keys("r1").specs()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spec=st.sampled_from(SPECS),
       payload=st.one_of(st.binary(max_size=600),
                         st.binary(max_size=600).map(lambda b: b"\x00\x01\x00\x00" + b)))
def test_random_bytes_on_any_key_are_dropped_and_counted_never_raised(spec, payload) -> None:
    keys = K.Keys("r1")
    key = spec.key.replace("<camera>", "c").replace("<body>", "b").replace("<node>", "n")
    dec = D.Decoder(keys)
    msg = dec.decode(key, payload)
    c = dec.counts()[key]
    if msg is None:
        assert c.malformed == 1 and c.decoded == 0
    else:  # random bytes that happen to be a valid message must re-encode
        assert c.decoded == 1 and isinstance(msg, M.MESSAGE_TYPES[spec.ros_type])
        M.encode(msg)


@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_bit_flipped_samples_never_raise(data) -> None:
    payload = bytearray(M.encode(sample(m=3)))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(4, len(payload) - 1))
        payload[i] ^= 1 << data.draw(st.integers(0, 7))
    dec = D.Decoder(K.Keys("r1"))
    dec.decode("lfh/r1/sample", bytes(payload))
    c = dec.counts()["lfh/r1/sample"]
    assert c.decoded + c.malformed == 1
