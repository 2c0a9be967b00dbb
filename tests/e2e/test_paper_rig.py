"""The paper's rig end to end on 127.0.0.1 (the rig: :mod:`tests.e2e.rig`).

One flight, with the Tello peer streaming a real H.264 clip, feeds the first
tests: the drone flies towards the post, the force on the stylus rises as it
nears it and points away from the post (against the motion), the mocap state's
velocity is the peer's, the video frames reach the recording and ``lfh
annotate`` shows them, and ``lfh fit`` on that recording with edits lowers
the MSE. The failsafe tests (tests/e2e/test_paper_rig_failsafes.py) each
fly a rig of their own.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("rosbags")
HAVE_AV = importlib.util.find_spec("av") is not None     # without PyAV: the flight, no video

from lfh_casadi.cli.inputs import load_any  # noqa: E402
from tests.e2e.rig import D_SAFE, GROUPS, POST, RADIUS, PaperRig  # noqa: E402
from tests.support.peers.tello_video_peer import clip_frames, encode_clip  # noqa: E402

pytestmark = [pytest.mark.timeout(90),
              pytest.mark.skipif(sys.platform != "linux",
                                 reason="the stand-in HD library is built for Linux")]

W, H, FPS = 160, 120, 30
#: |v_state - v_true| RMS away from the steps of the true velocity, relative to the speed
VEL_RMS_TOL = 0.05
SPEED_ASKED_M_S = 0.3
SETTLE_S = 0.5       # the filter's settling after a step of the true velocity
TRACK_SETTLE_S = 0.25  # ... and after a new track (warmed up before its first state)


@pytest.fixture(scope="module")
def clip() -> tuple[list[np.ndarray], list[bytes]] | None:
    """Two seconds of 160x120 at 30 frames/s, encoded with the driver's decoder's library."""
    if not HAVE_AV:
        return None
    frames = clip_frames(2 * FPS, W, H)
    return frames, encode_clip(frames, FPS)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory, clip) -> dict[str, Any]:
    """Fly the rig with video until the drone is 0.25 m from the post; keep what it carried."""
    folder = tmp_path_factory.mktemp("paper_rig")
    with PaperRig(folder, video_units=clip[1] if clip else None) as rig:
        rig.fly_until_near(0.25)
        video_status = rig.tello_node.status()
    video = rig.tello_node.video
    assert rig.recorder is not None and rig.recorder.returncode == 0, rig.record_log
    return {"rig": rig, "log": rig.log, "video_status": video_status,
            "frames_published": video.rate.count if video is not None else 0}


def test_the_force_rises_near_the_post_points_away_and_the_flight_is_recorded(flight) -> None:
    rig, log = flight["rig"], flight["log"]
    states = rig.states.msgs
    # the mocap state is the only state (the Tello driver ran --no-state) and it moved +x
    assert all(s.frame_id == "world" for s in states)
    assert states[-1].pos_m[0] > 0.8, states[-1].pos_m
    # the force against the drone's distance to the post: it rises as the drone nears the
    # post and points away from it
    got = [(np.linalg.norm(f.force_n), f.force_n) for f in rig.forces.msgs]
    assert got, log
    mags = np.array([g[0] for g in got])
    assert mags.max() > 0.3, (mags.max(), log)
    strong = [f for m, f in got if m > 0.1]
    assert all(f[0] < 0 for f in strong)                         # away from the post (-x)
    third = len(mags) // 3
    print(f"paper rig: {len(states)} states, {len(got)} forces; |F| median first third "
          f"{np.median(mags[:third]):.3f} N, last third {np.median(mags[-third:]):.3f} N, "
          f"max {mags.max():.3f} N; drone at {np.round(states[-1].pos_m, 3)}")
    assert np.median(mags[-third:]) > 2 * np.median(mags[:third]) + 0.05, \
        (np.median(mags[:third]), np.median(mags[-third:]))

    # the recording opens as lfh fit's input: samples with the post's rows
    session = load_any(rig.out)
    assert session.t.size > 100
    active = session.group >= 0
    assert active.any() and set(session.group[active].tolist()) == {GROUPS.index("tree")}
    i = int(np.argmax(active.any(axis=1) * np.arange(session.t.size)))   # the last active
    d = np.linalg.norm(session.x_p[i] - POST) - RADIUS - D_SAFE
    j = int(np.flatnonzero(active[i])[0])
    print(f"paper rig: {session.t.size} samples, last h {session.h[i, j]:.4f} m, analytic "
          f"{d:.4f} m")
    assert session.h[i, j] == pytest.approx(d, abs=0.05)         # h: the analytic distance
    assert math.isfinite(session.k_f)


def test_the_mocap_state_velocity_is_the_peers_within_five_percent_of_the_speed(
        flight) -> None:
    """The peer integrates ``rc`` exactly: its velocity at a state's stamp is the truth.

    A state's stamp is the moment it describes (the pose's capture carried to the
    publish time), so each is compared with the peer's velocity then, whenever the
    state arrived. Tolerance: away from the steps of the true velocity (the first
    ``rc``, the hover at the end; ``SETTLE_S`` after each) and from the starts of new
    tracks (a gap in the states: a starved interpreter can hold poses back past
    ``max_gap_s``; ``TRACK_SETTLE_S`` after each), the RMS error is at most 5 % of the
    0.3 m/s asked (the issue's target for the filter) and 95 % of the states are within
    10 %.
    """
    rig = flight["rig"]
    states = rig.states.msgs[:len(rig.states.t)]
    stamps = np.array([s.stamp_ns for s in states])
    est = np.array([s.vel_m_s for s in states])
    truth = rig.truth_vel_at(stamps)
    t = stamps * 1e-9
    t_truth = np.array([x[0] for x in rig.truth]) + rig.wall_minus_monotonic_s
    v_truth = np.array([x[1] for x in rig.truth])
    steps = t_truth[1:][np.linalg.norm(np.diff(v_truth, axis=0), axis=1) > 0.02]
    tracks = t[1:][np.diff(t) > 0.05]
    settled = np.ones(t.size, dtype=bool)
    for ts, settle_s in [(x, SETTLE_S) for x in steps] + [(x, TRACK_SETTLE_S) for x in tracks]:
        settled &= ~((t >= ts - 0.01) & (t < ts + settle_s))
    keep = settled & (np.abs(truth[:, 0]) > 0.15)
    assert keep.sum() >= 30, (keep.sum(), t.size, steps, np.round(np.diff(t).max(), 3), tracks)
    err = np.linalg.norm(est - truth, axis=1)[keep]
    rms = float(np.sqrt(np.mean(err ** 2)))
    print(f"paper rig: state velocity vs the peer's over {keep.sum()} of {t.size} states "
          f"({steps.size} steps of the truth, {tracks.size} new tracks left out): RMS error "
          f"{rms:.4f} m/s ({100 * rms / SPEED_ASKED_M_S:.1f} % of {SPEED_ASKED_M_S} m/s), "
          f"p95 {np.percentile(err, 95):.4f} m/s, max {err.max():.4f} m/s, mean vx "
          f"{est[keep, 0].mean():.4f} vs {truth[keep, 0].mean():.4f} m/s")
    assert rms <= VEL_RMS_TOL * SPEED_ASKED_M_S, rms
    assert np.percentile(err, 95) <= 2 * VEL_RMS_TOL * SPEED_ASKED_M_S, np.sort(err)[-10:]


@pytest.mark.skipif(not HAVE_AV, reason="the Tello video needs PyAV (extra 'tello')")
def test_the_video_frames_reach_the_recording_and_lfh_annotate_shows_them(
        flight, clip, tmp_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bridge import recording as R
    from lfh_casadi.cli.annotate import recorded_frames
    from lfh_casadi.cli.main import main as lfh_main

    rig = flight["rig"]
    published = flight["frames_published"]
    assert published > FPS, (published, flight["video_status"])   # over a second of video
    assert len(rig.images) >= published - 5
    # image/rgb messages in the recording (the recorder ran first and stopped last), as
    # annotate finds them
    found = recorded_frames(rig.out, None)
    assert found is not None, rig.record_log
    assert (found.robot, found.camera, found.encoding) == (rig.keys.robot, "rgb", "rgb8")
    assert published - 5 <= len(found) <= published, (len(found), published)
    frames, _ = clip
    img = found(float(found.t[len(found) // 2]))
    assert img.shape == (H, W, 3)
    psnr = max(10 * np.log10(255.0 ** 2 / max(np.mean((img.astype(float) - f) ** 2), 1e-12))
               for f in frames)
    assert psnr > 30.0, psnr                                      # a frame of the clip
    # lfh annotate opens the recording headless and shows the frame at the cursor
    session_t = R.load_session(rig.out).t
    t_mid = float(session_t[session_t.size // 2])
    before = set(plt.get_fignums())
    code = lfh_main(["annotate", str(rig.out), "--out", str(tmp_path / "e.toml"), "--refit",
                     "off", "--screenshot", str(tmp_path / "shot.png"), "--at", str(t_mid)])
    assert code == 0 and (tmp_path / "shot.png").stat().st_size > 0
    shown = None
    for k in set(plt.get_fignums()) - before:
        fig = plt.figure(k)
        ax = next(a for a in fig.axes if a.get_title() == "FPV camera")
        shown = np.asarray(ax.images[0].get_array()) if ax.images else None
        plt.close(fig)
    assert shown is not None, "the FPV panel shows no frame"
    np.testing.assert_array_equal(shown, found.image(found.index(t_mid)))


def test_lfh_fit_on_the_recording_with_edits_reduces_the_mse(flight, tmp_path: Path) -> None:
    from tests.support.fitting import assert_the_fit_reduced_the_mse, edits_at_force_peaks, lfh_fit

    rig = flight["rig"]
    session = load_any(rig.out)
    # the operator asks for more push at the force peaks near the post: every sample of the
    # flight has h > 0, so a smaller k1 pushes harder, and the fit must find it
    edits = edits_at_force_peaks(session, (1.6, 1.4, 1.5))
    assert edits.m >= 2, edits
    metrics = lfh_fit(rig.out, edits, tmp_path / "fit", variant="global", method="diffqp")
    v = metrics["variants"]
    print(f"paper rig: lfh fit MSE nominal {v['nominal']['mse']:.4g}, global "
          f"{v['global']['mse']:.4g} ({v['global']['mse_reduction_pct']:.1f} % less)")
    assert_the_fit_reduced_the_mse(metrics, "global")
