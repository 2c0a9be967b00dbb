"""The project's own types (ROS 2 package ``lfh_msgs``): rows, gains, sample, replay, status.

Their ``.msg`` files ship in ``bridge/msg/lfh_msgs/msg``. Use them through
:mod:`bridge.messages` (which encodes and decodes them).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from bridge.keys import NAME_RE
from bridge.messages.base import (
    _INT32_MAX,
    _UINT32,
    _UINT64,
    _from_header,
    _header,
    _int,
    _stamp,
    _str,
    _t,
    _vec,
)
from lfh_casadi.checks import finite_number
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError


@dataclass(frozen=True, eq=False)
class ConstraintArray:
    """CBF constraint rows at one instant (``constraints``).

    Attributes
    ----------
    constraints
        The rows (``h, grad, hess, group``); all entries finite.
    stamp_ns
        Time the rows hold for [ns].
    frame_id
        Frame of the positions the rows are differentiated in.
    """

    ros_type: ClassVar[str] = "lfh_msgs/msg/ConstraintArray"

    constraints: ConstraintSet
    stamp_ns: int = 0
    frame_id: str = "world"

    def __post_init__(self) -> None:
        c = self.constraints
        if not isinstance(c, ConstraintSet):
            raise ValidationError("constraints", f"expected a ConstraintSet, got {type(c)}")
        for name in ("h", "grad", "hess"):
            if not np.isfinite(getattr(c, name)).all():
                raise ValidationError(name, "expected finite constraint rows")
        if c.m and c.group.max() > _INT32_MAX:
            raise ValidationError("group", f"expected group indices <= {_INT32_MAX}")
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        _str("frame_id", self.frame_id)

    @property
    def dim(self) -> int:
        """Spatial dimension ``d``."""
        return self.constraints.d

    def _to_ros(self) -> Any:
        c = self.constraints
        return _t(self.ros_type)(
            header=_header(self.stamp_ns, self.frame_id), dim=c.d, h=c.h,
            grad=c.grad.reshape(-1), hess=c.hess.reshape(-1), group=c.group.astype(np.int32))

    @classmethod
    def _from_ros(cls, m: Any) -> ConstraintArray:
        stamp_ns, frame_id = _from_header(m.header)
        return cls._from_wire(stamp_ns, frame_id, int(m.dim), m.h, m.grad, m.hess, m.group)

    @classmethod
    def _from_wire(cls, stamp_ns: int, frame_id: str, d: int, h: np.ndarray,
                   grad: np.ndarray, hess: np.ndarray, group: np.ndarray) -> ConstraintArray:
        """From the wire's flat arrays (sizes checked against ``dim`` here)."""
        n = len(h)
        if d not in (2, 3):
            raise ValidationError("dim", f"expected 2 or 3, got {d}")
        for name, arr, size in (("grad", grad, n * d), ("hess", hess, n * d * d),
                                ("group", group, n)):
            if len(arr) != size:
                raise ValidationError(name, f"expected {size} entries for {n} rows in {d} "
                                            f"dimensions, got {len(arr)}")
        rows = ConstraintSet(h, grad.reshape(n, d), hess.reshape(n, d, d),
                             group.astype(np.int64))
        return cls(rows, stamp_ns, frame_id)

    @classmethod
    def _from_checked(cls, stamp_ns: int, frame_id: str, d: int, h: np.ndarray,
                      grad: np.ndarray, hess: np.ndarray, group: np.ndarray) -> ConstraintArray:
        """:meth:`_from_wire` for the fast reader's float64 / int32 arrays, checked once.

        Builds the same values; anything :meth:`_from_wire` would refuse goes to it.
        """
        n = len(h)
        if (d not in (2, 3) or len(grad) != n * d or len(hess) != n * d * d
                or len(group) != n or not (np.isfinite(h).all() and np.isfinite(grad).all()
                                           and np.isfinite(hess).all())
                or (n and group.min() < 0)):
            return cls._from_wire(stamp_ns, frame_id, d, h, grad, hess, group)
        rows = object.__new__(ConstraintSet)
        for name, value in (("h", h), ("grad", grad.reshape(n, d)),
                            ("hess", hess.reshape(n, d, d)), ("group", group.astype(np.int64))):
            object.__setattr__(rows, name, value)
        msg = object.__new__(cls)
        object.__setattr__(msg, "constraints", rows)
        object.__setattr__(msg, "stamp_ns", stamp_ns)
        object.__setattr__(msg, "frame_id", frame_id)
        return msg


