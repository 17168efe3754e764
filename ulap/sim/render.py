"""Offscreen camera rendering for SimEnv with fast settings measured on a llvmpipe (software GL) machine.

Fast: no multisampling (offsamples 0), offscreen buffer = image size, reflections off, the robot
pedestal's 33k-face mesh hidden (it sits mostly behind the table in both cameras), no shadow map
where no light casts a shadow (robosuite's scenes). The GL
context is made current before every frame, so frames stay valid when another context was
freed in the same process (the silent-garbage failure mode of robosuite's `sim.render`).
`RenderSettings.default()` mimics robosuite's own offscreen settings for benchmarking.
"""
from __future__ import annotations

import atexit
import os
import weakref
from dataclasses import dataclass

import mujoco
import numpy as np

MIN_SIZE, MAX_SIZE = 32, 512
_LIVE: "weakref.WeakSet[CameraRenderer]" = weakref.WeakSet()
_HOOKED = False
_GL_PID: int | None = None  # the process that first created a GL context


def _close_all() -> None:
    """Free live contexts before EGL's own atexit hook terminates the display (LIFO order)."""
    for r in list(_LIVE):
        try:
            r.close()
        except Exception:  # the display may already be gone (another library's exit hook)
            pass


@dataclass(frozen=True)
class RenderSettings:
    offsamples: int | None = 0           # None: keep the model's value (robosuite: 4)
    buffer: tuple[int, int] | None = None  # offscreen buffer (w, h); None: the image size
    reflection: bool = False
    hidden: tuple[str, ...] = ("fixed_mount0_pedestal_vis",)  # 33k-face mesh, mostly behind the table

    @staticmethod
    def fast() -> "RenderSettings":
        return RenderSettings()

    @staticmethod
    def default() -> "RenderSettings":
        """robosuite 1.5's MjRenderContext: model MSAA, 640x480 buffer, reflections on."""
        return RenderSettings(offsamples=None, buffer=(640, 480), reflection=True, hidden=())


def check_size(size: int, where: str = "camera_size") -> int:
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not MIN_SIZE <= size <= MAX_SIZE:
        raise ValueError(f"{where}: expected an integer in [{MIN_SIZE}, {MAX_SIZE}], got {size!r}")
    return int(size)


def casts_shadows(model: mujoco.MjModel) -> bool:
    """Whether any light of the model casts a shadow (robosuite's scenes: none; MetaWorld's, SO-101's: yes)."""
    return bool(model.light_castshadow.any())


def _release_current(gl) -> None:
    """Leave no context current between frames: a foreign context freed later without making
    itself current (robosuite's MjRenderContext.__del__) then cannot delete our GL objects."""
    if type(gl).__module__ == "mujoco.egl":
        import mujoco.egl as egl
        egl.EGL.eglMakeCurrent(egl.EGL_DISPLAY, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_SURFACE,
                               egl.EGL.EGL_NO_CONTEXT)


class CameraRenderer:
    """Renders named fixed cameras of one MjModel into upright uint8 [size, size, 3] frames."""

    def __init__(self, model: mujoco.MjModel, size: int, settings: RenderSettings = RenderSettings()):
        self.size = check_size(size)
        self.settings = settings
        self.model = model
        bw, bh = settings.buffer or (self.size, self.size)
        bw, bh = max(bw, self.size), max(bh, self.size)
        global _GL_PID
        self.pid = os.getpid()
        if _GL_PID is not None and _GL_PID != self.pid:
            raise RuntimeError("render: this process was forked after its parent started rendering; EGL then "
                               "hangs. Start workers with multiprocessing's 'spawn' (or 'forkserver') method")
        self._gl = mujoco.GLContext(bw, bh)
        _GL_PID = self.pid
        self._gl.make_current()
        global _HOOKED
        if not _HOOKED:  # registered after EGL's hook, so it runs first at exit
            atexit.register(_close_all)
            _HOOKED = True
        _LIVE.add(self)
        model.vis.global_.offwidth, model.vis.global_.offheight = bw, bh
        if settings.offsamples is not None:
            model.vis.quality.offsamples = settings.offsamples
        if not casts_shadows(model):
            # the shadow map is never drawn, so MjrContext allocates none (robosuite's 4096^2 map held
            # 64 MB per process on llvmpipe); the pixels are the same
            model.vis.quality.shadowsize = 0
        for name in settings.hidden:  # group 5 is not drawn (visual only: physics ignores geom_group)
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
            if gid >= 0:
                model.geom_group[gid] = 5
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(settings.reflection)
        self._opt = mujoco.MjvOption()
        self._opt.geomgroup[0] = 0  # robosuite: collision geoms hidden, visual geoms (group 1) shown
        self._opt.geomgroup[1] = 1
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, self.size, self.size)
        self._cam_ids: dict[str, int] = {}

    def camera_id(self, name: str) -> int:
        if name not in self._cam_ids:
            cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                raise ValueError(f"render: the model has no camera {name!r}")
            self._cam_ids[name] = cid
        return self._cam_ids[name]

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """One upright RGB frame of `camera` for the current `data` (after mj_forward/step)."""
        if self._con is None:
            raise RuntimeError("render: renderer was closed")
        self._gl.make_current()  # robosuite's render never does; frames go silently bad
        self._cam.fixedcamid = self.camera_id(camera)
        mujoco.mjv_updateScene(self.model, data, self._opt, None, self._cam,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._con)
        out = np.empty((self.size, self.size, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(out, None, self._rect, self._con)
        _release_current(self._gl)
        return np.ascontiguousarray(out[::-1])  # OpenGL rows start at the bottom

    def close(self) -> None:
        if self._con is not None and self.pid != os.getpid():
            self._con = None  # inherited through fork: leave the parent's GL objects alone
            return
        if self._con is not None:
            self._gl.make_current()
            self._con.free()
            self._con = None
            self._gl.free()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
