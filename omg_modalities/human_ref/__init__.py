"""The ``human_ref`` modality: a human reference motion (22 joints, 66-D per frame) for the robot to follow.

Registered through the ``omg`` entry point group like any third-party plugin
(``human_ref = "omg_modalities.human_ref"``). Frame interface: per future
frame, the 22 SMPL body joints in the motion's canonical frame (the anchor =
the last history frame: root position and heading), a per-frame MLP, and a
zero-initialized per-layer FiLM adapter (paper: dropout 0.5).

Inputs are world-frame joints plus the anchor::

    from omg_modalities.human_ref import load_human_reference
    ref = load_human_reference("walk.npz", up_axis="y")          # AMASS-style joints, its fps
    ref = ref.with_anchor(history_qpos[-1], align_to_anchor=True)  # put it where the robot stands
    condition = get_modality("human_ref").preprocess(ref, config, horizon=60, fps=30)

Paired training data comes from G1 motion through a documented *proxy*
skeleton on the robot's links, :func:`g1_proxy_human_joints`. See
``docs/modalities/human_ref.md``.
"""

from __future__ import annotations

from omg_core.plugins import hookimpl
from omg_modalities.human_ref.canonical import (
    FEATURE_DIM,
    human_anchor_qpos,
    human_heading,
    human_ref_features,
    human_ref_joints,
)
from omg_modalities.human_ref.config import HumanRefConfig
from omg_modalities.human_ref.proxy import G1_PROXY_LINKS, G1_PROXY_TORSO_OFFSETS, g1_proxy_human_joints
from omg_modalities.human_ref.reference import (
    HumanReference,
    bone_lengths,
    load_human_reference,
    resample_positions,
    y_up_to_z_up,
)
from omg_modalities.human_ref.skeleton import (
    MIXAMO_JOINT_NAMES,
    MIXAMO_TO_SMPL,
    NUM_JOINTS,
    SMPL_JOINT_NAMES,
    SMPL_PARENTS,
    mixamo_to_smpl_joints,
    select_smpl_joints,
)
from omg_modalities.human_ref.spec import HumanRefSpec, preprocess_human_ref

__all__ = [
    "FEATURE_DIM",
    "G1_PROXY_LINKS",
    "G1_PROXY_TORSO_OFFSETS",
    "MIXAMO_JOINT_NAMES",
    "MIXAMO_TO_SMPL",
    "NUM_JOINTS",
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "HumanRefConfig",
    "HumanRefSpec",
    "HumanReference",
    "bone_lengths",
    "g1_proxy_human_joints",
    "human_anchor_qpos",
    "human_heading",
    "human_ref_features",
    "human_ref_joints",
    "load_human_reference",
    "mixamo_to_smpl_joints",
    "omg_register_eval_tasks",
    "omg_register_modalities",
    "preprocess_human_ref",
    "resample_positions",
    "select_smpl_joints",
    "y_up_to_z_up",
]


@hookimpl
def omg_register_modalities(register):
    """Register the ``human_ref`` modality."""
    register(HumanRefSpec())


@hookimpl
def omg_register_eval_tasks(register):
    """Register ``omg eval --task human_ref``."""
    from omg_modalities.human_ref.eval_task import HumanRefTask

    register(HumanRefTask())
