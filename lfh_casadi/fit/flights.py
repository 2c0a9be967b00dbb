"""Joining several annotated flights into one learning problem.

A joint fit learns one gain set from the edits of several flights.  The
flights are joined into one :class:`~lfh_casadi.session.model.Session`:

* the samples are concatenated; flight ``i``'s times are shifted so that it
  starts :func:`gap` seconds after flight ``i - 1`` ends (the first flight
  keeps its recorded times), so ``t`` stays strictly increasing;
* each flight's desired force comes from **its own** GP posterior
  ``rho_hat`` (its own edits, length scale and noise):
  :func:`joint_cache` builds the nominal cache that
  :func:`lfh_casadi.fit.problem.build_problem` takes, flight by flight, so no
  edit can leak into another flight.  The joined session also carries the
  shifted edits of every flight (used for display); the gap is
  ``50`` times the largest length scale, where the RBF kernel is
  ``exp(-1250)``, so even the joined edits act on their own flight only;
* slots are padded to the largest ``m`` (unused slots, group ``-1``);
* the flights must agree on the group names (the same set; another order is
  mapped to the first flight's), the dimension ``d``, ``theta0``, ``k_f``, the
  force limit ``f_max`` and the bounds ``theta_bounds``: these define the
  problem (the regularization centre, the force scale, the clip and Ω) and
  no single value is right for flights
  that differ, so a mismatch is a :class:`~lfh_casadi.errors.ValidationError`
  naming the flight and the field.

Per-flight sample weights (:func:`flight_weights`): ``equal`` gives each
flight the same total weight (a long flight does not drown a short one: a
user's preference shown on a short flight counts as much as on a long one),
``samples`` gives every informative sample the same weight.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from lfh_casadi.errors import ValidationError
from lfh_casadi.fit.problem import FitSettings, nominal
from lfh_casadi.qp.forces import Forces
from lfh_casadi.session.model import Annotations, Session

FLIGHT_WEIGHTS = ("equal", "samples")

#: the gap between joined flights, in units of the largest GP length scale
GAP_LENGTH_SCALES = 50.0


@dataclass(frozen=True)
class Flight:
    """One flight of a joint fit."""

    name: str
    session: Session


@dataclass
class Joined:
    """Several flights joined into one session."""

    session: Session
    flights: list[Flight]
    #: (F + 1,) sample offsets: flight ``i`` is ``slice(bounds[i], bounds[i + 1])``
    bounds: np.ndarray
    #: (F,) time shift of each flight [s]
    offsets: np.ndarray

    @property
    def names(self) -> list[str]:
        """Flight names in order."""
        return [f.name for f in self.flights]

    def flight_of(self) -> np.ndarray:
        """(N,) index of the flight of each joined sample."""
        return np.repeat(np.arange(len(self.flights)), np.diff(self.bounds))

    def sl(self, i: int) -> slice:
        """Slice of flight ``i``'s samples in the joined session."""
        return slice(int(self.bounds[i]), int(self.bounds[i + 1]))


def unique_names(names: list[str]) -> list[str]:
    """Make flight names unique by appending ``-2``, ``-3``, ... to repeats."""
    out, seen = [], {}
    for n in names:
        k = seen.get(n, 0) + 1
        seen[n] = k
        out.append(n if k == 1 else f"{n}-{k}")
    return out


def gap(flights: list[Flight]) -> float:
    """Time between joined flights [s]: ``50`` length scales of the widest GP, at least 1 s."""
    scales = [f.session.annotations.length_scale for f in flights
              if f.session.annotations is not None]
    return max(1.0, GAP_LENGTH_SCALES * max(scales, default=1.0))


def _check(first: Flight, other: Flight) -> Session:
    """Check ``other`` against ``first``; return ``other`` with its groups in ``first``'s order."""
    a, b = first.session, other.session
    where = f"flight {other.name!r}"
    if set(a.group_names) != set(b.group_names):
        raise ValidationError("group_names", f"{where} has groups {list(b.group_names)} but "
                              f"flight {first.name!r} has {list(a.group_names)}; a joint fit "
                              "needs the same groups in every flight", b.source)
    if b.d != a.d:
        raise ValidationError("d", f"{where} is {b.d}-D but flight {first.name!r} is {a.d}-D",
                              b.source)
    if b.group_names != a.group_names:  # same set, other order: map to the first's order
        perm = np.array([a.group_names.index(g) for g in b.group_names], dtype=np.int64)
        theta0 = np.empty_like(b.theta0)
        theta0[perm] = b.theta0
        group = np.where(b.group >= 0, perm[np.maximum(b.group, 0)], -1)
        b = dataclasses.replace(b, group=group, group_names=a.group_names, theta0=theta0)
    if not np.allclose(b.theta0, a.theta0, rtol=1e-9, atol=0.0):
        raise ValidationError("theta0", f"{where} has nominal gains {b.theta0.tolist()} but "
                              f"flight {first.name!r} has {a.theta0.tolist()}; fit flights "
                              "flown with the same nominal gains together", b.source)
    if not np.isclose(b.k_f, a.k_f, rtol=1e-9, atol=0.0):
        raise ValidationError("k_f", f"{where} has k_f={b.k_f} but flight {first.name!r} has "
                              f"k_f={a.k_f}; fit flights with the same force gain together",
                              b.source)
    if not np.allclose(b.theta_bounds, a.theta_bounds, rtol=1e-9, atol=0.0):
        raise ValidationError("theta_bounds", f"{where} has bounds {list(b.theta_bounds)} but "
                              f"flight {first.name!r} has {list(a.theta_bounds)}; give every "
                              "flight the same admissible range", b.source)
    if (a.f_max is None) != (b.f_max is None) or (
            a.f_max is not None and not np.isclose(b.f_max, a.f_max, rtol=1e-9, atol=0.0)):
        raise ValidationError("f_max", f"{where} has f_max={b.f_max} but flight {first.name!r} "
                              f"has f_max={a.f_max} (None: not recorded); fit flights flown "
                              "with the same force limit together", b.source)
    return b


