"""``lfh annotate``: the replay-based preference editor (a matplotlib window).

Opens a session (or any file :func:`lfh_casadi.cli.inputs.load_any` reads),
with the FPV frames of ``--frames`` or, for a recording, its own camera
frames (:func:`bridge.recording.load_frames`, ``--camera``), solves its
nominal force at ``theta0`` and lets the user scale the force at a
few instants; the edits are written to ``--out`` (TOML, the file
``lfh fit --annotations`` reads) after every change.  Key bindings: see
``docs/annotate.md`` or :data:`lfh_casadi.editor.view.HELP`.

With ``--refit VARIANT`` (default ``topk``) every change of the edits is
refitted in a child process (:class:`LiveRefit`, run by
:class:`lfh_casadi.editor.refit.ProcessRefitter` under a
:class:`~lfh_casadi.editor.refit.BackgroundRefit`) and the window draws the
force the fitted gains give; the editor does not import the fit, this
command injects it.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lfh_casadi.errors import LfhError, ValidationError

if TYPE_CHECKING:
    from bridge.recording import RecordedFrames
    from bridge.replay import ForceReplay
    from lfh_casadi.editor.refit import BackgroundRefit, RefitRequest, RefitResult
    from lfh_casadi.session.model import Session

#: backends that cannot open a window
_NON_INTERACTIVE = {"agg", "pdf", "ps", "svg", "pgf", "cairo", "template"}


def register(sub) -> None:
    """Add the ``annotate`` parser."""
    p = sub.add_parser("annotate", help="replay a flight and edit the force (preference editor)",
                       description="Replay a recorded flight, scale the haptic force at a few "
                                   "instants and save the edits for lfh fit --annotations.")
    p.add_argument("session", type=Path, metavar="SESSION_OR_RECORDING",
                   help="session file (.lfhs, .npz layout) or recording")
    p.add_argument("--out", type=Path, default=None,
                   help="edits TOML to write (default: SESSION.annotations.toml in the current "
                        "folder); if it exists, the editor resumes from it")
    p.add_argument("--annotations", type=Path, default=None,
                   help="edits TOML to start from (default: --out if it exists, else the "
                        "session's own edits)")
    p.add_argument("--frames", type=Path, default=None,
                   help="FPV frames: .npz with 't' (K,) [s] and 'images' (K, H, W[, 3]) "
                        "(default: a recording's own camera frames)")
    p.add_argument("--camera", default=None, metavar="NAME",
                   help="camera of a recording to show (default: the first RGB camera, else "
                        "a depth camera in grey)")
    p.add_argument("--no-autosave", action="store_true",
                   help="write --out only when s is pressed (default: after every change)")
    p.add_argument("--at", type=float, default=None, help="start the cursor at this time [s]")
    p.add_argument("--screenshot", type=Path, default=None,
                   help="render the editor to this image and exit (no window; with --refit, "
                        "after the refit of the edits it starts from)")
    f = p.add_argument_group("live refit")
    f.add_argument("--refit", default="topk", metavar="VARIANT|off",
                   help="after each change of the edits, refit this variant of lfh fit in the "
                        "background and draw the force its gains give (default: topk; off: no "
                        "refit)")
    f.add_argument("--refit-samples", type=int, default=None, metavar="N",
                   help="informative samples the live refit fits on at most, evenly spaced in "
                        "time (default 200; 0: all, and with --refit-cold lfh fit's result); the "
                        "drawn force "
                        "is always solved at every sample")
    f.add_argument("--refit-cold", action="store_true",
                   help="every refit is lfh fit's full bilevel fit (default: a refit starts from "
                        "the last one's gains, with a full fit at the first, when the learned "
                        "groups change and every 8th)")
    r = p.add_argument_group("replay through the haptic device (bus extra)")
    r.add_argument("--replay", metavar="ENDPOINT", action="append", default=None,
                   help="connect to the bus here (e.g. tcp/127.0.0.1:7448, repeatable); b then "
                        "publishes the edited force on lfh/<robot>/force from the cursor at the "
                        "recorded timing (no haptic loop may run on that robot meanwhile)")
    r.add_argument("--robot", default=None,
                   help="robot whose force key to publish on (default: a recording's robot)")
    r.add_argument("--frame-id", default="world",
                   help="frame of the replayed forces (the device driver's frame; world)")
    r.add_argument("--speed", type=float, default=1.0,
                   help="replay and playback speed (1: recorded timing)")
    p.set_defaults(func=run)


class LiveRefit:
    """The refitter of ``--refit``: :class:`lfh_casadi.fit.refit.SessionRefit` answering the editor.

    Built in the refit's child process (by :class:`~lfh_casadi.editor.refit.ProcessRefitter`);
    turns each :class:`~lfh_casadi.editor.refit.RefitRequest` into a
    :class:`~lfh_casadi.editor.refit.RefitResult`.
    """

    def __init__(self, session: Session, variant: str, max_samples: int | None = None,
                 warm: bool = True) -> None:
        from lfh_casadi.fit.refit import DEFAULT_MAX_SAMPLES, SessionRefit

        self.fit = SessionRefit(session, variant, max_samples=DEFAULT_MAX_SAMPLES
                                if max_samples is None else max_samples, warm=warm)
        self.group_names = tuple(session.group_names)

    def __call__(self, request: RefitRequest) -> RefitResult:
        """Refit ``request``'s edits."""
        from lfh_casadi.editor.refit import RefitResult

        r = self.fit(request.annotations, request.rho_hat)
        return RefitResult(request.version, r.variant, self.group_names, r.theta, r.force_n,
                           r.learned_groups, r.mse, r.nominal_mse, r.seconds,
                           {**r.info, "n_informative": r.n_informative, "n_fitted": r.n_fitted})


