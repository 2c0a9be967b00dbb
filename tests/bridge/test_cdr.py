"""The struct-packed CDR of the 1 kHz messages against the generic codec (rosbags)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge import cdr
from bridge import messages as M
from bridge.nodes.haptic import _Encoder
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError

PAIRS = [(M.VelocityCommand, "vel_m_s", "ang_vel_rad_s"), (M.Force, "force_n", "torque_nm")]

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
stamps = st.integers(0, 2**31 * 10**9 - 1)
frames = st.text(st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)),
                 max_size=12)


def rosbags_bytes(msg: object) -> bytes:
    """The generic encoding, bypassing the fast path."""
    return bytes(M.typestore().serialize_cdr(msg._to_ros(), msg.ros_type))


def rosbags_decode(cls: type, payload: bytes) -> object:
    """The generic decoding, bypassing the fast path."""
    return cls._from_ros(M.typestore().deserialize_cdr(payload, cls.ros_type))


@settings(max_examples=300, deadline=None)
@given(pair=st.sampled_from(PAIRS), a=st.lists(finite, min_size=3, max_size=3),
       b=st.lists(finite, min_size=3, max_size=3), stamp=stamps, frame=frames)
def test_the_packed_pair_types_are_the_bytes_rosbags_writes_and_read_back(
        pair, a, b, stamp, frame) -> None:
    cls, fa, fb = pair
    msg = cls(a, b, stamp, frame)
    wire = rosbags_bytes(msg)
    assert M.encode(msg) == wire
    back = M.decode(cls.ros_type, wire)
    assert cdr.unpack_stamped_pair(wire) is not None  # the fast path took it
    assert (back.stamp_ns, back.frame_id) == (stamp, frame)
    np.testing.assert_array_equal(getattr(back, fa), a)
    np.testing.assert_array_equal(getattr(back, fb), b)
    assert not getattr(back, fa).flags.writeable


@settings(max_examples=400, deadline=None)
@given(pair=st.sampled_from(PAIRS), data=st.data())
def test_altered_bytes_decode_as_the_generic_decoder_decides(pair, data) -> None:
    cls, fa, fb = pair
    wire = bytearray(rosbags_bytes(cls([1.0, -2.0, 3.0], [0.5, 0.0, -0.5], 77 * 10**9 + 5,
                                       data.draw(frames))))
    how = data.draw(st.sampled_from(["flip", "cut", "extend", "nan"]))
    if how == "flip":
        i = data.draw(st.integers(0, len(wire) - 1))
        wire[i] = data.draw(st.integers(0, 255))
    elif how == "cut":
        wire = wire[:data.draw(st.integers(0, len(wire) - 1))]
    elif how == "extend":
        wire += bytes(data.draw(st.integers(1, 16)))
    else:
        wire[-8:] = np.float64(np.nan).tobytes()
    try:
        want = rosbags_decode(cls, bytes(wire))
    except Exception:  # noqa: BLE001 - the generic decoder rejects: so must decode
        with pytest.raises(ValidationError):
            M.decode(cls.ros_type, bytes(wire))
        return
    got = M.decode(cls.ros_type, bytes(wire))
    assert (got.stamp_ns, got.frame_id) == (want.stamp_ns, want.frame_id)
    np.testing.assert_array_equal(getattr(got, fa), getattr(want, fa))
    np.testing.assert_array_equal(getattr(got, fb), getattr(want, fb))


def test_unpack_refuses_what_is_not_canonical() -> None:
    wire = rosbags_bytes(M.VelocityCommand([1.0, 2.0, 3.0], stamp_ns=5, frame_id="w"))
    assert cdr.unpack_stamped_pair(wire) is not None
    assert cdr.unpack_stamped_pair(b"\x01" + wire[1:]) is None  # big-endian header
    assert cdr.unpack_stamped_pair(wire + b"\x00") is None
    assert cdr.unpack_stamped_pair(wire[:-1]) is None
    bad_ns = bytearray(wire)
    bad_ns[8:12] = (10**9).to_bytes(4, "little")
    assert cdr.unpack_stamped_pair(bytes(bad_ns)) is None
    with pytest.raises(ValidationError, match="nanosec"):
        M.decode(M.VelocityCommand.ros_type, bytes(bad_ns))


names = st.lists(st.text("abcxyz_é", min_size=1, max_size=6), min_size=1, max_size=4,
                 unique=True)


@settings(max_examples=200, deadline=None)
@given(d=st.sampled_from([2, 3]), m=st.integers(0, 5), groups=names, frame=frames,
       source=st.text(max_size=9), seed=st.integers(0, 2**32 - 1),
       status=st.integers(0, 2**32 - 1), seq=st.integers(0, 2**64 - 1), stamp=stamps)
def test_the_loops_sample_encoder_writes_the_bytes_rosbags_writes(
        d, m, groups, frame, source, seed, status, seq, stamp) -> None:
    rng = np.random.default_rng(seed)
    rows = ConstraintSet(rng.uniform(0, 2, m), rng.normal(size=(m, d)),
                         rng.normal(size=(m, d, d)), rng.integers(0, len(groups), m))
    cons = M.ConstraintArray(rows, int(rng.integers(0, 10**12)), frame)
    gains = M.Gains(tuple(groups), rng.uniform(0.1, 3, len(groups)),
                    rng.uniform(0.1, 3, len(groups)), source, int(rng.integers(0, 10**12)))
    v = [rng.normal(size=d) for _ in range(5)]
    v[0][0] = np.nan  # QP inputs may be non-finite
    args = (stamp, float(rng.uniform(0, 100)), v[0], v[1], v[2], v[3], cons, gains,
            float(rng.uniform(0, 5)), float(rng.uniform(0.01, 1)), v[4], status, seq, frame,
            None if seed % 3 == 0 else float(rng.uniform(0.1, 20)))   # f_max (None: unknown)
    enc = _Encoder()
    want = rosbags_bytes(M.Sample(*args))
    assert enc.sample(*args) == want
    assert enc.sample(*args) == want  # again, from the nested-field cache


def test_the_cached_rows_and_gains_fit_samples_of_any_frame() -> None:
    rows = ConstraintSet([0.5, 1.0], [[-1.0, 0, 0], [0, -1.0, 0]], np.zeros((2, 3, 3)), [0, 0])
    cons = M.ConstraintArray(rows, 3, "w")
    gains = M.Gains(("walls",), [1.0], [2.0], "nominal", 4)
    enc = _Encoder()
    v = np.array([0.1, 0.2, 0.3])
    for frame in ("a", "abcde", "abcdefghi", "a"):  # the header's length varies
        args = (9, 0.5, v, v, v, v, cons, gains, 1.0, 0.5, v, 0, 1, frame)
        assert enc.sample(*args) == rosbags_bytes(M.Sample(*args))


def same_state(a: M.State, b: M.State) -> None:
    assert (a.stamp_ns, a.frame_id, a.child_frame_id) == (b.stamp_ns, b.frame_id, b.child_frame_id)
    for name in ("pos_m", "vel_m_s", "quat_xyzw", "ang_vel_rad_s"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def same_rows(a: M.ConstraintArray, b: M.ConstraintArray) -> None:
    assert (a.stamp_ns, a.frame_id, a.dim) == (b.stamp_ns, b.frame_id, b.dim)
    for name in ("h", "grad", "hess", "group"):
        np.testing.assert_array_equal(getattr(a.constraints, name), getattr(b.constraints, name))


def state_and_rows(seed: int, frame: str) -> list[tuple[type, object, object]]:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    state = M.State(rng.normal(size=3), rng.normal(size=3), q / np.linalg.norm(q),
                    rng.normal(size=3), int(rng.integers(0, 10**15)), frame, frame[::-1])
    m, d = int(rng.integers(0, 5)), int(rng.choice([2, 3]))
    rows = M.ConstraintArray(ConstraintSet(rng.uniform(0, 2, m), rng.normal(size=(m, d)),
                                           rng.normal(size=(m, d, d)), rng.integers(0, 9, m)),
                             int(rng.integers(0, 10**15)), frame)
    q2 = rng.normal(size=4)
    pose = M.Pose(rng.normal(size=3), q2 / np.linalg.norm(q2), int(rng.integers(0, 10**15)),
                  frame)
    return [(M.State, state, same_state), (M.ConstraintArray, rows, same_rows),
            (M.Pose, pose, same_pose)]


def same_pose(a: M.Pose, b: M.Pose) -> None:
    assert (a.stamp_ns, a.frame_id) == (b.stamp_ns, b.frame_id)
    np.testing.assert_array_equal(a.pos_m, b.pos_m)
    np.testing.assert_array_equal(a.quat_xyzw, b.quat_xyzw)


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), frame=frames)
def test_state_and_rows_read_at_fixed_offsets_equal_the_generic_decoding(seed, frame) -> None:
    for cls, msg, same in state_and_rows(seed, frame):
        wire = rosbags_bytes(msg)
        assert M.encode(msg) == wire
        reader = {M.State: cdr.read_odometry, M.ConstraintArray: cdr.read_rows,
                  M.Pose: cdr.read_pose}[cls]
        assert reader(wire) is not None  # the fast path took it
        same(M.decode(cls.ros_type, wire), rosbags_decode(cls, wire))


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), data=st.data())
def test_altered_state_and_rows_decode_as_the_generic_decoder_decides(seed, data) -> None:
    for cls, msg, same in state_and_rows(seed, data.draw(frames)):
        wire = bytearray(rosbags_bytes(msg))
        how = data.draw(st.sampled_from(["flip", "cut", "extend"]))
        if how == "flip":
            for _ in range(data.draw(st.integers(1, 3))):
                wire[data.draw(st.integers(0, len(wire) - 1))] = data.draw(st.integers(0, 255))
        elif how == "cut":
            wire = wire[:data.draw(st.integers(0, len(wire) - 1))]
        else:
            wire += bytes(data.draw(st.integers(1, 16)))
        try:
            want = rosbags_decode(cls, bytes(wire))
        except Exception:  # noqa: BLE001 - rejected by the generic decoder: so by decode
            with pytest.raises(ValidationError):
                M.decode(cls.ros_type, bytes(wire))
            continue
        same(M.decode(cls.ros_type, bytes(wire)), want)
