"""The generated C package: build, patches, and 10^5 cases against CasADi and OSQP.

The library is checked against three independent references:

* the interpreted CasADi Function (``Function.map``), with the saturation
  rule of ``lfh_force.h`` applied here in numpy;
* the KKT conditions of the QP, evaluated in numpy (an optimality
  certificate that does not involve CasADi at all);
* OSQP at tight tolerances with polishing.
"""

from __future__ import annotations

import ctypes
import re
import shutil
import subprocess

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lfh_casadi.qp import codegen, compiled
from lfh_casadi.qp.binding import CompiledForce
from lfh_casadi.qp.cbf_qp import force_function
from lfh_casadi.qp.status import Status

D, M = 3, 16
RTOL = 1e-8

pytestmark = pytest.mark.skipif(
    not any(shutil.which(c) for c in ("cc", "gcc", "clang")), reason="no C compiler")

settings.register_profile("lfh_codegen", derandomize=True, max_examples=250, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow,
                                                 HealthCheck.data_too_large])


@pytest.fixture(scope="module")
def package(tmp_path_factory) -> codegen.Package:
    pkg = codegen.generate_package(tmp_path_factory.mktemp("pkg") / "lfh_force", D, M)
    codegen.build_package(pkg)
    return pkg


@pytest.fixture(scope="module")
def solver(package) -> CompiledForce:
    return CompiledForce(package.library)


@pytest.fixture(scope="module")
def mapped():
    cache: dict[int, object] = {}

    def get(n: int):
        if n not in cache:
            cache[n] = force_function(D, M).map(n)
        return cache[n]
    return get


# ----------------------------------------------------------------- helpers

def reference(mapped, c: dict) -> dict:
    """The interpreted CasADi Function on a batch, plus the documented saturation."""
    N = c["x_v"].shape[0]
    H = c["H"].reshape(N, M, D * D)
    args = [c["x_v"].T, c["u_ref"].T, c["h"].T, c["g"].transpose(1, 0, 2).reshape(M, N * D),
            H.transpose(1, 0, 2).reshape(M, N * D * D), c["k1"].T, c["k2"].T,
            c["mask"].T.astype(float), c["k_f"][None, :]]
    u, F, mu, status = (np.asarray(o) for o in mapped(N)(*args))
    F = F.T.copy()
    norm = np.linalg.norm(F, axis=1)
    return dict(u=u.T, F_raw=F, mu=mu.T, status=status.ravel().astype(int), norm=norm)


def run(solver: CompiledForce, c: dict):
    return solver.solve_batch(c["x_v"], c["u_ref"], c["h"], c["g"], c["H"], k1=c["k1"],
                              k2=c["k2"], mask=c["mask"], k_f=c["k_f"], f_max=c["f_max"])


def close(a, b, scale) -> np.ndarray:
    """Rowwise |a - b| <= RTOL * scale (scale: a per-row magnitude)."""
    return np.all(np.abs(a - b) <= RTOL * scale[:, None], axis=1)


def check_against_reference(r, ref, c) -> None:
    fmax = c["f_max"]
    good_fmax = fmax >= 0
    # status bits 0..3 come from the graph; the wrapper adds SATURATED and
    # BAD_INPUT for an unusable f_max
    expect = ref["status"].copy()
    expect[~good_fmax] |= Status.BAD_INPUT
    live = good_fmax & ((expect & (Status.BAD_INPUT | Status.SOLVER_FAILED)) == 0)
    sat = live & (ref["norm"] > fmax)
    expect[sat] |= Status.SATURATED
    bad = np.flatnonzero(r.status != expect)
    assert bad.size == 0, (f"{bad.size} status mismatches, first case {bad[0]}: "
                           f"library {r.status[bad[0]]}, expected {expect[bad[0]]}")
    # force: the reference force, scaled to f_max where saturated
    F_ref = ref["F_raw"].copy()
    F_ref[~live] = 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        F_ref[sat] *= (fmax[sat] / ref["norm"][sat])[:, None]
    with np.errstate(over="ignore", invalid="ignore"):
        scale = (np.abs(c["k_f"]) * (1 + np.abs(c["u_ref"]).max(axis=1))
                 + np.linalg.norm(F_ref, axis=1))
    scale = np.where(np.isfinite(scale), scale, 1.0)
    ok = close(r.F, F_ref, scale)
    i = np.flatnonzero(~ok)[:1]
    assert ok.all(), (f"{(~ok).sum()} force mismatches, first {i}: library {r.F[i]}, "
                      f"reference {F_ref[i]}, status {r.status[i]}")
    assert np.all(np.linalg.norm(r.F, axis=1) <= np.where(good_fmax, fmax, 0.0))
    # safe acceleration and multipliers where the graph solved
    uscale = 1 + np.abs(ref["u"]).max(axis=1)
    assert close(r.u_cbf[live], ref["u"][live], uscale[live]).all()
    mscale = 1 + np.abs(ref["mu"]).max(axis=1)
    assert close(r.mu[live], ref["mu"][live], mscale[live]).all()