def check_refit(args: argparse.Namespace) -> str | None:
    """Return the variant of ``--refit`` (None: off); an unknown name lists the variants."""
    from lfh_casadi.fit.problem import VARIANTS

    if args.refit_samples is not None and args.refit_samples < 0:
        raise ValidationError("refit-samples", f"expected an integer >= 0, got "
                                               f"{args.refit_samples}")
    if args.refit == "off":
        return None
    if args.refit not in VARIANTS:
        raise ValidationError("refit", f"unknown variant {args.refit!r}; choose from "
                                       f"{[*VARIANTS, 'off']}")
    return args.refit


def open_refit(session: Session, variant: str, max_samples: int | None,
               in_process: bool = False, warm: bool = True) -> BackgroundRefit:
    """Start the live refit of ``variant``: in a child process (or here, for a screenshot)."""
    from lfh_casadi.editor.refit import BackgroundRefit, ProcessRefitter

    if in_process:
        return BackgroundRefit(LiveRefit(session, variant, max_samples, warm), variant,
                               debounce_s=0.0)
    return BackgroundRefit(ProcessRefitter(LiveRefit, session, variant, max_samples, warm),
                           variant)


def default_out(session_path: Path) -> Path:
    """``<stem>.annotations.toml`` in the current folder."""
    return Path.cwd() / f"{session_path.stem}.annotations.toml"


def load_frames(path: Path) -> list[tuple[float, np.ndarray]]:
    """Frames from an ``.npz`` with ``t`` (K,) and ``images`` (K, H, W[, C])."""
    try:
        with np.load(path, allow_pickle=False) as z:
            t, images = z["t"], z["images"]
    except FileNotFoundError:
        raise ValidationError("path", "file not found", str(path)) from None
    except KeyError as exc:
        raise ValidationError(str(exc).strip("'"), "expected arrays 't' and 'images'",
                              str(path)) from None
    except (ValueError, OSError) as exc:
        raise ValidationError("path", f"not a readable .npz file ({exc})", str(path)) from None
    if t.ndim != 1 or images.shape[0] != t.shape[0]:
        raise ValidationError("images", f"expected {t.shape[0]} images, got shape "
                                        f"{images.shape}", str(path))
    return [(float(tk), images[k]) for k, tk in enumerate(t)]


def is_recording(path: Path) -> bool:
    """Whether ``path`` is read as a recording (a ``.mcap`` file or a rosbag2 folder)."""
    return path.is_dir() or path.suffix.lower() == ".mcap"


def recorded_frames(path: Path, camera: str | None) -> RecordedFrames | None:
    """Return the camera frames of a recording (``bridge.recording.load_frames``), or None."""
    from bridge.recording import load_frames  # rosbags only when a recording is read

    frames = load_frames(path, camera=camera)
    if frames is not None:
        cut = " (truncated recording: up to the cut)" if frames.truncated else ""
        print(f"lfh annotate: camera {frames.camera} ({frames.encoding}, {len(frames)} frames, "
              f"t = {frames.t[0]:.2f} .. {frames.t[-1]:.2f} s){cut}; cameras: "
              f"{', '.join(frames.cameras)}", file=sys.stderr)
    return frames


