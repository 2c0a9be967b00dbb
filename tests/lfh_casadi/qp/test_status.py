"""The status bits: one set of values in Python, the C header and the Sample message.

:class:`~lfh_casadi.qp.status.Status` is held against ``enum lfh_force_status``
of ``lfh_force.h`` and the ``STATUS_*`` constants of the recorded ``Sample``
message (both read as text), and every bit is produced by a case that should
produce it, on each backend of :func:`lfh_casadi.qp.binding.load` where the
bit applies.
"""

from __future__ import annotations

import ctypes
import re
import shutil

import numpy as np
import pytest

from lfh_casadi.errors import ValidationError
from lfh_casadi.qp import binding
from lfh_casadi.qp.cbf_qp import force_function
from lfh_casadi.qp.status import BY_VALUE, ZERO_FORCE, Status
from tests.support import REPO_ROOT

HAVE_CC = any(shutil.which(c) for c in ("cc", "gcc", "clang"))
D, M = 3, 4
HEADER = REPO_ROOT / "lfh_casadi" / "qp" / "c_src" / "lfh_force.h"
SAMPLE_MSG = REPO_ROOT / "bridge" / "msg" / "lfh_msgs" / "msg" / "Sample.msg"
#: bits the C library never sets (the haptic loop does)
LOOP_ONLY = {"WATCHDOG"}


def header_enum() -> dict[str, int]:
    text = HEADER.read_text()
    body = re.search(r"enum lfh_force_status\s*\{(.*?)\}", text, re.S)
    assert body, f"no enum lfh_force_status in {HEADER}"
    entries = dict((name, int(value)) for name, value in
                   re.findall(r"LFH_(\w+)\s*=\s*(\d+)", body.group(1)))
    assert entries, "enum lfh_force_status parsed empty"
    return entries


def sample_constants() -> dict[str, int]:
    found = re.findall(r"^\s*uint32\s+STATUS_(\w+)\s*=\s*(\d+)\s*$", SAMPLE_MSG.read_text(), re.M)
    return {name: int(value) for name, value in found}


# ------------------------------------------------------------------- values

def test_the_c_header_enum_has_the_values_of_status():
    enum = header_enum()
    for name, value in enum.items():
        assert name in Status.__members__, f"LFH_{name} is not a Status member"
        assert Status[name] == value, (name, value, int(Status[name]))
    assert set(enum) == set(Status.__members__) - LOOP_ONLY


def test_the_sample_message_constants_have_the_values_of_status():
    consts = sample_constants()
    assert set(consts) == set(Status.__members__)  # every bit a sample can carry is named
    for name, value in consts.items():
        assert name in Status.__members__, f"STATUS_{name} is not a Status member"
        assert Status[name] == value, (name, value, int(Status[name]))


def test_the_bits_are_distinct_powers_of_two_and_the_lookup_table_covers_them():
    bits = [s for s in Status if s != Status.OK]
    assert all(int(b) & (int(b) - 1) == 0 for b in bits)
    assert len({int(b) for b in bits}) == len(bits)
    assert len(BY_VALUE) == 2 * max(int(b) for b in bits)
    assert all(BY_VALUE[i] == i and isinstance(BY_VALUE[i], Status) for i in range(len(BY_VALUE)))
    assert ZERO_FORCE == Status.BAD_INPUT | Status.SOLVER_FAILED | Status.BAD_ARGUMENT


# --------------------------------------------------------------- behaviour

BACKENDS = [pytest.param("generated_c", marks=pytest.mark.skipif(not HAVE_CC,
                                                                 reason="no C compiler")),
            "casadi"]


@pytest.fixture(scope="module", params=BACKENDS)
def solver(request):
    s = binding.load(D, M, backend=request.param)
    assert s.backend == request.param
    return s


EX, EY = [1.0, 0, 0], [0, 1.0, 0]
#: name -> (solve arguments, expected status): each case produces its bit alone
CASES = {
    "clean": (dict(x_v=np.zeros(D), u_ref=np.array([-1.0, 0, 0]), h=[0.5], g=[EX],
                   k1=[1.0], k2=[1.0]), Status.OK),
    # u_x >= 1 and -u_x >= 1: no u satisfies both
    "infeasible": (dict(x_v=np.zeros(D), u_ref=np.zeros(D), h=[-1.0, -1.0],
                        g=[EX, [-1.0, 0, 0]], k1=[1.0, 1.0], k2=[1.0, 1.0]), Status.RELAXED),
    "zero gradient": (dict(x_v=np.zeros(D), u_ref=np.array([-1.0, 0, 0]), h=[0.5, 0.2],
                           g=[[0.0, 0, 0], EY], k1=[1.0, 1.0], k2=[1.0, 1.0]),
                      Status.DEGENERATE),
    "NaN velocity": (dict(x_v=np.array([np.nan, 0, 0]), u_ref=np.ones(D), h=[0.5], g=[EX],
                          k1=[1.0], k2=[1.0]), Status.BAD_INPUT),
    # the row pushes u_x from -5 up to 0: |F| = 5 k_f, clipped to f_max = 1
    "clipped": (dict(x_v=np.zeros(D), u_ref=np.array([-5.0, 0, 0]), h=[0.0], g=[EX],
                     k1=[1.0], k2=[1.0], f_max=1.0), Status.SATURATED),
    "infeasible and degenerate": (
        dict(x_v=np.zeros(D), u_ref=np.zeros(D), h=[-1.0, -1.0, 0.3],
             g=[EX, [-1.0, 0, 0], [0.0, 0, 0]], k1=[1.0] * 3, k2=[1.0] * 3),
        Status.RELAXED | Status.DEGENERATE),
}