def check_invariants(r, c) -> None:
    for name in ("F", "u_cbf", "mu"):
        assert np.isfinite(getattr(r, name)).all(), f"non-finite {name}"
    assert ((r.status >= 0) & (r.status < 32)).all()
    fmax = np.where(c["f_max"] >= 0, c["f_max"], 0.0)
    assert np.all(np.linalg.norm(r.F, axis=1) <= fmax)


def random_cases(rng: np.random.Generator, N: int) -> dict:
    """Bulk cases: random active counts, geometries, gains, saturations."""
    m_act = rng.integers(0, M + 1, N)
    mask = (np.arange(M)[None, :] < m_act[:, None])
    rng.permuted(mask, axis=1, out=mask)
    g = rng.normal(size=(N, M, D)) * np.exp(rng.uniform(-2, 2, (N, M, 1)))
    H = rng.normal(size=(N, M, D, D)) * 0.3
    H = 0.5 * (H + H.transpose(0, 1, 3, 2)) * (rng.random((N, 1, 1, 1)) < 0.5)
    f_max = np.where(rng.random(N) < 0.2, np.inf, rng.uniform(0.2, 30.0, N))
    return dict(
        x_v=rng.normal(size=(N, D)) * rng.choice([0.1, 1.0, 3.0], (N, 1)),
        u_ref=rng.normal(size=(N, D)) * rng.choice([0.5, 3.0, 20.0], (N, 1)),
        h=rng.uniform(-0.3, 2.0, (N, M)), g=g, H=H,
        k1=rng.uniform(0.1, 20.0, (N, M)), k2=rng.uniform(0.1, 10.0, (N, M)),
        mask=mask, k_f=rng.uniform(0.05, 3.0, N), f_max=f_max)


# ------------------------------------------------------------------- build

def test_generated_c_is_patched_for_failures_and_threads(package):
    src = (package.path / f"{package.fn_name}.c").read_text()
    assert "static LFH_TLS struct casadi_daqp_data" in src
    assert "if (!d_qp.success)" not in src
    assert "malloc" not in src  # every allocation is inside daqp, routed to the arena
    assert src.count("lfh_daqp_setup(&d->daqp") == 1 and "setup_daqp(" not in src
    assert "lfh_daqp_release(&d->work);" in src and "free_daqp_workspace" not in src
    assert "]? arg[" not in src  # no NULL test left on the SX functions' reads ...
    assert not re.search(r"if \(res\[\d+\]!=0\) res", src)  # ... nor on their writes


def test_unknown_casadi_output_is_refused():
    with pytest.raises(codegen.CodegenError, match="thread-local patch"):
        codegen.make_pools_thread_local("int main(void) { return 0; }\n")
    with pytest.raises(codegen.CodegenError, match="daqp glue"):
        codegen.keep_daqp_workspace("int main(void) { return 0; }\n")
    with pytest.raises(codegen.CodegenError, match="no SX reads or writes"):
        codegen.drop_null_pointer_tests("int main(void) { return 0; }\n")


