r"""The preference GP: sparse force-scale edits to a scale at every sample.

``rho(t)`` has prior mean 1 and the RBF kernel
:math:`k(a, b) = \exp(-(a-b)^2 / (2 r^2))` (unit signal variance); the edits
``(t_i, rho_i)`` are observed with noise variance ``noise``.  The posterior
mean ``rho_hat`` and variance ``sigma2`` at the query times follow the usual
conditioning formulas, solved with a Cholesky factor (the noise, floored at
1e-10, keeps it positive definite even for repeated edit times).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from lfh_casadi.session.model import Annotations

#: least observation noise variance: keeps ``K + noise I`` positive definite
#: even for repeated edit times
NOISE_FLOOR = 1e-10


def rbf(a: np.ndarray, b: np.ndarray, length_scale: float) -> np.ndarray:
    """RBF kernel matrix between the times ``a`` (n,) and ``b`` (m,)."""
    diff = np.asarray(a, dtype=float)[:, None] - np.asarray(b, dtype=float)[None, :]
    return np.exp(-0.5 * (diff / length_scale) ** 2)


def gram(t: np.ndarray, length_scale: float, noise: float) -> np.ndarray:
    """Return ``K + noise I`` of the edit times ``t`` (m,), noise floored at :data:`NOISE_FLOOR`."""
    kxx = rbf(t, t, length_scale)
    kxx[np.diag_indices_from(kxx)] += max(noise, NOISE_FLOOR)
    return kxx


def posterior(annotations: Annotations | None, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean and variance of ``rho`` at the times ``t``.

    With no edits the prior is returned: mean 1, variance 1.

    Returns
    -------
    rho_hat, sigma2
        (n,) arrays; ``sigma2`` is clipped at 0 from below.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    if annotations is None or annotations.m == 0:
        return np.ones_like(t), np.ones_like(t)
    r = annotations.length_scale
    chol = scipy.linalg.cho_factor(gram(annotations.t, r, annotations.noise), lower=True)
    alpha = scipy.linalg.cho_solve(chol, annotations.rho - 1.0)
    ksx = rbf(t, annotations.t, r)
    mean = 1.0 + ksx @ alpha
    v = scipy.linalg.solve_triangular(chol[0], ksx.T, lower=True)
    var = np.clip(1.0 - np.sum(v * v, axis=0), 0.0, None)
    return mean, var
