"""Headless MuJoCo rendering on the CPU: EGL set-up, checks, and a one-pass depth+label renderer.

MuJoCo renders offscreen through EGL with Mesa's software rasteriser
(``swrast``), so no GPU or display is needed.  Importing this module changes
nothing: :func:`use_egl` sets ``MUJOCO_GL=egl`` when it is unset (MuJoCo
reads it when first imported; another value is refused); :func:`import_mujoco`
(which :class:`CameraRenderer` and the simulator's constructor call) calls it
before importing MuJoCo, and a program importing MuJoCo itself calls it
first. The renderer creates its context with :mod:`mujoco.egl` directly, so
it also works when MuJoCo was imported earlier without the variable.  The
shared libraries it needs and the Debian packages that hold them are listed
in :data:`EGL_LIBRARIES`;
:func:`check_egl` reports the missing ones (``python -m drivers.sim.render``
runs the check).

:class:`CameraRenderer` renders a fixed camera of a model.  Depth and
segmentation come from *one* pass (MuJoCo's segmentation mode writes object
ids as colours and the depth buffer at the same time); RGB is a second pass.
Depth is planar (distance to the image plane) in metres, recovered from
MuJoCo's reversed-Z float depth buffer; background pixels read 0.
Shadows, reflections and multisampling are off (the model's ``<quality>``).

Threads: an EGL context can be current in one thread at a time, and a
context left current in one thread makes ``eglMakeCurrent`` fail in every
other with ``EGL_BAD_ACCESS``.  A :class:`CameraRenderer` therefore never
leaves its context current: every render (and :meth:`CameraRenderer.close`)
binds it in the calling thread under the renderer's lock and, when done,
restores whatever context that thread had before (usually none).  A renderer
built in one thread renders from any other, one thread at a time.  A failed
render raises :class:`~drivers.errors.RenderError`; missing prerequisites raise
:class:`~drivers.errors.RenderingUnavailable`.
"""

from __future__ import annotations

import contextlib
import ctypes.util
import glob
import os
import sys
import threading
from collections.abc import Iterator
from types import ModuleType

import numpy as np

from drivers.errors import RenderError, RenderingUnavailable

#: (shared library, Debian package) pairs MuJoCo's EGL rendering loads on Linux.
EGL_LIBRARIES: tuple[tuple[str, str], ...] = (
    ("EGL", "libegl1"),              # libEGL.so.1, the GLVND dispatcher
    ("EGL_mesa", "libegl-mesa0"),    # Mesa's EGL vendor library
    ("OpenGL", "libopengl0"),        # libOpenGL.so.0 (GL entry points)
    ("gbm", "libgbm1"),              # buffer management for surfaceless contexts
    ("glapi", "libglapi-mesa"),
)
#: The software rasteriser (Debian package libgl1-mesa-dri).
DRI_DRIVER = ("swrast_dri.so", "libgl1-mesa-dri")

_DRI_DIRS = ("/usr/lib/x86_64-linux-gnu/dri", "/usr/lib/aarch64-linux-gnu/dri", "/usr/lib/dri",
             "/usr/lib64/dri", "/usr/local/lib/dri")


def missing_egl_packages() -> tuple[str, ...]:
    """Debian packages whose EGL/Mesa libraries cannot be found (empty = all present)."""
    if not sys.platform.startswith("linux"):
        return ()
    missing = [pkg for lib, pkg in EGL_LIBRARIES if ctypes.util.find_library(lib) is None]
    dirs = [d for d in os.environ.get("LIBGL_DRIVERS_PATH", "").split(":") if d] + list(_DRI_DIRS)
    if not any(glob.glob(os.path.join(d, DRI_DRIVER[0])) for d in dirs):
        missing.append(DRI_DRIVER[1])
    return tuple(missing)


def check_egl() -> None:
    """Raise :class:`RenderingUnavailable` naming the packages to install if EGL is incomplete."""
    missing = missing_egl_packages()
    if missing:
        raise RenderingUnavailable(
            "MuJoCo's offscreen (EGL) rendering needs shared libraries that are not installed: "
            f"install the Debian packages {' '.join(missing)} "
            f"(sudo apt-get install {' '.join(missing)})", missing)


def use_egl() -> None:
    """Set ``MUJOCO_GL=egl`` if unset, so that MuJoCo, once imported, renders with EGL.

    MuJoCo reads the variable when it is first imported: call this before
    (as :func:`import_mujoco` does). Idempotent.

    Raises
    ------
    RenderingUnavailable
        If ``MUJOCO_GL`` is set to another back-end.
    """
    gl = os.environ.setdefault("MUJOCO_GL", "egl")
    if gl.lower() != "egl":
        raise RenderingUnavailable(
            f"MUJOCO_GL={gl!r}; the simulator renders headless with EGL: unset it or "
            "export MUJOCO_GL=egl")