SX_CALLEE = """static int casadi_f1(const casadi_real** arg, casadi_real** res, casadi_int* iw, \
casadi_real* w, int mem) {
  a0=arg[0]? arg[0][0] : 0;
  a1=arg[1]? arg[1][0] : 0;
  if (res[0]!=0) res[0][0]=a0;
  if (res[1]!=0) res[1][2]=a1;
  return 0;
}
"""
CALL = "  if (casadi_f1(arg1, res1, iw, w, 0)) return 1;\n"


@pytest.mark.parametrize("call, safe", [
    ("  arg1[0]=w0;\n  arg1[1]=w1;\n  res1[0]=w2;\n  res1[1]=w3;\n" + CALL, True),
    ("  arg1[0]=w0;\n  arg1[1]=0;\n  res1[0]=w2;\n  res1[1]=w3;\n" + CALL, False),
    ("  arg1[0]=w0;\n  arg1[1]=w1;\n  res1[0]=w2;\n  res1[1]=0;\n" + CALL, False),
    ("  if (casadi_f1(arg+1, res, iw, w, 0)) return 1;\n", False),
    ("  if (casadi_f1(arg1, res+1, iw, w, 0)) return 1;\n", False),
    (CALL + "  g = casadi_f1;\n  x = casadi_f1(\n      arg1, res1, iw, w, 0);\n", False),
])
def test_null_pointer_tests_are_dropped_only_where_no_call_can_pass_null(call, safe):
    caller = ("static int casadi_f0(const casadi_real** arg, casadi_real** res, casadi_int* iw, "
              "casadi_real* w, int mem) {\n" + call + "  return 0;\n}\n")
    src = SX_CALLEE + caller
    if safe:
        out = codegen.drop_null_pointer_tests(src)
        assert "a0=arg[0][0];" in out and "a1=arg[1][0];" in out
        assert "  res[0][0]=a0;" in out and "  res[1][2]=a1;" in out and "!=0" not in out
    else:
        with pytest.raises(codegen.CodegenError,
                           match="NULL pointer to casadi_f1|casadi_f1 is used other"):
            codegen.drop_null_pointer_tests(src)


def test_size_is_validated():
    from lfh_casadi.errors import ValidationError
    with pytest.raises(ValidationError, match="dim"):
        codegen.check_size(4, 16)
    with pytest.raises(ValidationError, match="m_max"):
        codegen.check_size(3, 0)


def test_copied_folder_builds_with_make_and_runs_the_1khz_example(package, tmp_path):
    if not shutil.which("make"):
        pytest.skip("make is not installed")
    dest = tmp_path / "elsewhere" / "solver"
    shutil.copytree(package.path, dest, ignore=shutil.ignore_patterns("*.so"))
    build = subprocess.run(["make"], cwd=dest, capture_output=True, text=True,
                           env={"PATH": "/usr/bin:/bin"})
    assert build.returncode == 0, build.stderr
    lib = dest / codegen.LIB_NAME
    if shutil.which("readelf"):
        dyn = subprocess.run(["readelf", "-d", str(lib)], capture_output=True, text=True).stdout
        needed = sorted(line.split("[")[1].rstrip("]") for line in dyn.splitlines()
                        if "(NEEDED)" in line)
        # libc, libm and the loader (it provides __tls_get_addr): no CasADi, no daqp
        assert all(n.startswith(("libc.so", "libm.so", "ld-linux")) for n in needed), needed
    syms = subprocess.run(["nm", "-D", "--defined-only", str(lib)], capture_output=True,
                          text=True).stdout if shutil.which("nm") else ""
    assert "daqp_solve" not in syms  # daqp stays private to the library
    run_ = subprocess.run(["./example_loop", "300"], cwd=dest, capture_output=True, text=True,
                          timeout=60)
    assert run_.returncode == 0, run_.stdout + run_.stderr
    assert "heap fallbacks 0" in run_.stdout and run_.stdout.rstrip().endswith("OK")


