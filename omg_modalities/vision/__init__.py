"""The ``vision`` modality: egocentric RGB + a target-colour command for perceptive locomotion.

Registered through the ``omg`` entry point group like any third-party plugin
(``vision = "omg_modalities.vision"``). Context interface: 64×64 RGB is cut into
8×8 patches (64 tokens) plus one command token (yellow / blue / red), encoded by a
small transformer and attended by every block in a separate visual cross-attention
whose output is scaled by a learnable gate (0.05 at init, the paper's).

The MuJoCo side — the target-square scene around the G1 and the torso-mounted
camera — lives in :mod:`omg_modalities.vision.scene` and
:mod:`omg_modalities.vision.camera`; they import ``mujoco`` only when used::

    from omg_modalities.vision import build_vision_scene, render_egocentric
    scene = build_vision_scene(seed=3)
    image = render_egocentric(qpos36, scene)        # (64, 64, 3) uint8
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from omg_core.plugins import hookimpl
from omg_modalities.vision.config import DEFAULT_COMMANDS, VisionConfig
from omg_modalities.vision.preprocess import VisionInput
from omg_modalities.vision.spec import VisionSpec

if TYPE_CHECKING:
    from omg_modalities.vision.camera import (
        EgocentricRenderer,
        VisionRenderError,
        available_backend,
        render_egocentric,
    )
    from omg_modalities.vision.scene import (
        TARGET_COLORS,
        TargetSquare,
        VisionScene,
        VisionSceneConfig,
        build_vision_scene,
        sample_targets,
    )

__all__ = [
    "DEFAULT_COMMANDS",
    "TARGET_COLORS",
    "EgocentricRenderer",
    "TargetSquare",
    "VisionConfig",
    "VisionInput",
    "VisionRenderError",
    "VisionScene",
    "VisionSceneConfig",
    "VisionSpec",
    "available_backend",
    "build_vision_scene",
    "omg_register_modalities",
    "render_egocentric",
    "sample_targets",
]

# Public names served from the MuJoCo modules on first use (keeps plugin loading free of mujoco).
_LAZY = {
    "EgocentricRenderer": "camera",
    "VisionRenderError": "camera",
    "available_backend": "camera",
    "render_egocentric": "camera",
    "TARGET_COLORS": "scene",
    "TargetSquare": "scene",
    "VisionScene": "scene",
    "VisionSceneConfig": "scene",
    "build_vision_scene": "scene",
    "sample_targets": "scene",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        module = importlib.import_module(f"omg_modalities.vision.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@hookimpl
def omg_register_modalities(register):
    register(VisionSpec())
