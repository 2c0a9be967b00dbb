"""The C servo (``lfh_servo.h``): the tick against a Python reference, hand-off, ring, failsafes.

The reference of the tick is independent of the C library: the interpreted
CasADi force Function of :mod:`lfh_casadi.qp.cbf_qp` for the QP, the Python
stylus rule (:func:`lfh_casadi.loop.stylus.stylus_to_velocity`), the Python
row cut (:func:`lfh_casadi.loop.law.closest_rows`), the Python gains ramp
(:class:`lfh_casadi.loop.gains.GainsTable`) and numpy for the rest
(propagation, stale ramp, saturation, device frame), as ``lfh_servo.h``
states them.  The hand-off under concurrent writers is checked by a C
program built with ``-fsanitize=thread`` (``servo_tsan.c``).
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.gains import GainsTable
from lfh_casadi.loop.law import closest_rows
from lfh_casadi.loop.servo import Servo, ServoSettings
from lfh_casadi.loop.stylus import StylusMapping, stylus_to_velocity
from lfh_casadi.qp import codegen
from lfh_casadi.qp.cbf_qp import force_function
from lfh_casadi.qp.status import Status
from tests.support import REPO_ROOT

HAVE_CC = any(shutil.which(c) for c in ("cc", "gcc", "clang"))
pytestmark = pytest.mark.skipif(not HAVE_CC, reason="no C compiler")

D, M = 3, 4          # the library: d = 3, 4 QP slots
NG = 5               # gain groups the tests hand over (rows also use groups 5, 6: defaults)
HERE = Path(__file__).parent
C_SRC = REPO_ROOT / "lfh_casadi" / "qp" / "c_src"

SETTINGS = ServoSettings(dim=D, m_max=M, k_f=1.5, f_max=2.0, dt_ref=0.3, stale_s=0.05,
                         ramp_s=0.04, default_gains=(1.3, 2.1), propagate=True,
                         propagate_max_s=0.03, force_scale=0.8, device_max_force_n=1.5,
                         ring_capacity=1 << 14)
MAPPING = StylusMapping(neutral_mm=(1.0, -2.0, 3.0), scale_m_s_per_mm=0.02, dead_band_mm=5.0,
                        max_speed_m_s=0.8, axis_map=("-z", "-x", "y"), dim=D)


@pytest.fixture(scope="module")
def library() -> Path:
    from lfh_casadi.qp import backend_c

    return backend_c.build_cached(D, M)


def make_servo(library, settings=SETTINGS, mapping=MAPPING) -> Servo:
    return Servo(settings, mapping, library=library)


def wall(h: float, g=(-1.0, 0.0, 0.0), group: int = 0) -> ConstraintSet:
    return ConstraintSet(np.array([h]), np.array([g], dtype=float), np.zeros((1, D, D)),
                         np.array([group]))


# ------------------------------------------------------------ the reference

class Reference:
    """The servo's tick as ``lfh_servo.h`` states it, in numpy and the Python loop modules.

    Collects each tick's QP inputs; :meth:`solve` runs the interpreted
    CasADi Function on all of them at once and finishes the ticks.
    """

    def __init__(self, settings: ServoSettings, mapping: StylusMapping, slots: int) -> None:
        self.s, self.mapping = settings, mapping
        self.d, self.m = settings.dim, slots
        self.hist: list[tuple[np.ndarray, np.ndarray, float]] = []
        self.state = None            # (x_p, x_v, stamp)
        self.rows = None             # (ConstraintSet, stamp, x_p or None)
        self.ref: np.ndarray | None = None
        self.ref_final = False
        self.table: GainsTable | None = None
        self.scale, self.last_t = 0.0, None
        self.pending: dict[str, tuple] = {}
        self.ticks: list[dict] = []

    # inputs, taken by the next tick
    def set_state(self, x_p, x_v, stamp):
        self.pending["state"] = (np.array(x_p, float), np.array(x_v, float), float(stamp))

    def set_rows(self, rows, stamp, x_p=None):
        self.pending["rows"] = (rows, float(stamp), None if x_p is None else np.array(x_p, float))

    def set_gains(self, k1, k2, ramp_s):
        self.pending["gains"] = (np.array(k1, float), np.array(k2, float), float(ramp_s))

    def _x_p_at(self, t_r: float) -> tuple[np.ndarray | None, bool]:
        """x_p at the rows' stamp from the states seen; (position, final)."""
        pmax = self.s.propagate_max_s
        st = self.hist[-32:]
        before = [e for e in st if e[2] <= t_r]
        after = [e for e in st if e[2] > t_r]
        if before and after:
            a = max(before, key=lambda e: e[2])
            b = min(after, key=lambda e: e[2])
            x = np.array([np.interp(t_r, [a[2], b[2]], [a[0][j], b[0][j]]) for j in range(self.d)])
            return x, True
        if before:
            a = max(before, key=lambda e: e[2])
            return a[0] + a[1] * float(np.clip(t_r - a[2], 0.0, pmax)), False
        if after:
            b = min(after, key=lambda e: e[2])
            return b[0] + b[1] * float(np.clip(t_r - b[2], -pmax, 0.0)), True
        return None, False

    def _resolve(self) -> None:
        rows, t_r, x_p = self.rows
        if x_p is not None:
            self.ref, self.ref_final = x_p, True
        else:
            self.ref, self.ref_final = self._x_p_at(t_r)

    def tick(self, t: float, stylus) -> None:
        s = self.s
        if "state" in self.pending:
            self.state = self.pending.pop("state")
            self.hist.append(self.state)
            if self.rows is not None and not self.ref_final:
                self._resolve()
        if "rows" in self.pending:
            self.rows = self.pending.pop("rows")
            self._resolve()
        if "gains" in self.pending:
            k1, k2, ramp = self.pending.pop("gains")
            names = [f"g{i}" for i in range(len(k1))]
            if self.table is None or self.last_t is None:
                self.table = GainsTable(names, k1, k2, default=s.default_gains)
            else:
                new = {n: (a, b) for n, a, b in zip(names, k1, k2, strict=True)}
                self.table.update(new, "new", ramp)
        # stale ramp
        state_age = t - self.state[2] if self.state else math.inf
        rows_age = t - self.rows[1] if self.rows else math.inf
        stale = state_age > s.stale_s or rows_age > s.stale_s
        dt = 0.0 if self.last_t is None else t - self.last_t
        if stale:
            self.scale = max(0.0, self.scale - dt / s.ramp_s)
        else:
            self.scale = 1.0 if self.last_t is None else min(1.0, self.scale + dt / s.ramp_s)
        self.last_t = t
        # stylus, state, propagation
        p = np.asarray(stylus, dtype=float)
        bad = not np.all(np.abs(p) <= 1e8)
        x_vd = np.zeros(3) if bad else stylus_to_velocity(p, self.mapping)
        x_v = self.state[1] if self.state else np.full(self.d, np.nan)
        delta = np.zeros(self.d)
        if self.state:
            x_hat = self.state[0] + self.state[1] * np.clip(t - self.state[2], 0.0,
                                                            s.propagate_max_s)
            if s.propagate and self.ref is not None:
                delta = x_hat - self.ref
        rows = self.rows[0] if self.rows else ConstraintSet.empty(self.d)
        index = np.arange(rows.m)
        hp = rows.h + rows.grad @ delta
        moved = ConstraintSet(hp, rows.grad, rows.hess, index)  # the group field carries the index
        used = closest_rows(moved, s.m_max)
        idx = used.group
        groups = rows.group[idx]
        if self.table is not None and self.table.ramping:
            self.table.advance(t)
        k1 = np.array([self.table.k1[g] if self.table is not None and g < len(self.table)
                       else s.default_gains[0] for g in groups])
        k2 = np.array([self.table.k2[g] if self.table is not None and g < len(self.table)
                       else s.default_gains[1] for g in groups])
        self.ticks.append(dict(t=t, x_vd=x_vd, x_v=x_v, u_ref=(x_vd[:self.d] - x_v) / s.dt_ref,
                               h=used.h, g=used.grad, H=used.hess, k1=k1, k2=k2, index=idx,
                               groups=groups, delta=delta, scale=self.scale, bad=bad))

    def solve(self) -> list[dict]:
        """Finish every tick: the interpreted QP, f_max, the ramp, the device frame."""
        s, N, D, M = self.s, len(self.ticks), self.d, self.m
        xv = np.zeros((N, D))
        ur = np.zeros((N, D))
        h, k1, k2, mask = (np.zeros((N, M)) for _ in range(4))
        g = np.zeros((N, M, D))
        H = np.zeros((N, M, D * D))
        for i, tk in enumerate(self.ticks):
            n = len(tk["h"])
            xv[i], ur[i] = tk["x_v"], tk["u_ref"]
            h[i, :n], k1[i, :n], k2[i, :n], mask[i, :n] = tk["h"], tk["k1"], tk["k2"], 1.0
            g[i, :n] = tk["g"]
            H[i, :n] = tk["H"].reshape(n, D * D)
        fn = force_function(D, M).map(N)
        u, F, mu, st = (np.asarray(o) for o in fn(
            xv.T, ur.T, h.T, g.transpose(1, 0, 2).reshape(M, N * D),
            H.transpose(1, 0, 2).reshape(M, N * D * D), k1.T, k2.T, mask.T,
            np.full((1, N), s.k_f)))
        F, mu, st = F.T.copy(), mu.T, st.ravel().astype(int)
        axis = self.mapping.matrix
        for i, tk in enumerate(self.ticks):
            f, status = F[i], int(st[i])
            norm = np.linalg.norm(f)
            if norm > s.f_max:
                f = f * (s.f_max / norm)
                status |= Status.SATURATED
            if tk["bad"]:
                f, status = np.zeros(D), status | Status.BAD_INPUT
            if tk["scale"] < 1.0:
                f, status = f * tk["scale"], status | Status.WATCHDOG
            f3 = np.zeros(3)
            f3[:D] = f
            fd = s.force_scale * (axis.T @ f3)
            nd = np.linalg.norm(fd)
            if nd > s.device_max_force_n:
                fd, status = fd * (s.device_max_force_n / nd), status | Status.SATURATED
            tk.update(F=f, F_dev=fd, status=status, mu=mu[i, :len(tk["h"])])
        return self.ticks