@dataclass(frozen=True, eq=False)
class Gains:
    """CBF gains per constraint group (``gains``).

    Attributes
    ----------
    group_names
        Name of each group; group index ``g`` is ``group_names[g]``.
    k1
        (G,) clearance gains [1/s^2], finite and > 0.
    k2
        (G,) approach-rate gains [1/s], finite and > 0.
    source
        Where the gains come from (``"nominal"``, ``"fit:<run>"``).
    stamp_ns
        Time the gains were made [ns].
    """

    ros_type: ClassVar[str] = "lfh_msgs/msg/Gains"

    group_names: tuple[str, ...]
    k1: np.ndarray
    k2: np.ndarray
    source: str = ""
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.group_names, str):
            raise ValidationError("group_names", "expected a sequence of names, got one string")
        names = tuple(_str("group_names", n) for n in self.group_names)
        if not names:
            raise ValidationError("group_names", "expected at least one group")
        if any(not n for n in names) or len(set(names)) != len(names):
            raise ValidationError("group_names", f"expected unique non-empty names, got {names}")
        for name in ("k1", "k2"):
            k = _vec(name, getattr(self, name), len(names))
            if (k <= 0).any():
                raise ValidationError(name, f"expected gains > 0, got {k}")
            object.__setattr__(self, name, k)
        object.__setattr__(self, "group_names", names)
        _str("source", self.source)
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))

    def as_dict(self) -> dict[str, tuple[float, float]]:
        """``{group name: (k1, k2)}``."""
        rows = zip(self.group_names, self.k1, self.k2, strict=True)
        return {n: (float(a), float(b)) for n, a, b in rows}

    def _to_ros(self) -> Any:
        return _t(self.ros_type)(header=_header(self.stamp_ns, ""),
                                 group_names=list(self.group_names), k1=self.k1, k2=self.k2,
                                 source=self.source)

    @classmethod
    def _from_ros(cls, m: Any) -> Gains:
        stamp_ns, _ = _from_header(m.header)
        return cls(tuple(m.group_names), m.k1, m.k2, m.source, stamp_ns)


def _known(value: float) -> float | None:
    """Return a wire float that means "unknown" when NaN: None then."""
    v = float(value)
    return None if math.isnan(v) else v


@dataclass(frozen=True, eq=False)
class Sample:
    """One haptic-loop step with every QP input (``sample``).

    The QP inputs are recorded as the loop saw them, so ``x_p``, ``x_v``,
    ``x_vd`` and ``u_ref`` may hold non-finite values (the loop then reports
    ``BAD_INPUT``); the output ``force_n`` and the scalars must be finite.

    Attributes
    ----------
    stamp_ns
        Sample time [ns].
    t
        Loop time [s] since the loop started.
    x_p, x_v
        (d,) position [m] and velocity [m/s], ``d`` in {2, 3}.
    x_vd
        (d,) operator's commanded velocity [m/s].
    u_ref
        (d,) reference acceleration ``(x_vd - x_v) / dt_ref`` [m/s^2].
    constraints
        The rows the QP used (their own stamp says when they were computed).
    gains
        The gains the QP used; every row's group indexes them.
    k_f
        Force gain [N/(m/s^2)], >= 0.
    dt_ref
        Reference time constant [s], > 0.
    force_n
        (d,) haptic force [N].
    status
        QP status bits (``lfh_casadi.qp.status.Status``; ``STATUS_*`` in Sample.msg).
    seq
        Step counter of the loop.
    frame_id
        Frame of the vectors.
    f_max
        Force limit ``|F| <= f_max`` [N] of the loop (> 0), or None: unknown
        (NaN on the wire; a sample recorded before the field existed).
    """

    ros_type: ClassVar[str] = "lfh_msgs/msg/Sample"

    stamp_ns: int
    t: float
    x_p: np.ndarray
    x_v: np.ndarray
    x_vd: np.ndarray
    u_ref: np.ndarray
    constraints: ConstraintArray
    gains: Gains
    k_f: float
    dt_ref: float
    force_n: np.ndarray
    status: int = 0
    seq: int = 0
    frame_id: str = "world"
    f_max: float | None = None

    def __post_init__(self) -> None:
        x_p = _vec("x_p", self.x_p, (2, 3), finite=False)
        d = x_p.shape[0]
        object.__setattr__(self, "x_p", x_p)
        for name in ("x_v", "x_vd", "u_ref"):
            object.__setattr__(self, name, _vec(name, getattr(self, name), d, finite=False))
        object.__setattr__(self, "force_n", _vec("force_n", self.force_n, d))
        if not isinstance(self.constraints, ConstraintArray):
            raise ValidationError("constraints", f"expected a ConstraintArray, "
                                                 f"got {type(self.constraints)}")
        rows = self.constraints.constraints
        if rows.d != d:
            raise ValidationError("constraints", f"expected rows in {d} dimensions (len(x_p)), "
                                                 f"got {rows.d}")
        if not isinstance(self.gains, Gains):
            raise ValidationError("gains", f"expected a Gains, got {type(self.gains)}")
        if rows.m and rows.group.max() >= len(self.gains.group_names):
            raise ValidationError("group", f"row group {rows.group.max()} has no gains "
                                           f"({len(self.gains.group_names)} groups)")
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        object.__setattr__(self, "t", finite_number("t", self.t))
        object.__setattr__(self, "k_f", finite_number("k_f", self.k_f, lo=0.0))
        object.__setattr__(self, "dt_ref",
                           finite_number("dt_ref", self.dt_ref, lo=0.0, lo_open=True))
        object.__setattr__(self, "status", _int("status", self.status, 0, _UINT32))
        object.__setattr__(self, "seq", _int("seq", self.seq, 0, _UINT64))
        _str("frame_id", self.frame_id)
        if self.f_max is not None:
            object.__setattr__(self, "f_max",
                               finite_number("f_max", self.f_max, lo=0.0, lo_open=True))

    @property
    def dim(self) -> int:
        """Spatial dimension ``d``."""
        return int(self.x_p.shape[0])

    def _to_ros(self) -> Any:
        return _t(self.ros_type)(
            header=_header(self.stamp_ns, self.frame_id), t=self.t, x_p=self.x_p, x_v=self.x_v,
            x_vd=self.x_vd, u_ref=self.u_ref, constraints=self.constraints._to_ros(),
            gains=self.gains._to_ros(), k_f=self.k_f, dt_ref=self.dt_ref, force_n=self.force_n,
            status=self.status, seq=self.seq,
            f_max=math.nan if self.f_max is None else self.f_max)

    @classmethod
    def _from_ros(cls, m: Any) -> Sample:
        stamp_ns, frame_id = _from_header(m.header)
        return cls(stamp_ns, m.t, m.x_p, m.x_v, m.x_vd, m.u_ref,
                   ConstraintArray._from_ros(m.constraints), Gains._from_ros(m.gains),
                   m.k_f, m.dt_ref, m.force_n, int(m.status), int(m.seq), frame_id,
                   _known(getattr(m, "f_max", math.nan)))


