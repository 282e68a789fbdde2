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
and named so everywhere. The one definition lives in
``omg_core.motion.proxy_devices`` (``omg eval``'s pico task uses the same devices).
"""

from __future__ import annotations

from omg_core.motion.proxy_devices import G1_PROXY_DEVICE_FRAMES
from omg_core.motion.proxy_devices import g1_proxy_device_poses as g1_proxy_pico_keypoints

__all__ = ["G1_PROXY_DEVICE_FRAMES", "g1_proxy_pico_keypoints"]
