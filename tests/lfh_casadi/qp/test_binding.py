"""The ctypes binding: cached build, fallback, single calls, threads, CLI."""

from __future__ import annotations

import logging
import shutil
import threading

import numpy as np
import pytest

from lfh_casadi.cli.main import main as cli_main
from lfh_casadi.errors import CompilerUnavailable, ValidationError
from lfh_casadi.qp import binding, codegen, compiled
from lfh_casadi.qp.binding import CompiledForce, InterpretedForce
from lfh_casadi.qp.status import Status

HAVE_CC = any(shutil.which(c) for c in ("cc", "gcc", "clang"))
needs_cc = pytest.mark.skipif(not HAVE_CC, reason="no C compiler")
D, M = 3, 4


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    path = tmp_path_factory.mktemp("lfh_cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("LFH_CACHE", str(path))
    mp.delenv("LFH_NO_COMPILE", raising=False)
    yield path
    mp.undo()


@pytest.fixture(scope="module")
def solver(cache) -> CompiledForce:
    if not HAVE_CC:
        pytest.skip("no C compiler")
    s = binding.load(D, M)
    assert isinstance(s, CompiledForce)
    return s


def step(rng: np.random.Generator, n: int) -> dict:
    return dict(x_v=rng.normal(size=D), u_ref=rng.normal(size=D) * 3,
                h=rng.uniform(-0.2, 1.0, n), g=rng.normal(size=(n, D)),
                H=0.1 * rng.normal(size=(n, D, D)), k1=rng.uniform(0.5, 5, n),
                k2=rng.uniform(0.5, 5, n))


@needs_cc
def test_load_builds_once_and_reuses_the_cache(solver, cache):
    lib = solver.library
    assert lib.is_relative_to(cache) and lib.exists()
    mtime = lib.stat().st_mtime_ns
    again = binding.load(D, M)
    assert again.library == lib and lib.stat().st_mtime_ns == mtime
    assert binding.package_dir(D, M) != binding.package_dir(D, M + 1)


@needs_cc
def test_single_calls_match_the_batch_and_the_interpreted_solver(solver):
    rng = np.random.default_rng(3)
    interp = InterpretedForce(D, M)
    for n in (0, 1, 3, M):
        for _ in range(20):
            s = step(rng, n)
            a = solver.solve(**{k: s[k] for k in ("x_v", "u_ref", "h", "g", "H")},
                             k1=s["k1"], k2=s["k2"], k_f=0.7, f_max=4.0)
            b = interp.solve(**{k: s[k] for k in ("x_v", "u_ref", "h", "g", "H")},
                             k1=s["k1"], k2=s["k2"], k_f=0.7, f_max=4.0)
            assert a.status == b.status
            np.testing.assert_allclose(a.F, b.F, rtol=1e-8, atol=1e-12)
            np.testing.assert_allclose(a.u_cbf, b.u_cbf, rtol=1e-8, atol=1e-12)
            np.testing.assert_allclose(a.mu, b.mu, rtol=1e-8, atol=1e-12)
            assert np.linalg.norm(a.F) <= 4.0
            assert a.mu.shape == (n,)


@needs_cc
def test_mask_and_missing_hessian_are_honoured(solver):
    rng = np.random.default_rng(4)
    s = step(rng, 3)
    s["h"][:] = -1.0  # every row violated: each would push
    full = solver.solve(s["x_v"], s["u_ref"], s["h"], s["g"], k1=s["k1"], k2=s["k2"])
    masked = solver.solve(s["x_v"], s["u_ref"], s["h"], s["g"], k1=s["k1"], k2=s["k2"],
                          mask=[0, 0, 0])
    zeroH = solver.solve(s["x_v"], s["u_ref"], s["h"], s["g"], np.zeros((3, D, D)),
                         k1=s["k1"], k2=s["k2"])
    assert np.linalg.norm(full.F) > 0 and np.all(masked.F == 0) and np.all(masked.mu == 0)
    np.testing.assert_array_equal(full.F, zeroH.F)


@needs_cc
def test_non_finite_input_gives_zero_force_and_a_status(solver):
    rng = np.random.default_rng(5)
    s = step(rng, 2)
    s["x_v"][1] = np.nan
    r = solver.solve(**{k: s[k] for k in ("x_v", "u_ref", "h", "g", "H")},
                     k1=s["k1"], k2=s["k2"], f_max=1.0)
    assert r.status & Status.BAD_INPUT and np.all(r.F == 0)
    r = solver.solve(np.zeros(D), np.ones(D), [0.1], [[1.0, 0, 0]], k1=[1.0], k2=[1.0],
                     f_max=float("nan"))
    assert r.status & Status.BAD_INPUT and np.all(r.F == 0)


@needs_cc
def test_wrong_shapes_raise_validation_errors(solver):
    with pytest.raises(ValidationError, match="m_max"):
        solver.solve(np.zeros(D), np.zeros(D), np.zeros(M + 1), np.zeros((M + 1, D)),
                     k1=np.ones(M + 1), k2=np.ones(M + 1))
    with pytest.raises(ValidationError):
        solver.solve(np.zeros(2), np.zeros(D), [0.0], [[1.0, 0, 0]], k1=[1.0], k2=[1.0])
    with pytest.raises(ValidationError):
        solver.solve(np.zeros(D), np.zeros(D), [0.0], [[1.0, 0]], k1=[1.0], k2=[1.0])


@needs_cc
def test_scalars_broadcast_to_their_rows_and_errors_name_the_argument(solver):
    rng = np.random.default_rng(5)
    s = step(rng, 3)
    full = solver.solve(s["x_v"], s["u_ref"], s["h"], s["g"], s["H"], k1=np.full(3, 2.0),
                        k2=np.full(3, 1.5), k_f=0.5, f_max=4.0)
    short = solver.solve(s["x_v"], s["u_ref"], s["h"], s["g"], s["H"], k1=2.0, k2=1.5,
                         k_f=0.5, f_max=4.0)
    np.testing.assert_array_equal(full.F, short.F)
    np.testing.assert_array_equal(full.mu, short.mu)
    for bad, name in ((dict(k1=np.ones(2)), "k1"), (dict(g=np.ones((3, 2))), "g"),
                      (dict(H=np.ones((3, 2, 2))), "H"), (dict(mask=np.ones(4)), "mask"),
                      (dict(k_f="strong"), "k_f"), (dict(f_max=None), "f_max")):
        args = dict(s, k1=np.ones(3), k2=np.ones(3), k_f=1.0, f_max=1.0, mask=None)
        args.update(bad)
        with pytest.raises(ValidationError) as err:
            solver.solve(args.pop("x_v"), args.pop("u_ref"), args.pop("h"), args.pop("g"),
                         args.pop("H"), **args)
        assert err.value.field == name, (name, err.value)
    with pytest.raises(ValidationError, match="set_rows"):  # a refused call keeps no rows
        solver.step(s["x_v"], s["u_ref"])


@needs_cc
def test_instances_run_concurrently_on_threads(solver):
    rng = np.random.default_rng(6)
    N = 4000
    s = [step(rng, M) for _ in range(N)]
    args = dict(x_v=np.array([p["x_v"] for p in s]), u_ref=np.array([p["u_ref"] for p in s]),
                h=np.array([p["h"] for p in s]), g=np.array([p["g"] for p in s]),
                H=np.array([p["H"] for p in s]), k1=np.array([p["k1"] for p in s]),
                k2=np.array([p["k2"] for p in s]), k_f=0.5, f_max=10.0)
    serial = solver.solve_batch(**args)
    results: dict[int, object] = {}

    def work(i: int) -> None:
        results[i] = CompiledForce(solver.library).solve_batch(**args)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in results.values():
        np.testing.assert_array_equal(r.F, serial.F)
        np.testing.assert_array_equal(r.status, serial.status)


def test_no_compiler_falls_back_with_one_warning(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("LFH_CACHE", str(tmp_path))
    monkeypatch.delenv("LFH_NO_COMPILE", raising=False)

    def no_cc() -> str:
        raise CompilerUnavailable("no C compiler found (test)")
    monkeypatch.setattr(compiled, "find_compiler", no_cc)
    compiled._warn_once.cache_clear()
    with caplog.at_level(logging.WARNING, logger="lfh_casadi.qp.compiled"):
        a = binding.load(D, 2)
        b = binding.load(D, 2)
    assert isinstance(a, InterpretedForce) and isinstance(b, InterpretedForce)
    warnings = [r for r in caplog.records if "interpreted" in r.getMessage()]
    assert len(warnings) == 1 and "no C compiler" in warnings[0].getMessage()
    r = a.solve(np.zeros(D), np.array([5.0, 0, 0]), [0.0], [[-1.0, 0, 0]], k1=[1.0],
                k2=[1.0], k_f=1.0, f_max=2.0)
    assert r.status == Status.SATURATED
    np.testing.assert_allclose(r.F, [-2.0, 0, 0])


def test_no_compile_environment_variable_selects_the_interpreted_solver(monkeypatch):
    monkeypatch.setenv("LFH_NO_COMPILE", "1")
    assert isinstance(binding.load(D, 2), InterpretedForce)


def test_load_validates_the_size():
    with pytest.raises(ValidationError):
        binding.load(5, 16)


def test_cli_codegen_writes_a_buildable_folder(tmp_path, capsys):
    out = tmp_path / "solver"
    assert cli_main(["codegen", "--dim", "2", "--m-max", "3", "--out", str(out),
                     "--no-build"]) == 0
    assert (out / "lfh_force.h").exists() and (out / "Makefile").exists()
    assert (out / "lfh_force_rm_d2_m3.c").exists()
    assert "make -C" in capsys.readouterr().out
    assert cli_main(["codegen", "--dim", "3", "--m-max", "0", "--no-build"]) == 2
    if HAVE_CC:
        assert cli_main(["codegen", "--dim", "2", "--m-max", "3", "--out", str(out)]) == 0
        s = CompiledForce(out / codegen.LIB_NAME)
        assert (s.dim, s.m_max) == (2, 3)


def test_step_with_resident_rows_equals_solve_and_rows_can_be_replaced():
    from lfh_casadi.qp.binding import load

    solver = load(3, 16)
    rng = np.random.default_rng(11)
    for n in (0, 3, 16):
        rows = dict(h=rng.uniform(0.1, 1.5, n), g=rng.normal(size=(n, 3)),
                    H=0.05 * rng.normal(size=(n, 3, 3)), k1=rng.uniform(1, 5, n),
                    k2=rng.uniform(1, 3, n), k_f=0.7, f_max=2.0)
        solver.set_rows(rows["h"], rows["g"], rows["H"], k1=rows["k1"], k2=rows["k2"],
                        k_f=rows["k_f"], f_max=rows["f_max"])
        for _ in range(5):
            x_v, u_ref = rng.normal(size=3), 3 * rng.normal(size=3)
            fast = solver.step(x_v, u_ref)
            ref = solver.solve(x_v, u_ref, rows["h"], rows["g"], rows["H"], k1=rows["k1"],
                               k2=rows["k2"], k_f=rows["k_f"], f_max=rows["f_max"])
            np.testing.assert_array_equal(fast.F, ref.F)
            np.testing.assert_array_equal(fast.mu, ref.mu)
            assert fast.status == ref.status
            assert np.linalg.norm(fast.F) <= 2.0 + 1e-12


def test_step_refuses_wrong_lengths():
    from lfh_casadi.errors import ValidationError
    from lfh_casadi.qp.binding import load

    solver = load(3, 16)
    solver.set_rows(np.ones(2), np.ones((2, 3)), k1=np.ones(2), k2=np.ones(2))
    with pytest.raises(ValidationError):
        solver.step(np.zeros(2), np.zeros(4))


def test_an_unknown_backend_name_lists_the_known_ones():
    with pytest.raises(ValidationError) as err:
        binding.load(D, 2, backend="fortran")
    assert err.value.field == "backend"
    assert "'fortran'" in str(err.value)
    assert all(name in str(err.value) for name in binding.BACKENDS)


@pytest.mark.parametrize("name", list(binding.BACKENDS))
def test_every_backend_of_the_table_offers_the_one_interface(name, cache):
    if name == "generated_c" and not HAVE_CC:
        pytest.skip("no C compiler")
    s = binding.load(D, M, backend=name)
    assert (s.backend, s.dim, s.m_max) == (name, D, M)
    assert isinstance(s.name, str) and s.name
    for method in ("solve", "solve_batch", "set_rows", "step"):
        assert callable(getattr(s, method)), method
    rng = np.random.default_rng(8)
    p = step(rng, 3)
    one = s.solve(p["x_v"], p["u_ref"], p["h"], p["g"], p["H"], k1=p["k1"], k2=p["k2"],
                  k_f=0.6, f_max=2.0)
    s.set_rows(p["h"], p["g"], p["H"], k1=p["k1"], k2=p["k2"], k_f=0.6, f_max=2.0)
    again = s.step(p["x_v"], p["u_ref"])
    batch = s.solve_batch(p["x_v"][None], p["u_ref"][None], p["h"][None], p["g"][None],
                          p["H"][None], k1=p["k1"][None], k2=p["k2"][None], k_f=0.6, f_max=2.0)
    assert one.status == again.status == batch.status[0]
    np.testing.assert_array_equal(one.F, again.F)
    np.testing.assert_allclose(batch.F[0], one.F, rtol=1e-12, atol=1e-15)


def test_the_casadi_backend_by_name_needs_no_compiler(monkeypatch):
    def no_cc() -> str:
        raise CompilerUnavailable("no C compiler found (test)")
    monkeypatch.setattr(compiled, "find_compiler", no_cc)
    s = binding.load(D, 2, backend="casadi")
    assert isinstance(s, InterpretedForce) and s.backend == "casadi"
