r"""The haptic servo in C (``lfh_servo.h``) through ctypes: configure, feed, tick, drain.

The servo is the control law of one tick, from the stylus to the force on
the stylus, as C code built into the generated solver's library
(``liblfh_force.so``, :func:`lfh_casadi.qp.backend_c.build_cached`; also in
every ``lfh codegen`` folder). One tick:

.. math::

    x_{vd} = \mathrm{stylus}(p),\quad
    u_{ref} = (x_{vd} - x_v)/\Delta t_{ref},\quad
    h_i(t) = h_i + g_i^T(\hat x_p(t) - x_p(t_r)),

then the ``m_max`` rows of smallest ``h_i(t)``, each with its group's
(ramped) gains, the CBF-QP, ``F = k_f (u_cbf - u_ref)`` with
``|F| <= f_max``, the stale-input ramp and ``F_dev = force_scale M^T F``
(:mod:`lfh_casadi.loop.stylus` gives the stylus rule and ``M``;
:func:`lfh_casadi.loop.law.closest_rows` the cut's rule;
:mod:`lfh_casadi.loop.gains` the gains ramp). ``lfh_servo.h`` documents what
is propagated (``h``, first order, with ``\hat x_p(t)`` extrapolated from the
last state with its velocity) and what is held (``g``, ``H``, groups,
``x_v``).

Threads: one thread calls :meth:`Servo.tick`; the setters
(:meth:`~Servo.set_state`, :meth:`~Servo.set_rows`, :meth:`~Servo.set_gains`,
:meth:`~Servo.configure`) may be called from any thread (the C side hands
each input over by a triple buffer: the tick never waits); one thread at a
time calls :meth:`~Servo.drain`. Every tick leaves one record
(:attr:`Servo.record_dtype`) in a lock-free ring; a full ring drops the
record and counts it (:attr:`Servo.overflows`), it never blocks the tick.

Times are seconds on one clock for the ticks and the stamps (the C servo
thread's is ``CLOCK_MONOTONIC``, which is Python's ``time.monotonic()``);
this module reads no clock.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lfh_casadi.checks import finite_number
from lfh_casadi.constraints.rows import ConstraintSet
from lfh_casadi.errors import ValidationError
from lfh_casadi.loop.gains import GainsTable
from lfh_casadi.loop.law import LawSettings
from lfh_casadi.loop.stylus import StylusMapping
from lfh_casadi.qp.status import BY_VALUE, Status

_PTR = ctypes.c_void_p
_D = ctypes.c_double
#: C API version this module speaks (``LFH_SERVO_API_VERSION``)
API_VERSION = 1
#: ``LFH_BAD_ARGUMENT``: a setter's refusal is ``-BAD_ARGUMENT``
_REFUSED = -int(Status.BAD_ARGUMENT)


@dataclass(frozen=True)
class ServoSettings(LawSettings):
    """Settings of the C servo: the law's (:class:`LawSettings`) and the servo's own.

    The stylus mapping comes separately (:class:`~lfh_casadi.loop.stylus.StylusMapping`).
    """

    #: propagate the rows to each tick with the latest state (False: hold them as given)
    propagate: bool = True
    #: longest extrapolation of a state's position with its velocity [s]
    propagate_max_s: float = 0.1
    #: device force per world force (F_dev = force_scale M^T F)
    force_scale: float = 1.0
    #: limit on |F_dev| [N] (inf: none; the device driver may clamp further)
    device_max_force_n: float = math.inf
    #: records the ring holds (rounded up to a power of two)
    ring_capacity: int = 4096

    def __post_init__(self) -> None:
        """Check every field (those of :class:`LawSettings` first).

        Raises
        ------
        ValidationError
            Naming the first field that is out of range.
        """
        super().__post_init__()
        if not isinstance(self.propagate, bool):
            raise ValidationError("propagate", f"expected True or False, got {self.propagate!r}")
        finite_number("propagate_max_s", self.propagate_max_s, 0.0)
        finite_number("force_scale", self.force_scale, 0.0)
        if not (isinstance(self.device_max_force_n, (int, float)) and self.device_max_force_n > 0):
            raise ValidationError("device_max_force_n", f"expected a force > 0 N (inf: no "
                                                        f"limit), got {self.device_max_force_n!r}")
        if not (isinstance(self.ring_capacity, int) and 1 <= self.ring_capacity <= 1 << 24):
            raise ValidationError("ring_capacity", f"expected an int in [1, 2**24] (records), "
                                                   f"got {self.ring_capacity!r}")


class _CSettings(ctypes.Structure):
    """``lfh_servo_settings`` of ``lfh_servo.h`` (checked against its size)."""

    _fields_ = [("dt_ref", _D), ("k_f", _D), ("f_max", _D), ("stale_s", _D), ("ramp_s", _D),
                ("default_k1", _D), ("default_k2", _D), ("propagate_max_s", _D),
                ("neutral_mm", _D * 3), ("scale_m_s_per_mm", _D), ("dead_band_mm", _D),
                ("max_speed_m_s", _D), ("axis", _D * 9), ("force_scale", _D),
                ("device_max_force_n", _D), ("m_max", ctypes.c_int32),
                ("propagate", ctypes.c_int32)]


#: Fields of one record: name -> (numpy type, shape); see ``lfh_servo_record``
RECORD_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "tick": ("<u8", ()), "rows_id": ("<u8", ()), "gains_id": ("<u8", ()),
    "state_id": ("<u8", ()), "settings_id": ("<u8", ()), "t": ("<f8", ()),
    "stylus_mm": ("<f8", (3,)), "x_vd": ("<f8", (3,)), "x_p": ("<f8", (3,)),
    "x_v": ("<f8", (3,)), "delta_p": ("<f8", (3,)), "u_ref": ("<f8", (3,)),
    "u_cbf": ("<f8", (3,)), "force": ("<f8", (3,)), "force_device": ("<f8", (3,)),
    "scale": ("<f8", ()), "state_stamp": ("<f8", ()), "rows_stamp": ("<f8", ()),
    "tick_ns": ("<f8", ()), "status": ("<i4", ()), "n_rows": ("<i4", ()),
}
#: Fields of one row slot of a record (``lfh_servo_row``)
ROW_FIELDS: dict[str, str] = {"index": "<i4", "group": "<i4", "h": "<f8", "k1": "<f8",
                              "k2": "<f8", "mu": "<f8"}


def c_settings(settings: ServoSettings, mapping: StylusMapping) -> _CSettings:
    """Return the C settings struct of ``settings`` and ``mapping``.

    Raises
    ------
    ValidationError
        If the mapping's ``dim`` is not the settings' ``dim``.
    """
    if mapping.dim != settings.dim:
        raise ValidationError("mapping", f"dim {mapping.dim} differs from the settings' dim "
                                         f"{settings.dim}")
    c = _CSettings()
    for name in ("dt_ref", "k_f", "f_max", "stale_s", "ramp_s", "propagate_max_s",
                 "force_scale", "device_max_force_n"):
        setattr(c, name, float(getattr(settings, name)))
    c.default_k1, c.default_k2 = settings.default_gains
    c.neutral_mm[:] = [float(v) for v in mapping.neutral_mm]
    c.scale_m_s_per_mm = float(mapping.scale_m_s_per_mm)
    c.dead_band_mm = float(mapping.dead_band_mm)
    c.max_speed_m_s = float(mapping.max_speed_m_s)
    c.axis[:] = [float(v) for v in np.asarray(mapping.matrix, dtype=float).ravel()]
    c.m_max = settings.m_max
    c.propagate = int(settings.propagate)
    return c


class Servo:
    """One C servo (``lfh_servo_create``): its inputs, its tick and its ring of records.

    Parameters
    ----------
    settings
        Law and servo settings; ``dim`` and ``m_max`` select the library
        unless ``library`` is given.
    mapping
        The stylus mapping (its ``dim`` must be ``settings.dim``).
    library
        A ``liblfh_force.so`` with the servo (default: the cached build for
        ``(settings.dim, settings.m_max)``, built if needed).

    Raises
    ------
    ValidationError
        If the library does not fit the settings or refuses them (naming the field).
    CompilerUnavailable
        If the library has to be built and no C compiler works.
    """

    def __init__(self, settings: ServoSettings, mapping: StylusMapping, *,
                 library: Path | None = None) -> None:
        if library is None:
            from lfh_casadi.qp import backend_c

            library = backend_c.build_cached(settings.dim, settings.m_max)
        self.library = Path(library)
        lib = ctypes.CDLL(str(self.library))
        if not hasattr(lib, "lfh_servo_api_version"):
            raise ValidationError("library", f"{library} has no servo (lfh_servo.c); rebuild it")
        if lib.lfh_servo_api_version() != API_VERSION:
            raise ValidationError("library", f"{library}: servo C API version "
                                  f"{lib.lfh_servo_api_version()} is not {API_VERSION}; rebuild")
        self._lib = lib
        self._declare(lib)
        if lib.lfh_servo_settings_size() != ctypes.sizeof(_CSettings):
            raise ValidationError("library", f"{library}: lfh_servo_settings has "
                                  f"{lib.lfh_servo_settings_size()} bytes, expected "
                                  f"{ctypes.sizeof(_CSettings)}; rebuild it")
        #: spatial dimension and constraint slots of the library
        self.dim = int(lib.lfh_force_dim())
        self.m_max = int(lib.lfh_force_m_max())
        #: rows one rows set may hold, gain groups one gains set may hold
        self.max_rows = int(lib.lfh_servo_max_rows())
        self.max_groups = 64
        if self.dim != settings.dim or self.m_max < settings.m_max:
            raise ValidationError("library", f"{library} is for dim={self.dim}, m_max={self.m_max};"
                                  f" the settings need dim={settings.dim}, "
                                  f"m_max>={settings.m_max}")
        self.record_dtype = self._record_dtype(lib)
        self.settings, self.mapping = settings, mapping
        cs = c_settings(settings, mapping)
        self._check_c_settings(cs)
        self._sv = lib.lfh_servo_create(ctypes.byref(cs), settings.ring_capacity)
        if not self._sv:
            raise ValidationError("settings", "lfh_servo_create failed (out of memory?)")
        self._handle = ctypes.c_void_p(self._sv)
        self._stylus = np.zeros(3)
        self._force = np.zeros(3)
        self._p_stylus = ctypes.c_void_p(self._stylus.ctypes.data)
        self._p_force = ctypes.c_void_p(self._force.ctypes.data)
        self._rec = np.zeros(1, dtype=self.record_dtype)

    # ------------------------------------------------------------- set-up

    @staticmethod
    def _declare(lib: ctypes.CDLL) -> None:
        ll = ctypes.c_longlong
        sigs: dict[str, tuple[Any, list[Any]]] = {
            "lfh_servo_create": (_PTR, [_PTR, ctypes.c_long]),
            "lfh_servo_destroy": (None, [_PTR]),
            "lfh_servo_settings_error": (ctypes.c_char_p, [_PTR]),
            "lfh_servo_settings_size": (ctypes.c_size_t, []),
            "lfh_servo_record_size": (ctypes.c_size_t, []),
            "lfh_servo_record_field": (ctypes.c_long, [ctypes.c_char_p, _PTR]),
            "lfh_servo_set_state": (ll, [_PTR, _PTR, _PTR, _D]),
            "lfh_servo_set_rows": (ll, [_PTR, ctypes.c_int, _PTR, _PTR, _PTR, _PTR, _D, _PTR]),
            "lfh_servo_set_gains": (ll, [_PTR, ctypes.c_int, _PTR, _PTR, _D]),
            "lfh_servo_set_settings": (ll, [_PTR, _PTR]),
            "lfh_servo_tick": (ctypes.c_int, [_PTR, _D, _PTR, _PTR]),
            "lfh_servo_last_record": (ctypes.c_int, [_PTR, _PTR]),
            "lfh_servo_drain": (ctypes.c_long, [_PTR, _PTR, ctypes.c_long]),
            "lfh_servo_overflows": (ctypes.c_uint64, [_PTR]),
            "lfh_servo_pending": (ctypes.c_long, [_PTR]),
            "lfh_servo_ring_capacity": (ctypes.c_long, [_PTR]),
            "lfh_servo_ticks": (ctypes.c_uint64, [_PTR]),
            "lfh_servo_work": (_PTR, [_PTR]),
            "lfh_force_arena_stats": (ctypes.c_long, [_PTR, _PTR, _PTR]),
        }
        for name, (res, args) in sigs.items():
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = res, args

    def _record_dtype(self, lib: ctypes.CDLL) -> np.dtype:
        size = ctypes.c_long()

        def offset(name: str, nbytes: int) -> int:
            off = lib.lfh_servo_record_field(name.encode(), ctypes.byref(size))
            if off < 0 or size.value != nbytes:
                raise ValidationError("library", f"{self.library}: record field {name!r} at "
                                      f"{off} ({size.value} bytes), expected {nbytes} bytes; "
                                      "rebuild it")
            return int(off)
        row_size = ctypes.c_long()
        lib.lfh_servo_record_field(b"row", ctypes.byref(row_size))
        row = np.dtype({"names": list(ROW_FIELDS), "formats": list(ROW_FIELDS.values()),
                        "offsets": [offset(f"row.{n}", np.dtype(f).itemsize)
                                    for n, f in ROW_FIELDS.items()],
                        "itemsize": int(row_size.value)})
        names, formats, offsets = [], [], []
        for name, (fmt, shape) in RECORD_FIELDS.items():
            dt = np.dtype((fmt, shape))
            names.append(name)
            formats.append(dt)
            offsets.append(offset(name, dt.itemsize))
        names.append("rows")
        formats.append(np.dtype((row, (self.m_max,))))
        offsets.append(offset("rows", row.itemsize * self.m_max))
        return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                         "itemsize": int(lib.lfh_servo_record_size())})

    def _check_c_settings(self, cs: _CSettings) -> None:
        err = self._lib.lfh_servo_settings_error(ctypes.byref(cs))
        if err:
            field, _, msg = err.decode().partition(": ")
            raise ValidationError(field, msg)

    def close(self) -> None:
        """Free the C servo (no other call may be running on it); idempotent."""
        sv, self._sv = getattr(self, "_sv", None), None
        if sv:
            self._lib.lfh_servo_destroy(sv)

    def __del__(self) -> None:
        self.close()

    def __enter__(self) -> Servo:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --------------------------------------------------------------- inputs

    def _ok(self) -> ctypes.c_void_p:
        if not self._sv:
            raise ValidationError("servo", "the servo is closed")
        return self._handle

    @staticmethod
    def _id(ret: int, what: str) -> int:
        if ret == _REFUSED or ret <= 0:
            raise ValidationError(what, "refused by the servo (see lfh_servo.h for what it takes)")
        return int(ret)

    def configure(self, settings: ServoSettings, mapping: StylusMapping | None = None) -> int:
        """Hand new settings (and a new stylus mapping) to the servo; their id.

        ``dim`` must stay; ``m_max`` may change up to the library's slots;
        ``ring_capacity`` is fixed at creation (a new value is ignored).

        Raises
        ------
        ValidationError
            Naming the field the servo refuses.
        """
        mapping = self.mapping if mapping is None else mapping
        if settings.dim != self.dim or settings.m_max > self.m_max:
            raise ValidationError("settings", f"expected dim={self.dim}, m_max<={self.m_max}; got "
                                  f"dim={settings.dim}, m_max={settings.m_max}")
        cs = c_settings(settings, mapping)
        self._check_c_settings(cs)
        out = self._id(self._lib.lfh_servo_set_settings(self._ok(), ctypes.byref(cs)), "settings")
        self.settings, self.mapping = settings, mapping
        return out

    def set_state(self, x_p: Any, x_v: Any, stamp: float) -> int:
        """Hand over the latest state: ``x_p`` [m], ``x_v`` [m/s] at ``stamp`` [s].

        Returns the state's id (as recorded). Non-finite values are taken;
        ticks with them give zero force and ``BAD_INPUT``.
        """
        xp = _vector("x_p", x_p, self.dim)
        xv = _vector("x_v", x_v, self.dim)
        return self._id(self._lib.lfh_servo_set_state(self._ok(), xp.ctypes.data, xv.ctypes.data,
                                                      float(stamp)), "state")

    def set_rows(self, rows: ConstraintSet, stamp: float, x_p: Any = None) -> int:
        """Hand over a constraint rows set that holds for ``stamp`` [s]; its id.

        ``x_p`` is the position the rows were computed at (None: the servo
        estimates it from the states it has seen, see ``lfh_servo.h``).
        Rows past ``m_max`` are cut by the servo (smallest propagated ``h``).

        Raises
        ------
        ValidationError
            If the rows are not of this dimension, too many, or the stamp or ``x_p`` unusable.
        """
        if rows.d != self.dim and rows.m:
            raise ValidationError("rows", f"expected rows of dimension {self.dim}, got {rows.d}")
        if rows.m > self.max_rows:
            raise ValidationError("rows", f"{rows.m} rows; a set holds at most {self.max_rows}")
        stamp = float(stamp)
        if not math.isfinite(stamp):
            raise ValidationError("stamp", f"expected a finite time [s], got {stamp!r}")
        h = np.ascontiguousarray(rows.h, dtype=np.float64)
        g = np.ascontiguousarray(rows.grad, dtype=np.float64)
        H = np.ascontiguousarray(rows.hess, dtype=np.float64)
        grp = np.ascontiguousarray(rows.group, dtype=np.int32)
        xp = None
        if x_p is not None:
            xp = _vector("x_p", x_p, self.dim)
            if not np.isfinite(xp).all():
                raise ValidationError("x_p", f"expected finite numbers, got {xp.tolist()}")
        ret = self._lib.lfh_servo_set_rows(
            self._ok(), rows.m, h.ctypes.data, g.ctypes.data, H.ctypes.data if H.any() else None,
            grp.ctypes.data, stamp, None if xp is None else xp.ctypes.data)
        return self._id(ret, "rows")

    def set_gains(self, k1: Any, k2: Any, ramp_s: float = 0.0) -> int:
        """Hand over the gains of groups ``0..n-1`` (index = a row's group); their id.

        Parameters
        ----------
        k1, k2
            (n,) gains per group, finite and >= 0 (n <= :attr:`max_groups`).
        ramp_s
            0: at once; > 0: a linear ramp from the gains in use to these
            over ``ramp_s`` seconds of tick time.

        Raises
        ------
        ValidationError
            Naming the argument that is not usable.
        """
        a = np.ascontiguousarray(k1, dtype=np.float64).reshape(-1)
        b = np.ascontiguousarray(k2, dtype=np.float64).reshape(-1)
        if a.shape != b.shape or a.size > self.max_groups:
            raise ValidationError("gains", f"expected k1, k2 of one length <= {self.max_groups}, "
                                           f"got {a.size} and {b.size}")
        if not (np.isfinite(a).all() and np.isfinite(b).all() and (a >= 0).all()
                and (b >= 0).all()):
            raise ValidationError("gains", "expected finite gains >= 0")
        ramp_s = float(ramp_s)
        if not (math.isfinite(ramp_s) and ramp_s >= 0.0):
            raise ValidationError("gains_ramp_s", f"expected a time >= 0 s, got {ramp_s!r}")
        return self._id(self._lib.lfh_servo_set_gains(self._ok(), a.size, a.ctypes.data,
                                                      b.ctypes.data, ramp_s), "gains")

    def set_gains_table(self, table: GainsTable, ramp_s: float = 0.0) -> int:
        """Hand over the gains a :class:`GainsTable` holds (its ramp target), by group index."""
        target = table.target()
        k = np.array([target[n] for n in table.names], dtype=float).reshape(-1, 2)
        return self.set_gains(k[:, 0], k[:, 1], ramp_s)

    # ----------------------------------------------------------------- tick

    def tick(self, t: float, stylus_mm: Any) -> tuple[np.ndarray, Status]:
        """Run one tick at time ``t`` [s] with the stylus at ``stylus_mm`` [mm, device frame].

        For callers without a C servo thread (simulators, scripted stylus,
        tests). Returns the force in the device frame [N] (a new array) and
        the status bits.
        """
        try:
            self._stylus[...] = stylus_mm
        except (ValueError, TypeError):
            self._stylus[...] = np.nan
        status = self._lib.lfh_servo_tick(self._ok(), float(t), self._p_stylus, self._p_force)
        return self._force.copy(), BY_VALUE[status & 127]

    def last(self, copy: bool = True) -> np.void:
        """Return the record of the last tick (call from the ticking thread).

        ``copy=False``: a view of the servo's record buffer, valid until the next call.
        """
        if self._lib.lfh_servo_last_record(self._ok(), self._rec.ctypes.data) != 0:
            raise ValidationError("servo", "no tick yet")
        return self._rec[0].copy() if copy else self._rec[0]

    def drain(self, max_records: int | None = None) -> np.ndarray:
        """Take the queued records, oldest first (at most ``max_records``; default all)."""
        n = self.pending if max_records is None else int(max_records)
        out = np.zeros(max(n, 0), dtype=self.record_dtype)
        if n <= 0:
            return out
        got = self._lib.lfh_servo_drain(self._ok(), out.ctypes.data, n)
        return out[:got]

    @property
    def overflows(self) -> int:
        """Records dropped because the ring was full."""
        return int(self._lib.lfh_servo_overflows(self._ok()))

    @property
    def pending(self) -> int:
        """Records queued now."""
        return int(self._lib.lfh_servo_pending(self._ok()))

    @property
    def ring_capacity(self) -> int:
        """Records the ring holds."""
        return int(self._lib.lfh_servo_ring_capacity(self._ok()))

    @property
    def ticks(self) -> int:
        """Ticks run so far."""
        return int(self._lib.lfh_servo_ticks(self._ok()))

    def arena_stats(self) -> tuple[int, int, int]:
        """(heap fallbacks, peak arena bytes of one QP, arena capacity) of the ticks so far.

        Heap fallbacks 0: no tick's QP reached the system allocator.
        """
        peak, cap = ctypes.c_size_t(), ctypes.c_size_t()
        fb = self._lib.lfh_force_arena_stats(self._lib.lfh_servo_work(self._ok()),
                                             ctypes.byref(peak), ctypes.byref(cap))
        return int(fb), int(peak.value), int(cap.value)

    @property
    def handle(self) -> int:
        """Address of the C servo (for C code that ticks it, e.g. a device's servo callback)."""
        return int(self._ok().value or 0)


def _vector(name: str, x: Any, d: int) -> np.ndarray:
    try:
        v = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValidationError(name, f"expected {d} numbers, got {x!r}") from None
    if v.shape != (d,):
        raise ValidationError(name, f"expected {d} numbers, got shape {v.shape}")
    return v