def import_mujoco(render: bool = True) -> ModuleType:
    """Import :mod:`mujoco` for headless EGL rendering (:func:`use_egl` first, then the check)."""
    if render:
        use_egl()
        check_egl()
    try:
        import mujoco
    except ImportError as exc:
        raise RenderingUnavailable(
            f"mujoco is not installed ({exc}); pip install 'mujoco>=3.1'") from exc
    return mujoco


class CameraRenderer:
    """Renders one fixed camera of a MuJoCo model: RGB, and depth + segmentation in one pass.

    Parameters
    ----------
    model
        The ``mujoco.MjModel`` (its offscreen buffer must be at least ``width x height``).
    camera
        Name of the camera.
    width, height
        Image size [pixel].
    hidden_geom_groups
        Geom groups not drawn (e.g. the drone's own body).
    """

    def __init__(self, model, camera: str, width: int, height: int,
                 hidden_geom_groups: tuple[int, ...] = ()) -> None:
        mj = import_mujoco()
        self._mj = mj
        self.model = model
        self.width, self.height = int(width), int(height)
        if self.width > model.vis.global_.offwidth or self.height > model.vis.global_.offheight:
            raise RenderingUnavailable(
                f"image {self.width}x{self.height} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}; raise "
                "<visual><global offwidth/offheight> in the model")
        cam_id = mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise RenderingUnavailable(f"the model has no camera {camera!r}")
        self._lock = threading.RLock()
        self._nesting = 0              # current() depth in the thread holding the lock
        self._prev: tuple = ()         # that thread's binding before current()
        self._ctx = None
        try:
            import mujoco.egl as megl

            self._egl = megl
            prev = self._binding()     # GLContext() releases this thread's context
            self._gl = megl.GLContext(self.width, self.height)
            self._gl.make_current()
        except Exception as exc:   # the GL back-end raises assorted types
            raise RenderingUnavailable(
                f"could not create an EGL context ({type(exc).__name__}: {exc}); check that "
                f"the Mesa EGL packages are installed: {' '.join(p for _, p in EGL_LIBRARIES)} "
                f"{DRI_DRIVER[1]}") from exc
        try:
            self._ctx = mj.MjrContext(model, mj.mjtFontScale.mjFONTSCALE_50)
            mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
            self._ctx.readDepthMap = mj.mjtDepthMap.mjDEPTH_ZEROFAR
        finally:
            self._restore(prev)        # never leave the context current (module docstring)
        self._scene = mj.MjvScene(model, maxgeom=max(100, 2 * model.ngeom + 20))
        self._opt = mj.MjvOption()
        for g in hidden_geom_groups:
            self._opt.geomgroup[g] = 0
        self._cam = mj.MjvCamera()
        self._cam.type = mj.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = cam_id
        self._rect = mj.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._depth = np.empty((self.height, self.width), dtype=np.float32)
        ext = model.stat.extent
        near = np.float32(model.vis.map.znear * ext)
        far = np.float32(model.vis.map.zfar * ext)
        c = -(far + near) / (far - near)
        dd = -(np.float32(2) * far * near) / (far - near)
        self._c = float(np.float32(-0.5) * c - np.float32(0.5))     # reversed Z
        self._dd = float(np.float32(-0.5) * dd)
        self.near, self.far = float(near), float(far)

    # ------------------------------------------------------------ context
    def _binding(self) -> tuple:
        """Return the calling thread's (display, draw, read, context), to restore later."""
        egl = self._egl.EGL
        return (egl.eglGetCurrentDisplay(), egl.eglGetCurrentSurface(egl.EGL_DRAW),
                egl.eglGetCurrentSurface(egl.EGL_READ), egl.eglGetCurrentContext())

    def _restore(self, prev: tuple) -> None:
        """Give this thread back the binding ``prev`` (none: release ours)."""
        egl = self._egl.EGL
        if self._egl.EGL_DISPLAY is None:   # terminated at exit: nothing is current
            return
        if prev and prev[3]:
            egl.eglMakeCurrent(*prev)
        else:
            egl.eglMakeCurrent(self._egl.EGL_DISPLAY, egl.EGL_NO_SURFACE, egl.EGL_NO_SURFACE,
                               egl.EGL_NO_CONTEXT)

    @contextlib.contextmanager
    def current(self) -> Iterator[None]:
        """Bind the context in this thread (under the lock) for several renders; reentrant.

        The render methods bind it themselves; this only saves the switches
        between passes.  On exit the thread gets its previous context back.

        Raises
        ------
        RenderError
            If the context cannot be bound here, or the renderer is closed.
        """
        with self._lock:
            if self._nesting == 0:
                thread = threading.current_thread().name
                if self._ctx is None:
                    raise RenderError("the renderer is closed", thread)
                prev = self._binding()
                try:
                    self._gl.make_current()
                except Exception as exc:   # EGLError and friends
                    raise RenderError(
                        f"could not make the EGL context current in thread {thread!r} "
                        f"({type(exc).__name__}: {getattr(exc, 'err', exc)}); EGL_BAD_ACCESS "
                        "means it is current in another thread, which must release it (this "
                        "renderer never leaves it current)", thread) from exc
                self._prev = prev
            self._nesting += 1
            try:
                yield
            finally:
                self._nesting -= 1
                if self._nesting == 0:
                    prev, self._prev = self._prev, ()
                    self._restore(prev)

    @contextlib.contextmanager
    def _rendering(self, what: str) -> Iterator[None]:
        """:meth:`current`, with GL failures raised as :class:`RenderError`."""
        with self.current():
            try:
                yield
            except RenderError:
                raise
            except Exception as exc:   # GL and MuJoCo raise assorted types
                raise RenderError(f"rendering {what} failed ({type(exc).__name__}: {exc})",
                                  threading.current_thread().name) from exc

    # ------------------------------------------------------------- render
    def _update(self, data, segment: bool) -> None:
        mj = self._mj
        mj.mjv_updateScene(self.model, data, self._opt, None, self._cam,
                           mj.mjtCatBit.mjCAT_ALL, self._scene)
        self._scene.flags[mj.mjtRndFlag.mjRND_SEGMENT] = segment
        self._scene.flags[mj.mjtRndFlag.mjRND_IDCOLOR] = segment
        self._scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = False
        self._scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = False

    def rgb(self, data) -> np.ndarray:
        """(H, W, 3) uint8 colour image (row 0 at the top); from any thread (module docstring)."""
        with self._rendering("rgb"):
            self._update(data, segment=False)
            self._mj.mjr_render(self._rect, self._scene, self._ctx)
            self._mj.mjr_readPixels(self._rgb, None, self._rect, self._ctx)
            return np.flipud(self._rgb).copy()

    def depth_and_geoms(self, data) -> tuple[np.ndarray, np.ndarray]:
        """Planar depth (H, W) float32 [m] (0 = nothing) and geom ids (H, W) int32 (-1 = none).

        Any thread (see the module docstring).
        """
        mj = self._mj
        with self._rendering("depth and labels"):
            self._update(data, segment=True)
            mj.mjr_render(self._rect, self._scene, self._ctx)
            mj.mjr_readPixels(self._rgb, self._depth, self._rect, self._ctx)
            seg = self._rgb.astype(np.int32)
            n = self._scene.ngeom
            table = np.full(n + 2, -1, dtype=np.int32)
            geom_type = int(mj.mjtObj.mjOBJ_GEOM)
            for g in self._scene.geoms[:n]:
                if g.segid >= 0 and g.objtype == geom_type:
                    table[g.segid + 1] = g.objid
            raw = self._depth.astype(np.float64)
        segid = seg[..., 0] + (seg[..., 1] << 8) + (seg[..., 2] << 16)   # = scene segid + 1
        geoms = table[np.minimum(segid, n + 1)]
        with np.errstate(divide="ignore"):
            depth = (self._dd / (raw + self._c)).astype(np.float32)
        depth[segid == 0] = 0.0
        return np.flipud(depth).copy(), np.flipud(geoms).copy()

    def close(self) -> None:
        """Free the GL resources (idempotent; any thread)."""
        with self._lock:
            if getattr(self, "_ctx", None) is None:
                return
            with self.current():
                self._ctx.free()
            self._ctx = None
            self._gl.free()

    def __enter__(self) -> "CameraRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def main() -> int:
    """Check the rendering prerequisites; exit status 0 when rendering will work."""
    try:
        check_egl()
        mj = import_mujoco()
        model = mj.MjModel.from_xml_string(
            '<mujoco><worldbody><geom type="sphere" size="1" pos="0 0 -3"/>'
            '<camera name="c" pos="0 0 0"/></worldbody></mujoco>')
        with CameraRenderer(model, "c", 32, 24) as r:
            data = mj.MjData(model)
            mj.mj_forward(model, data)
            depth, _ = r.depth_and_geoms(data)
        print(f"MuJoCo {mj.__version__} renders with EGL; centre depth {depth[12, 16]:.3f} m "
              "(expect 2.000)")
        return 0
    except RenderingUnavailable as exc:
        print(f"rendering unavailable: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
