"""The paper's rig (:mod:`tests.e2e.rig`) losing each of its links, mid-flight.

Each ends in the failsafe its node documents:

* **tracking loss** (``bridge.nodes.mocap_state``, docs/rig.md): Motive stops
  tracking the Tello → ``status/mocap-state`` TRIPPED at once, counter
  ``tracking/lost``, no state published; the touch's haptic loop sees the
  state go stale and ramps the force to zero; tracking back → a new track,
  states again (``tracking/recovered``).
* **video loss** (``drivers.vehicles.tello_video``): the stream stops →
  ``fault/video_lost`` once, ``status/tello`` WARN ``"no video from the
  Tello ..."``, ``streamon`` retried; the driver keeps flying (``rc`` from
  the operator's commands) and the video comes back when the stream does.
* **vanished drone** (``drivers.vehicles.tello_node``, "Tello silent"): no
  state packet for ``state_timeout_s`` → ``status/tello`` TRIPPED ``"no
  state from the Tello for X s"``, counter ``link/lost`` once; the
  operator's ``rc`` keeps going out; stopping the driver sends ``land`` and
  is bounded by the land timeout.

Everything is asserted on the bus (status, state, force) and on what the
peers received, never on log text.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from bridge import messages as M  # noqa: E402
from tests.e2e.rig import MAX_GAP_S, RAMP_S, STALE_S, TELLO_BODY, PaperRig  # noqa: E402
from tests.support.net import wait_until  # noqa: E402

pytestmark = [pytest.mark.timeout(90),
              pytest.mark.skipif(sys.platform != "linux",
                                 reason="the stand-in HD library is built for Linux")]


def force_n(rig: PaperRig, last: int = 50) -> float:
    """Median |F| of the last ``last`` forces on the bus [N]."""
    msgs = rig.forces.msgs[-last:]
    return float(np.median([np.linalg.norm(f.force_n) for f in msgs])) if msgs else 0.0


def statuses(rig: PaperRig, node: str, t0: float) -> list[M.Status]:
    """``status/<node>`` messages received after ``t0``."""
    return rig.status[node].since(t0)


def test_a_tracking_loss_trips_mocap_state_stops_the_state_and_ramps_the_force_to_zero(
        tmp_path: Path) -> None:
    with PaperRig(tmp_path, record=False) as rig:
        # fly until the post pushes back
        assert wait_until(lambda: force_n(rig) > 0.15, 45.0, 0.05), rig.describe()
        f_before = force_n(rig)
        t_loss = time.monotonic()
        rig.natnet.set_body(TELLO_BODY, tracked=False)   # Motive: tracking-valid flag off
        assert wait_until(lambda: any(
            s.watchdog == M.WATCHDOG_TRIPPED and "tracking lost" in s.message
            for s in statuses(rig, "mocap-state", t_loss)), 3.0), \
            [s.message for s in statuses(rig, "mocap-state", t_loss)]
        t_trip = time.monotonic()
        time.sleep(STALE_S + RAMP_S + 1.0)
        t_last_state = rig.states.t[-1]
        forces_t = np.array(rig.forces.t)
        mags = np.array([np.linalg.norm(f.force_n) for f in rig.forces.msgs[:forces_t.size]])
        assert rig.touch.poll() is None, rig.describe()                  # the device runs on
        # tracking back: a new track, states again
        t_back = time.monotonic()
        rig.natnet.set_body(TELLO_BODY, tracked=True)
        assert wait_until(lambda: len(rig.states.since(t_back)) > 10, 5.0), rig.describe()
        assert wait_until(lambda: rig.mocap_node.counters.get("tracking/recovered") >= 1, 2.0)
    assert rig.mocap_node.counters.get("tracking/lost") >= 1
    # no state while the body was lost: none once the poses sent before the loss are in
    # (a starved interpreter may still hold some when the gap trips)
    assert t_last_state < max(t_loss + MAX_GAP_S, t_trip) + 0.5, (t_last_state - t_loss,
                                                                  t_trip - t_loss)
    # the force: as before up to the loss, zero once the state is stale_s old plus the ramp
    after = forces_t > t_last_state + STALE_S + RAMP_S + 0.2
    before_loss = (forces_t > t_loss - 0.5) & (forces_t < t_loss)
    print(f"tracking loss: |F| {f_before:.3f} N before; last state "
          f"{1e3 * (t_last_state - t_loss):.0f} ms after the loss; {after.sum()} forces after "
          f"stale_s + ramp_s, max |F| {mags[after].max() if after.any() else float('nan'):.2e} N")
    assert mags[before_loss].max() > 0.15
    assert after.sum() > 50, after.sum()                 # the servo keeps publishing (zeros)
    assert mags[after].max() < 1e-6, mags[after].max()
    # a ramp, not a step: the force goes down through intermediate values
    ramp = (forces_t > t_last_state) & (forces_t < t_last_state + STALE_S + RAMP_S + 0.2)
    assert np.any((mags[ramp] > 0.05 * f_before) & (mags[ramp] < 0.9 * f_before)), \
        np.round(mags[ramp][::10], 3)


def test_a_video_loss_is_a_warn_fault_and_the_driver_flies_on(tmp_path: Path) -> None:
    pytest.importorskip("av")
    from drivers.vehicles.tello_video_clip import clip_frames, encode_clip

    units = encode_clip(clip_frames(60, 160, 120), 30)
    with PaperRig(tmp_path, video_units=units, record=False,
                  video={"timeout_s": 0.5, "streamon_retry_s": 0.5}) as rig:
        assert wait_until(lambda: len(rig.images) > 20 and len(rig.states) > 50, 20.0), \
            (len(rig.images), rig.describe())
        streamons = rig.tello.words().count("streamon")
        t_loss = time.monotonic()
        rig.video_peer.pause()
        assert wait_until(lambda: any(
            s.watchdog == M.WATCHDOG_WARN and "no video from the Tello" in s.message
            for s in statuses(rig, "tello", t_loss)), 3.0), \
            [s.message for s in statuses(rig, "tello", t_loss)]
        t_warn = time.monotonic()
        x_lost = rig.states.msgs[-1].pos_m[0]
        time.sleep(1.5)
        # the driver flies on: the operator's rc forwarded, the drone moved, state on the bus
        rc_after = [rc for t, rc in rig.tello.rc_log if t > t_loss + 0.5]
        forward = [rc for rc in rc_after if rc[1] > 0]       # towards the post (+x)
        assert len(rc_after) >= 10 and len(forward) >= len(rc_after) // 2, rc_after[-5:]
        assert rig.states.msgs[-1].pos_m[0] > x_lost + 0.1, (x_lost, rig.states.msgs[-1].pos_m)
        assert rig.tello.words().count("streamon") > streamons          # retried
        assert rig.tello_node.running and not rig.tello_node.faulted
        assert rig.touch.poll() is None
        last = statuses(rig, "tello", t_loss)[-1]
        assert last.counters.get("fault/video_lost") == 1, last.counters
        assert not rig.images.since(t_warn + 0.5)            # no frame while the stream is off
        # the stream back: frames again, the warning gone
        t_back = time.monotonic()
        rig.video_peer.resume()
        assert wait_until(lambda: len(rig.images.since(t_back)) > 10, 5.0)
        assert wait_until(lambda: (s := rig.status["tello"].since(t_back + 0.5)) != []
                          and s[-1].watchdog == M.WATCHDOG_OK, 3.0), \
            [s.message for s in rig.status["tello"].since(t_back)]
        assert rig.tello_node.counters.get("fault/video_lost") == 1       # once per loss


def test_a_vanished_drone_trips_the_driver_which_keeps_sending_and_lands_on_exit(
        tmp_path: Path) -> None:
    state_timeout_s, land_timeout_s = 1.0, 0.5
    with PaperRig(tmp_path, record=False, tello={"state_timeout_s": state_timeout_s,
                                                 "land_timeout_s": land_timeout_s}) as rig:
        assert wait_until(lambda: len(rig.tello.rc_log) > 20 and len(rig.states) > 50, 20.0), \
            rig.describe()
        t_gone = time.monotonic()
        rig.tello.vanish()
        assert wait_until(lambda: any(
            s.watchdog == M.WATCHDOG_TRIPPED and "no state from the Tello for" in s.message
            for s in statuses(rig, "tello", t_gone)), state_timeout_s + 3.0), \
            [s.message for s in statuses(rig, "tello", t_gone)]
        time.sleep(1.0)
        # commands keep going out (the driver never blocks on the link): the operator's rc
        heard = rig.tello.heard_after(t_gone + state_timeout_s)
        assert heard.count("rc") >= 10, heard[-10:]
        sent = [c for t, c in list(rig.tello.unheard) if t > t_gone + state_timeout_s]
        forward = [c for c in sent if c.startswith("rc ") and int(c.split()[2]) > 0]
        assert len(forward) >= len(sent) // 2, sent[-5:]      # the operator's, towards +x
        assert rig.tello_node.running and not rig.tello_node.faulted
        last = statuses(rig, "tello", t_gone)[-1]
        assert last.watchdog == M.WATCHDOG_TRIPPED and last.counters.get("link/lost") == 1, \
            (last.message, last.counters)
        # stopping the driver: hover, land (unanswered: bounded by the land timeout)
        t_stop = time.monotonic()
        rig.tello_node.stop(timeout_s=10.0)
        stop_s = time.monotonic() - t_stop
        heard = rig.tello.heard_after(t_stop)
    print(f"vanished drone: {heard.count('rc')} rc after the stop began, land x "
          f"{heard.count('land')}; stop took {stop_s:.2f} s")
    assert "land" in heard
    assert stop_s < 3 * land_timeout_s + 2.0, stop_s           # three attempts at most
