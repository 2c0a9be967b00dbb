"""Tello video: a real H.264 clip (encoded here with PyAV's libx264) over UDP on 127.0.0.1.

The decoded frames are checked against the encoder's own input (PSNR, the
codec's tolerance), not against another decode of the same bytes.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest

from lfh_casadi.errors import ValidationError
from tests.support.peers import Collector, Publisher, free_port, wait_until
from tests.support.peers.tello_peer import TelloPeer

av = pytest.importorskip("av")
if "libx264" not in av.codecs_available:
    pytest.skip("this PyAV has no libx264 encoder for the test clip", allow_module_level=True)
zenoh = pytest.importorskip("zenoh")

from bridge import messages as M  # noqa: E402
from bridge.config import BusSettings, open_session  # noqa: E402
from bridge.keys import Keys  # noqa: E402
from drivers.errors import MissingExtra  # noqa: E402
from drivers.vehicles import tello_node  # noqa: E402
from drivers.vehicles.tello_node import TelloNode, TelloSettings  # noqa: E402
from drivers.vehicles.tello_video import (  # noqa: E402
    H264Decoder,
    TelloVideoReceiver,
    TelloVideoSettings,
)
from lfh_casadi.constraints.rows import ConstraintSet  # noqa: E402
from tests.support.peers.tello_video_peer import (  # noqa: E402
    TelloVideoPeer,
    clip_frames,
    datagrams,
    encode_clip,
)

pytestmark = pytest.mark.timeout(30)

N, W, H, FPS = 60, 320, 240, 30   # 2 s of 320x240 at 30 frames/s, an IDR frame each second
MIN_PSNR_DB = 30.0


@pytest.fixture(scope="module")
def clip() -> tuple[list[np.ndarray], list[bytes]]:
    frames = clip_frames(N, W, H)
    return frames, encode_clip(frames, FPS)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else float(10 * np.log10(255.0 ** 2 / mse))


def best_match(img: np.ndarray, frames: list[np.ndarray]) -> tuple[int, float]:
    """Index of the clip frame nearest to ``img`` and its PSNR [dB]."""
    scores = [psnr(img, f) for f in frames]
    k = int(np.argmax(scores))
    return k, scores[k]


# ------------------------------------------------------------------ decoder (no I/O)


def feed_all(dec: H264Decoder, units: list[bytes]) -> list[np.ndarray]:
    out = []
    for u in units:
        for d in datagrams(u):
            out += dec.feed(d)
    return out


def test_the_decoder_gives_back_the_encoders_frames_within_codec_tolerance(clip) -> None:
    frames, units = clip
    dec = H264Decoder()
    out = feed_all(dec, units)
    assert len(out) == N and dec.decode_errors == 0
    assert out[0].shape == (H, W, 3) and out[0].dtype == np.uint8
    own = np.array([psnr(a, b) for a, b in zip(out, frames, strict=True)])
    assert own.min() > MIN_PSNR_DB, own.min()
    # each frame is its own input, not a neighbour's (a mix-up or a frame late)
    nxt = np.array([psnr(out[k], frames[k + 1]) for k in range(N - 1)])
    assert (own[:-1] > nxt + 5.0).all()


def test_a_short_datagram_ends_the_frame_one_frame_before_the_parser_alone(clip) -> None:
    frames, units = clip
    fast, slow = H264Decoder(frame_end_datagram=True), H264Decoder(frame_end_datagram=False)
    got_fast, got_slow = [], []
    for k, u in enumerate(units[:10]):
        for d in datagrams(u):
            got_fast += fast.feed(d)
            got_slow += slow.feed(d)
        assert len(got_fast) == k + 1       # frame k out as its last datagram arrives
        assert len(got_slow) == k           # the parser waits for frame k + 1 to start
    got_slow += slow.flush()
    assert len(got_slow) == 10
    for a, b in zip(got_fast, got_slow, strict=True):
        np.testing.assert_array_equal(a, b)


def test_lost_datagrams_never_raise_and_the_next_idr_frame_decodes_clean(clip) -> None:
    frames, units = clip
    dec = H264Decoder()
    out = []
    for k, u in enumerate(units):
        parts = datagrams(u)
        if k == 5:
            parts = parts[:1]          # most of frame 5 lost in the air
        if k == 6:
            out += dec.feed(b"\x00\x00\x00\x01\x41garbage" * 20)   # and a corrupt datagram
        for d in parts:
            out += dec.feed(d)
    # frames 30.. follow the second IDR frame: whatever came before, they are clean
    tail = out[-(N - 30):]
    scores = [psnr(a, b) for a, b in zip(tail, frames[30:], strict=True)]
    assert min(scores) > MIN_PSNR_DB, min(scores)


def test_a_scaled_decoder_gives_the_area_mean_of_the_full_frames(clip) -> None:
    _, units = clip
    full = feed_all(H264Decoder(), units[:10])
    half = feed_all(H264Decoder(scale=0.5), units[:10])
    assert half[0].shape == (H // 2, W // 2, 3)
    means = [f.reshape(H // 2, 2, W // 2, 2, 3).mean(axis=(1, 3)) for f in full]
    scores = [psnr(a, b) for a, b in zip(half, means, strict=True)]
    assert min(scores) > 25.0, scores          # the scaler's own filter differs from a box


def test_bad_decoder_settings_are_refused_naming_the_field() -> None:
    with pytest.raises(ValidationError) as err:
        H264Decoder(scale=1.5)
    assert err.value.field == "scale"
    with pytest.raises(ValidationError) as err:
        TelloVideoSettings(camera="front camera")
    assert err.value.field == "camera"
    with pytest.raises(ValidationError) as err:
        TelloVideoSettings(timeout_s=0.0)
    assert err.value.field == "timeout_s"


def test_without_pyav_the_video_names_the_extra_to_install(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "av", None)      # import av -> ImportError
    with pytest.raises(MissingExtra, match=r"'av'.*\.\[tello\]"):
        H264Decoder()


# ------------------------------------------------------------------ receiver vs peer


def test_the_receiver_decodes_the_peers_udp_stream_in_order(clip) -> None:
    frames, units = clip
    got: list = []
    port = free_port()
    with TelloVideoReceiver(("127.0.0.1", port), on_frame=got.append) as rx, \
            TelloVideoPeer(units, port, loop=False) as peer:
        assert peer.done.wait(10.0)
        assert wait_until(lambda: len(got) == N, 2.0), len(got)
        stats = rx.stats()
    assert stats["datagrams"] == peer.datagrams_sent and stats["decode_errors"] == 0
    assert [f.seq for f in got] == list(range(N))
    scores = [psnr(f.pixels, frames[k]) for k, f in enumerate(got)]
    assert min(scores) > MIN_PSNR_DB
    # each frame is out about when its last datagram left the peer (loopback: no wire time)
    delays = np.array([f.t_received - t for f, (t, _) in zip(got, peer.sent, strict=True)])
    print(f"datagram-to-frame delay: median {np.median(delays) * 1e3:.1f} ms, "
          f"max {delays.max() * 1e3:.1f} ms")
    assert np.median(delays) < 0.1


# ------------------------------------------------------------------ the bus node


@pytest.fixture
def bus():
    port = free_port(kind=1)   # SOCK_STREAM
    with open_session(BusSettings(listen=port)) as session:
        yield session, BusSettings(connect=[f"tcp/127.0.0.1:{port}"])


def video_node(peer: TelloPeer, video_port: int, bus_settings: BusSettings,
               **video) -> TelloNode:
    settings = TelloSettings(remote=peer.address, local=("127.0.0.1", 0),
                             state=("127.0.0.1", peer.state_port),
                             video=TelloVideoSettings(address=("127.0.0.1", video_port),
                                                      **video))
    return TelloNode(Keys("t1"), settings, bus_settings, status_period_s=0.2)


def test_the_node_sends_streamon_and_publishes_images_at_the_stream_rate(bus, clip) -> None:
    session, bus_settings = bus
    frames, units = clip
    keys = Keys("t1")
    images = Collector(session, keys.image("rgb").key, M.decode_image)
    status = Collector(session, keys.status("tello").key, M.decode_status)
    vport = free_port()
    with TelloPeer(state_port=free_port()) as peer, TelloVideoPeer(units, vport), \
            video_node(peer, vport, bus_settings) as node:
        assert "streamon" in peer.words()
        assert wait_until(lambda: len(images.items) > 5, 3.0)
        t0 = time.monotonic()
        time.sleep(1.5)
        n = len(images.since(t0))
        last = images.last()
        st = status.last()
    rate = n / 1.5
    print(f"images on the bus: {rate:.1f} /s (stream {FPS} frames/s)")
    assert 0.7 * FPS < rate < 1.15 * FPS
    assert (last.width, last.height, last.encoding, last.frame_id) == (W, H, "rgb8",
                                                                       "tello_camera")
    assert abs(last.stamp_ns - time.time_ns()) < 5e9
    _, score = best_match(last.to_array(), frames)
    assert score > MIN_PSNR_DB
    assert st.rates_hz["video_hz"] > 0.5 * FPS
    assert node.counters.get("video/frames") > 0 and node.counters.get("fault/video_lost") == 0


def sample(j: int) -> M.Sample:
    """A haptic-loop sample at loop time ``0.01 j`` (one row), so ``lfh annotate`` has a session."""
    g = np.array([[-1.0, 0.0, 0.0]])
    rows = ConstraintSet(np.array([0.5]), g, np.zeros((1, 3, 3)), np.zeros(1, dtype=int))
    gains = M.Gains(("g0",), [1.0], [2.0], "nominal")
    return M.Sample(1_000 + j, 0.01 * j, [0.01 * j, 0.0, 1.0], [1.0, 0, 0], [1.5, 0, 0],
                    [1.0, 0, 0], M.ConstraintArray(rows), gains, 1.0, 0.5, [0.0, 0.0, 0.0], 0, j)


def test_a_recording_of_the_video_opens_in_lfh_annotate_with_its_frames(bus, clip,
                                                                        tmp_path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bridge import recording as R
    from bridge.nodes.recorder import Recorder
    from lfh_casadi.cli.annotate import recorded_frames
    from lfh_casadi.cli.main import main as lfh_main

    session, bus_settings = bus
    frames, units = clip
    keys = Keys("t1")
    out = tmp_path / "flight"
    vport = free_port()
    counter = iter(range(10**6))
    with TelloPeer(state_port=free_port()) as peer, TelloVideoPeer(units, vport) as vpeer, \
            Recorder(keys, out, bus=bus_settings) as rec, \
            video_node(peer, vport, bus_settings) as node:
        assert wait_until(lambda: rec.per_key.get(keys.image("rgb").key, 0) > 0, 5.0), \
            rec.per_key
        with Publisher(session, keys.sample.key, lambda: M.encode(sample(next(counter))), 100):
            time.sleep(1.5)
    published = node.video.rate.count          # images put on the bus
    assert published > 30 and len(vpeer.sent) > 30
    # annotate's own frame lookup, headless
    found = recorded_frames(out, None)
    assert (found.robot, found.camera, found.encoding) == ("t1", "rgb", "rgb8")
    assert published - 5 <= len(found) <= published
    t_mid = float(found.t[len(found) // 2])
    img = found(t_mid)
    assert img.shape == (H, W, 3)
    _, score = best_match(img, frames)
    assert score > MIN_PSNR_DB, score
    # and the editor itself shows that frame at the cursor
    before = set(plt.get_fignums())
    code = lfh_main(["annotate", str(out), "--out", str(tmp_path / "e.toml"), "--refit", "off",
                     "--screenshot", str(tmp_path / "shot.png"), "--at", str(t_mid)])
    assert code == 0 and (tmp_path / "shot.png").stat().st_size > 0
    shown = None
    for n in set(plt.get_fignums()) - before:
        fig = plt.figure(n)
        ax = next(a for a in fig.axes if a.get_title() == "FPV camera")
        shown = np.asarray(ax.images[0].get_array()) if ax.images else None
        plt.close(fig)
    session_t = R.load_session(out).t
    k_cursor = found.index(float(session_t[np.argmin(np.abs(session_t - t_mid))]))
    np.testing.assert_array_equal(shown, found.image(k_cursor))


def test_video_loss_is_a_status_fault_the_node_flies_on_and_the_video_comes_back(
        bus, clip) -> None:
    session, bus_settings = bus
    _, units = clip
    keys = Keys("t1")
    images = Collector(session, keys.image("rgb").key, M.decode_image)
    states = Collector(session, keys.state.key, M.decode_state)
    status = Collector(session, keys.status("tello").key, M.decode_status)
    vport = free_port()
    vpeer = TelloVideoPeer(units, vport)
    with TelloPeer(state_port=free_port()) as peer, vpeer, \
            video_node(peer, vport, bus_settings, timeout_s=0.5, streamon_retry_s=0.4) as node:
        assert wait_until(lambda: len(images.items) > 5, 3.0)
        streamons = peer.words().count("streamon")
        vpeer.pause()
        t_loss = time.monotonic()
        assert wait_until(lambda: any(s.watchdog == M.WATCHDOG_WARN
                                      and "no video from the Tello" in s.message
                                      for s in status.since(t_loss)), 2.0)
        assert node.counters.get("fault/video_lost") == 1
        time.sleep(1.0)
        # the rest of the node goes on: state published, rc (hover) sent, streamon retried
        assert len(states.since(t_loss + 0.5)) >= 5
        assert sum(1 for t, _ in peer.rc_log if t > t_loss + 0.5) >= 10
        assert peer.words().count("streamon") > streamons
        assert node.running and not node.faulted
        vpeer.resume()
        t_back = time.monotonic()
        assert wait_until(lambda: len(images.since(t_back)) > 10, 3.0)
        assert wait_until(lambda: (s := status.last()) is not None and s.stamp_ns > 0
                          and "no video" not in s.message
                          and s.rates_hz["video_hz"] > 0.5 * FPS, 2.0)
        assert node.counters.get("fault/video_lost") == 1       # once per loss


def test_no_video_at_all_is_the_same_fault_and_stopping_stays_bounded(bus) -> None:
    _, bus_settings = bus
    with TelloPeer(state_port=free_port()) as peer:
        node = video_node(peer, free_port(), bus_settings, timeout_s=0.3, first_frame_s=0.3,
                          streamon_retry_s=0.3)
        node.start()
        try:
            assert wait_until(lambda: node.counters.get("fault/video_lost") == 1, 2.0)
            _, wd, msg = node.health()
            assert wd == M.WATCHDOG_WARN and "no video from the Tello for ever" in msg
        finally:
            t0 = time.monotonic()
            node.stop()
            stop_s = time.monotonic() - t0
    assert stop_s < 1.5


def test_a_drone_that_ignores_streamon_is_a_counted_fault_not_a_failed_start(bus) -> None:
    _, bus_settings = bus
    with TelloPeer(state_port=free_port(), ignore=("streamon",)) as peer:
        settings = TelloSettings(remote=peer.address, local=("127.0.0.1", 0),
                                 state=("127.0.0.1", peer.state_port), reply_timeout_s=0.1,
                                 video=TelloVideoSettings(address=("127.0.0.1", free_port()),
                                                          timeout_s=0.2, first_frame_s=0.2,
                                                          streamon_retry_s=0.3))
        with TelloNode(Keys("t1"), settings, bus_settings, status_period_s=0.2) as node:
            assert node.counters.get("fault/video_streamon") == 1    # 3 sends, one fault
            assert wait_until(lambda: node.counters.get("fault/video_streamon") >= 2, 2.0)
            assert node.running and node.client.counts["state"] > 0
    assert peer.words().count("streamon") >= 4


# ------------------------------------------------------------------ command line


def test_the_video_flags_build_the_video_settings(monkeypatch) -> None:
    seen = {}

    def fake_run(args, make, errors, on_error):
        seen["args"] = args
        seen["make"] = make
        return 0

    monkeypatch.setattr(tello_node, "run_driver", fake_run)
    assert tello_node.main(["--video", "--video-address", "127.0.0.1:11200",
                            "--video-camera", "fpv", "--video-scale", "0.5"]) == 0
    a = seen["args"]
    assert a.video and a.video_address == ("127.0.0.1", 11200) and a.video_camera == "fpv"
    assert tello_node.build_parser().parse_args([]).video is False
    assert tello_node.build_parser().parse_args(["--no-video"]).video is False
    with pytest.raises(ValidationError) as err:
        tello_node.main(["--video", "--video-scale", "2"])
    assert err.value.field == "scale"


def test_the_driver_process_streams_video_onto_the_bus(bus, clip) -> None:
    from tests.support.processes import module_process, sigterm

    session, bus_settings = bus
    _, units = clip
    images = Collector(session, Keys("t3").image("rgb").key, M.decode_image)
    vport = free_port()
    with TelloPeer(state_port=free_port()) as peer, TelloVideoPeer(units, vport), \
            module_process("drivers.vehicles.tello_node", "--robot", "t3",
                           "--tello", f"127.0.0.1:{peer.address[1]}", "--local", "127.0.0.1:0",
                           "--state", f"127.0.0.1:{peer.state_port}", "--video",
                           "--video-address", f"127.0.0.1:{vport}",
                           "--connect", bus_settings.connect[0], "--seconds", "20") as proc:
        assert wait_until(lambda: len(images.items) > 10, 10.0)
        out = sigterm(proc)
    assert proc.returncode == 0, out
    assert "streamon" in peer.words()
