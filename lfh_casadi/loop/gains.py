r"""The loop's gains table: CBF gains ``(k1, k2)`` per group, hot-reloaded.

A constraint row of group index ``s`` takes ``(k1[s], k2[s])``. Two ways
the table changes while the loop runs:

* an **update** (a gains message, a ``gains-*.toml`` from ``lfh fit``)
  replaces the gains of the groups it names; one naming a group the table
  does not have is rejected whole (:class:`UnknownGroups`), so a fit for
  another world never half-applies;
* a row whose group index is past the table's end gets the **default
  gains**: :meth:`GainsTable.ensure` appends ``group_<i>`` entries.

Every change bumps :attr:`GainsTable.version`, which is how the loop knows
to repack its rows.

Ramped updates
--------------
An update given ``ramp_s > 0`` does not jump: the table's gains go
linearly from the values they had when the update came (mid-ramp values
if another ramp was running) to the new ones,

.. math::

    k(t) = k_0 + a\,(k_1 - k_0),\qquad a = \min(1, (t - t_0) / T_{ramp}),

where ``t_0`` is the time of the first :meth:`GainsTable.advance` after the
update (the loop's tick time: this package reads no clock). The CBF rows
are affine in ``(k1, k2)``, so the QP's solution, and the force, are
continuous in the gains, hence in time: a switch has no force step. The
last ramp tick sets the new gains exactly (``a = 1``: a copy, not a sum).
During a ramp every :meth:`~GainsTable.advance` bumps the version (the
loop repacks its rows each tick; outside a ramp nothing changes) and
:attr:`~GainsTable.source` reads ``"<new source> (ramping)"``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from lfh_casadi.errors import ValidationError


class UnknownGroups(ValidationError):
    """A gains update names groups the table does not have (nothing was applied).

    Attributes
    ----------
    unknown
        The names it does not know, sorted.
    known
        The table's group names.
    """

    def __init__(self, unknown: list[str], known: list[str]) -> None:
        self.unknown = unknown
        self.known = known
        super().__init__("gains", f"unknown groups {unknown}; the loop has {known}")


class GainsTable:
    """Per-group gains by group index (see the module docstring).

    Parameters
    ----------
    names
        Group names; index ``s`` is the group index of the rows.
    k1, k2
        Gains per group, same length as ``names``.
    source
        Where the gains came from (``"nominal"``, ``"file:gains-grouped.toml"``).
    default
        ``(k1, k2)`` of groups past the end of ``names``.
    """

    def __init__(self, names: Sequence[str], k1: Sequence[float] | np.ndarray,
                 k2: Sequence[float] | np.ndarray, source: str = "nominal",
                 default: tuple[float, float] = (1.0, 2.0)) -> None:
        self.names: list[str] = list(names)
        self.k1 = np.array(k1, dtype=float)
        self.k2 = np.array(k2, dtype=float)
        if self.k1.shape != (len(self.names),) or self.k2.shape != (len(self.names),):
            raise ValidationError("gains", f"expected k1, k2 of length {len(self.names)} "
                                           f"(one per group), got {self.k1.shape}, "
                                           f"{self.k2.shape}")
        self.source = source
        self.default = (float(default[0]), float(default[1]))
        #: bumped by every change of names or gains
        self.version = 0
        #: the running ramp: [k1 at start, k2 at start, k1 target, k2 target, t0 or None,
        #: ramp_s, source at the end]; None outside a ramp
        self._ramp: list | None = None

    def __len__(self) -> int:
        """Return the number of groups."""
        return len(self.names)

    @property
    def ramping(self) -> bool:
        """Whether a ramped update is still running (see :meth:`advance`)."""
        return self._ramp is not None

    def target(self) -> dict[str, tuple[float, float]]:
        """Return ``{name: (k1, k2)}`` the table holds once the running ramp ends."""
        r = self._ramp
        if r is None:
            return self.as_dict()
        return {n: (float(a), float(b)) for n, a, b in zip(self.names, r[2], r[3], strict=True)}

    def update(self, gains: Mapping[str, tuple[float, float]], source: str,
               ramp_s: float = 0.0) -> None:
        """Replace the gains of the groups named in ``gains``, all or none.

        Parameters
        ----------
        gains
            ``{name: (k1, k2)}`` of the groups to change.
        source
            Where they came from (the table's :attr:`source` once applied).
        ramp_s
            0: at once; > 0: ramp to them over ``ramp_s`` seconds of the
            times given to :meth:`advance` (see the module docstring).

        Raises
        ------
        UnknownGroups
            If a name is not in the table; then nothing changes.
        ValidationError
            If ``ramp_s`` is negative or not finite (the gains themselves are
            the caller's to check: a bad gain makes the solver fail safe).
        """
        unknown = sorted(set(gains) - set(self.names))
        if unknown:
            raise UnknownGroups(unknown, list(self.names))
        ramp_s = float(ramp_s)
        if not (ramp_s >= 0.0 and np.isfinite(ramp_s)):
            raise ValidationError("gains_ramp_s", f"expected a time >= 0 s, got {ramp_s!r}")
        new = {n: (float(k1), float(k2)) for n, (k1, k2) in gains.items()}
        r = self._ramp
        k1_t = self.k1.copy() if r is None else r[2].copy()
        k2_t = self.k2.copy() if r is None else r[3].copy()
        for name, (k1, k2) in new.items():
            i = self.names.index(name)
            k1_t[i], k2_t[i] = k1, k2
        if ramp_s == 0.0:
            self.k1, self.k2 = k1_t, k2_t
            self.source = source
            self._ramp = None
        else:  # from where the gains are now (mid-ramp values too): no step
            self._ramp = [self.k1.copy(), self.k2.copy(), k1_t, k2_t, None, ramp_s, source]
            self.source = f"{source} (ramping)"
        self.version += 1

    def advance(self, now: float) -> bool:
        """Move a running ramp to time ``now``; whether the gains changed.

        The first call after a ramped :meth:`update` starts the ramp at
        ``now``; the call with ``now >= t0 + ramp_s`` sets the new gains
        exactly and ends it. Outside a ramp: nothing (``False``).
        """
        r = self._ramp
        if r is None:
            return False
        if r[4] is None:
            r[4] = now
        a = (now - r[4]) / r[5]
        if a >= 1.0:
            self.k1, self.k2 = r[2].copy(), r[3].copy()
            self.source = r[6]
            self._ramp = None
        else:
            a = max(a, 0.0)
            self.k1 = r[0] + a * (r[2] - r[0])
            self.k2 = r[1] + a * (r[3] - r[1])
        self.version += 1
        return True

    def ensure(self, top: int) -> list[str]:
        """Give groups ``len(self) .. top`` the default gains; the names added."""
        added = []
        while len(self.names) <= top:
            name = f"group_{len(self.names)}"
            self.names.append(name)
            self.k1 = np.append(self.k1, self.default[0])
            self.k2 = np.append(self.k2, self.default[1])
            r = self._ramp
            if r is not None:  # a new group holds the default gains through the ramp
                for j in range(4):
                    r[j] = np.append(r[j], self.default[j % 2])
            added.append(name)
        if added:
            self.version += 1
        return added

    def row_gains(self, group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(k1, k2)`` of each row from its group index (all below ``len(self)``)."""
        return self.k1[group], self.k2[group]

    def as_dict(self) -> dict[str, tuple[float, float]]:
        """Return ``{name: (k1, k2)}``."""
        return {n: (float(a), float(b)) for n, a, b in zip(self.names, self.k1, self.k2,
                                                            strict=True)}
