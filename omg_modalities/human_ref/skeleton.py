"""The 22-joint human skeleton of the ``human_ref`` modality and the mappings onto it.

The modality's skeleton is the 22 body joints of SMPL / SMPL-H / SMPL-X (their
first 22 joints are the same body joints in the same order), so AMASS-style
joint exports feed it directly. Other skeletons are mapped onto those 22:

- the 53-joint Mixamo rig of the holosoma mocap (``MIXAMO_JOINT_NAMES``) by
  :data:`MIXAMO_TO_SMPL`: each SMPL joint is one Mixamo joint or the mean of
  two (Mixamo's spine has two joints between hips and neck where SMPL has
  three, so SMPL's ``spine2`` is the midpoint of Mixamo's ``Spine`` and
  ``Spine1``);
- the Unitree G1's links by :func:`omg_modalities.human_ref.proxy.g1_proxy_human_joints`
  (a proxy for making paired training data, not a human).

Everything here is in metres, z up.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from omg_core.plugins.spec import ConditionError

__all__ = [
    "MIXAMO_JOINT_NAMES",
    "MIXAMO_TO_SMPL",
    "NUM_JOINTS",
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "mixamo_to_smpl_joints",
    "select_smpl_joints",
]

SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
)
NUM_JOINTS = len(SMPL_JOINT_NAMES)  # 22

# Kinematic parent of each SMPL joint (-1 for the pelvis): the bones used for plausibility checks.
SMPL_PARENTS: tuple[int, ...] = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)

_FINGERS = tuple(
    f"{finger}{segment}" for finger in ("Thumb", "Index", "Middle", "Ring", "Pinky") for segment in (1, 2, 3)
)

# Joint order of the holosoma-retargeting mocap arrays (T, 53, 3).
MIXAMO_JOINT_NAMES: tuple[str, ...] = (
    ("Hips", "Spine", "Spine1", "Neck", "Head")
    + ("LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand")
    + tuple(f"LeftHand{finger}" for finger in _FINGERS)
    + ("RightShoulder", "RightArm", "RightForeArm", "RightHand")
    + tuple(f"RightHand{finger}" for finger in _FINGERS)
    + ("LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase")
    + ("LeftFootMod", "RightFootMod")
)

# SMPL joint -> the Mixamo joint(s) whose mean gives it. Mixamo's "Arm" is the upper arm
# (shoulder joint), "ForeArm" starts at the elbow, "Hand" at the wrist, "UpLeg" at the hip,
# "Leg" at the knee, "Foot" at the ankle and "ToeBase" at the ball of the foot (SMPL's foot).
MIXAMO_TO_SMPL: Mapping[str, tuple[str, ...]] = {
    "pelvis": ("Hips",),
    "left_hip": ("LeftUpLeg",),
    "right_hip": ("RightUpLeg",),
    "spine1": ("Spine",),
    "left_knee": ("LeftLeg",),
    "right_knee": ("RightLeg",),
    "spine2": ("Spine", "Spine1"),
    "left_ankle": ("LeftFoot",),
    "right_ankle": ("RightFoot",),
    "spine3": ("Spine1",),
    "left_foot": ("LeftToeBase",),
    "right_foot": ("RightToeBase",),
    "neck": ("Neck",),
    "left_collar": ("LeftShoulder",),
    "right_collar": ("RightShoulder",),
    "head": ("Head",),
    "left_shoulder": ("LeftArm",),
    "right_shoulder": ("RightArm",),
    "left_elbow": ("LeftForeArm",),
    "right_elbow": ("RightForeArm",),
    "left_wrist": ("LeftHand",),
    "right_wrist": ("RightHand",),
}


def _check_points(points: np.ndarray, what: str, joints: int | None) -> None:
    if points.ndim != 3 or points.shape[2] != 3 or (joints is not None and points.shape[1] != joints):
        expected = f"(T, {joints}, 3)" if joints is not None else "(T, J, 3)"
        raise ConditionError(f"human_ref: {what}: expected joint positions {expected}, got shape {points.shape}")


def _mean_of_names(points: np.ndarray, names: tuple[str, ...], index: Mapping[str, int]) -> np.ndarray:
    return points[:, [index[name] for name in names]].mean(axis=1)  # (T, k, 3) -> (T, 3)


def mixamo_to_smpl_joints(points: np.ndarray, joint_names: tuple[str, ...] = MIXAMO_JOINT_NAMES) -> np.ndarray:
    """Mixamo-rig joint positions ``(T, J, 3)`` -> the 22 SMPL joints ``(T, 22, 3)`` by :data:`MIXAMO_TO_SMPL`.

    ``joint_names`` gives the order of the J input joints (default: the 53 of the
    holosoma mocap); it must contain every Mixamo joint the mapping uses.
    """
    points = np.asarray(points)
    _check_points(points, "Mixamo joints", len(joint_names))
    index = {name: i for i, name in enumerate(joint_names)}
    needed = sorted({name for names in MIXAMO_TO_SMPL.values() for name in names})
    missing = [name for name in needed if name not in index]
    if missing:
        raise ConditionError(f"human_ref: Mixamo joints: missing {missing} (needed for the 22-joint mapping)")
    mapped = [_mean_of_names(points, MIXAMO_TO_SMPL[name], index) for name in SMPL_JOINT_NAMES]
    return np.stack(mapped, axis=1).astype(np.float32)  # 22 x (T, 3) -> (T, 22, 3)


def select_smpl_joints(points: np.ndarray, joint_names: tuple[str, ...] | None = None) -> np.ndarray:
    """The 22 SMPL body joints ``(T, 22, 3)`` out of ``(T, J, 3)`` positions of a SMPL-family or Mixamo skeleton.

    Without ``joint_names`` the first 22 joints are taken (SMPL, SMPL-H and SMPL-X
    all start with the 22 body joints), except for J = 53, the holosoma Mixamo rig.
    With ``joint_names`` joints are picked by name: the SMPL names (any of the
    SMPL-X exports' spellings below) or the Mixamo names.
    """
    points = np.asarray(points)
    _check_points(points, "joints", None)
    if joint_names is None:
        if points.shape[1] == len(MIXAMO_JOINT_NAMES):
            return mixamo_to_smpl_joints(points)
        if points.shape[1] < NUM_JOINTS:
            raise ConditionError(
                f"human_ref: joints: expected at least the {NUM_JOINTS} SMPL body joints (T, >=22, 3), "
                f"got shape {points.shape}"
            )
        return np.ascontiguousarray(points[:, :NUM_JOINTS]).astype(np.float32)
    names = tuple(str(name) for name in joint_names)
    if len(names) != points.shape[1]:
        raise ConditionError(
            f"human_ref: joint_names has {len(names)} names but the joints array has {points.shape[1]} joints"
        )
    index = {name.lower(): i for i, name in enumerate(names)}
    if all(name in index for name in SMPL_JOINT_NAMES):
        picked = points[:, [index[name] for name in SMPL_JOINT_NAMES]]  # (T, J, 3) -> (T, 22, 3)
        return np.ascontiguousarray(picked).astype(np.float32)
    if all(name in names for name in ("Hips", "LeftUpLeg", "RightUpLeg", "Spine1")):
        return mixamo_to_smpl_joints(points, names)
    missing = [name for name in SMPL_JOINT_NAMES if name not in index]
    raise ConditionError(
        f"human_ref: joint_names matches neither the SMPL body joints (missing {missing}) nor the Mixamo rig"
    )
