"""The gains of a haptic loop on the bus: the table, its hot reload and the blinded A/B sets.

Shared by the two places the haptic loop runs: the remote loop
(:class:`bridge.nodes.haptic.HapticLoop`, ``lfh run haptic``) and the
loop in the device process (:class:`bridge.nodes.servo_loop.ServoLoop`).

Gains hot reload: a ``Gains`` message, or a change of ``gains_file`` (a
``gains-*.toml`` from ``lfh fit``, polled twice a second by the owner's
thread through :meth:`LoopGains.poll`), replaces the gains of the groups it
names; an update naming an unknown group is rejected whole
(:class:`lfh_casadi.loop.gains.GainsTable`). With ``gains_ramp_s > 0`` the
new gains are reached by a linear ramp over that time (the table's ramp,
and the C servo's, which follow the same rule).

Blinded A/B: with ``gains_a_file`` and ``gains_b_file`` set, the loop holds
two gain sets (each the nominal gains overlaid with its file, read at
start) and flies ``ab_start`` first. A ``Gains`` message whose source is
``switch:A``, ``switch:B`` or ``switch:toggle`` (its groups and gains are
ignored) ramps to that set; the label is in the samples' gains source only
(``ab:A``, ``ab:B``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bridge import messages as M
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.gains import GainsTable, UnknownGroups

log = logging.getLogger(__name__)

#: the labels of the blinded sets
AB_LABELS = ("A", "B")
#: source prefix of a switch request (a Gains message whose groups are ignored)
SWITCH_PREFIX = "switch:"
#: source prefix of the gains of a blinded set in the samples
AB_PREFIX = "ab:"


class LoopGains:
    """A loop's gains table with its hot reload and blinded A/B sets (see the module docstring).

    Parameters
    ----------
    gains
        Nominal gains per group (index order = group index of the rows).
    settings
        The loop's settings (:class:`bridge.nodes.haptic.HapticSettings`:
        ``default_gains``, ``gains_file``, ``gains_ramp_s``,
        ``gains_a_file``, ``gains_b_file``, ``ab_start``).
    lock
        The owner's lock: held around every change of the table.
    fault, count
        The owner's fault counter (``fault(counter, message)``) and event
        counter (``count(counter)``).
    on_change
        Called (under ``lock``) after every accepted update with the table
        and the ramp time, e.g. to hand the new gains to a C servo.
    name
        The owner's name, for the log.

    Raises
    ------
    ValidationError
        If an A/B gains file cannot be read or names groups the loop does not have.
    """

    def __init__(self, gains: M.Gains, settings: Any, lock: threading.Lock,
                 fault: Callable[[str, str], None], count: Callable[[str], None],
                 on_change: Callable[[GainsTable, float], None] | None = None,
                 name: str = "haptic") -> None:
        self.settings = settings
        self._lock = lock
        self._fault, self._count, self._on_change = fault, count, on_change
        self.name = name
        #: the table (the owner holds ``lock`` around its use)
        self.table = table = GainsTable(gains.group_names, gains.k1, gains.k2,
                                        gains.source or "nominal", settings.default_gains)
        #: the blinded sets ``{label: {group: (k1, k2)}}`` (empty: no A/B)
        self.ab_sets: dict[str, dict[str, tuple[float, float]]] = {}
        #: the blinded set flown (None: none)
        self.ab: str | None = None
        if settings.gains_a_file is not None:
            self.ab_sets = {x: self._load_set(x, getattr(settings, f"gains_{x.lower()}_file"))
                            for x in AB_LABELS}
            table.update(self.ab_sets[settings.ab_start], AB_PREFIX + settings.ab_start)
            self.ab = settings.ab_start
            gains = M.Gains(tuple(table.names), table.k1.copy(), table.k2.copy(), table.source,
                            time.time_ns())
        self._msg = gains
        #: the table version :attr:`message` was built for
        self.version = table.version
        self._file_mtime: float | None = None
        self._next_poll = 0.0

    def _load_set(self, label: str, path: str) -> dict[str, tuple[float, float]]:
        """Set ``label``: the nominal gains overlaid with the groups of its file."""
        from lfh_casadi.session.files import load_gains

        where = f"haptic.gains_{label.lower()}_file"
        try:
            named = load_gains(Path(path))
        except OSError as exc:
            raise ValidationError(where, f"cannot read {path}: {exc}") from exc
        except ValidationError as exc:
            raise ValidationError(where, f"{path}: {exc}") from exc
        table = self.table
        unknown = sorted(set(named) - set(table.names))
        if unknown:
            raise ValidationError(where, f"{path} names groups {unknown} the loop does not "
                                         f"have ({table.names}); use gains fitted for this world")
        return {**table.as_dict(), **named}

    # ------------------------------------------------------------- updates

    def on_message(self, msg: M.Gains) -> None:
        """Apply a received ``Gains`` message (a switch request or gains)."""
        if msg.source.startswith(SWITCH_PREFIX):
            self.switch(msg.source[len(SWITCH_PREFIX):])
        else:
            self.apply(msg.as_dict(), msg.source or "message")

    def _changed(self) -> None:
        self.rebuild()
        if self._on_change is not None:
            self._on_change(self.table, self.settings.gains_ramp_s)

    def switch(self, target: str) -> bool:
        """Ramp to the blinded set ``target`` (``"A"``, ``"B"``, ``"toggle"``); whether it did.

        A request without A/B sets, for another label, or for the set
        already flown is counted (``gains/switch_rejected``,
        ``gains/switch_same``) and changes nothing.
        """
        if not self.ab_sets or target not in (*AB_LABELS, "toggle"):
            why = ("no A/B sets: set gains_a_file and gains_b_file in [haptic]"
                   if not self.ab_sets else f"expected switch:A, switch:B or switch:toggle, "
                                            f"got switch:{target}")
            self._fault("gains/switch_rejected", why)
            return False
        with self._lock:
            current = self.ab
            if target == "toggle":
                target = "B" if current == "A" else "A"
            if target == current:
                self._count("gains/switch_same")
                return False
            self.table.update(self.ab_sets[target], AB_PREFIX + target,
                              self.settings.gains_ramp_s)
            self.ab = target
            self._changed()
        self._count("gains/switched")  # the label goes to the samples only
        return True

    def apply(self, gains: dict[str, tuple[float, float]], source: str) -> bool:
        """Ramp to ``gains`` for the groups they name; whether they were accepted."""
        bad = {n: k for n, k in gains.items()
               if not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in k)}
        if bad:
            self._fault("gains/rejected", f"from {source}: gains must be finite and > 0, "
                                          f"got {bad}")
            return False
        with self._lock:
            try:
                self.table.update(gains, source, self.settings.gains_ramp_s)
            except UnknownGroups as exc:
                self._fault("gains/rejected", f"from {source}: unknown groups {exc.unknown}; "
                                              f"the loop has {exc.known}")
                return False
            except ValidationError as exc:
                self._fault("gains/rejected", f"from {source}: {exc}")
                return False
            self.ab = None  # explicit gains: no blinded set is flown
            self._changed()
        self._count("gains/applied")
        log.info("%s: gains from %s applied: %s", self.name, source, gains)
        return True

    def rebuild(self, ramp_tick: bool = False) -> None:
        """Make the gains message of the table (after a change of it; call under ``lock``).

        On a ramp tick (``ramp_tick`` and the table still ramping) the
        message keeps the stamp of the update that started the ramp.
        """
        t = self.table
        if ramp_tick and t.ramping:
            # every tick of a ramp: the gains are convex combinations of checked ones, so
            # the message is built without re-checking them (about 35 us a tick otherwise)
            msg = object.__new__(M.Gains)
            for name, value in (("group_names", tuple(t.names)), ("k1", t.k1.copy()),
                                ("k2", t.k2.copy()), ("source", t.source),
                                ("stamp_ns", self._msg.stamp_ns)):
                object.__setattr__(msg, name, value)
            self._msg = msg
        else:
            self._msg = M.Gains(tuple(t.names), t.k1.copy(), t.k2.copy(), t.source,
                                time.time_ns())
        self.version = t.version

    @property
    def message(self) -> M.Gains:
        """The gains message of the table as last rebuilt (the gains in use)."""
        return self._msg

    @property
    def shown_source(self) -> str:
        """The table's source for a status message (``blinded`` while an A/B set flies)."""
        source = self.table.source
        return "blinded" if source.startswith(AB_PREFIX) else source

    # ------------------------------------------------------------- the gains file

    def poll(self, now: float, force: bool = False) -> None:
        """Re-read ``gains_file`` if it changed (at most twice a second unless ``force``)."""
        if not self.settings.gains_file or (not force and now < self._next_poll):
            return
        self._next_poll = now + 0.5
        from lfh_casadi.session.files import load_gains

        path = Path(self.settings.gains_file)
        try:
            mtime = path.stat().st_mtime_ns
        except OSError:
            if force:
                self._fault("gains/file_missing", f"{path} does not exist (yet)")
            return
        if mtime == self._file_mtime:
            return
        self._file_mtime = mtime
        try:
            gains = load_gains(path)
        except ValidationError as exc:
            self._fault("gains/rejected", f"{exc}")
            return
        self.apply(gains, f"file:{path.name}")
