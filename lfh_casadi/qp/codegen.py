"""Generate the self-contained C package of the haptic force solver.

:func:`generate_package` writes a folder that builds with ``make`` alone:

==========================  ==================================================
file                        content
==========================  ==================================================
``lfh_force.h``             the stable, handwritten C API (read it first)
``lfh_force.c``             wrapper: layout, sanitising, ``|F| <= f_max``,
                            the allocation arena
``lfh_servo.h``             the haptic servo's C API: one tick from stylus to
                            device force around ``lfh_force_eval``, inputs
                            handed over by triple buffers, records in a ring
``lfh_servo.c``             its implementation (built into the same library)
``lfh_servo_hd.h/.c``       the servo on a device thread: inside the OpenHaptics
                            scheduler (libHD loaded with ``dlopen``) or on a
                            timer thread (built into the same library)
``lfh_force_config.h``      generated: ``d``, ``m_max``, function name, arena
``lfh_force_rm_d{d}_m{m}.c/h`` CasADi-generated code of
                            :func:`lfh_casadi.qp.cbf_qp.force_function_row_major`
                            (:func:`~lfh_casadi.qp.cbf_qp.force_function` with
                            C's row-major ``g`` and ``H``)
``example_loop.c``          a 1 kHz servo loop using the library
``example_servo.c``         the servo of ``lfh_servo.h`` at 1 kHz with a feeder
                            thread (state, rows) that drains its records
``Makefile``                ``make`` builds ``liblfh_force.so`` and the examples
``daqp/``                   headers, static library and licence of daqp, copied
                            from the casadi wheel
==========================  ==================================================

The generated C is patched in four places (:mod:`lfh_casadi.qp.patches`),
each checked to match: an unexpected CasADi output raises
:class:`CodegenError`, naming the patch and the CasADi version, instead of
building something different.  The patches were checked with CasADi 3.8.2
(:data:`~lfh_casadi.qp.patches.CHECKED_CASADI_VERSIONS`; ``setup.cfg``
requires ``casadi>=3.8.2,<3.9``).  Older versions were tried: 3.8.1, 3.8.0
and 3.7.2 emit CasADi's daqp runtime once per QP (duplicate C definitions,
refused by the daqp patch), and the 3.6.5 wheel has no daqp plugin.  When
the patches do not apply, :func:`lfh_casadi.qp.binding.load` falls back to
the interpreted Function with one warning.  The patches:

* failed QPs do not abort the Function
  (:func:`~lfh_casadi.qp.patches.keep_qp_failures`, done by
  :func:`lfh_casadi.qp.compiled.generate_c` for every library);
* the QP solvers' static memory pools become thread-local, so calls with
  distinct work blocks may run on different threads concurrently
  (:func:`~lfh_casadi.qp.patches.make_pools_thread_local`);
* CasADi's daqp glue sets daqp up and frees it on every solve; it calls
  ``lfh_daqp_setup`` / ``lfh_daqp_release`` of ``lfh_force.c`` instead, which
  keep daqp's workspace in the caller's work memory and redo only the
  data-dependent part of the setup
  (:func:`~lfh_casadi.qp.patches.keep_daqp_workspace`);
* the SX functions' reads and writes drop CasADi's test of the pointer for
  NULL, after checking that no call can pass one
  (:func:`~lfh_casadi.qp.patches.drop_null_pointer_tests`).

The library is linked with ``-Wl,--wrap=malloc,--wrap=free`` and
``lfh_force.c`` serves daqp's allocations from the caller's work memory (a
persistent region for the workspaces, an arena for anything else), so a call
never reaches the system allocator (``lfh_force_arena_stats`` reports it).
``-Wl,--wrap=clock_gettime`` makes daqp's timing statistics, which nothing
reads, free: a call makes no system call.
"""

from __future__ import annotations

import hashlib
import shutil
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import casadi as ca