def solve(solver, case: dict):
    args = dict(case)
    lead = [args.pop(k) for k in ("x_v", "u_ref", "h", "g")]
    return solver.solve(*lead, k_f=1.0, **args)


@pytest.mark.parametrize("name", list(CASES))
def test_each_bit_is_produced_by_the_case_that_should_produce_it(solver, name):
    case, expected = CASES[name]
    r = solve(solver, case)
    assert r.status == expected, (name, solver.backend, r.status)
    assert isinstance(r.status, Status)
    f_max = case.get("f_max", np.inf)
    assert np.all(np.isfinite(r.F)) and np.linalg.norm(r.F) <= f_max
    if expected & ZERO_FORCE:
        assert np.all(r.F == 0) and np.all(r.mu == 0)
    if expected & Status.SATURATED:
        np.testing.assert_allclose(np.linalg.norm(r.F), f_max, rtol=1e-12)
        np.testing.assert_allclose(r.F / np.linalg.norm(r.F), [1.0, 0, 0], atol=1e-12)
    if expected & Status.DEGENERATE:
        assert r.mu[list(np.linalg.norm(case["g"], axis=1)).index(0.0)] == 0.0
    if expected & Status.RELAXED:
        assert np.any(r.mu > 0)


@pytest.mark.parametrize("name", [n for n, (_, s) in CASES.items() if s < Status.SATURATED])
def test_the_force_function_itself_sets_the_bits_of_the_qp(name):
    """RELAXED, DEGENERATE and BAD_INPUT come from the CasADi graph, before any backend."""
    case, expected = CASES[name]
    fn = force_function(D, M)
    n = len(case["h"])
    pad = M - n

    def slots(x, shape=()):
        x = np.asarray(x, dtype=float).reshape((n, *shape))
        return np.concatenate([x, np.zeros((pad, *shape))])
    out = fn(x_v=case["x_v"], u_ref=case["u_ref"], h=slots(case["h"]), g=slots(case["g"], (D,)),
             H=np.zeros((M, D * D)), k1=slots(case["k1"]), k2=slots(case["k2"]),
             mask=slots(np.ones(n)), k_f=1.0)
    assert int(float(out["status"])) == expected


def test_the_force_function_does_not_saturate():
    case, _ = CASES["clipped"]
    fn = force_function(D, M)
    g = np.zeros((M, D))
    g[0] = EX
    out = fn(x_v=case["x_v"], u_ref=case["u_ref"], h=np.zeros(M), g=g, H=np.zeros((M, D * D)),
             k1=np.ones(M), k2=np.ones(M), mask=np.eye(M)[0], k_f=1.0)
    assert int(float(out["status"])) == Status.OK
    np.testing.assert_allclose(np.asarray(out["F"]).ravel(), [5.0, 0, 0], atol=1e-9)


def test_a_negative_f_max_is_bad_input(solver):
    case, _ = CASES["clipped"]
    r = solve(solver, dict(case, f_max=-1.0))
    assert r.status == Status.BAD_INPUT and np.all(r.F == 0)


def test_too_many_rows_are_refused_before_the_solver(solver):
    n = M + 1
    with pytest.raises(ValidationError, match="m_max"):
        solver.solve(np.zeros(D), np.zeros(D), np.zeros(n), np.tile(EX, (n, 1)),
                     k1=np.ones(n), k2=np.ones(n))


@pytest.mark.skipif(not HAVE_CC, reason="no C compiler")
@pytest.mark.parametrize("n_rows", [M + 1, -1, 10**6])
def test_a_bad_row_count_is_bad_argument_in_the_c_library(n_rows):
    s = binding.load(D, M, backend="generated_c")
    lib = s._lib
    rows = max(n_rows, 1) if n_rows < 1000 else M + 1
    h, k1, k2 = np.zeros(rows), np.ones(rows), np.ones(rows)
    g = np.tile(EX, (rows, 1))
    x_v, u_ref = np.zeros(D), np.array([-5.0, 0, 0])
    F, u, mu = np.full(D, 7.0), np.full(D, 7.0), np.full(rows, 7.0)

    def p(a):
        return ctypes.c_void_p(a.ctypes.data)
    status = lib.lfh_force_eval(ctypes.c_void_p(s._work), p(x_v), p(u_ref), n_rows, p(h), p(g),
                                None, p(k1), p(k2), None, 1.0, 1.0, p(F), p(u), p(mu))
    assert status == Status.BAD_ARGUMENT
    assert np.all(F == 0)
    assert np.all(u == 7.0) and np.all(mu == 7.0)   # nothing else is written
    # the same library still answers a well-formed call
    assert s.solve(x_v, u_ref, [0.0], [EX], k1=[1.0], k2=[1.0], f_max=1.0).status \
        == Status.SATURATED
