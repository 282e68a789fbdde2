"""A G1 -> Pico *proxy*: where a headset and two controllers would be if the G1 wore them.

For paired training data from G1 motion (there is no recorded Pico data
paired with G1 motion here), :func:`g1_proxy_pico_keypoints` places

- the **headset** at the centre of the G1's head shell, a fixed point above
  the ``torso_link`` (the head is welded to it): ``torso_link`` + (0.008, 0, 0.375) m,
  with the torso's orientation;
- each **controller** at the palm, 0.10 m along the ``*_wrist_yaw_link``'s x
  axis (the centre of the G1 hand), with that link's orientation (x along the
  hand, z up with the arm hanging and the palm facing in).

These are proxies for a human's devices (the G1's proportions, its frames),
and named so everywhere.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

if TYPE_CHECKING:
    from omg_core.motion.g1 import G1

__all__ = ["G1_PROXY_DEVICE_FRAMES", "g1_proxy_pico_keypoints"]

# Device -> (G1 link it is fixed to, offset in that link's frame in metres); orientation = the link's.
G1_PROXY_DEVICE_FRAMES: dict[str, tuple[str, tuple[float, float, float]]] = {
    "head": ("torso_link", (0.008, 0.0, 0.375)),
    "left_hand": ("left_wrist_yaw_link", (0.10, 0.0, 0.0)),
    "right_hand": ("right_wrist_yaw_link", (0.10, 0.0, 0.0)),
}


def g1_proxy_pico_keypoints(
    qpos: Tensor | np.ndarray, g1: G1 | None = None
) -> tuple[Tensor, Tensor] | tuple[np.ndarray, np.ndarray]:
    """Proxy Pico poses of G1 poses: qpos ``(..., 36)`` -> positions ``(..., 3, 3)``, quaternions wxyz ``(..., 3, 4)``.

    Devices in ``PICO_DEVICES`` order (head, left hand, right hand), world frame;
    see the module docstring for where they sit. ``g1``: the robot model whose FK
    to use (default ``G1.load()``). Torch in, torch out (batched, differentiable);
    numpy in gives float64 numpy.
    """
    from omg_core.motion.g1 import G1  # imports MuJoCo: only when a proxy is made
    from omg_core.motion.rotations import quat_rotate

    if isinstance(qpos, np.ndarray):
        positions, quaternions = g1_proxy_pico_keypoints(torch.as_tensor(qpos, dtype=torch.float64), g1)
        return positions.numpy(), quaternions.numpy()
    robot = g1 if g1 is not None else G1.load()
    body_pos, body_quat = robot.fk_full(qpos)  # (..., 30, 3), (..., 30, 4)
    links = [robot.body_index(link) for link, _ in G1_PROXY_DEVICE_FRAMES.values()]
    offsets = torch.tensor(
        [offset for _, offset in G1_PROXY_DEVICE_FRAMES.values()], dtype=body_pos.dtype, device=body_pos.device
    )  # (3, 3)
    link_pos = body_pos[..., links, :]  # (..., 3, 3)
    link_quat = body_quat[..., links, :]  # (..., 3, 4)
    positions = link_pos + quat_rotate(link_quat, offsets.expand_as(link_pos))
    return positions, link_quat
