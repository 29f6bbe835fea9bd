"""The fast headless renderer: one MuJoCo scene -> one small uint8 frame, EGL (default) or OSMesa.

Speed settings (measured per frame on Hopper 84x84, one CPU core, Mesa llvmpipe; see docs/simulator.md (Rendering) for the table):

- shadows, reflections and the skybox off (``mjvScene.flags``): the big one, most of gymnasium's 42 ms;
- the offscreen buffer exactly ``size`` x ``size`` (``vis.global_.offwidth/offheight``) and no multisampling
  (``vis.quality.offsamples = 0``): nothing is rendered that is then thrown away;
- the floor plane's render-grid spacing (``geom_size[floor, 2]``; Hopper's is 0.125, Walker2d's already 40)
  raised to 1: fewer floor triangles. The checkerboard texture is kept, so the floor still shows motion;
- ``LP_NUM_THREADS=0`` before the first GL context of the process (llvmpipe rasterises in the calling thread
  instead of handing tiny frames to a thread pool); a value set by the user is kept;
- fewer sphere/capsule slices (``vis.quality.numslices = 8``, ``numstacks = 4``).

Every setting is a rendering-only parameter: the physics is untouched (checked against gymnasium in the tests).

Frames are ``(C, H, W)`` uint8, C-contiguous, top row first. Grayscale is ITU-R BT.601 luma as computed by
``cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)``: ``Y = 0.299 R + 0.587 G + 0.114 B`` in OpenCV's fixed-point integer
arithmetic with rounding, so it is exact and identical on every machine.

One process holds one GL backend: ``PYOPENGL_PLATFORM`` is fixed by the first GL import, and ``import mujoco``
already imports the backend named by ``$MUJOCO_GL``; so ``backend`` may differ from ``$MUJOCO_GL`` only when
that is unset.
"""

from __future__ import annotations

import dataclasses
import os
import threading

import cv2
import mujoco
import numpy as np

from rm_msgs_py.errors import ConfigError
from rm_sim.specs import CameraSpec

BACKENDS = ("egl", "osmesa")
"""Headless OpenGL backends: 'egl' (default; a GPU if the driver has one, else Mesa llvmpipe) or 'osmesa'."""

COLORS = (1, 3)
"""Channels per frame: 1 = grayscale (the paper's default), 3 = RGB."""

_current = threading.local()  # the GL context current in this thread (several renderers may share a process)


def resolve_backend(backend: str | None) -> str:
    """``None`` -> ``$MUJOCO_GL`` or 'egl'; anything else must be one of :data:`BACKENDS` (ConfigError)."""
    name = backend if backend is not None else os.environ.get("MUJOCO_GL", "egl")
    name = name.lower()
    if name not in BACKENDS:
        source = "backend" if backend is not None else "MUJOCO_GL"
        raise ConfigError(
            f"invalid {source} {name!r}: expected one of {', '.join(BACKENDS)} (headless rendering; "
            "set MUJOCO_GL=egl, or osmesa where EGL is unavailable)"
        )
    return name


def gl_context_class(backend: str) -> type:
    """The ``GLContext`` class of ``backend`` (imports it; sets ``LP_NUM_THREADS=0`` unless already set)."""
    os.environ.setdefault("LP_NUM_THREADS", "0")
    platform = os.environ.get("PYOPENGL_PLATFORM")
    if platform and platform.lower() != backend:
        raise ConfigError(
            f"invalid backend {backend!r}: this process already uses PYOPENGL_PLATFORM={platform!r} (fixed by the "
            "first GL import; `import mujoco` does it from $MUJOCO_GL): a process has one GL backend; start it with "
            f"MUJOCO_GL={backend}, or use backend {platform.lower()!r}"
        )
    if backend == "egl":
        from mujoco.egl import GLContext
    else:
        from mujoco.osmesa import GLContext
    return GLContext


