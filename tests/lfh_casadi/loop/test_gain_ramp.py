"""Ramped gains updates: the table's interpolation and a gain switch's force over time.

The switch runs in the C servo (ticked as the remote loop ticks it,
``test_law.ServoLaw``); the force references are the interpreted CasADi
force Function (``test_law.reference_force``) with an independent
interpolation of the gains, not the generated C code.
"""

from __future__ import annotations

import numpy as np
import pytest

from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.gains import GainsTable
from tests.lfh_casadi.loop.test_law import SETTINGS, ServoLaw, reference_force

OLD = {"near": (1.0, 2.0), "side": (0.5, 1.5)}
NEW = {"near": (4.0, 0.6), "side": (2.0, 3.0)}
DT = 1e-3                                            # a 1 kHz loop


@pytest.fixture(scope="module")
def library():
    from lfh_casadi.qp import backend_c

    return backend_c.build_cached(3, SETTINGS.m_max)


def table() -> GainsTable:
    return GainsTable(list(OLD), [k[0] for k in OLD.values()], [k[1] for k in OLD.values()])


def test_a_ramp_interpolates_linearly_from_its_first_tick_and_ends_exactly_on_the_new_gains():
    t = table()
    t.update(NEW, "fit:x", ramp_s=0.2)
    assert t.ramping and t.source == "fit:x (ramping)" and t.as_dict() == OLD
    assert t.target() == NEW
    assert t.advance(5.0) and t.as_dict() == OLD          # the first tick starts the ramp
    t.advance(5.05)                                     # a quarter of the way
    for name in OLD:
        for j in range(2):
            want = OLD[name][j] + 0.25 * (NEW[name][j] - OLD[name][j])
            assert t.as_dict()[name][j] == pytest.approx(want, rel=1e-12)
    t.advance(5.2 + 1e-9)
    assert not t.ramping and t.as_dict() == NEW and t.source == "fit:x"   # exact, not a sum
    v = t.version
    assert not t.advance(6.0) and t.version == v        # outside a ramp nothing changes


def test_an_update_during_a_ramp_starts_from_the_gains_in_use_and_new_groups_keep_defaults():
    t = GainsTable(list(OLD), [1.0, 0.5], [2.0, 1.5], default=(7.0, 8.0))
    t.update({"near": (3.0, 2.0)}, "a", ramp_s=1.0)
    t.advance(0.0)
    t.advance(0.5)
    mid = t.as_dict()
    assert mid["near"] == pytest.approx((2.0, 2.0))
    t.update({"side": (1.5, 1.5)}, "b", ramp_s=1.0)      # near's target stays 3.0
    assert t.as_dict() == mid and t.target() == {"near": (3.0, 2.0), "side": (1.5, 1.5)}
    t.ensure(2)                                         # a group appears mid-ramp
    t.advance(1.0)
    t.advance(1.5)
    assert t.as_dict()["near"] == pytest.approx((2.5, 2.0))
    assert t.as_dict()["group_2"] == (7.0, 8.0)
    t.advance(2.0)
    assert t.as_dict() == {"near": (3.0, 2.0), "side": (1.5, 1.5), "group_2": (7.0, 8.0)}
    with pytest.raises(ValidationError, match="gains_ramp_s"):
        t.update({"near": (1.0, 1.0)}, "c", ramp_s=-1.0)


def rows() -> ConstraintSet:
    """A wall ahead (group near) and one to the side (group side), both active."""
    g = np.array([[-1.0, 0.0, 0.0], [-0.3, -1.0, 0.0]])
    return ConstraintSet(np.array([0.25, 0.3]), g, np.zeros((2, 3, 3)), np.array([0, 1]))


def flight(library, ramp_s: float | None, n: int = 700, t_switch: float = 0.2):
    """Forces of ``n`` ticks on a moving state; the gains switch at ``t_switch`` (None: never)."""
    law = ServoLaw(library, SETTINGS, list(OLD), [k[0] for k in OLD.values()],
                   [k[1] for k in OLD.values()])
    r = rows()
    forces, used = [], []
    for i in range(n):
        now = i * DT
        if ramp_s is not None and abs(now - t_switch) < DT / 2:
            law.table.update(NEW, "switch", ramp_s=ramp_s)
            law.servo.set_gains_table(law.table, ramp_s)
        x_v = np.array([1.0 + 0.3 * np.sin(2 * np.pi * now), 0.4 * np.cos(3 * now), 0.0])
        x_vd = np.array([1.5, 0.3, 0.0])
        rec = law.step(x_vd, x_v, r, now)
        forces.append(rec["force"].copy())
        slots = rec["rows"][:2]                         # the gains the tick's QP used, per row
        gains = {g: (float(slots[j]["k1"]), float(slots[j]["k2"]))
                 for j, g in enumerate(("near", "side"))}
        used.append((now, x_v, (x_vd - x_v) / SETTINGS.dt_ref, gains))
    return np.array(forces), used


def test_a_ramped_switch_has_no_force_step_and_an_immediate_one_does(library):
    calm, _ = flight(library, None)
    ramped, used = flight(library, 0.2)
    jumped, _ = flight(library, 0.0)
    step = lambda f: np.linalg.norm(np.diff(f, axis=0), axis=1)  # noqa: E731
    natural = step(calm).max()                          # per-tick change of the flight itself
    total = np.linalg.norm(force_with(NEW) - force_with(OLD))
    assert total > 0.5                                  # the switch matters
    assert step(jumped).max() > 50 * natural            # without a ramp: a step
    assert step(ramped).max() < 3 * natural + total / 200 * 1.5
    assert step(ramped).max() < step(jumped).max() / 20
    # each tick used the gains of its instant (independent interpolation) and they end on NEW
    t0, t1 = 0.2, 0.4
    for now, x_v, u_ref, gains in used[195:420:15]:
        a = min(1.0, max(0.0, (now - t0) / (t1 - t0)))
        want = {g: tuple(o + a * (w - o) for o, w in zip(OLD[g], NEW[g], strict=True))
                for g in OLD}
        for g in OLD:
            assert gains[g] == pytest.approx(want[g], rel=1e-9)
        k1 = [want[g][0] for g in ("near", "side")]
        k2 = [want[g][1] for g in ("near", "side")]
        i = round(now / DT)
        np.testing.assert_allclose(ramped[i], reference_force(x_v, u_ref, rows(), k1, k2,
                                                              SETTINGS), atol=1e-8)
    assert used[-1][3] == NEW
    np.testing.assert_allclose(ramped[-1], jumped[-1], atol=1e-12)   # same gains, same force


def force_with(gains) -> np.ndarray:
    """The reference force of ``rows()`` with ``gains`` at a typical state of the flight."""
    x_v = np.array([1.0, 0.4, 0.0])
    u_ref = (np.array([1.5, 0.3, 0.0]) - x_v) / SETTINGS.dt_ref
    return reference_force(x_v, u_ref, rows(), [gains["near"][0], gains["side"][0]],
                           [gains["near"][1], gains["side"][1]], SETTINGS)
