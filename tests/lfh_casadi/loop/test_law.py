"""The force law of one tick, in C: row cut, per-row gains, the force, its guard, the stale ramp.

The law is the C servo (:class:`lfh_casadi.loop.servo.Servo`), ticked here
from Python as the remote loop ticks it (the direct stylus map, rows held);
:func:`lfh_casadi.loop.law.closest_rows` is the cut's rule for Python
callers. References are independent of the generated C code: the
interpreted CasADi force Function, a sort, and OSQP.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.gains import GainsTable
from lfh_casadi.loop.law import LawSettings, closest_rows
from lfh_casadi.loop.servo import Servo, ServoSettings
from lfh_casadi.loop.stylus import direct_mapping
from lfh_casadi.qp.cbf_qp import force_function
from lfh_casadi.qp.status import Status
from tests.support.problems import make_geometry, osqp_hard

SETTINGS = LawSettings(dim=3, m_max=4, k_f=2.0, f_max=5.0, dt_ref=0.5, stale_s=0.1, ramp_s=0.1,
                       default_gains=(1.0, 2.0))
NAMES = ("person", "tree", "car")
K1, K2 = (1.0, 0.5, 3.0), (2.0, 1.5, 0.7)
X_V, X_VD = np.array([1.0, 0.0, 0.0]), np.array([1.5, 0.3, 0.0])


@pytest.fixture(scope="module")
def library():
    from lfh_casadi.qp import backend_c

    return backend_c.build_cached(3, SETTINGS.m_max)


class ServoLaw:
    """The C servo ticked once per step, as ``lfh run haptic`` ticks it (rows held).

    ``step(x_vd, x_v, rows, now, state_age, rows_age)`` hands the state and
    the rows with stamps ``now - age`` and ticks at ``now``; it returns the
    tick's record.
    """

    def __init__(self, library, settings: LawSettings = SETTINGS, names=NAMES, k1=K1, k2=K2):
        law = {f: getattr(settings, f) for f in LawSettings.__dataclass_fields__}
        self.settings = settings
        self.servo = Servo(ServoSettings(**law, propagate=False), direct_mapping(settings.dim),
                           library=library)
        self.table = GainsTable(names, k1, k2, "nominal", settings.default_gains)
        self.servo.set_gains_table(self.table)

    def update(self, gains, source="test") -> None:
        self.table.update(gains, source)
        self.servo.set_gains_table(self.table)

    def step(self, x_vd, x_v, rows, now, state_age=0.0, rows_age=0.0, state=True):
        d = self.settings.dim
        if state:
            self.servo.set_state(np.zeros(d), x_v, now - state_age)
        self.servo.set_rows(rows, now - rows_age)
        p = np.zeros(3)
        with np.errstate(all="ignore"):
            p[:d] = x_vd
        self.servo.tick(now, p)
        return self.servo.last()


def force(rec) -> np.ndarray:
    return rec["force"][:3]


def walls(h, group) -> ConstraintSet:
    """Walls ahead in +x and to the side, one row per ``h``."""
    h = np.asarray(h, dtype=float)
    g = np.tile([[-1.0, -0.2, 0.0]], (len(h), 1))
    return ConstraintSet(h, g, np.zeros((len(h), 3, 3)), np.asarray(group, dtype=np.int64))


def reference_force(x_v, u_ref, rows: ConstraintSet, k1, k2, s: LawSettings) -> np.ndarray:
    """The interpreted CasADi force of ``rows`` (at most m_max), saturated to f_max."""
    m, d = s.m_max, s.dim
    n = rows.m
    pad = lambda a: np.concatenate([np.asarray(a, dtype=float), np.zeros(m - n)])  # noqa: E731
    g = np.zeros((m, d))
    g[:n] = rows.grad
    H = np.zeros((m, d * d))
    H[:n] = rows.hess.reshape(n, d * d)
    out = force_function(d, m)(x_v, u_ref, pad(rows.h), g, H, pad(k1), pad(k2),
                               pad(np.ones(n)), s.k_f)
    F = np.array(out[1]).reshape(-1)
    norm = np.linalg.norm(F)
    if norm > s.f_max:
        F = F * (s.f_max / norm)
    return F


# ---------------------------------------------------------------- the row cut


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from([0.0, 0.1, 0.5, 0.5, 1.0, 2.0, -0.3, 7.0]) | st.floats(-5, 5),
                max_size=12), st.integers(1, 6))
def test_the_row_cut_keeps_the_m_max_smallest_h_in_their_given_order(h, m_max) -> None:
    n = len(h)
    rows = ConstraintSet(np.array(h, dtype=float).reshape(n), np.ones((n, 3)),
                         np.zeros((n, 3, 3)), np.arange(n))   # group = original index
    used = closest_rows(rows, m_max)
    want = sorted(sorted(range(n), key=lambda i: (h[i], i))[:m_max])   # ties: the earlier row
    np.testing.assert_array_equal(used.group, want)
    np.testing.assert_array_equal(used.h, np.asarray(h, dtype=float)[want])
    np.testing.assert_array_equal(np.sort(used.h), np.sort(np.asarray(h, dtype=float))[:m_max])
    if n <= m_max:
        assert used is rows


# ---------------------------------------------------------------- the cut in the servo


def test_the_servo_cuts_to_m_max_keeping_the_closest_in_their_given_order(library) -> None:
    law = ServoLaw(library)
    rows = walls([3.0, 0.2, 2.0, 1.0, 0.5, 4.0], [0, 0, 1, 1, 2, 0])
    rec = law.step(X_VD, X_V, rows, 1.0)
    n = int(rec["n_rows"])
    np.testing.assert_array_equal(rec["rows"][:n]["h"], [0.2, 2.0, 1.0, 0.5])
    np.testing.assert_array_equal(rec["rows"][:n]["h"], closest_rows(rows, SETTINGS.m_max).h)
    rec = law.step(X_VD, X_V, walls([1.0], [0]), 1.001)
    assert int(rec["n_rows"]) == 1                        # 1 row: nothing to cut


# ---------------------------------------------------------------- gains


def test_per_row_gains_follow_the_rows_groups(library) -> None:
    law = ServoLaw(library)
    rows = ConstraintSet(np.array([0.3, 0.4, 0.2]),
                         np.array([[-1.0, 0.0, 0.0], [-0.6, -0.8, 0.0], [0.0, -1.0, 0.2]]),
                         np.zeros((3, 3, 3)), np.array([2, 0, 1]))
    u_ref = (X_VD - X_V) / SETTINGS.dt_ref
    by_name = dict(zip(NAMES, zip(K1, K2, strict=True), strict=True))
    k1 = [by_name[NAMES[s]][0] for s in rows.group]
    k2 = [by_name[NAMES[s]][1] for s in rows.group]
    want = reference_force(X_V, u_ref, rows, k1, k2, SETTINGS)
    assert np.linalg.norm(want) > 0.1                     # the rows are active
    np.testing.assert_allclose(force(law.step(X_VD, X_V, rows, 1.0)), want, atol=1e-9)
    # a hot reload of one group moves only that group's rows
    law.update({"person": (0.1, 0.1)})                    # row 1, the active one
    k1[1], k2[1] = 0.1, 0.1
    f = force(law.step(X_VD, X_V, rows, 1.001))
    np.testing.assert_allclose(f, reference_force(X_V, u_ref, rows, k1, k2, SETTINGS), atol=1e-9)
    assert not np.allclose(f, want, atol=1e-6)            # and it did change the force


def test_a_row_of_an_unknown_group_gets_the_default_gains(library) -> None:
    law = ServoLaw(library, names=("person",), k1=(5.0,), k2=(5.0,))
    rows = walls([0.2, 0.25], [0, 3])
    rec = law.step(X_VD, X_V, rows, 1.0)
    np.testing.assert_array_equal(rec["rows"][:2]["k1"], [5.0, SETTINGS.default_gains[0]])
    u_ref = (X_VD - X_V) / SETTINGS.dt_ref
    want = reference_force(X_V, u_ref, rows, [5.0, 1.0], [5.0, 2.0], SETTINGS)
    np.testing.assert_allclose(force(rec), want, atol=1e-9)


def test_a_library_with_fewer_rows_than_m_max_is_refused(library) -> None:
    with pytest.raises(ValidationError, match="library"):
        ServoLaw(library, LawSettings(dim=3, m_max=8))


# ---------------------------------------------------------------- the stale-input ramp


@pytest.mark.parametrize("which", ["state", "constraints"])
def test_stale_inputs_ramp_the_force_to_zero_in_ramp_s_and_back(library, which) -> None:
    law = ServoLaw(library)
    rows = walls([0.2], [0])
    dt, s = 1e-3, SETTINGS
    t0 = 1.0
    rec = law.step(X_VD, X_V, rows, t0)
    full = force(rec).copy()
    assert np.linalg.norm(full) > 0.1 and rec["scale"] == 1.0
    t, rx = t0, t0
    scales, forces, stat = [], [], []

    def tick(fresh: bool) -> None:
        nonlocal t, rx
        t += dt
        if fresh:
            rx = t
        age = t - rx
        ages = (age, 0.0) if which == "state" else (0.0, age)
        r = law.step(X_VD, X_V, rows, t, *ages)
        scales.append(float(r["scale"]))
        forces.append(force(r).copy())
        stat.append(int(r["status"]))

    for _ in range(50):
        tick(True)
    assert scales[-1] == 1.0 and not stat[-1] & Status.WATCHDOG
    n_fresh = len(scales)
    for _ in range(400):
        tick(False)
    stale = np.array(scales[n_fresh:])
    # full scale until the inputs are older than stale_s, then down by dt / ramp_s per tick
    n_hold = int(np.argmax(stale < 1.0))
    assert n_hold == pytest.approx(s.stale_s / dt, abs=1)
    down = stale[n_hold:]
    n_zero = int(np.argmax(down == 0.0)) + 1
    assert n_zero == pytest.approx(s.ramp_s / dt, abs=1)            # 1 -> 0 in ramp_s
    np.testing.assert_allclose(np.diff(down[:n_zero - 1]), -dt / s.ramp_s, rtol=1e-6)
    assert (down[n_zero:] == 0.0).all()
    for k in range(n_fresh + n_hold, len(scales)):
        np.testing.assert_allclose(forces[k], scales[k] * full, atol=1e-12)
        assert stat[k] & Status.WATCHDOG
    n_back = len(scales)
    for _ in range(200):
        tick(True)
    up = np.array(scales[n_back:])
    n_full = int(np.argmax(up == 1.0)) + 1
    assert n_full == pytest.approx(s.ramp_s / dt, abs=1)            # 0 -> 1 in ramp_s
    assert (np.diff(up) >= 0).all() and (up[n_full:] == 1.0).all()
    assert not stat[-1] & Status.WATCHDOG
    np.testing.assert_allclose(forces[-1], full, atol=1e-12)


def test_before_the_first_state_the_force_is_zero_and_flagged(library) -> None:
    law = ServoLaw(library)
    rec = law.step(X_VD, X_V, walls([0.2], [0]), 1.0, state=False)
    assert np.array_equal(force(rec), np.zeros(3)) and rec["status"] & Status.BAD_INPUT
    # a state that arrives but is not finite: zero force, the same bit
    rec = law.step(X_VD, np.full(3, np.nan), walls([0.2], [0]), 1.001)
    assert np.array_equal(force(rec), np.zeros(3)) and rec["status"] & Status.BAD_INPUT


# ---------------------------------------------------------------- the force


floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
vec = st.tuples(floats, floats, floats).map(np.array)
small = st.floats(-10, 10)


@st.composite
def row_sets(draw) -> ConstraintSet:
    n = draw(st.integers(0, 7))
    val = floats | small
    h = np.array([draw(val) for _ in range(n)], dtype=float).reshape(n)
    g = np.array([[draw(val) for _ in range(3)] for _ in range(n)], dtype=float).reshape(n, 3)
    H = np.array([draw(val) for _ in range(9 * n)], dtype=float).reshape(n, 3, 3)
    group = np.array([draw(st.integers(0, 4)) for _ in range(n)], dtype=np.int64)
    return ConstraintSet(h, g, H, group)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(vec | st.tuples(small, small, small).map(np.array),
                          vec | st.tuples(small, small, small).map(np.array),
                          row_sets(), st.floats(0.0, 0.3), st.floats(0.0, 0.3),
                          st.none() | st.tuples(st.floats(0.01, 50), st.floats(0.01, 50))),
                min_size=1, max_size=8))
def test_the_force_is_finite_and_within_f_max_for_any_input(library, ticks) -> None:
    law = ServoLaw(library)
    now = 1.0
    for x_vd, x_v, rows, state_age, rows_age, gains in ticks:
        if gains is not None:
            law.update({"tree": gains}, "hypothesis")
        now += 1e-3
        rec = law.step(x_vd, x_v, rows, now, state_age, rows_age)
        f = force(rec)
        norm = float(np.linalg.norm(f))
        assert np.isfinite(f).all() and norm <= SETTINGS.f_max * (1 + 1e-9)
        assert bool(rec["status"] & Status.WATCHDOG) == (rec["scale"] < 1.0)
        assert rec["n_rows"] <= SETTINGS.m_max


def test_the_force_matches_the_interpreted_casadi_function_on_random_ticks(library) -> None:
    rng = np.random.default_rng(7)
    law = ServoLaw(library)
    s = SETTINGS
    active = 0
    for j in range(300):
        n = int(rng.integers(0, 8))
        g = rng.normal(size=(n, 3))
        A = rng.normal(scale=0.3, size=(n, 3, 3))
        rows = ConstraintSet(rng.uniform(-0.2, 2.0, size=n), g, A + A.transpose(0, 2, 1),
                             rng.integers(0, 4, size=n))
        x_v, x_vd = rng.normal(size=3), rng.normal(scale=2.0, size=3)
        if j % 50 == 0:
            law.update({"person": tuple(rng.uniform(0.2, 5.0, size=2))}, "random")
        rec = law.step(x_vd, x_v, rows, 1.0 + j * 1e-3)
        # independently: cut by a sort, look the gains up by name, solve interpreted
        keep = np.sort(np.argsort(rows.h, kind="stable")[:s.m_max])
        used = ConstraintSet(rows.h[keep], rows.grad[keep], rows.hess[keep], rows.group[keep])
        table = law.table.as_dict()
        names = law.table.names
        k1 = [table[names[i]][0] if i < len(names) else s.default_gains[0] for i in used.group]
        k2 = [table[names[i]][1] if i < len(names) else s.default_gains[1] for i in used.group]
        u_ref = (x_vd - x_v) / s.dt_ref
        want = reference_force(x_v, u_ref, used, k1, k2, s)
        np.testing.assert_allclose(rec["u_ref"], u_ref, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(force(rec), want, rtol=1e-7, atol=1e-8)
        active += np.linalg.norm(want) > 1e-3
    assert active > 100                                    # not a test of zeros


@pytest.mark.parametrize("seed", range(40))
def test_on_feasible_ticks_the_force_is_the_projection_osqp_finds(library, seed) -> None:
    geo = make_geometry(seed, 3, 4, garbage=False)
    s = LawSettings(dim=3, m_max=4, k_f=geo.k_f, f_max=1e6, dt_ref=0.5)
    # one group per row, in a shuffled order, so the gains reach the rows through the groups
    perm = np.random.default_rng(seed).permutation(4)
    names = [f"g{i}" for i in range(4)]
    k1, k2 = np.zeros(4) + 1e-3, np.zeros(4) + 1e-3
    k1[perm], k2[perm] = geo.k1, geo.k2
    law = ServoLaw(library, s, names, k1, k2)
    rows = ConstraintSet(geo.h, geo.g, geo.H, perm)
    x_vd = geo.x_v + s.dt_ref * geo.u_ref
    rec = law.step(x_vd, geo.x_v, rows, 1.0)
    u_ref = rec["u_ref"][:3].copy()
    u_osqp, _ = osqp_hard(geo.with_(u_ref=u_ref))
    assert not rec["status"] & (Status.RELAXED | Status.DEGENERATE | Status.SATURATED)
    np.testing.assert_allclose(force(rec), geo.k_f * (u_osqp - u_ref), atol=1e-6)