@dataclass(frozen=True, eq=False)
class Replay:
    """One sample of an edited force played back by ``lfh annotate --replay`` (``replay``).

    Attributes
    ----------
    t
        The recorded sample time [s] (the session's clock).
    rho_hat
        The editor's scale at ``t`` (the GP mean, as the editor draws it), finite.
    force0_n
        (3,) the recorded force ``F0`` [N] (a 2-D session's padded with z = 0).
    force_n
        (3,) the played force ``rho_hat F0`` [N].
    stamp_ns
        ``round(t * 1e9)``, as on the force key (a listener matches the two).
    frame_id
        Frame of the forces (the device driver's, ``world``).
    """

    ros_type: ClassVar[str] = "lfh_msgs/msg/Replay"

    t: float
    rho_hat: float
    force0_n: np.ndarray
    force_n: np.ndarray
    stamp_ns: int = 0
    frame_id: str = "world"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t", finite_number("t", self.t))
        object.__setattr__(self, "rho_hat", finite_number("rho_hat", self.rho_hat))
        for name in ("force0_n", "force_n"):
            object.__setattr__(self, name, _vec(name, getattr(self, name), 3))
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        _str("frame_id", self.frame_id)

    def _to_ros(self) -> Any:
        return _t(self.ros_type)(header=_header(self.stamp_ns, self.frame_id), t=self.t,
                                 rho_hat=self.rho_hat, force0=np.array(self.force0_n),
                                 force=np.array(self.force_n))

    @classmethod
    def _from_ros(cls, m: Any) -> Replay:
        stamp_ns, frame_id = _from_header(m.header)
        return cls(float(m.t), float(m.rho_hat), m.force0, m.force, stamp_ns, frame_id)