def random_script(rng: np.random.Generator, n_ticks: int, D: int, mapping: StylusMapping):
    """Events and ticks of a flight: states, rows, gains, stale stretches, odd styli."""
    t, x_p, x_v = 1.0, rng.normal(size=D), rng.normal(size=D)
    blackout_state = blackout_rows = 0
    for k in range(n_ticks):
        t += 1e-3 * rng.uniform(0.8, 1.2)
        x_v = x_v + rng.normal(size=D) * 0.05
        x_p = x_p + 1e-3 * x_v
        events = []
        if k == 0:
            events.append(("gains", rng.uniform(0.5, 5, NG), rng.uniform(0.5, 5, NG), 0.0))
        if rng.random() < 0.002:
            blackout_state = int(rng.integers(60, 200))
        if rng.random() < 0.002:
            blackout_rows = int(rng.integers(60, 200))
        blackout_state, blackout_rows = max(blackout_state - 1, 0), max(blackout_rows - 1, 0)
        if k > 3 and not blackout_state and rng.random() < 0.25:
            events.append(("state", x_p + rng.normal(size=D) * 1e-3, x_v.copy(),
                           t - rng.uniform(0, 3e-3)))
        if k > 5 and not blackout_rows and rng.random() < 0.04:
            n = int(rng.integers(0, 10))
            grad = rng.normal(size=(n, D))
            hess = 0.2 * rng.normal(size=(n, D, D)) if rng.random() < 0.5 else np.zeros((n, D, D))
            rows = ConstraintSet(rng.uniform(-0.3, 1.0, n), grad, hess,
                                 rng.integers(0, NG + 2, n))
            x_ref = x_p + rng.normal(size=D) * 0.01 if rng.random() < 0.3 else None
            events.append(("rows", rows, t - rng.uniform(0, 0.04), x_ref))
        if k > 0 and rng.random() < 0.004:
            ramp = 0.0 if rng.random() < 0.3 else float(rng.uniform(0.01, 0.2))
            events.append(("gains", rng.uniform(0.5, 5, NG), rng.uniform(0.5, 5, NG), ramp))
        stylus = np.asarray(mapping.neutral_mm) + rng.normal(size=3) * 30
        if rng.random() < 0.01:
            stylus[int(rng.integers(3))] = [np.nan, np.inf, -np.inf, 1e12][int(rng.integers(4))]
        yield t, events, stylus


