"""``lfh annotate RECORDING``: the recording's own camera frames in the FPV panel.

The recording is written the way the recorder writes it
(:class:`bridge.recording.RecordingWriter`, the ROS type of each key's spec,
raw CDR payloads, log time = receive time) with haptic-loop samples and two
cameras (``rgb`` rgb8 and ``depth`` 32FC1) whose pixels encode the frame
number.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

pytest.importorskip("rosbags")

from bridge import messages as M  # noqa: E402
from bridge import recording as R  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from bridge.recording import frames as RF  # noqa: E402
from lfh_casadi.cli.main import main as lfh_main  # noqa: E402
from lfh_casadi.constraints.rows import ConstraintSet  # noqa: E402
from lfh_casadi.errors import ValidationError  # noqa: E402

KEYS = Keys("r1")
GAINS = M.Gains(("person", "tree"), [1.0, 0.5], [2.0, 1.5], "nominal")
T0_NS = 1_700_000_000_000_000_000   # log time of the first sample
LOOP_T0 = 2.0                        # loop time of the first sample [s]
N_SAMPLES, SAMPLE_DT = 200, 0.01     # 2 s at 100 Hz
N_FRAMES, FRAME_DT, FRAME_LAG = 20, 0.1, 0.005   # 10 Hz, 5 ms after a sample


def sample(j: int) -> M.Sample:
    """Sample ``j`` at loop time ``LOOP_T0 + j * SAMPLE_DT`` with two rows."""
    g = np.zeros((2, 3))
    g[:, 0] = -1.0
    rows = ConstraintSet(0.5 + np.arange(2.0), g, np.zeros((2, 3, 3)), np.arange(2) % 2)
    x = np.array([0.01 * j, 0.0, 1.0])
    return M.Sample(1_000 + j, LOOP_T0 + j * SAMPLE_DT, x, [1.0, 0, 0], [1.5, 0, 0],
                    [1.0, 0, 0], M.ConstraintArray(rows), GAINS, 1.0, 0.5, [0.0, 0.0, 0.0], 0, j)


def rgb(k: int) -> np.ndarray:
    """Frame ``k`` of the rgb camera: channel c = 10 k + c, one marked pixel."""
    img = np.empty((6, 8, 3), dtype=np.uint8)
    img[...] = 10 * k + np.arange(3, dtype=np.uint8)
    img[0, 0] = (k, 0, 255)
    return img


def depth(k: int) -> np.ndarray:
    """Frame ``k`` of the depth camera [m]: a ramp from 1 m, no hit in one pixel."""
    d = 1.0 + 0.25 * np.arange(20, dtype=np.float32).reshape(4, 5) + 0.01 * k
    d[3, 4] = np.inf
    return d


def frame_time(k: int) -> float:
    """Loop time [s] of frame ``k`` (its log time on the samples' clock)."""
    return LOOP_T0 + k * FRAME_DT + FRAME_LAG


def write_recording(path: Path, images: bool = True) -> Path:
    """Samples, a force and (if ``images``) the two cameras, in log-time order, in chunks."""
    items = [(T0_NS + round(j * SAMPLE_DT * 1e9), KEYS.sample.key, M.encode(sample(j)))
             for j in range(N_SAMPLES)]
    items.append((T0_NS + 1, KEYS.force.key, M.encode(M.Force([1.0, 2.0, 3.0]))))
    if images:
        for k in range(N_FRAMES):
            ns = T0_NS + round((k * FRAME_DT + FRAME_LAG) * 1e9)
            items.append((ns, KEYS.image("rgb").key,
                          M.encode(M.Image.from_array(rgb(k), "rgb8", ns))))
            items.append((ns, KEYS.image("depth").key,
                          M.encode(M.Image.from_array(depth(k), "32FC1", ns))))
    items.sort(key=lambda it: it[0])
    with R.RecordingWriter(path, flush_s=1.0, compression="none") as w:   # cuts land in frames
        for i, (ns, key, data) in enumerate(items):
            w.write(key, KEYS.spec_for(key).ros_type, ns, data)   # as the recorder does
            if i % 37 == 36:
                w.flush()   # several chunks
    return path


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return write_recording(tmp_path_factory.mktemp("rec") / "flight")


def fpv_array(argv: list[str]) -> tuple[int, np.ndarray | None]:
    """Run ``lfh`` with ``argv``: its exit code and the FPV panel's image (None: placeholder)."""
    before = set(plt.get_fignums())
    code = lfh_main(argv)
    new = [n for n in plt.get_fignums() if n not in before]
    data = None
    for n in new:
        fig = plt.figure(n)
        ax = next(a for a in fig.axes if a.get_title() == "FPV camera")
        if ax.images:
            data = np.asarray(ax.images[0].get_array())
        plt.close(fig)
    return code, data


# ------------------------------------------------------------------ reader

def test_load_frames_gives_the_rgb_frame_nearest_in_time_on_the_sessions_clock(bag):
    frames = R.load_frames(bag)
    assert (frames.robot, frames.camera, frames.encoding) == ("r1", "rgb", "rgb8")
    assert frames.cameras == {"rgb": "rgb8", "depth": "32FC1"}
    assert not frames.truncated and len(frames) == N_FRAMES
    np.testing.assert_allclose(frames.t, [frame_time(k) for k in range(N_FRAMES)], atol=1e-9)
    assert frames.decoded == 0                      # nothing decoded up front
    mid = 0.5 * (frame_time(3) + frame_time(4))
    np.testing.assert_array_equal(frames(mid - 0.01), rgb(3))
    np.testing.assert_array_equal(frames(mid + 0.01), rgb(4))
    np.testing.assert_array_equal(frames(0.0), rgb(0))            # before the first frame
    np.testing.assert_array_equal(frames(1e3), rgb(N_FRAMES - 1))  # after the last
    assert frames(mid - 0.01) is frames(mid - 0.02)               # cached, not decoded again
    assert frames.decoded == 4


def test_the_frame_cache_stays_small(bag):
    frames = R.load_frames(bag)
    for k in range(N_FRAMES):
        frames(frame_time(k))
    assert frames.decoded == N_FRAMES and len(frames._cache) == R.FRAME_CACHE


def test_a_named_depth_camera_is_shown_grey_near_white_and_no_hit_black(bag):
    frames = R.load_frames(bag, camera="depth")
    img = frames(frame_time(2))
    assert img.shape == (4, 5, 3) and img.dtype == np.uint8
    assert (img[..., 0] == img[..., 1]).all() and (img[..., 1] == img[..., 2]).all()
    grey = img[..., 0].astype(int).ravel()[:-1]
    assert (np.diff(grey) <= 0).all() and grey[0] > grey[-1]   # nearer is brighter
    assert img[3, 4, 0] == 0


def test_an_unknown_camera_is_refused_naming_the_cameras(bag):
    with pytest.raises(ValidationError, match=r"'front'.*rgb \(rgb8\), depth \(32FC1\)") as err:
        R.load_frames(bag, camera="front")
    assert err.value.field == "camera"


def test_a_recording_without_images_has_no_frames(tmp_path):
    bag = write_recording(tmp_path / "noimg", images=False)
    assert R.load_frames(bag) is None
    with pytest.raises(ValidationError, match="cameras found: none"):
        R.load_frames(bag, camera="rgb")


def test_skipping_chunks_by_their_message_index_finds_what_reading_every_chunk_finds(bag):
    found = []
    for use_index in (True, False):
        idx = RF._FrameIndex(R.ReadReport(), use_index)
        for fi, file in enumerate(R.mcap_files(bag)):
            idx.walk_file(fi, file)
        found.append(({topic: [(ns, idx.payloads.read(loc)) for ns, loc in items]
                       for topic, items in idx.images.items()}, idx.report.messages))
    assert found[0] == found[1]
    assert found[0][1] == N_SAMPLES + 1 + 2 * N_FRAMES


def test_the_sample_time_is_read_without_decoding(bag):
    for j in (0, 7, 199):
        assert RF._sample_t(M.encode(sample(j))) == sample(j).t


def test_a_compressed_recording_reads_the_same_frames(tmp_path):
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    path = tmp_path / "zstd"
    writer = Writer(path, version=8, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        conns = {}
        for k in range(5):
            for key, msg in ((KEYS.sample.key, sample(10 * k)),
                             (KEYS.image("rgb").key, M.Image.from_array(rgb(k), "rgb8"))):
                if key not in conns:
                    conns[key] = writer.add_connection("/" + key, type(msg).ros_type,
                                                       typestore=M.typestore())
                writer.write(conns[key], T0_NS + k * 100_000_000, M.encode(msg))
    frames = R.load_frames(path)
    assert len(frames) == 5
    np.testing.assert_allclose(frames.t, LOOP_T0 + 0.1 * np.arange(5), atol=1e-9)
    for k in (3, 1, 4):
        np.testing.assert_array_equal(frames(frames.t[k]), rgb(k))


# ---------------------------------------------------------- truncated files

def test_a_truncated_copy_gives_the_frames_up_to_the_cut(bag, tmp_path):
    data = R.mcap_files(bag)[0].read_bytes()
    whole = R.load_frames(bag)
    seen = set()
    for frac in (0.3, 0.55, 0.8):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[:int(frac * len(data))])
        frames = R.load_frames(cut)
        assert frames.truncated and 0 < len(frames) < N_FRAMES
        np.testing.assert_allclose(frames.t, whole.t[:len(frames)], atol=1e-9)   # a prefix
        for k in range(len(frames)):
            np.testing.assert_array_equal(frames(frames.t[k]), rgb(k))
        np.testing.assert_array_equal(frames(1e3), rgb(len(frames) - 1))
        seen.add(len(frames))
    assert len(seen) == 3


def test_annotate_renders_a_truncated_recording_with_its_last_frames(bag, tmp_path):
    data = R.mcap_files(bag)[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(0.6 * len(data))])
    n = len(R.load_frames(cut))
    code, img = fpv_array(["annotate", str(cut), "--out", str(tmp_path / "e.toml"),
                           "--screenshot", str(tmp_path / "cut.png"), "--at", "1e3"])
    assert code == 0
    np.testing.assert_array_equal(img, rgb(n - 1))


