"""The patches of CasADi's generated C: each refuses a source it does not recognise.

Every patch is fed CasADi's real output for the force package with that
patch's pattern altered, and must raise :class:`CodegenError` naming the
patch and the CasADi version.  A node loading the solver then falls back to
the interpreted Function with one warning, and answers like the compiled one.
"""

from __future__ import annotations

import logging
import re
import shutil

import casadi as ca
import numpy as np
import pytest

from lfh_casadi.qp import binding, compiled, patches
from lfh_casadi.qp.cbf_qp import force_function, force_function_row_major
from lfh_casadi.qp.patches import CodegenError

HAVE_CC = any(shutil.which(c) for c in ("cc", "gcc", "clang"))
D, M = 3, 4


@pytest.fixture(scope="module")
def casadi_c(tmp_path_factory) -> str:
    """CasADi's C of the force package's Function, before any patch."""
    out = tmp_path_factory.mktemp("gen")
    fn = force_function_row_major(D, M)
    gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": True})
    gen.add(fn)
    gen.generate(str(out) + "/")
    return (out / f"{fn.name()}.c").read_text()


@pytest.fixture
def clean_caches():
    """Forget warnings and compiled Functions before and after (a test may patch a pattern)."""
    compiled._warn_once.cache_clear()
    compiled._compiled.cache_clear()
    yield
    compiled._warn_once.cache_clear()
    compiled._compiled.cache_clear()


def apply_all(src: str) -> str:
    src = patches.keep_qp_failures(src)
    for patch in patches.FORCE_PACKAGE_PATCHES:
        src = patch(src)
    return src


def test_every_patch_applies_to_this_casadis_output(casadi_c):
    assert ca.__version__ in patches.CHECKED_CASADI_VERSIONS
    out = apply_all(casadi_c)
    assert "if (!d_qp.success)" not in out and "static LFH_TLS" in out
    assert "lfh_daqp_setup(&d->daqp" in out and "]? arg[" not in out


#: (patch, its name in the error, how to break its pattern in CasADi's output)
BROKEN = [
    (patches.keep_qp_failures, "qp-failure",
     lambda s: s.replace("if (!d_qp.success) {", "if (d_qp.success == 0) {", 1)),
    (patches.make_pools_thread_local, "thread-local",
     lambda s: re.sub(r"^static (struct \w+ casadi_f\d+_mem)\b", r"\1", s, count=1, flags=re.M)),
    (patches.keep_daqp_workspace, "daqp-workspace",
     lambda s: s.replace("flag = setup_daqp(", "flag = daqp_setup_v2(")),
    (patches.drop_null_pointer_tests, "NULL-test",
     lambda s: re.sub(r"arg\[(\d+)\]\? arg\[\1\]\[(\d+)\] : 0", r"(arg[\1] ? arg[\1][\2] : 0)", s)),
    (patches.drop_null_pointer_tests, "NULL-test",
     lambda s: s.replace("arg1, res1, iw, w, 0)", "arg+1, res1, iw, w, 0)", 1)),
]


@pytest.mark.parametrize("patch, name, broken", BROKEN,
                         ids=[f"{b[1]}-{i}" for i, b in enumerate(BROKEN)])
def test_a_patch_whose_pattern_is_absent_raises_a_codegen_error_naming_it(
        casadi_c, patch, name, broken):
    src = broken(casadi_c)
    assert src != casadi_c, "the test did not alter the pattern"
    if patch is not patches.keep_qp_failures:
        src = patches.keep_qp_failures(src)
    with pytest.raises(CodegenError) as err:
        patch(src)
    assert err.value.patch == name
    assert err.value.casadi_version == ca.__version__
    text = str(err.value)
    assert f"the {name} patch" in text and f"CasADi {ca.__version__}" in text
    assert "lfh_casadi/qp/patches.py" in text


def test_code_without_a_qp_needs_no_qp_failure_patch():
    src = "int casadi_f0(const casadi_real** arg) { return 0; }\n"
    assert patches.keep_qp_failures(src) == src
    with pytest.raises(CodegenError, match="qp-failure"):
        patches.keep_qp_failures("struct casadi_qp_data* d_qp = d->qp;\n")


def test_load_falls_back_to_the_interpreted_function_with_one_warning_when_a_patch_fails(
        tmp_path, monkeypatch, caplog, clean_caches):
    monkeypatch.delenv("LFH_NO_COMPILE", raising=False)
    reference = None
    if HAVE_CC:  # the compiled solver, built before the pattern is broken
        monkeypatch.setenv("LFH_CACHE", str(tmp_path / "good"))
        reference = binding.load(D, M, backend="generated_c")
    monkeypatch.setenv("LFH_CACHE", str(tmp_path / "broken"))
    monkeypatch.setattr(patches, "_DAQP_SETUP", "flag = no_such_call();")
    with caplog.at_level(logging.WARNING, logger="lfh_casadi.qp.compiled"):
        a = binding.load(D, M)
        b = binding.load(D, M)
    assert a.backend == b.backend == "casadi"
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1, [r.getMessage() for r in warnings]
    assert "daqp-workspace" in warnings[0].getMessage()
    assert ca.__version__ in warnings[0].getMessage()
    # nothing half-built is left in the cache
    assert not list((tmp_path / "broken").glob("lfh_force_*"))
    with pytest.raises(CodegenError, match="daqp-workspace"):
        binding.load(D, M, backend="generated_c")  # asked for by name: the error itself
    if reference is None:
        return
    rng = np.random.default_rng(21)
    for n in (0, 2, M):
        for _ in range(10):
            args = dict(x_v=rng.normal(size=D), u_ref=3 * rng.normal(size=D),
                        h=rng.uniform(-0.3, 1.0, n), g=rng.normal(size=(n, D)),
                        H=0.1 * rng.normal(size=(n, D, D)))
            kw = dict(k1=rng.uniform(0.5, 5, n), k2=rng.uniform(0.5, 5, n), k_f=0.8, f_max=2.0)
            got, want = a.solve(**args, **kw), reference.solve(**args, **kw)
            assert got.status == want.status
            np.testing.assert_allclose(got.F, want.F, rtol=1e-8, atol=1e-12)
            np.testing.assert_allclose(got.mu, want.mu, rtol=1e-8, atol=1e-12)


def test_compiled_falls_back_to_the_interpreted_function_when_the_qp_patch_fails(
        tmp_path, monkeypatch, caplog, clean_caches):
    if not HAVE_CC:
        pytest.skip("no C compiler")
    monkeypatch.delenv("LFH_NO_COMPILE", raising=False)
    monkeypatch.setenv("LFH_CACHE", str(tmp_path))
    monkeypatch.setattr(patches, "_FAIL_SNIPPET", re.compile("no such text"))
    fn = force_function(D, 2)
    with caplog.at_level(logging.WARNING, logger="lfh_casadi.qp.compiled"):
        assert compiled.compiled(fn).class_name() == "MXFunction"  # not an external
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "qp-failure" in warnings[0]