def feed(target, events) -> None:
    for ev in events:
        if ev[0] == "state":
            target.set_state(ev[1], ev[2], ev[3])
        elif ev[0] == "rows":
            target.set_rows(ev[1], ev[2], ev[3])
        else:
            target.set_gains(ev[1], ev[2], ev[3])


# ------------------------------------------------------------------- tests

@pytest.mark.parametrize("d, n_ticks", [(3, 10_000), (2, 2_000)])
def test_the_c_tick_equals_the_python_reference_on_10k_random_ticks(library, d, n_ticks):
    """10^4 random ticks at d = 3 (and 2000 on a planar rig, d = 2)."""
    if d == D:
        settings, mapping = SETTINGS, MAPPING
    else:
        from lfh_casadi.qp import backend_c

        library = backend_c.build_cached(d, M)
        settings = replace(SETTINGS, dim=d)
        mapping = replace(MAPPING, dim=d)
    rng = np.random.default_rng(20261217 + d)
    servo = make_servo(library, settings, mapping)
    ref = Reference(settings, mapping, M)
    recs = []
    for t, events, stylus in random_script(rng, n_ticks, d, mapping):
        feed(servo, events)
        feed(ref, events)
        servo.tick(t, stylus)
        ref.tick(t, stylus)
        if servo.pending > 4000:
            recs.append(servo.drain())
    recs.append(servo.drain())
    rec = np.concatenate(recs)
    assert servo.overflows == 0 and len(rec) == n_ticks
    assert servo.arena_stats()[0] == 0  # no tick's QP reached the system allocator
    assert np.array_equal(rec["tick"], np.arange(n_ticks))
    ticks = ref.solve()
    status = np.array([tk["status"] for tk in ticks])
    np.testing.assert_array_equal(rec["status"], status)
    for name, key in (("x_vd", "x_vd"), ("delta_p", "delta")):
        np.testing.assert_allclose(rec[name][:, :len(ticks[0][key])],
                                   np.array([tk[key] for tk in ticks]), rtol=0, atol=1e-12)
    u_ref = np.array([tk["u_ref"] for tk in ticks])
    fin = np.isfinite(u_ref).all(axis=1)
    np.testing.assert_allclose(rec["u_ref"][fin, :d], u_ref[fin], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rec["scale"], [tk["scale"] for tk in ticks], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(rec["n_rows"], [len(tk["h"]) for tk in ticks])
    for r, tk in zip(rec, ticks, strict=True):
        n = len(tk["h"])
        rows = r["rows"][:n]
        np.testing.assert_array_equal(rows["index"], tk["index"])
        np.testing.assert_array_equal(rows["group"], tk["groups"])
        np.testing.assert_allclose(rows["h"], tk["h"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(rows["k1"], tk["k1"], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(rows["k2"], tk["k2"], rtol=1e-13, atol=1e-13)
    F = np.zeros((n_ticks, 3))
    F[:, :d] = [tk["F"] for tk in ticks]
    F_dev = np.array([tk["F_dev"] for tk in ticks])
    np.testing.assert_allclose(rec["force"], F, rtol=0, atol=1e-7)
    np.testing.assert_allclose(rec["force_device"], F_dev, rtol=0, atol=1e-7)
    # every path of the tick was taken, often enough to mean something
    c = n_ticks / 10_000
    counts = {b.name: int(np.sum((status & b) != 0)) for b in Status if b}
    assert counts["SATURATED"] > 500 * c and counts["WATCHDOG"] > 500 * c, counts
    assert counts["BAD_INPUT"] > 50 * c and counts["RELAXED"] > 50 * c, counts
    assert np.sum(rec["n_rows"] == M) > 1000 * c  # the cut
    assert np.sum(np.linalg.norm(rec["delta_p"], axis=1) > 0) > 5000 * c  # propagation
    ramping = [tk for tk in ticks if tk["scale"] not in (0.0, 1.0)]
    assert len(ramping) > 200 * c
    if d == 2:
        assert np.all(rec["x_vd"][:, 2] == 0) and np.all(rec["force"][:, 2] == 0)
    assert np.all(np.linalg.norm(rec["force"], axis=1) <= settings.f_max)
    assert np.all(np.linalg.norm(rec["force_device"], axis=1) <= settings.device_max_force_n)


def test_rows_are_propagated_to_the_tick_as_the_header_states(library):
    """Closed form: a wall 1 m ahead, the drone moving at 1 m/s along x."""
    servo = make_servo(library, ServoSettings(dim=D, m_max=M, stale_s=1.0, propagate_max_s=0.05))
    servo.set_gains([1.0], [2.0])
    servo.set_state([0.0, 0, 0], [1.0, 0, 0], 0.0)
    servo.tick(0.0, MAPPING.neutral_mm)
    servo.set_state([0.02, 0, 0], [1.0, 0, 0], 0.02)
    # rows computed at x = 0 (given), the tick at t = 0.03: x^ = 0.02 + 0.01 = 0.03
    servo.set_rows(wall(1.0), 0.0, x_p=[0.0, 0, 0])
    servo.tick(0.03, MAPPING.neutral_mm)
    r = servo.last()
    assert r["rows"][0]["h"] == pytest.approx(1.0 - 0.03, abs=1e-15)
    np.testing.assert_allclose(r["x_p"], [0.03, 0, 0], atol=1e-15)
    # no x_p with the rows: it is interpolated between the states around t_r = 0.01
    servo.set_rows(wall(1.0), 0.01)
    servo.tick(0.04, MAPPING.neutral_mm)
    r = servo.last()
    np.testing.assert_allclose(r["delta_p"], [0.04 - 0.01, 0, 0], atol=1e-15)
    # t_r after every state: extrapolated with the last velocity, at most propagate_max_s
    servo.set_rows(wall(1.0), 0.2)
    servo.tick(0.21, MAPPING.neutral_mm)
    r = servo.last()  # x^(0.21) = 0.02 + 0.05; x(t_r) = 0.02 + 0.05: no offset
    np.testing.assert_allclose(r["delta_p"], [0.0, 0, 0], atol=1e-15)
    # a newer state arrives: x(t_r) is estimated again from the two states around t_r
    servo.set_state([0.25, 0, 0], [1.0, 0, 0], 0.25)
    servo.tick(0.25, MAPPING.neutral_mm)
    r = servo.last()
    x_tr = 0.02 + (0.2 - 0.02) / (0.25 - 0.02) * (0.25 - 0.02)
    np.testing.assert_allclose(r["delta_p"], [0.25 - x_tr, 0, 0], atol=1e-14)
    # propagate=False holds the rows as given
    servo.configure(ServoSettings(dim=D, m_max=M, stale_s=1.0, propagate=False))
    servo.tick(0.26, MAPPING.neutral_mm)
    r = servo.last()
    assert r["rows"][0]["h"] == 1.0 and np.all(r["delta_p"] == 0)


def test_a_new_gains_set_ramps_in_without_a_force_step(library):
    servo = make_servo(library, ServoSettings(dim=D, m_max=M, stale_s=10.0, f_max=100.0))
    servo.set_state([0.0, 0, 0], [0.5, 0, 0], 0.0)
    servo.set_rows(wall(0.2), 0.0)
    servo.set_gains([1.0], [1.0])
    push = np.asarray(MAPPING.neutral_mm) + [0, 0, -40.0]  # forward, into the wall
    servo.tick(0.0, push)
    servo.set_gains([9.0], [5.0], ramp_s=0.1)
    k1 = []
    for i in range(1, 150):
        servo.tick(i * 1e-3, push)
        k1.append(servo.last()["rows"][0]["k1"])
    k1 = np.array(k1)
    # the tick that takes the set starts the ramp: t0 = 1 ms, then linear to 9 at 101 ms
    np.testing.assert_allclose(k1[:101], 1.0 + 8.0 * np.arange(101) / 100, atol=1e-12)
    assert np.all(k1[101:] == 9.0)  # the last ramp tick sets the gains exactly
    f = np.linalg.norm(servo.drain()["force"], axis=1)
    assert np.max(np.abs(np.diff(f))) < 0.05 * (f.max() - f.min())


@pytest.mark.parametrize("capacity", [1, 8])
def test_ring_overflow_is_counted_and_never_blocks(library, capacity):
    servo = make_servo(library, ServoSettings(dim=D, m_max=M, ring_capacity=capacity))
    cap = servo.ring_capacity
    assert cap == max(2, capacity)
    t0 = time.perf_counter()
    for k in range(5000):
        servo.tick(k * 1e-3, MAPPING.neutral_mm)
    elapsed = time.perf_counter() - t0
    assert servo.ticks == 5000 and servo.pending == cap
    assert servo.overflows == 5000 - cap
    out = servo.drain()
    np.testing.assert_array_equal(out["tick"], np.arange(cap))  # the oldest are kept
    assert servo.pending == 0 and len(servo.drain()) == 0
    servo.tick(5.0, MAPPING.neutral_mm)
    assert servo.drain()["tick"].tolist() == [5000] and servo.overflows == 5000 - cap
    assert elapsed < 30.0  # 5000 ticks on a full ring returned (no wait on the consumer)


def test_drain_takes_at_most_what_is_asked_in_order(library):
    servo = make_servo(library)
    for k in range(10):
        servo.tick(k * 1e-3, MAPPING.neutral_mm)
    assert servo.drain(3)["tick"].tolist() == [0, 1, 2]
    assert servo.drain()["tick"].tolist() == list(range(3, 10))


NONFINITE = {
    "NaN stylus": dict(stylus=[np.nan, 0, 0]),
    "inf stylus": dict(stylus=[0, np.inf, 0]),
    "absurd stylus": dict(stylus=[0, 0, 1e12]),
    "no stylus": dict(stylus="garbage"),
    "NaN position": dict(x_p=[np.nan, 0, 0]),
    "NaN velocity": dict(x_v=[0, np.nan, 0]),
    "inf state stamp": dict(stamp=np.inf),
    "NaN tick time": dict(t=np.nan),
}


@pytest.mark.parametrize("case", list(NONFINITE))
def test_non_finite_inputs_give_zero_force_and_a_status_bit(library, case):
    c = NONFINITE[case]
    servo = make_servo(library, ServoSettings(dim=D, m_max=M, stale_s=10.0))
    push = np.asarray(MAPPING.neutral_mm) + [0, 0, -40.0]
    servo.set_state([0.0, 0, 0], [0.5, 0, 0], 0.0)
    servo.set_rows(wall(0.05), 0.0)
    F, st = servo.tick(0.001, push)
    assert np.linalg.norm(F) > 0.1 and st == Status.OK  # the same set-up pushes back
    servo.set_state(c.get("x_p", [0.0, 0, 0]), c.get("x_v", [0.5, 0, 0]), c.get("stamp", 0.001))
    F, st = servo.tick(c.get("t", 0.002), c.get("stylus", push))
    r = servo.last()
    assert st & Status.BAD_INPUT, st
    assert np.all(F == 0) and np.all(r["force"] == 0) and np.all(r["force_device"] == 0)
    assert np.all(np.isfinite(r["x_vd"]))
    if "stylus" in c:
        assert np.all(r["x_vd"] == 0)
    # and the next good tick renders again
    servo.set_state([0.0, 0, 0], [0.5, 0, 0], 0.002)
    F, st = servo.tick(0.003, push)
    assert np.linalg.norm(F) > 0.1 and not st & Status.BAD_INPUT


def test_a_non_finite_row_is_ignored_and_flagged(library):
    servo = make_servo(library, ServoSettings(dim=D, m_max=M, stale_s=10.0))
    push = np.asarray(MAPPING.neutral_mm) + [0, 0, -40.0]
    servo.set_state([0.0, 0, 0], [0.5, 0, 0], 0.0)
    good = wall(0.05)
    servo.set_rows(good, 0.0)
    F_good, _ = servo.tick(0.001, push)
    both = ConstraintSet(np.array([0.05, np.nan]), np.array([[-1.0, 0, 0], [0, 1.0, 0]]),
                         np.zeros((2, D, D)), np.array([0, 1]))
    servo.set_rows(both, 0.001)
    F, st = servo.tick(0.002, push)
    assert st == Status.DEGENERATE
    np.testing.assert_allclose(F, F_good, atol=1e-12)


def test_before_any_input_the_force_is_zero_and_flagged(library):
    servo = make_servo(library)
    F, st = servo.tick(0.0, MAPPING.neutral_mm)
    assert np.all(F == 0) and st == Status.BAD_INPUT | Status.WATCHDOG
    r = servo.last()
    assert r["rows_id"] == 0 and r["gains_id"] == 0 and r["state_id"] == 0
    assert r["settings_id"] == 1 and np.isnan(r["state_stamp"])


def test_setters_refuse_what_the_servo_cannot_use(library):
    servo = make_servo(library)
    with pytest.raises(ValidationError, match="gains"):
        servo.set_gains([1.0, -1.0], [1.0, 1.0])
    with pytest.raises(ValidationError, match="gains"):
        servo.set_gains(np.ones(65), np.ones(65))
    with pytest.raises(ValidationError, match="gains_ramp_s"):
        servo.set_gains([1.0], [1.0], ramp_s=-1)
    with pytest.raises(ValidationError, match="x_p"):
        servo.set_state([0.0, 0], [0, 0, 0], 0.0)
    with pytest.raises(ValidationError, match="stamp"):
        servo.set_rows(wall(1.0), np.nan)
    too_many = servo.max_rows + 1
    with pytest.raises(ValidationError, match="at most"):
        servo.set_rows(ConstraintSet(np.zeros(too_many), np.ones((too_many, D)),
                                     np.zeros((too_many, D, D)), np.zeros(too_many, int)), 0.0)
    # the C side refuses what bypasses the wrapper (a negative group)
    lib = servo._lib
    h, g, grp = np.zeros(1), np.ones(D), np.array([-1], dtype=np.int32)
    assert lib.lfh_servo_set_rows(servo._handle, 1, h.ctypes.data, g.ctypes.data, None,
                                  grp.ctypes.data, 0.0, None) == -int(Status.BAD_ARGUMENT)
    # ids count per input; a refusal publishes nothing
    assert servo.set_gains([1.0], [1.0]) == 1 and servo.set_rows(wall(1.0), 0.0) == 1


@pytest.mark.parametrize("field, value, match", [
    ("device_max_force_n", 0.0, "device_max_force_n"),
    ("propagate_max_s", -1.0, "propagate_max_s"),
    ("ring_capacity", 0, "ring_capacity"),
    ("m_max", 5, "m_max"),
])
def test_bad_settings_are_refused_naming_the_field(library, field, value, match):
    with pytest.raises(ValidationError, match=match):
        make_servo(library, ServoSettings(**{**dict(dim=D, m_max=M), field: value}))


def test_the_c_side_names_the_bad_field_of_an_axis_that_is_not_a_rotation(library):
    servo = make_servo(library)
    bent = StylusMapping(dim=D)
    object.__setattr__(bent, "matrix", np.diag([1.0, 2.0, 1.0]))
    with pytest.raises(ValidationError, match="axis"):
        servo.configure(SETTINGS, bent)


def test_settings_can_change_while_running(library):
    servo = make_servo(library, ServoSettings(dim=D, m_max=M, stale_s=10.0, f_max=100.0,
                                              propagate=False))
    servo.set_state([0.0, 0, 0], [0.5, 0, 0], 0.0)
    servo.set_rows(wall(0.05), 0.0)
    push = np.asarray(MAPPING.neutral_mm) + [0, 0, -40.0]
    F1, _ = servo.tick(0.001, push)
    assert servo.configure(ServoSettings(dim=D, m_max=M, stale_s=10.0, f_max=100.0, k_f=2.0,
                                         force_scale=0.5, propagate=False)) == 2
    F2, _ = servo.tick(0.002, push)
    np.testing.assert_allclose(F2, F1, rtol=1e-9)  # k_f x2, force_scale x0.5
    assert servo.last()["settings_id"] == 2


# ----------------------------------------------------------- status bits

def _enum(path: Path, name: str) -> dict[str, int]:
    body = re.search(rf"enum {name}\s*\{{(.*?)\}}", path.read_text(), re.S)
    assert body, f"no enum {name} in {path}"
    return {k: int(v) for k, v in re.findall(r"LFH_(\w+)\s*=\s*(\d+)", body.group(1))}


def test_the_status_bits_of_both_headers_are_those_of_status():
    bits = {**_enum(C_SRC / "lfh_force.h", "lfh_force_status"),
            **_enum(C_SRC / "lfh_servo.h", "lfh_servo_status")}
    assert bits == {name: int(m) for name, m in Status.__members__.items()}


# --------------------------------------------------------- codegen folder

def test_the_servo_is_in_the_library_and_the_codegen_folder(library):
    assert {"lfh_servo.h", "lfh_servo.c"} <= set(codegen.C_SOURCES)
    folder = library.parent
    assert (folder / "lfh_servo.h").read_text() == (C_SRC / "lfh_servo.h").read_text()
    assert "lfh_servo.c" in (folder / "Makefile").read_text()


# ------------------------------------------------------ threads and tsan

def _tsan_build(library: Path, out: Path) -> Path:
    """Build servo_tsan.c against the cached package's sources, with -fsanitize=thread."""
    from lfh_casadi.qp import compiled

    cc = compiled.find_compiler()
    pkg = library.parent
    probe = out / "probe.c"
    probe.write_text("int main(void) { return 0; }\n")
    ok = subprocess.run([cc, "-fsanitize=thread", str(probe), "-o", str(out / "probe")],
                        capture_output=True, text=True)
    if ok.returncode != 0 or subprocess.run([str(out / "probe")]).returncode != 0:
        pytest.skip(f"{cc} cannot build with -fsanitize=thread: {ok.stderr.strip()[:200]}")
    fn = next(pkg.glob("lfh_force_rm_*.c"))
    inc = [f"-I{pkg}", f"-I{pkg / 'daqp' / 'include'}"]
    # the generated QP code is single-threaded number crunching: built without
    # instrumentation (ThreadSanitizer watches lfh_servo.c, lfh_force.c and the test)
    qp_obj = out / "qp.o"
    subprocess.run([cc, "-std=gnu11", "-O2", "-c", *inc, str(fn), "-o", str(qp_obj)],
                   check=True, capture_output=True)
    exe = out / "servo_tsan"
    build = subprocess.run(
        [cc, "-std=gnu11", "-O1", "-g", "-fsanitize=thread", "-Wall", *inc,
         str(HERE / "servo_tsan.c"), str(pkg / "lfh_servo.c"), str(pkg / "lfh_force.c"),
         str(qp_obj), "-o", str(exe), *codegen.WRAP_FLAGS[:3],
         str(pkg / "daqp" / "lib" / "libdaqpstat.a"), "-lm", "-pthread"],
        capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    return exe


def test_no_tick_sees_a_torn_set_while_a_writer_swaps_at_1khz_under_tsan(library, tmp_path):
    exe = _tsan_build(library, tmp_path)
    run = subprocess.run([str(exe), "1000000"], capture_output=True, text=True, timeout=1200,
                         env={"TSAN_OPTIONS": "halt_on_error=1 exitcode=66"})
    out = run.stdout + run.stderr
    assert "ThreadSanitizer" not in out, out[-4000:]
    assert run.returncode == 0, out[-4000:]
    counts = dict(re.findall(r"(\w+) (\d+)", run.stdout.splitlines()[0]))
    assert int(counts["ticks"]) == 1_000_000
    assert int(counts["torn_rows"]) == 0 and int(counts["torn_gains"]) == 0
    assert int(counts["rows_sets"]) > 100 and int(counts["distinct_rows_seen"]) > 100
    assert int(counts["drained"]) + int(counts["overflows"]) == 1_000_000