def open_context(backend: str, size: int) -> object:
    """A ``size`` x ``size`` offscreen GL context of ``backend``; ConfigError naming what to install if the backend's
    libraries cannot be loaded here."""
    try:
        return gl_context_class(backend)(size, size)
    except Exception as exc:  # noqa: BLE001 - PyOpenGL found no such library (ImportError, NullFunctionError, ...)
        other = "osmesa" if backend == "egl" else "egl"
        packages = "libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri" if backend == "egl" else "libosmesa6"
        raise ConfigError(
            f"invalid backend {backend!r}: no {backend.upper()} OpenGL library could be loaded here "
            f"({type(exc).__name__}: {exc}); install it (sudo apt-get install -y {packages}) or use backend "
            f"{other!r} (MUJOCO_GL={other})"
        ) from None


def check_backend(backend: str | None = None) -> str:
    """Open and free a tiny context of ``backend`` (None: ``$MUJOCO_GL`` or egl): rendering works in this process.
    Returns the backend's name; ConfigError as :func:`open_context`. ``python -m rm_sim.render [BACKEND]`` runs it
    in a fresh process (a process has one GL backend) and exits 2 with the message."""
    name = resolve_backend(backend)
    open_context(name, 8).free()
    return name


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """The renderer's speed/fidelity knobs (defaults = the measured fast settings)."""

    shadows: bool = False
    """Render shadows (costs a shadow-map pass per light)."""
    reflection: bool = False
    """Render the floor's reflection (renders the scene a second time)."""
    skybox: bool = False
    """Render the skybox (the area above the horizon is then a gradient instead of the haze colour)."""
    offsamples: int = 0
    """Multisampling of the offscreen buffer (gymnasium: 4)."""
    numslices: int | None = 8
    """Slices of spheres/capsules/cylinders (MuJoCo: 28); None keeps the model's."""
    numstacks: int | None = 4
    """Stacks of spheres/capsules (MuJoCo: 16); None keeps the model's."""
    floor_grid: bool = True
    """Apply the environment's floor render-grid spacing (``EnvSpec.floor_grid_spacing``)."""

    def __post_init__(self) -> None:
        if self.offsamples < 0:
            raise ConfigError(f"invalid offsamples {self.offsamples!r}: expected an integer >= 0")
        for name in ("numslices", "numstacks"):
            value = getattr(self, name)
            if value is not None and value < 3:
                raise ConfigError(
                    f"invalid {name} {value!r}: expected an integer >= 3, or None for the model's"
                )


GYMNASIUM_LIKE = RenderSettings(
    shadows=True, reflection=True, skybox=True, offsamples=4, numslices=None, numstacks=None, floor_grid=False
)
"""gymnasium's rendering settings at our frame size (for the benchmark's cost breakdown)."""


def prepare_model(
    model: mujoco.MjModel,
    size: int,
    settings: RenderSettings,
    floor_grid_spacing: float | None,
    marker_sizes: tuple[tuple[str, float], ...] = (),
) -> None:
    """Apply the model-side settings; must run before the ``MjrContext`` is made (it builds meshes from them).

    ``marker_sizes`` redraws visual-only geoms (no collision: contype = conaffinity = 0) with another radius.
    The physics is unchanged: masses and inertias were computed when the model was compiled, and such a geom
    takes part in no contact.
    """
    model.vis.global_.offwidth = size
    model.vis.global_.offheight = size
    model.vis.quality.offsamples = settings.offsamples
    if settings.numslices is not None:
        model.vis.quality.numslices = settings.numslices
    if settings.numstacks is not None:
        model.vis.quality.numstacks = settings.numstacks
    if settings.floor_grid and floor_grid_spacing is not None:
        for g in range(model.ngeom):
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
                model.geom_size[g, 2] = floor_grid_spacing
    for name, radius in marker_sizes:
        g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if g < 0 or model.geom_contype[g] or model.geom_conaffinity[g]:
            raise ConfigError(
                f"invalid marker geom {name!r}: expected the name of a geom with contype = conaffinity = 0 "
                "(drawing it larger must not change the physics)"
            )
        model.geom_size[g, 0] = radius