# --------------------------------------------------------------------- CLI

def test_annotate_on_a_recording_shows_its_rgb_frame_at_the_cursor(bag, tmp_path):
    png = tmp_path / "shot.png"
    at = LOOP_T0 + 0.71   # the sample nearest is at 2.71 s; frame 7 is at 2.705 s
    code, img = fpv_array(["annotate", str(bag), "--out", str(tmp_path / "e.toml"),
                           "--screenshot", str(png), "--at", str(at)])
    assert code == 0 and png.stat().st_size > 0
    np.testing.assert_array_equal(img, rgb(7))
    # the .mcap file itself works the same, and --camera chooses
    code, img = fpv_array(["annotate", str(R.mcap_files(bag)[0]), "--camera", "depth",
                           "--out", str(tmp_path / "e.toml"), "--screenshot", str(png),
                           "--at", str(at)])
    assert code == 0
    np.testing.assert_array_equal(img, R.load_frames(bag, camera="depth")(at))


def test_frames_given_with_frames_win_over_the_recordings(bag, tmp_path):
    npz = tmp_path / "frames.npz"
    mine = np.full((2, 3, 3), 0.5)
    np.savez(npz, t=np.array([0.0]), images=mine[None])
    code, img = fpv_array(["annotate", str(bag), "--frames", str(npz), "--out",
                           str(tmp_path / "e.toml"), "--screenshot", str(tmp_path / "s.png")])
    assert code == 0
    np.testing.assert_array_equal(img, mine)


