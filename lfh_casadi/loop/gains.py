"""The loop's gains table: CBF gains ``(k1, k2)`` per group, hot-reloaded.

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

    def __len__(self) -> int:
        """Return the number of groups."""
        return len(self.names)

    def update(self, gains: Mapping[str, tuple[float, float]], source: str) -> None:
        """Replace the gains of the groups named in ``gains``, all or none.

        Raises
        ------
        UnknownGroups
            If a name is not in the table; then nothing changes.
        """
        unknown = sorted(set(gains) - set(self.names))
        if unknown:
            raise UnknownGroups(unknown, list(self.names))
        for name, (k1, k2) in gains.items():
            i = self.names.index(name)
            self.k1[i], self.k2[i] = float(k1), float(k2)
        self.source = source
        self.version += 1

    def ensure(self, top: int) -> list[str]:
        """Give groups ``len(self) .. top`` the default gains; the names added."""
        added = []
        while len(self.names) <= top:
            name = f"group_{len(self.names)}"
            self.names.append(name)
            self.k1 = np.append(self.k1, self.default[0])
            self.k2 = np.append(self.k2, self.default[1])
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
