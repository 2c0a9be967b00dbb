"""Fixtures shared by the whole suite; the hypothesis profile ``lfh`` (derandomized, no deadline).

The builders behind them live in :mod:`tests.support.problems`.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import settings

from tests.support.problems import tiny_arrays

settings.register_profile("lfh", derandomize=True, deadline=None, print_blob=True)
settings.load_profile("lfh")


@pytest.fixture(scope="session")
def small_session():
    """A seeded synthetic annotated session (3-D, 300 samples) and its hidden theta*."""
    from lfh_casadi.scripted import synthetic

    return synthetic.make_session(300, seed=3)


@pytest.fixture
def arrays() -> dict[str, np.ndarray]:
    """A fresh :func:`tiny_arrays` dict (tests may modify it)."""
    return tiny_arrays()