class FrameRenderer:
    """Renders ``(C, size, size)`` uint8 frames of one model from one camera into a preallocated buffer.

    Several environments of the same model (one ``MjModel``, several ``MjData``) share one renderer; several
    renderers may live in one process: each call makes its own GL context current when another one is (a
    per-thread record avoids a switch when it already is). The scene is rebuilt from the given ``MjData``.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: CameraSpec,
        *,
        size: int = 84,
        colors: int = 1,
        backend: str | None = None,
        settings: RenderSettings = RenderSettings(),
        floor_grid_spacing: float | None = None,
        marker_sizes: tuple[tuple[str, float], ...] = (),
        max_geom: int = 1000,
    ) -> None:
        if colors not in COLORS:
            raise ConfigError(f"invalid colors {colors!r}: expected one of 1 (grayscale), 3 (RGB)")
        if not (8 <= size <= 4096):
            raise ConfigError(
                f"invalid size {size!r}: expected an integer in [8, 4096] (pixels; the paper uses 84)"
            )
        self.model = model
        self.size = size
        self.colors = colors
        self.backend = resolve_backend(backend)
        self.settings = settings
        prepare_model(model, size, settings, floor_grid_spacing, marker_sizes)
        self._ctx = open_context(self.backend, size)
        self._make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(settings.shadows)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(settings.reflection)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = int(settings.skybox)
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._camera = mujoco.MjvCamera()
        self.camera = camera
        self.reset_camera()
        self._viewport = mujoco.MjrRect(0, 0, size, size)
        self._rgb = np.empty((size, size, 3), dtype=np.uint8)  # bottom row first, as OpenGL reads it
        self._closed = False

    def _make_current(self) -> None:
        self._ctx.make_current()
        _current.ctx = self._ctx

    def reset_camera(self) -> None:
        """Put the abstract camera back to its configured pose (called at every episode start)."""
        cam, spec = self._camera, self.camera
        cam.type = spec.mjv_type
        cam.fixedcamid = -1
        cam.trackbodyid = spec.trackbodyid
        cam.distance = spec.distance
        cam.elevation = spec.elevation
        cam.azimuth = spec.azimuth
        cam.lookat[:] = spec.lookat

    def render_rgb(self, data: mujoco.MjData) -> np.ndarray:
        """Render ``data`` and return the internal ``(H, W, 3)`` RGB buffer, BOTTOM row first (reused)."""
        if self._closed:
            raise RuntimeError("FrameRenderer.render on a closed renderer: create a new one")
        if getattr(_current, "ctx", None) is not self._ctx:
            self._make_current()
        mujoco.mjv_updateScene(
            self.model,
            data,
            self._option,
            self._perturb,
            self._camera,
            mujoco.mjtCatBit.mjCAT_ALL,
            self._scene,
        )
        mujoco.mjr_render(self._viewport, self._scene, self._con)
        mujoco.mjr_readPixels(self._rgb, None, self._viewport, self._con)
        return self._rgb

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """A new ``(C, H, W)`` uint8 C-contiguous frame of ``data``, top row first."""
        rgb = self.render_rgb(data)
        if self.colors == 1:
            gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            frame = np.empty((1, self.size, self.size), dtype=np.uint8)
            cv2.flip(gray, 0, dst=frame[0])
            return frame
        return np.ascontiguousarray(rgb[::-1].transpose(2, 0, 1))

    def close(self) -> None:
        """Free the GL resources (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._make_current()  # free OUR GL objects, not those of whichever context is current
            self._con.free()
        finally:
            _current.ctx = None
            self._ctx.free()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL libraries may already be gone
            pass


if __name__ == "__main__":
    import sys

    try:
        print(
            f"rendering works here with backend {check_backend(sys.argv[1] if len(sys.argv) > 1 else None)!r}"
        )
    except ConfigError as exc:
        print(f"configuration error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
