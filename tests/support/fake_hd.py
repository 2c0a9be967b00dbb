"""The stand-in HD library (``peers/fake_hd.c``), compiled for a test with the system C compiler."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from tests.support import REPO_ROOT

FAKE_HD_C = REPO_ROOT / "tests" / "support" / "peers" / "fake_hd.c"


def build_fake_hd(folder: Path) -> Path:
    """Compile ``fake_hd.c`` into ``folder/libfakehd.so`` (a fresh dir: fresh global state).

    Skips the test when no C compiler is found.
    """
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    out = folder / "libfakehd.so"
    subprocess.run([cc, "-shared", "-fPIC", "-O2", "-pthread", "-o", str(out), str(FAKE_HD_C),
                    "-lm"], check=True, capture_output=True, timeout=60)
    return out
