"""Where a Pico headset and two controllers would sit if the G1 wore them: the one definition in ``omg_core``.

G1 geometry, so it lives with the motion space: the pico task of ``omg eval``
builds its inputs and its keypoint error from these G1-proxy devices, and the
``pico`` modality plugin builds its paired training data from them
(``omg_modalities.pico.proxy`` imports :data:`G1_PROXY_DEVICE_FRAMES` from here;
``omg_core`` never imports a plugin, and a plugin imports no eval internals).

- the **headset** at the centre of the G1's head shell, a fixed point above
  ``torso_link`` (the head is welded to it): ``torso_link`` + (0.008, 0, 0.375) m,
  with the torso's orientation;
- each **controller** at the palm, 0.10 m along the ``*_wrist_yaw_link``'s x
  axis, with that link's orientation.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["G1_PROXY_DEVICE_FRAMES", "g1_proxy_device_poses", "proxy_device_poses"]

G1_PROXY_DEVICE_FRAMES: dict[str, tuple[str, tuple[float, float, float]]] = {
    "head": ("torso_link", (0.008, 0.0, 0.375)),
    "left_hand": ("left_wrist_yaw_link", (0.10, 0.0, 0.0)),
    "right_hand": ("right_wrist_yaw_link", (0.10, 0.0, 0.0)),
}
"""Device -> (G1 link it is fixed to, offset in that link's frame in metres); its orientation is the link's."""


def g1_proxy_device_poses(qpos: Any, g1: Any = None) -> tuple[Any, Any]:
    """Proxy device poses of G1 poses: qpos ``(..., 36)`` -> positions ``(..., 3, 3)``, quaternions wxyz ``(..., 3, 4)``.

    Devices in :data:`G1_PROXY_DEVICE_FRAMES` order (head, left hand, right hand),
    world frame. ``g1``: the robot whose FK to use (default ``G1.load()``). Torch
    in, torch out (batched, differentiable); numpy in gives float64 numpy.
    """
    from omg_core.motion.g1 import G1  # imports MuJoCo: only when a proxy is made
    from omg_core.motion.rotations import quat_rotate

    if isinstance(qpos, np.ndarray):
        positions, quaternions = g1_proxy_device_poses(torch.as_tensor(qpos, dtype=torch.float64), g1)
        return positions.numpy(), quaternions.numpy()
    robot = g1 if g1 is not None else G1.load()
    body_pos, body_quat = robot.fk_full(qpos)  # (..., 30, 3), (..., 30, 4)
    links = [robot.body_index(link) for link, _ in G1_PROXY_DEVICE_FRAMES.values()]
    offsets = torch.tensor(
        [offset for _, offset in G1_PROXY_DEVICE_FRAMES.values()], dtype=body_pos.dtype, device=body_pos.device
    )  # (3, 3)
    link_pos, link_quat = body_pos[..., links, :], body_quat[..., links, :]  # (..., 3, 3), (..., 3, 4)
    return link_pos + quat_rotate(link_quat, offsets.expand_as(link_pos)), link_quat


def proxy_device_poses(qpos: np.ndarray, g1: Any) -> np.ndarray:
    """G1-proxy devices ``(T, 3, 7)`` [x, y, z, qw, qx, qy, qz] (head, left hand, right hand) of qpos ``(T, 36)``."""
    positions, quaternions = g1_proxy_device_poses(np.asarray(qpos, dtype=np.float64), g1)  # (T, 3, 3), (T, 3, 4)
    return np.concatenate([positions, quaternions], axis=-1)  # (T, 3, 7)
