"""Headless egocentric rendering: the torso camera's (S, S, 3) uint8 view of a qpos36 pose.

The renderer owns its OpenGL context, so it works without a display: EGL first (Mesa's
llvmpipe on CPU machines, the GPU driver elsewhere), OSMesa as fallback, or whichever of
the two ``MUJOCO_GL`` names. Rendering is kinematic only (no physics step): the pose is
written, forward kinematics places bodies and the camera, and the view is read back.
"""

from __future__ import annotations

import contextlib
from typing import Any

import mujoco
import numpy as np

from omg_core.errors import OMGError
from omg_modalities.vision.scene import VisionScene, validate_qpos

__all__ = ["EgocentricRenderer", "VisionRenderError", "available_backend", "render_egocentric", "scene_renderer"]


class VisionRenderError(OMGError):
    """No headless OpenGL backend can be used here, or rendering failed."""


def _context_class(backend: str) -> Any:
    from omg_core.sim.render import RenderError, load_context_class

    try:
        return load_context_class(backend)
    except RenderError as exc:
        raise VisionRenderError(str(exc)) from None


def available_backend(requested: str | None = None) -> str:
    """The first usable headless OpenGL backend (``"egl"`` or ``"osmesa"``), else VisionRenderError saying why.

    The same selection as the core renderer (:func:`omg_core.sim.render.available_backend`).
    """
    from omg_core.sim.render import RenderError
    from omg_core.sim.render import available_backend as core_available_backend

    try:
        return core_available_backend(requested)
    except RenderError as exc:
        raise VisionRenderError(f"egocentric rendering: {exc}") from None


class EgocentricRenderer:
    """Renders the scene's torso camera for qpos36 poses. Close it (or use ``with``) to free OpenGL."""

    def __init__(self, scene: VisionScene, *, backend: str | None = None) -> None:
        self.scene = scene
        model = scene.model
        size = scene.image_size
        self.data = mujoco.MjData(model)
        self.backend = available_backend(backend)
        context_class = _context_class(self.backend)
        try:
            self._gl = context_class(size, size)
            self._gl.make_current()
        except Exception as exc:  # the backends raise RuntimeError / GLError / OSError
            raise VisionRenderError(f"cannot create an OpenGL context with backend {self.backend!r}: {exc}") from exc
        # The context sizes its offscreen and shadow buffers from model.vis; robot files ask for
        # e.g. 1280x720 and a 4096² shadow map, which costs seconds to allocate on software GL.
        # This camera needs S×S and no shadows, so shrink both for the allocation only.
        visual = model.vis
        saved = (visual.global_.offwidth, visual.global_.offheight, visual.quality.shadowsize)
        visual.global_.offwidth = visual.global_.offheight = size
        visual.quality.shadowsize = size
        try:
            self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
        except Exception as exc:
            self._gl.free()
            raise VisionRenderError(f"cannot upload the scene to OpenGL ({self.backend}): {exc}") from exc
        finally:
            visual.global_.offwidth, visual.global_.offheight, visual.quality.shadowsize = saved
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
        self._scene = mujoco.MjvScene(model, maxgeom=model.ngeom + 100)
        # Shadows and reflections cost most of a software-GL frame and carry no task information.
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = scene.camera_id
        self._viewport = mujoco.MjrRect(0, 0, size, size)
        self._pixels = np.empty((size, size, 3), dtype=np.uint8)

    @property
    def closed(self) -> bool:
        return self._context is None

    def close(self) -> None:
        if getattr(self, "_context", None) is not None:
            with contextlib.suppress(Exception):
                self._gl.make_current()
                self._context.free()
            self._context = None
        if getattr(self, "_gl", None) is not None:
            with contextlib.suppress(Exception):
                self._gl.free()
            self._gl = None

    def __enter__(self) -> EgocentricRenderer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _render_one(self, qpos36: np.ndarray) -> np.ndarray:
        self.scene.write_qpos(self.data, qpos36)
        mujoco.mj_kinematics(self.scene.model, self.data)
        mujoco.mj_camlight(self.scene.model, self.data)  # camera and light poses follow the torso
        mujoco.mjv_updateScene(
            self.scene.model, self.data, self._option, self._perturb, self._camera,
            mujoco.mjtCatBit.mjCAT_ALL.value, self._scene,
        )
        mujoco.mjr_render(self._viewport, self._scene, self._context)
        mujoco.mjr_readPixels(self._pixels, None, self._viewport, self._context)
        return np.flipud(self._pixels).copy()  # OpenGL rows start at the bottom

    def render(self, qpos: Any) -> np.ndarray:
        """qpos36 (36,) -> (S, S, 3) uint8, or (T, 36) -> (T, S, S, 3) uint8."""
        if self._context is None:
            raise VisionRenderError("egocentric renderer is closed")
        poses = validate_qpos(qpos, what="render_egocentric qpos")
        self._gl.make_current()
        if poses.ndim == 1:
            return self._render_one(poses)
        size = self.scene.image_size
        frames = np.empty((poses.shape[0], size, size, 3), dtype=np.uint8)
        for index, pose in enumerate(poses):
            frames[index] = self._render_one(pose)
        return frames


def render_egocentric(qpos: Any, scene: VisionScene) -> np.ndarray:
    """The torso camera's view in ``scene`` of pose ``qpos`` (36,) -> (S, S, 3) uint8; (T, 36) -> (T, S, S, 3).

    Uses the scene's renderer (its OpenGL context opens on the first call; free it with
    ``scene.close()``). Raises VisionRenderError when no headless OpenGL backend works.
    """
    return scene_renderer(scene).render(qpos)


def scene_renderer(scene: VisionScene) -> EgocentricRenderer:
    """``scene``'s egocentric renderer (created, with its OpenGL context, on first call; ``scene.close()`` frees it)."""
    if scene._renderer is None:
        scene._renderer = EgocentricRenderer(scene)
    return scene._renderer