def test_annotate_with_an_unknown_camera_exits_2_naming_the_cameras(bag, tmp_path, capsys):
    code, _ = fpv_array(["annotate", str(bag), "--camera", "front", "--out",
                         str(tmp_path / "e.toml"), "--screenshot", str(tmp_path / "s.png")])
    assert code == 2
    err = capsys.readouterr().err
    assert "'front'" in err and "rgb (rgb8)" in err and "depth (32FC1)" in err


def test_annotate_on_a_recording_without_images_shows_the_placeholder(tmp_path):
    bag = write_recording(tmp_path / "noimg", images=False)
    code, img = fpv_array(["annotate", str(bag), "--out", str(tmp_path / "e.toml"),
                           "--screenshot", str(tmp_path / "s.png")])
    assert code == 0 and img is None


def test_the_refit_child_process_refits_a_recordings_session_as_this_process_does(bag):
    from lfh_casadi.cli.annotate import LiveRefit
    from lfh_casadi.cli.inputs import load_any
    from lfh_casadi.editor.refit import ProcessRefitter, RefitRequest
    from lfh_casadi.qp import forces
    from lfh_casadi.session.model import Annotations

    session = load_any(bag)
    req = RefitRequest(3, Annotations([LOOP_T0 + 0.5, LOOP_T0 + 1.5], [1.8, 0.5],
                                      length_scale=0.3))
    here = LiveRefit(session, "grouped")(req)
    child = ProcessRefitter(LiveRefit, session, "grouped")   # the session is sent to the child
    try:
        there = child(req)
    finally:
        child.close()
    assert there.version == 3 and there.learned_groups == here.learned_groups != []
    np.testing.assert_allclose(there.theta, here.theta, rtol=1e-12)
    np.testing.assert_allclose(there.force_n, forces.solve(session, there.theta).force,
                               atol=1e-12)
