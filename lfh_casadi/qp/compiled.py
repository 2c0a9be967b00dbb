"""Compile named CasADi Functions to a shared library and load them back.

The generated C is self-contained: the ``daqp`` QP plugin is linked from the
static ``libdaqpstat.a`` that ships inside the casadi wheel, so the library
depends only on libc and libm.  Libraries are cached under
``$LFH_CACHE`` (default ``~/.cache/lfh_casadi``) by a hash of the
functions' serialized form, the CasADi version and the compiler flags, so a
second process reuses the first one's build.

When no C compiler works (or the generated C cannot be patched, see
:mod:`lfh_casadi.qp.patches`), :func:`compiled` returns the interpreted
Function and logs one warning: results are identical, only slower.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Sequence

import casadi as ca

from lfh_casadi.errors import CompilerUnavailable
from lfh_casadi.qp import patches

log = logging.getLogger(__name__)

#: Optimizing flags used for every build (``-fno-semantic-interposition``: the
#: library's own calls to its exported functions are direct, which nothing
#: here interposes; about 1.5% of a force call).
CFLAGS = ("-O3", "-fPIC", "-shared", "-fno-math-errno", "-fno-semantic-interposition")


def casadi_dir() -> Path:
    """Folder of the installed casadi package (headers and static daqp)."""
    return Path(ca.__file__).resolve().parent


def cache_dir() -> Path:
    """Where compiled libraries are kept (``$LFH_CACHE`` overrides)."""
    return Path(os.environ.get("LFH_CACHE", Path.home() / ".cache" / "lfh_casadi"))


def find_compiler() -> str:
    """Path of the system C compiler (``$CC``, ``cc``, ``gcc`` or ``clang``).

    Raises
    ------
    CompilerUnavailable
        If none is on the PATH.
    """
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)  # type: ignore[return-value]
    raise CompilerUnavailable(
        "no C compiler found (tried $CC, cc, gcc, clang); install gcc or set CC"
    )


def link_args() -> list[str]:
    """Include and link arguments for code that uses the daqp plugin."""
    cdir = casadi_dir()
    return [f"-I{cdir / 'include'}", str(cdir / "libdaqpstat.a"), "-lm"]


def generate_c(functions: list[ca.Function], path: Path, with_header: bool = True) -> Path:
    """Write the C code of ``functions`` to ``path`` (and ``.h`` beside it).

    The QP wrappers are patched so that a QP the solver reports as failed
    does not abort the Function (:func:`lfh_casadi.qp.patches.keep_qp_failures`).

    Raises
    ------
    CodegenError
        If CasADi's QP wrappers do not look as that patch expects.
    """
    path = Path(path)
    gen = ca.CodeGenerator(path.name, {"with_header": with_header})
    for fn in functions:
        gen.add(fn)
    gen.generate(str(path.parent) + os.sep)
    path.write_text(patches.keep_qp_failures(path.read_text()))
    return path


def build_library(functions: list[ca.Function], out_dir: Path, stem: str) -> Path:
    """Generate and compile ``functions`` into ``out_dir/lib{stem}.so``.

    Raises
    ------
    CompilerUnavailable
        If there is no compiler or the build fails.
    CodegenError
        If CasADi's generated C cannot be patched.
    """
    find_compiler()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    src = generate_c(functions, out_dir / f"{stem}.c")
    return compile_library([src], out_dir / f"lib{stem}.so")


def compile_library(sources: Sequence[Path], lib: Path, extra_args: Sequence[str] = (),
                    link: Sequence[str] | None = None) -> Path:
    """Compile C ``sources`` into the shared library ``lib`` with :data:`CFLAGS`.

    ``extra_args`` go after the sources (include dirs, linker options);
    ``link`` replaces :func:`link_args` (e.g. a local copy of daqp).  The
    library is written to a temporary name and renamed, so a concurrent
    reader sees the old or the new file.

    Raises
    ------
    CompilerUnavailable
        If there is no compiler or the build fails.
    """
    cc = find_compiler()
    lib = Path(lib)
    tmp = lib.with_name(f".{lib.name}.{os.getpid()}")
    cmd = [cc, *CFLAGS, *map(str, sources), "-o", str(tmp), *extra_args,
           *(link_args() if link is None else link)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        names = ", ".join(Path(s).name for s in sources)
        raise CompilerUnavailable(f"compiling {names} failed:\n{proc.stderr.strip()[:2000]}")
    os.replace(tmp, lib)
    return lib


def _key(functions: list[ca.Function]) -> str:
    h = hashlib.sha256()
    h.update(ca.__version__.encode())
    h.update(" ".join(CFLAGS).encode())
    h.update(patches.source_key().encode())
    for fn in functions:
        h.update(fn.serialize().encode())
    return h.hexdigest()[:16]


@functools.lru_cache(maxsize=None)
def _warn_once(reason: str) -> None:
    log.warning("using the interpreted CasADi function (slower): %s", reason)


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` compiled to C and loaded with ``casadi.external`` (cached on disk).

    Falls back to ``fn`` itself, with one warning, when no compiler works,
    when CasADi's C cannot be patched (:class:`~lfh_casadi.qp.patches.CodegenError`)
    or when ``LFH_NO_COMPILE=1``.
    """
    if os.environ.get("LFH_NO_COMPILE") == "1":
        _warn_once("LFH_NO_COMPILE=1")
        return fn
    return _compiled(fn.name(), fn.serialize())


@functools.lru_cache(maxsize=None)
def _compiled(name: str, serialized: str) -> ca.Function:
    fn = ca.Function.deserialize(serialized)
    key = _key([fn])
    out = cache_dir() / f"{name}-{key}"
    lib = out / f"lib{name}.so"
    try:
        if not lib.exists():
            parent = cache_dir().parent
            with tempfile.TemporaryDirectory(dir=parent if parent.exists() else None) as tmpd:
                built = build_library([fn], Path(tmpd), name)
                out.mkdir(parents=True, exist_ok=True)
                shutil.copy2(built, out / f".{lib.name}.{os.getpid()}")
                os.replace(out / f".{lib.name}.{os.getpid()}", lib)
        return ca.external(name, str(lib))
    except (CompilerUnavailable, patches.CodegenError, OSError, RuntimeError) as exc:
        _warn_once(str(exc).splitlines()[0])
        return fn