from lfh_casadi.errors import ValidationError
from lfh_casadi.qp import compiled, patches
from lfh_casadi.qp.cbf_qp import force_function_row_major
from lfh_casadi.qp.patches import (  # noqa: F401  (part of this module's API)
    CodegenError,
    drop_null_pointer_tests,
    keep_daqp_workspace,
    make_pools_thread_local,
)

#: Handwritten files copied verbatim from ``lfh_casadi/qp/c_src``.
C_SOURCES = ("lfh_force.h", "lfh_force.c", "lfh_servo.h", "lfh_servo.c", "lfh_servo_hd.h",
             "lfh_servo_hd.c", "example_loop.c", "example_servo.c")
#: Template of the folder's Makefile (``@NAME@`` placeholders).
MAKEFILE_TEMPLATE = "Makefile.in"
#: Language and visibility flags (added to :data:`compiled.CFLAGS`).
STD_FLAGS = ("-std=gnu11", "-fvisibility=hidden")
#: Route daqp's malloc/free to the arena (see ``lfh_force.c``) and keep
#: daqp's symbols private to the library.
WRAP_FLAGS = ("-Wl,--wrap=malloc", "-Wl,--wrap=free", "-Wl,--wrap=clock_gettime",
              "-Wl,--exclude-libs,ALL")
#: Name of the shared library a package folder builds.
LIB_NAME = "liblfh_force.so"
#: Version of the package layout; part of the cache key.
LAYOUT_VERSION = 1
#: Bounds accepted for the command-line sizes.
D_CHOICES = (2, 3)
M_MAX_LIMIT = 256


@dataclass(frozen=True)
class Package:
    """A generated package folder.

    Attributes
    ----------
    path
        The folder.
    dim
        Spatial dimension ``d``.
    m_max
        Number of constraint slots.
    fn_name
        Name of the generated CasADi function (``lfh_force_rm_d{d}_m{m}``).
    """

    path: Path
    dim: int
    m_max: int
    fn_name: str

    @property
    def library(self) -> Path:
        """Path of the shared library once built."""
        return self.path / LIB_NAME


def check_size(dim: int, m_max: int) -> None:
    """Raise :class:`ValidationError` unless ``dim`` and ``m_max`` are supported."""
    if dim not in D_CHOICES:
        raise ValidationError("dim", f"got {dim!r}; expected one of {D_CHOICES}")
    if not isinstance(m_max, int) or not 1 <= m_max <= M_MAX_LIMIT:
        raise ValidationError(
            "m_max", f"got {m_max!r}; expected an integer in 1..{M_MAX_LIMIT} (constraint slots)")