def test_a_work_block_too_small_for_the_qp_workspaces_gives_the_same_answers(
        package, solver, tmp_path):
    """With an arena far too small, every call sets daqp up afresh, with bit-equal answers.

    The QP workspaces cannot persist; daqp's memory comes from the system
    heap (counted).
    """
    if not shutil.which("make"):
        pytest.skip("make is not installed")
    dest = tmp_path / "tiny"
    shutil.copytree(package.path, dest, ignore=shutil.ignore_patterns("*.so"))
    cfg = dest / "lfh_force_config.h"
    text = cfg.read_text()
    assert "#define LFH_ARENA_BYTES " in text
    cfg.write_text("\n".join("#define LFH_ARENA_BYTES 256" if ln.startswith(
        "#define LFH_ARENA_BYTES ") else ln for ln in text.splitlines()) + "\n")
    build = subprocess.run(["make", codegen.LIB_NAME], cwd=dest, capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    tiny = CompiledForce(dest / codegen.LIB_NAME)
    c = random_cases(np.random.default_rng(99), 400)
    got, want = run(tiny, c), run(solver, c)
    assert np.any(got.status & Status.RELAXED)
    for a, b in ((got.F, want.F), (got.u_cbf, want.u_cbf), (got.mu, want.mu),
                 (got.status, want.status)):
        np.testing.assert_array_equal(a, b)
    fallbacks, _, _ = tiny.arena_stats()
    assert fallbacks > 400  # every call went to the system heap


# ------------------------------------------------------------------- 10^5

#: random cases; with the adversarial ones (250 x 16), the infeasible sets
#: (512), the junk-slot cases (80) and the small-arena cases (400) the
#: library is checked on more than 10^5 cases per run
BULK = 96_000


@pytest.fixture(scope="module")
def bulk(solver, mapped):
    c = random_cases(np.random.default_rng(20240601), BULK)
    return c, run(solver, c), reference(mapped, c)


def test_bulk_cases_match_the_interpreted_function(bulk):
    c, r, ref = bulk
    check_invariants(r, c)
    check_against_reference(r, ref, c)
    # the set is not trivial: clean solves, active rows, relaxed and saturated answers
    st_ = r.status
    assert (st_ == 0).mean() > 0.3
    assert ((st_ & Status.RELAXED) != 0).sum() > 100
    assert ((st_ & Status.SATURATED) != 0).sum() > 100
    assert (np.abs(r.mu) > 1e-9).any(axis=1).mean() > 0.5


def test_bulk_clean_solves_satisfy_the_kkt_conditions(bulk):
    c, r, _ = bulk
    ok = (r.status & 15) == 0
    mask = c["mask"][ok]
    g, u, mu = c["g"][ok], r.u_cbf[ok], r.mu[ok]
    xv, ur = c["x_v"][ok], c["u_ref"][ok]
    B = (np.einsum("ni,nmij,nj->nm", xv, c["H"][ok], xv)
         + c["k2"][ok] * np.einsum("nmj,nj->nm", g, xv) + c["k1"][ok] * c["h"][ok])
    slack = (B + np.einsum("nmj,nj->nm", g, u)) / np.linalg.norm(g, axis=2)
    scale = 1 + np.abs(ur).max(axis=1, keepdims=True) + np.abs(B).max(axis=1, keepdims=True)
    assert np.all(mu[~mask] == 0)
    assert np.all(mu >= -1e-12 * scale)
    assert np.all(np.where(mask, slack, 0) >= -1e-7 * scale)                 # feasible
    stat = u - ur - np.einsum("nm,nmj->nj", mu, g)                            # stationary
    assert np.all(np.abs(stat) <= 1e-8 * scale)
    # complementarity: rows with a positive multiplier are active (to the
    # feasibility tolerance; near-conflicting rows have huge multipliers)
    active = mask & (mu * np.linalg.norm(g, axis=2) > 1e-9 * scale)
    assert np.all(np.abs(np.where(active, slack, 0)) <= 1e-7 * scale)
    assert active.any(axis=1).mean() > 0.5


def test_bulk_clean_solves_agree_with_osqp(bulk):
    osqp = pytest.importorskip("osqp")
    c, r, _ = bulk
    cand = np.flatnonzero(((r.status & 15) == 0) & (r.mu > 0).any(axis=1))[:1500]
    compared = 0
    for p in cand:
        rows = np.flatnonzero(c["mask"][p])
        g, xv = c["g"][p, rows], c["x_v"][p]
        B = (np.einsum("i,mij,j->m", xv, c["H"][p, rows], xv) + c["k2"][p, rows] * (g @ xv)
             + c["k1"][p, rows] * c["h"][p, rows])
        n = np.linalg.norm(g, axis=1)
        solver = osqp.OSQP()
        solver.setup(sp.eye(D, format="csc"), -c["u_ref"][p], sp.csc_matrix(-g / n[:, None]),
                     np.full(len(rows), -np.inf), B / n, verbose=False, eps_abs=1e-13,
                     eps_rel=1e-13, polishing=True, max_iter=200_000, polish_refine_iter=10)
        res = solver.solve(raise_error=False)
        if res.info.status != "solved" or res.info.status_polish != 1:
            continue
        compared += 1
        scale = 1 + np.abs(res.x).max()
        assert np.all(np.abs(r.u_cbf[p] - res.x) <= RTOL * scale), (p, r.u_cbf[p], res.x)
    assert compared > 0.8 * len(cand)


# -------------------------------------------------------------- adversarial

SPECIAL = [np.nan, np.inf, -np.inf, 1e300, -1e300, 1e-300, 5e-324, 0.0, -0.0,
           1e8, 1.0000001e8, -1e8, 1e-12]
finite_small = st.floats(-5, 5, allow_nan=False)
weird = st.one_of(finite_small, st.sampled_from(SPECIAL),
                  st.floats(allow_nan=True, allow_infinity=True))


@st.composite
def problem(draw) -> dict:
    """One problem of an adversarial family (padded to M slots)."""
    kind = draw(st.sampled_from(["parallel", "opposing", "magnitudes", "nonfinite",
                                 "masked", "bytes"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    m = draw(st.integers(1, M))
    x_v, u_ref = rng.normal(size=D), rng.normal(size=D) * 3
    g = rng.normal(size=(M, D))
    h, H = rng.uniform(-0.5, 2, M), np.zeros((M, D, D))
    k1, k2 = rng.uniform(0.1, 10, M), rng.uniform(0.1, 10, M)
    mask = np.arange(M) < m
    k_f, f_max = float(rng.uniform(0.1, 2)), float(draw(st.sampled_from([0.5, 5.0, np.inf])))
    if kind == "parallel":       # near-parallel and duplicated normals
        eps = draw(st.sampled_from([0.0, 1e-15, 1e-10, 1e-6]))
        g[:m] = g[0] + eps * rng.normal(size=(m, D))
    elif kind == "opposing":     # opposing normals: often infeasible
        g[1:m:2] = -g[0:m - 1:2] * draw(st.sampled_from([1.0, 1 + 1e-9, 0.5]))
        h[:m] = -np.abs(h[:m]) * draw(st.sampled_from([1.0, 100.0, 1e-6]))
    elif kind == "magnitudes":   # huge and tiny magnitudes (within and beyond 1e8)
        s = draw(st.sampled_from([1e-300, 1e-12, 1e-9, 1e6, 1e7, 9.9e7, 1e8, 1e12]))
        target = draw(st.sampled_from(["g", "h", "x_v", "u_ref", "k", "H", "k_f"]))
        if target == "g":
            g[:m] *= s
        elif target == "h":
            h[:m] *= s
        elif target == "x_v":
            x_v *= s
        elif target == "u_ref":
            u_ref *= s
        elif target == "k":
            k1 *= s
            k2 *= s
        elif target == "H":
            H[:m] = s * np.eye(D)
        else:
            k_f *= s
    elif kind == "nonfinite":    # NaN/inf in a random input
        v = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        target = draw(st.sampled_from(["g", "h", "x_v", "u_ref", "k1", "k2", "H", "k_f",
                                       "f_max"]))
        i = draw(st.integers(0, m - 1))
        arr = {"g": g, "h": h, "x_v": x_v, "u_ref": u_ref, "k1": k1, "k2": k2, "H": H}
        if target == "k_f":
            k_f = v
        elif target == "f_max":
            f_max = v
        elif target in ("x_v", "u_ref"):
            arr[target][i % D] = v
        else:
            arr[target].reshape(M, -1)[i, draw(st.integers(0, arr[target][0].size - 1))] = v
    elif kind == "masked":       # all rows masked, or rows that are degenerate
        if draw(st.booleans()):
            mask[:] = False
        else:
            g[:m] *= draw(st.sampled_from([0.0, 1e-10]))
    else:                        # arbitrary doubles anywhere
        vals = draw(st.lists(weird, min_size=8, max_size=8))
        x_v[0], u_ref[1], h[0], g[0, 0], H[0, 1, 1], k1[0], k2[0], k_f = vals
    return dict(x_v=x_v, u_ref=u_ref, h=h, g=g, H=H, k1=k1, k2=k2, mask=mask,
                k_f=k_f, f_max=f_max)


def stack(problems: list[dict]) -> dict:
    return {k: np.array([p[k] for p in problems]) for k in problems[0]}


@settings(settings.get_profile("lfh_codegen"))
@given(st.lists(problem(), min_size=16, max_size=16))
def test_adversarial_cases_match_the_interpreted_function(solver, mapped, problems):
    c = stack(problems)
    r = run(solver, c)
    check_invariants(r, c)
    check_against_reference(r, reference(mapped, c), c)


def test_infeasible_sets_are_relaxed_exactly_as_interpreted(solver, mapped):
    rng = np.random.default_rng(7)
    N = 512
    c = random_cases(rng, N)
    c["mask"][:] = False
    c["mask"][:, :2] = True
    c["g"][:, 1] = -c["g"][:, 0]              # opposing walls ...
    c["h"][:, :2] = -1.0                      # ... both violated: no u satisfies both
    c["H"][:] = 0.0
    c["x_v"][:] = 0.0
    r = run(solver, c)
    # exactly opposing rows, both violated: every case is relaxed (huge
    # violations are solved scaled down, see cbf_qp.QP_SCALE)
    assert np.all((r.status & 15) == Status.RELAXED), np.unique(r.status)
    check_against_reference(r, reference(mapped, c), c)


@settings(settings.get_profile("lfh_codegen"), max_examples=80)
@given(problem(), st.integers(0, M), st.booleans(), st.sampled_from(SPECIAL))
def test_rows_left_by_an_earlier_call_do_not_reach_the_answer(package, p, n, no_hessian, junk):
    """Junk an earlier call left in the slots never reaches an answer.

    The wrapper only writes the used slots: a call after one that filled every
    slot (and the Hessian) with junk gives bit for bit the answer of a fresh
    work block.
    """
    dirty, fresh = CompiledForce(package.library), CompiledForce(package.library)
    full = np.full(M, junk)
    dirty.solve(p["x_v"], p["u_ref"], full, np.full((M, D), junk), np.full((M, D, D), junk),
                k1=full, k2=full, mask=np.ones(M), k_f=1.0, f_max=1.0)
    args = dict(k1=p["k1"][:n], k2=p["k2"][:n], mask=p["mask"][:n], k_f=p["k_f"],
                f_max=p["f_max"])
    rows = (p["x_v"], p["u_ref"], p["h"][:n], p["g"][:n], None if no_hessian else p["H"][:n])
    got, want = dirty.solve(*rows, **args), fresh.solve(*rows, **args)
    for a, b in zip(got[:3], want[:3], strict=True):
        np.testing.assert_array_equal(a, b)
    assert got.status == want.status


def test_bound_buffers_refuse_a_bad_row_count(solver):
    lib = solver._lib
    solver.set_rows(np.ones(2), np.ones((2, D)), k1=np.ones(2), k2=np.ones(2))
    for bad in (np.nan, -1.0, 2.5, M + 1.0, np.inf):
        solver._out[:] = 7.0
        solver._in[0] = bad
        assert solver._eval() == Status.BAD_ARGUMENT
        assert np.all(solver._out[:D] == 0)
    lib.lfh_force_work_create.restype = ctypes.c_void_p
    lib.lfh_force_work_destroy.argtypes = [ctypes.c_void_p]
    unbound = lib.lfh_force_work_create()
    try:
        assert lib.lfh_force_eval_bound(ctypes.c_void_p(unbound)) == Status.BAD_ARGUMENT
    finally:
        lib.lfh_force_work_destroy(unbound)
    assert lib.lfh_force_eval_bound(None) == Status.BAD_ARGUMENT
    assert lib.lfh_force_work_warm_up(None) == Status.BAD_ARGUMENT
    solver.set_rows(np.ones(2), np.ones((2, D)), k1=np.ones(2), k2=np.ones(2))
    assert solver.step(np.zeros(D), np.zeros(D)).status == Status.OK


def test_calls_do_not_allocate_from_the_system_heap(solver, bulk):
    fallbacks, peak, cap = solver.arena_stats()
    assert fallbacks == 0
    # the QP workspaces were set up once in the persistent region (both QPs:
    # the bulk cases include infeasible sets), so no call needed the arena
    assert np.any(bulk[1].status & Status.RELAXED)
    assert 0 < solver.persistent_bytes() <= cap // 2  # generous headroom
    assert peak == 0
    # the warm-up of a new instance sets up both: later calls add nothing
    assert CompiledForce(solver.library).persistent_bytes() == solver.persistent_bytes()


def test_bad_arguments_are_refused_without_writing_outside(solver):
    lib = solver._lib
    F = np.full(D, 7.0)
    st_ = lib.lfh_force_eval(solver._work, None, None, M + 1, None, None, None, None, None,
                             None, 1.0, 1.0, F.ctypes.data, None, None)
    assert st_ == Status.BAD_ARGUMENT and np.all(F == 0)
    st_ = lib.lfh_force_eval(None, None, None, 0, None, None, None, None, None,
                             None, 1.0, 1.0, F.ctypes.data, None, None)
    assert st_ == Status.BAD_ARGUMENT
    # NULL x_v / u_ref with no rows: bad input, zero force
    st_ = lib.lfh_force_eval(solver._work, None, None, 0, None, None, None, None, None,
                             None, 1.0, 1.0, F.ctypes.data, None, None)
    assert st_ & Status.BAD_INPUT and np.all(F == 0)


def test_cache_key_depends_on_size_and_casadi_version(monkeypatch):
    k = codegen.package_key(3, 16)
    assert k == codegen.package_key(3, 16)
    assert k != codegen.package_key(3, 8)
    monkeypatch.setattr(compiled.ca, "__version__", "0.0.0")
    assert k != codegen.package_key(3, 16)


def test_the_folder_ships_the_servo_built_into_the_library_and_its_example_runs(package,
                                                                                 tmp_path):
    """``lfh_servo.h``/``.c`` come with the generated solver: one library, one ``make``."""
    for name in ("lfh_servo.h", "lfh_servo.c", "example_servo.c"):
        assert (package.path / name).is_file(), name
    if shutil.which("nm"):
        syms = subprocess.run(["nm", "-D", "--defined-only", str(package.library)],
                              capture_output=True, text=True).stdout
        for sym in ("lfh_servo_create", "lfh_servo_tick", "lfh_servo_set_rows",
                    "lfh_servo_drain", "lfh_force_eval"):
            assert sym in syms, sym
    if not shutil.which("make"):
        pytest.skip("make is not installed")
    dest = tmp_path / "servo_folder"
    shutil.copytree(package.path, dest, ignore=shutil.ignore_patterns("*.so"))
    build = subprocess.run(["make", "example_servo"], cwd=dest, capture_output=True, text=True,
                           env={"PATH": "/usr/bin:/bin"})
    assert build.returncode == 0, build.stderr
    run_ = subprocess.run(["./example_servo", "300"], cwd=dest, capture_output=True, text=True,
                          timeout=60)
    assert run_.returncode == 0, run_.stdout + run_.stderr
    assert "dropped 0" in run_.stdout and run_.stdout.rstrip().endswith("OK")