def open_replay(args: argparse.Namespace, frames) -> ForceReplay:
    """Open the force replay of ``--replay`` and ``--robot`` (default: a recording's robot)."""
    from bridge.config import BusSettings
    from bridge.keys import Keys
    from bridge.replay import ForceReplay

    robot = args.robot if args.robot is not None else getattr(frames, "robot", None)
    if robot is None:
        raise ValidationError("robot", "--replay needs the robot whose force key to publish on: "
                                       "pass --robot NAME (a recording with camera frames "
                                       "names it)", str(args.session))
    if not (args.speed > 0 and np.isfinite(args.speed)):
        raise ValidationError("speed", f"expected a number > 0, got {args.speed}")
    replay = ForceReplay(Keys(robot), BusSettings(connect=args.replay), frame_id=args.frame_id,
                         speed=args.speed)
    return replay.open()


def run(args: argparse.Namespace) -> int:
    """Run ``lfh annotate``."""
    import matplotlib

    if args.screenshot is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lfh_casadi.cli.inputs import load_any
    from lfh_casadi.editor.model import AnnotationModel
    from lfh_casadi.editor.view import HELP, AnnotateView
    from lfh_casadi.session.files import load_annotations

    if args.screenshot is None and plt.get_backend().lower() in _NON_INTERACTIVE:
        raise LfhError(f"no interactive matplotlib backend (got {plt.get_backend()!r}; is DISPLAY "
                       "set and tkinter or Qt installed?); use --screenshot FILE.png to render "
                       "without a window")
    variant = check_refit(args)
    session = load_any(args.session)
    out = args.out if args.out is not None else default_out(args.session)
    start = args.annotations
    if start is None and out.exists():
        start = out
    annotations = load_annotations(start) if start is not None else None
    model = AnnotationModel.from_session(session, annotations, out=out,
                                         autosave=not args.no_autosave)
    if args.at is not None:
        model.seek(args.at)
    title = args.session.name
    if args.frames:
        if args.camera is not None:
            print("lfh annotate: --frames given: --camera is not used", file=sys.stderr)
        frames = load_frames(args.frames)
    elif is_recording(args.session):
        frames = recorded_frames(args.session, args.camera)
        if frames is not None:
            title = f"{title} [{frames.camera}]"
    elif args.camera is not None:
        raise ValidationError("camera", "only a recording (.mcap file or rosbag2 folder) has "
                                        "cameras; use --frames FRAMES.npz for a session file",
                              str(args.session))
    else:
        frames = None
    with contextlib.ExitStack() as stack:
        replay = None
        if args.replay and args.screenshot is None:
            replay = stack.enter_context(open_replay(args, frames))
        refit = None
        if variant is not None:
            refit = open_refit(session, variant, args.refit_samples,
                               in_process=args.screenshot is not None, warm=not args.refit_cold)
            stack.callback(refit.close)
        view = AnnotateView(model, frames=frames, title=title, sink=replay, refit=refit)
        if args.screenshot is not None:
            if refit is not None:
                refit.wait()
                view.poll_refit()
            view.snapshot(args.screenshot)
            print(f"wrote {args.screenshot}")
            return 0
        where = "from " + str(start) if start is not None else (
            "the session's own edits" if session.annotations is not None else "no edits")
        print(f"lfh annotate: {session.n} samples, {model.m} edits ({where}); "
              f"edits are {'saved to' if model.autosave else 'saved on s to'} {out}\n{HELP}",
              file=sys.stderr)
        if refit is not None:
            print(f"lfh annotate: refitting {variant} after each change (a child process; "
                  "--refit off: no refit)", file=sys.stderr)
        if replay is not None:
            print(f"lfh annotate: b replays the edited force on {replay.key} "
                  f"(bus: {', '.join(args.replay)})", file=sys.stderr)
        plt.show()
    if model.dirty:
        print("lfh annotate: changes since the last s were not saved (--no-autosave)",
              file=sys.stderr)
    elif model.last_saved is not None:
        print(f"lfh annotate: {model.m} edits in {model.last_saved}", file=sys.stderr)
    return 0