def _pad(s: Session, m: int) -> dict[str, np.ndarray]:
    extra = m - s.m
    n, d = s.n, s.d
    return dict(h=np.concatenate([s.h, np.zeros((n, extra))], axis=1),
                grad_h=np.concatenate([s.grad_h, np.zeros((n, extra, d))], axis=1),
                hess_h=np.concatenate([s.hess_h, np.zeros((n, extra, d, d))], axis=1),
                group=np.concatenate([s.group, -np.ones((n, extra), np.int64)], axis=1))


def join(flights: list[Flight]) -> Joined:
    """Join annotated flights into one session (see the module docstring).

    Raises
    ------
    ValidationError
        No flight, a flight without edits, or flights that disagree on the
        groups, ``d``, ``theta0``, ``k_f``, ``theta_bounds`` or ``f_max``.
    """
    if not flights:
        raise ValidationError("sessions", "give at least one session")
    for f in flights:
        s = f.session
        if s.annotations is None or s.annotations.m == 0:
            raise ValidationError("annotations", f"flight {f.name!r} has no edits; add them with "
                                  "lfh annotate or pass --annotations FILE (one session) or "
                                  "--annotations-for SESSION=FILE", s.source)
    sessions = [flights[0].session] + [_check(flights[0], f) for f in flights[1:]]
    flights = [Flight(f.name, s) for f, s in zip(flights, sessions, strict=True)]
    if len(flights) == 1:
        s = flights[0].session
        return Joined(s, flights, np.array([0, s.n]), np.zeros(1))
    m = max(s.m for s in sessions)
    step = gap(flights)
    offsets, end = [], None
    for s in sessions:
        off = 0.0 if end is None else end + step - float(s.t[0])
        offsets.append(off)
        end = float(s.t[-1]) + off
    pads = [_pad(s, m) for s in sessions]
    cat = {k: np.concatenate([p[k] for p in pads]) for k in ("h", "grad_h", "hess_h", "group")}
    for k in ("x_p", "x_v", "x_vd", "u_ref"):
        cat[k] = np.concatenate([getattr(s, k) for s in sessions])
    t = np.concatenate([s.t + o for s, o in zip(sessions, offsets, strict=True)])
    anns = [s.annotations for s in sessions]
    ann = Annotations(np.concatenate([a.t + o for a, o in zip(anns, offsets, strict=True)]),
                      np.concatenate([a.rho for a in anns]),
                      max(a.length_scale for a in anns), max(a.noise for a in anns))
    dts = {s.dt_ref for s in sessions}
    first = sessions[0]
    joined = Session(t=t, group_names=first.group_names, theta0=first.theta0.copy(),
                     k_f=first.k_f, theta_bounds=first.theta_bounds, f_max=first.f_max,
                     dt_ref=dts.pop() if len(dts) == 1 else None, annotations=ann,
                     source=" + ".join(str(s.source or f.name)
                                       for s, f in zip(sessions, flights, strict=True)),
                     **cat)
    bounds = np.concatenate([[0], np.cumsum([s.n for s in sessions])])
    return Joined(joined, flights, bounds, np.array(offsets))


def joint_cache(joined: Joined, settings: FitSettings = FitSettings()):
    """Return the nominal cache of :func:`~lfh_casadi.fit.problem.nominal` for the joined session.

    Computed flight by flight, so each flight's desired force comes from its
    own edits' GP; the result is what ``nominal(joined.session)`` returns
    and is passed to ``build_problem(..., cache=...)``.
    """
    if len(joined.flights) == 1:
        return nominal(joined.session, settings)
    parts = [nominal(f.session, settings) for f in joined.flights]
    m = joined.session.m

    def padm(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a, np.zeros((a.shape[0], m - a.shape[1]))], axis=1)

    res = Forces(u_cbf=np.concatenate([p[0].u_cbf for p in parts]),
                 force=np.concatenate([p[0].force for p in parts]),
                 mu=np.concatenate([padm(p[0].mu) for p in parts]),
                 status=np.concatenate([p[0].status for p in parts]))
    cat = [np.concatenate([p[k] for p in parts]) for k in (1, 2, 3, 4)]
    n_excl = int(sum(p[5] for p in parts))
    share = np.concatenate([p[6] for p in parts])
    return (res, *cat, n_excl, share)


def flight_weights(joined: Joined, informative: np.ndarray, mode: str = "equal") -> np.ndarray:
    """Per-sample weight factors (N,) that give each flight its share of the fit.

    ``equal``: each flight's informative samples get ``1 / n_i`` (each
    flight weighs the same); ``samples``: every sample gets 1.  The fit
    multiplies them into the variant's own weights and normalizes to mean 1.
    """
    if mode not in FLIGHT_WEIGHTS:
        raise ValidationError("--flight-weight",
                              f"unknown {mode!r}; choose from {list(FLIGHT_WEIGHTS)}")
    w = np.ones(joined.session.n)
    if mode == "equal":
        for i in range(len(joined.flights)):
            sl = joined.sl(i)
            n_i = int(np.sum(informative[sl]))
            w[sl] = 1.0 / max(n_i, 1)
    return w