@dataclass(frozen=True, eq=False)
class ClockOffsets:
    """The hosts' clock offsets to a recorder's clock (``clock_offsets``, recordings only).

    Attributes
    ----------
    offsets
        ``{host: (offset_ns, rtt_ns)}``: the host's clock was ``offset_ns``
        ahead of the recorder's (a stamp ``t`` from that host is
        ``t - offset_ns`` on the recording's clock), measured with a round
        trip of ``rtt_ns`` (the offset's error is at most half of it).
    stamp_ns
        The recorder's wall clock at the measurement [ns].
    """

    ros_type: ClassVar[str] = "lfh_msgs/msg/ClockOffsets"

    offsets: dict[str, tuple[int, int]]
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.offsets, dict):
            raise ValidationError("offsets", f"expected {{host: (offset_ns, rtt_ns)}}, "
                                             f"got {type(self.offsets).__name__}")
        clean: dict[str, tuple[int, int]] = {}
        for host, pair in self.offsets.items():
            _str("offsets", host)
            try:
                offset, rtt = (int(v) for v in pair)
            except (TypeError, ValueError):
                raise ValidationError(f"offsets[{host}]", f"expected (offset_ns, rtt_ns) "
                                                          f"integers, got {pair!r}") from None
            if not (-2**63 <= offset < 2**63) or not (0 <= rtt < 2**63):
                raise ValidationError(f"offsets[{host}]", "expected an int64 offset and a "
                                                          f"round trip >= 0, got {pair!r}")
            clean[host] = (offset, rtt)
        object.__setattr__(self, "offsets", clean)
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))

    def _to_ros(self) -> Any:
        hosts = list(self.offsets)
        return _t(self.ros_type)(
            header=_header(self.stamp_ns, ""), hosts=hosts,
            offset_ns=np.array([self.offsets[h][0] for h in hosts], dtype=np.int64),
            rtt_ns=np.array([self.offsets[h][1] for h in hosts], dtype=np.int64))

    @classmethod
    def _from_ros(cls, m: Any) -> ClockOffsets:
        stamp_ns, _ = _from_header(m.header)
        if not (len(m.hosts) == len(m.offset_ns) == len(m.rtt_ns)):
            raise ValidationError("hosts", "hosts, offset_ns and rtt_ns differ in length")
        return cls({str(h): (int(o), int(r)) for h, o, r in zip(m.hosts, m.offset_ns,
                                                                m.rtt_ns, strict=True)},
                   stamp_ns)


#: Watchdog states of :class:`Status` (``WATCHDOG_*`` in Status.msg).
WATCHDOG_OK, WATCHDOG_WARN, WATCHDOG_TRIPPED = 0, 1, 2


@dataclass(frozen=True, eq=False)
class Status:
    """Health of one node (``status/<node>``).

    Attributes
    ----------
    node
        Node name (letters, digits, ``_``, ``-``).
    rates_hz
        Measured loop / topic rates [Hz], finite and >= 0, by name.
    counters
        Fault and drop counters (>= 0), by name.
    watchdog
        ``WATCHDOG_OK``, ``WATCHDOG_WARN`` or ``WATCHDOG_TRIPPED``.
    message
        Human-readable state.
    stamp_ns
        Time of the report [ns].
    """

    ros_type: ClassVar[str] = "lfh_msgs/msg/Status"

    node: str
    rates_hz: Mapping[str, float] = field(default_factory=dict)
    counters: Mapping[str, int] = field(default_factory=dict)
    watchdog: int = WATCHDOG_OK
    message: str = ""
    stamp_ns: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.node, str) or NAME_RE.fullmatch(self.node) is None:
            raise ValidationError("node", f"expected letters, digits, '_' or '-', "
                                          f"got {self.node!r}")
        rates = {_str("rates_hz", k): finite_number(f"rates_hz[{k}]", v, lo=0.0)
                 for k, v in dict(self.rates_hz).items()}
        counters = {_str("counters", k): _int(f"counters[{k}]", v, 0, _UINT64)
                    for k, v in dict(self.counters).items()}
        object.__setattr__(self, "rates_hz", rates)
        object.__setattr__(self, "counters", counters)
        if self.watchdog not in (WATCHDOG_OK, WATCHDOG_WARN, WATCHDOG_TRIPPED):
            raise ValidationError("watchdog", f"expected 0 (ok), 1 (warn) or 2 (tripped), "
                                              f"got {self.watchdog!r}")
        object.__setattr__(self, "watchdog", int(self.watchdog))
        _str("message", self.message)
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))

    def _to_ros(self) -> Any:
        return _t(self.ros_type)(
            header=_header(self.stamp_ns, ""), node=self.node,
            rate_names=list(self.rates_hz), rates_hz=np.array(list(self.rates_hz.values()),
                                                              dtype=np.float64),
            counter_names=list(self.counters),
            counter_values=np.array(list(self.counters.values()), dtype=np.uint64),
            watchdog=self.watchdog, message=self.message)

    @classmethod
    def _from_ros(cls, m: Any) -> Status:
        stamp_ns, _ = _from_header(m.header)
        for names, values in (("rate_names", "rates_hz"), ("counter_names", "counter_values")):
            if len(getattr(m, names)) != len(getattr(m, values)):
                raise ValidationError(values, f"expected one value per name in {names}")
        rates = dict(zip(m.rate_names, (float(x) for x in m.rates_hz), strict=True))
        counters = dict(zip(m.counter_names, (int(x) for x in m.counter_values), strict=True))
        if len(rates) != len(m.rate_names) or len(counters) != len(m.counter_names):
            raise ValidationError("rate_names", "expected unique names")
        return cls(m.node, rates, counters, int(m.watchdog), m.message, stamp_ns)
