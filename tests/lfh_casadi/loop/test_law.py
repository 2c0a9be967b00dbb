"""The force law of one tick: row cut, per-row gains, the force, its guard and the stale ramp.

References are independent of the loop's generated C solver: the
interpreted CasADi force Function and OSQP.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.gains import GainsTable
from lfh_casadi.loop.law import ForceLaw, LawSettings, closest_rows
from lfh_casadi.qp import binding
from lfh_casadi.qp.cbf_qp import force_function
from lfh_casadi.qp.status import Status
from tests.support.problems import make_geometry, osqp_hard

SETTINGS = LawSettings(dim=3, m_max=4, k_f=2.0, f_max=5.0, dt_ref=0.5, stale_s=0.1, ramp_s=0.1,
                       default_gains=(1.0, 2.0))
NAMES = ("person", "tree", "car")
K1, K2 = (1.0, 0.5, 3.0), (2.0, 1.5, 0.7)
X_V, X_VD = np.array([1.0, 0.0, 0.0]), np.array([1.5, 0.3, 0.0])


class Events:
    """What a law reports, in order (``fault`` and ``count`` callables)."""

    def __init__(self) -> None:
        self.faults: list[tuple[str, str]] = []
        self.counts: list[str] = []

    def fault(self, counter: str, message: str) -> None:
        self.faults.append((counter, message))

    def count(self, counter: str) -> None:
        self.counts.append(counter)

    def names(self) -> list[str]:
        return [c for c, _ in self.faults]


class CountingSolver:
    """The real generated solver, counting its ``set_rows`` calls."""

    def __init__(self, solver) -> None:
        self.inner = solver
        self.dim, self.m_max = solver.dim, solver.m_max
        self.packs = 0

    def set_rows(self, *args, **kw) -> None:
        self.packs += 1
        self.inner.set_rows(*args, **kw)

    def step(self, x_v, u_ref):
        return self.inner.step(x_v, u_ref)


@pytest.fixture(scope="module")
def solver():
    return binding.load(3, SETTINGS.m_max)


def make_law(solver, settings: LawSettings = SETTINGS, names=NAMES, k1=K1, k2=K2):
    ev = Events()
    law = ForceLaw(settings, GainsTable(names, k1, k2, "nominal", settings.default_gains),
                   solver, fault=ev.fault, count=ev.count)
    return law, ev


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


def test_the_law_cuts_to_m_max_once_per_row_set_and_says_so(solver) -> None:
    law, ev = make_law(solver)
    rows = walls([3.0, 0.2, 2.0, 1.0, 0.5, 4.0], [0, 0, 1, 1, 2, 0])
    for _ in range(3):
        tick = law.step(X_VD, X_V, rows, 0.0, 0.0, 0.0)
    np.testing.assert_array_equal(tick.rows.h, [0.2, 2.0, 1.0, 0.5])
    assert ev.names() == ["rows/truncated"]
    assert ev.faults[0][1] == "6 rows, the QP takes 4"
    law.step(X_VD, X_V, walls([1.0], [0]), 0.001, 0.0, 0.0)
    assert ev.names() == ["rows/truncated"]              # 1 row: nothing to cut


# ---------------------------------------------------------------- gains


def test_per_row_gains_follow_the_rows_groups(solver) -> None:
    law, _ = make_law(solver)
    rows = ConstraintSet(np.array([0.3, 0.4, 0.2]),
                         np.array([[-1.0, 0.0, 0.0], [-0.6, -0.8, 0.0], [0.0, -1.0, 0.2]]),
                         np.zeros((3, 3, 3)), np.array([2, 0, 1]))
    u_ref = (X_VD - X_V) / SETTINGS.dt_ref
    by_name = dict(zip(NAMES, zip(K1, K2, strict=True), strict=True))
    k1 = [by_name[NAMES[s]][0] for s in rows.group]
    k2 = [by_name[NAMES[s]][1] for s in rows.group]
    want = reference_force(X_V, u_ref, rows, k1, k2, SETTINGS)
    assert np.linalg.norm(want) > 0.1                     # the rows are active
    tick = law.step(X_VD, X_V, rows, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(tick.force, want, atol=1e-9)
    # a hot reload of one group moves only that group's rows
    law.gains.update({"person": (0.1, 0.1)}, "fit:test")    # row 1, the active one
    k1[1], k2[1] = 0.1, 0.1
    tick = law.step(X_VD, X_V, rows, 0.001, 0.0, 0.0)
    np.testing.assert_allclose(tick.force, reference_force(X_V, u_ref, rows, k1, k2, SETTINGS),
                               atol=1e-9)
    assert not np.allclose(tick.force, want, atol=1e-6)  # and it did change the force


def test_a_row_of_an_unknown_group_gets_the_default_gains(solver) -> None:
    law, ev = make_law(solver, names=("person",), k1=(5.0,), k2=(5.0,))
    rows = walls([0.2, 0.25], [0, 3])
    tick = law.step(X_VD, X_V, rows, 0.0, 0.0, 0.0)
    assert law.gains.names == ["person", "group_1", "group_2", "group_3"]
    assert law.gains.as_dict()["group_3"] == SETTINGS.default_gains
    assert ev.names() == ["rows/unknown_group"] * 3
    assert ev.faults[0][1] == "row group 3 has no gains; using (1.0, 2.0)"
    u_ref = (X_VD - X_V) / SETTINGS.dt_ref
    want = reference_force(X_V, u_ref, rows, [5.0, 1.0], [5.0, 2.0], SETTINGS)
    np.testing.assert_allclose(tick.force, want, atol=1e-9)


def test_rows_are_packed_into_the_solver_only_when_they_or_the_gains_change(solver) -> None:
    spy = CountingSolver(solver)
    law, _ = make_law(spy)
    a, b = walls([0.2], [0]), walls([0.3], [1])
    for i in range(5):
        law.step(X_VD, X_V, a, i * 1e-3, 0.0, 0.0)
    assert spy.packs == 1
    law.step(X_VD, X_V, b, 0.01, 0.0, 0.0)
    law.step(X_VD, X_V, b, 0.011, 0.0, 0.0)
    assert spy.packs == 2
    law.gains.update({"tree": (2.0, 2.0)}, "message")
    law.step(X_VD, X_V, b, 0.012, 0.0, 0.0)
    law.step(X_VD, X_V, b, 0.013, 0.0, 0.0)
    assert spy.packs == 3


def test_a_solver_of_another_size_is_refused(solver) -> None:
    with pytest.raises(ValidationError, match="solver"):
        make_law(solver, LawSettings(dim=3, m_max=8))


# ---------------------------------------------------------------- the stale-input ramp


@pytest.mark.parametrize("which", ["state", "constraints"])
def test_stale_inputs_ramp_the_force_to_zero_in_ramp_s_and_back(solver, which) -> None:
    law, ev = make_law(solver)
    rows = walls([0.2], [0])
    dt, s = 1e-3, SETTINGS
    full = law.step(X_VD, X_V, rows, 0.0, 0.0, 0.0).force
    assert np.linalg.norm(full) > 0.1 and law.scale == 1.0
    t, rx = 0.0, 0.0
    scales, forces, stat = [], [], []

    def tick(fresh: bool) -> None:
        nonlocal t, rx
        t += dt
        if fresh:
            rx = t
        age = t - rx
        ages = (age, 0.0) if which == "state" else (0.0, age)
        r = law.step(X_VD, X_V, rows, t, *ages)
        scales.append(law.scale)
        forces.append(r.force)
        stat.append(r.status)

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
    assert ev.names() == [f"watchdog/{which}_stale"]                 # once per trip
    assert ev.faults[0][1] == "force ramps to zero"
    n_back = len(scales)
    for _ in range(200):
        tick(True)
    up = np.array(scales[n_back:])
    n_full = int(np.argmax(up == 1.0)) + 1
    assert n_full == pytest.approx(s.ramp_s / dt, abs=1)            # 0 -> 1 in ramp_s
    assert (np.diff(up) >= 0).all() and (up[n_full:] == 1.0).all()
    assert not stat[-1] & Status.WATCHDOG
    np.testing.assert_allclose(forces[-1], full, atol=1e-12)


def test_before_the_first_state_the_force_is_zero_and_counted_as_no_state(solver) -> None:
    law, ev = make_law(solver)
    nan = np.full(3, np.nan)
    r = law.step(X_VD, nan, walls([0.2], [0]), 0.0, math.inf, 0.0)
    assert np.array_equal(r.force, np.zeros(3))
    assert r.status & Status.BAD_INPUT and r.status & Status.WATCHDOG
    assert ev.counts == ["watchdog/no_state"]
    # a state that arrives but is not finite is a fault, not the start-up
    r = law.step(X_VD, nan, walls([0.2], [0]), 0.001, 0.0, 0.0)
    assert ev.counts == ["watchdog/no_state", "fault/bad_input"]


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
                          st.none() | st.tuples(floats, floats)),
                min_size=1, max_size=8))
def test_the_force_is_finite_and_within_f_max_for_any_input(solver, ticks) -> None:
    law, _ = make_law(solver)
    now = 0.0
    for x_vd, x_v, rows, state_age, rows_age, gains in ticks:
        if gains is not None:
            law.gains.update({"tree": gains}, "hypothesis")
        now += 1e-3
        with np.errstate(all="ignore"):          # inf - inf in u_ref is an input here
            r = law.step(x_vd, x_v, rows, now, state_age, rows_age)
        norm = float(np.linalg.norm(r.force))
        assert r.force.shape == (3,) and np.isfinite(r.force).all()
        assert norm <= SETTINGS.f_max * (1 + 1e-9)
        assert bool(r.status & Status.WATCHDOG) == (law.scale < 1.0)
        assert r.rows.m <= SETTINGS.m_max


def test_the_force_matches_the_interpreted_casadi_function_on_random_ticks(solver) -> None:
    rng = np.random.default_rng(7)
    law, _ = make_law(solver)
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
            law.gains.update({"person": tuple(rng.uniform(0.2, 5.0, size=2))}, "random")
        r = law.step(x_vd, x_v, rows, j * 1e-3, 0.0, 0.0)
        # independently: cut by a sort, look the gains up by name, solve interpreted
        keep = np.sort(np.argsort(rows.h, kind="stable")[:s.m_max])
        used = ConstraintSet(rows.h[keep], rows.grad[keep], rows.hess[keep], rows.group[keep])
        table = law.gains.as_dict()
        names = law.gains.names
        k1 = [table[names[i]][0] for i in used.group]
        k2 = [table[names[i]][1] for i in used.group]
        u_ref = (x_vd - x_v) / s.dt_ref
        want = reference_force(x_v, u_ref, used, k1, k2, s)
        np.testing.assert_allclose(r.u_ref, u_ref, rtol=0, atol=0)
        np.testing.assert_allclose(r.force, want, rtol=1e-7, atol=1e-8)
        active += np.linalg.norm(want) > 1e-3
    assert active > 100                                    # not a test of zeros


@pytest.mark.parametrize("seed", range(40))
def test_on_feasible_ticks_the_force_is_the_projection_osqp_finds(solver, seed) -> None:
    geo = make_geometry(seed, 3, 4, garbage=False)
    s = LawSettings(dim=3, m_max=4, k_f=geo.k_f, f_max=1e6, dt_ref=0.5)
    # one group per row, in a shuffled order, so the gains reach the rows through the groups
    perm = np.random.default_rng(seed).permutation(4)
    names = [f"g{i}" for i in range(4)]
    k1, k2 = np.zeros(4), np.zeros(4)
    k1[perm], k2[perm] = geo.k1, geo.k2
    law, _ = make_law(solver, s, names, k1, k2)
    rows = ConstraintSet(geo.h, geo.g, geo.H, perm)
    x_vd = geo.x_v + s.dt_ref * geo.u_ref
    r = law.step(x_vd, geo.x_v, rows, 0.0, 0.0, 0.0)
    u_osqp, _ = osqp_hard(geo.with_(u_ref=r.u_ref))
    assert not r.status & (Status.RELAXED | Status.DEGENERATE | Status.SATURATED)
    np.testing.assert_allclose(r.force, geo.k_f * (u_osqp - r.u_ref), atol=1e-6)
