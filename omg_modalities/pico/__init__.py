"""The ``pico`` modality: Pico VR teleoperation keypoints (headset + two controllers, 18-D per frame).

Registered through the ``omg`` entry point group like any third-party plugin
(``pico = "omg_modalities.pico"``). Frame interface: per future frame, each
device's position and orientation (yaw + tilt) in the motion's canonical frame (the
anchor = the last history frame: root position and heading), a per-frame MLP
and a zero-initialized per-layer FiLM adapter: the paper's fine-tuning
modality, added to a pretrained model without changing its output until it
trains (``omg finetune --modality pico``).

Inputs are world-frame device poses plus the anchor::

    from omg_modalities.pico import load_pico_keypoints
    keypoints = load_pico_keypoints("session.npz", convention="openxr").with_anchor(history_qpos[-1])
    condition = get_modality("pico").preprocess(keypoints, config, horizon=60, fps=30)

Paired training data comes from G1 motion through documented *proxy* devices
on the robot, :func:`g1_proxy_pico_keypoints`. See ``docs/modalities/pico.md``.
"""

from __future__ import annotations

from omg_core.plugins import hookimpl
from omg_modalities.pico.canonical import FEATURE_DIM, pico_features, pico_poses, yaw_tilt, yaw_tilt_to_quat
from omg_modalities.pico.config import PicoConfig
from omg_modalities.pico.keypoints import (
    NUM_DEVICES,
    OPENXR_TO_OMG,
    PICO_DEVICES,
    PicoKeypoints,
    load_pico_keypoints,
    openxr_to_omg,
)
from omg_modalities.pico.proxy import G1_PROXY_DEVICE_FRAMES, g1_proxy_pico_keypoints
from omg_modalities.pico.spec import PicoEncoder, PicoSpec, preprocess_pico

__all__ = [
    "FEATURE_DIM",
    "G1_PROXY_DEVICE_FRAMES",
    "NUM_DEVICES",
    "OPENXR_TO_OMG",
    "PICO_DEVICES",
    "PicoConfig",
    "PicoEncoder",
    "PicoKeypoints",
    "PicoSpec",
    "g1_proxy_pico_keypoints",
    "load_pico_keypoints",
    "omg_register_eval_tasks",
    "omg_register_modalities",
    "openxr_to_omg",
    "pico_features",
    "pico_poses",
    "preprocess_pico",
    "yaw_tilt",
    "yaw_tilt_to_quat",
]


@hookimpl
def omg_register_modalities(register):
    """Register the ``pico`` modality."""
    register(PicoSpec())


@hookimpl
def omg_register_eval_tasks(register):
    """Register ``omg eval --task pico``."""
    from omg_modalities.pico.eval_task import PicoTask

    register(PicoTask())