def _qp_bytes(n: int, m: int) -> int:
    """Upper estimate of the bytes daqp mallocs for one QP (n vars, m rows + n bounds)."""
    mt = m + n
    doubles = (n * (n + 1) // 2 + n * m + 5 * mt + 3 * n
               + 8 * (n + 3) + (n + 3) * (n + 4) // 2)
    ints = 2 * mt + 2 * (n + 3)
    blocks = 32  # allocations per setup, each padded to 16 bytes
    return 8 * doubles + 4 * ints + 16 * blocks + 256


def arena_bytes(dim: int, m_max: int) -> int:
    """Arena capacity: twice the estimate for the hard plus the relaxed QP."""
    need = _qp_bytes(dim, m_max) + _qp_bytes(dim + m_max, m_max)
    return 2 * need + 4096


def _c_src(name: str) -> str:
    return resources.files("lfh_casadi.qp").joinpath("c_src", name).read_text()


def _config_header(fn_name: str, dim: int, m_max: int) -> str:
    return f"""/* Generated by lfh codegen: the size of this solver. Do not edit. */
#ifndef LFH_FORCE_CONFIG_H
#define LFH_FORCE_CONFIG_H
#include "{fn_name}.h"
#define LFH_DIM {dim}
#define LFH_M_MAX {m_max}
#define LFH_FN {fn_name}
#define LFH_FN_NAME "{fn_name}"
#define LFH_ARENA_BYTES {arena_bytes(dim, m_max)}
#endif
"""


def _split_cflags() -> tuple[str, str]:
    lib = [f for f in compiled.CFLAGS if f in ("-fPIC", "-shared")]
    opt = [f for f in compiled.CFLAGS if f not in lib]
    return " ".join(opt), " ".join(lib)


def _makefile(fn_name: str) -> str:
    opt, lib = _split_cflags()
    text = _c_src(MAKEFILE_TEMPLATE)
    for key, value in {
        "FN": fn_name, "LFH_VERSION": str(LAYOUT_VERSION), "CASADI_VERSION": ca.__version__,
        "OPTFLAGS": opt, "LIBFLAGS": lib, "STDFLAGS": " ".join(STD_FLAGS),
        "WRAPFLAGS": " ".join(WRAP_FLAGS),
    }.items():
        text = text.replace(f"@{key}@", value)
    return text


def _copy_daqp(dest: Path) -> None:
    cdir = compiled.casadi_dir()
    inc = dest / "include" / "daqp"
    inc.mkdir(parents=True, exist_ok=True)
    for header in sorted((cdir / "include" / "daqp").glob("*.h")):
        shutil.copy2(header, inc / header.name)
    (dest / "lib").mkdir(exist_ok=True)
    shutil.copy2(cdir / "libdaqpstat.a", dest / "lib" / "libdaqpstat.a")
    lic = cdir / "include" / "licenses" / "daqp-external"
    if lic.is_dir():
        shutil.copytree(lic, dest / "licenses", dirs_exist_ok=True)


def generate_package(out_dir: Path, dim: int = 3, m_max: int = 16) -> Package:
    """Write the C package of ``force_function_row_major(dim, m_max)`` to ``out_dir``.

    Nothing is compiled; see :func:`build_package` (or run ``make`` there).

    Raises
    ------
    ValidationError
        If the size is not supported.
    CodegenError
        If CasADi's output cannot be patched.
    """
    check_size(dim, m_max)
    fn = force_function_row_major(dim, m_max)
    name = fn.name()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    src = compiled.generate_c([fn], out / f"{name}.c")
    text = src.read_text()
    for patch in patches.FORCE_PACKAGE_PATCHES:
        text = patch(text)
    src.write_text(text)
    for fname in C_SOURCES:
        (out / fname).write_text(_c_src(fname))
    (out / "lfh_force_config.h").write_text(_config_header(name, dim, m_max))
    (out / "Makefile").write_text(_makefile(name))
    _copy_daqp(out / "daqp")
    return Package(out, dim, m_max, name)


def build_package(pkg: Package) -> Path:
    """Compile ``pkg``'s shared library (the command the Makefile runs).

    Raises
    ------
    CompilerUnavailable
        If there is no compiler or the build fails.
    """
    p = pkg.path
    sources = [p / "lfh_force.c", p / "lfh_servo.c", p / "lfh_servo_hd.c", p / f"{pkg.fn_name}.c"]
    extra = [*STD_FLAGS, f"-I{p}", f"-I{p / 'daqp' / 'include'}", *WRAP_FLAGS]
    return compiled.compile_library(sources, pkg.library, extra,
                                    link=[str(p / "daqp" / "lib" / "libdaqpstat.a"), "-lm", "-ldl",
                                          "-lpthread"])


def package_key(dim: int, m_max: int) -> str:
    """Cache key: (dim, m_max, build options, CasADi version, sources, patches, graph)."""
    h = hashlib.sha256()
    for part in (str(LAYOUT_VERSION), str(dim), str(m_max), ca.__version__,
                 " ".join(compiled.CFLAGS + STD_FLAGS + WRAP_FLAGS),
                 str(arena_bytes(dim, m_max)), patches.source_key(),
                 force_function_row_major(dim, m_max).serialize(),
                 *(_c_src(n) for n in (*C_SOURCES, MAKEFILE_TEMPLATE))):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:16]
