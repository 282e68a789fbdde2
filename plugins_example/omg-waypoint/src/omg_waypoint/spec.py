"""``WaypointSpec``: the contract OMG sees (what the modality is, how input becomes a Condition, its modules)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from omg_core.conditioning import Condition
from omg_core.model.adapters import FiLMAdapter, FrameMLPEncoder
from omg_core.plugins.spec import ConditionError, ModalitySpec, MotionWindow
from omg_waypoint.config import WaypointConfig
from omg_waypoint.waypoints import (
    FEATURE_DIM,
    Waypoints,
    canonical_waypoint_features,
    load_waypoints,
    waypoint_features,
)

__all__ = ["WaypointEncoder", "WaypointSpec", "derived_waypoint_mask"]

# Every 0.5 s at 30 FPS: the "keyframes" pattern of derived training targets.
_KEYFRAME_STRIDE = 15


class WaypointEncoder(FrameMLPEncoder):
    """Condition value ``[B,H,5]`` -> ``[B,H,width]``: a per-frame MLP (the adapter zeroes masked frames)."""

    def __init__(self, width: int, layers: int) -> None:
        super().__init__(FEATURE_DIM, width, layers, name="waypoint")


def _window_keys(anchor_qpos: Tensor) -> list[int]:
    """A well-mixed integer per window, from the bits of its anchor ``[B,36]``.

    Derived targets need a per-window random pattern that is the same on every rank, every
    epoch and after a resume, without a generator threaded through the trainer: the anchor
    pose identifies the window, so hashing it gives exactly that.
    """
    bits = anchor_qpos.detach().to(torch.float32).cpu().contiguous().view(torch.int32).to(torch.int64)  # [B,36]
    mixed = np.asarray(bits.numpy(), dtype=np.uint64)
    with np.errstate(over="ignore"):
        key = np.zeros(mixed.shape[0], dtype=np.uint64)
        for column in range(mixed.shape[1]):  # FNV-style fold: every channel changes the key
            key = (key ^ mixed[:, column]) * np.uint64(0x100000001B3)
    return [int(k % np.uint64(2**31 - 1)) for k in key]


def derived_waypoint_mask(anchor_qpos: Tensor, horizon: int, targets: str) -> tuple[Tensor, Tensor]:
    """Which future frames carry a waypoint ``[B,H]`` and which samples keep the heading ``[B]``, per ``targets``.

    'mixed' teaches the model every way users give waypoints: dense paths, keyframes every
    0.5 s, only the end point, or a few random frames; half the windows without heading.
    """
    size = anchor_qpos.shape[0]
    mask = torch.zeros(size, horizon, dtype=torch.bool)
    heading = torch.ones(size, dtype=torch.bool)
    if targets == "dense":
        mask[:] = True
        return mask, heading
    if targets == "final":
        mask[:, -1] = True
        return mask, heading
    for row, key in enumerate(_window_keys(anchor_qpos)):
        pattern = key % 4
        heading[row] = (key // 4) % 2 == 0
        if pattern == 0:
            mask[row] = True
        elif pattern == 1:
            mask[row, torch.arange(horizon - 1, -1, -_KEYFRAME_STRIDE)] = True  # ends on the final frame
        elif pattern == 2:
            mask[row, -1] = True
        else:
            generator = torch.Generator().manual_seed(key)
            count = int(torch.randint(1, 5, (1,), generator=generator))
            mask[row, torch.randperm(horizon, generator=generator)[:count]] = True
    return mask, heading


class WaypointSpec(ModalitySpec):
    """Root-path / waypoint commands: target pelvis ground position (+ heading) per future frame.

    Raw input: a waypoint file (.json/.npz/.npy), a mapping ``{'t' | 'frame', 'xy', 'heading'?}``
    or :class:`~omg_waypoint.waypoints.Waypoints`, in the world frame; the runtime supplies each
    plan's anchor. Condition: ``value`` [B,H,5] ``[x, y, cos ψ, sin ψ, has_heading]`` in the
    anchor's canonical frame, ``mask`` [B,H] True at waypoint frames. Encoder: per-frame MLP;
    adapter: zero-initialized per-layer FiLM, so adding it to a trained model changes nothing
    until it trains. From motion: the window's own future root path.
    """

    name = "waypoint"
    interface = "frame"  # aligned with the H future frames, like Kimodo's path constraints
    config_class = WaypointConfig

    def input_dim(self, config: WaypointConfig) -> int:
        return FEATURE_DIM

    def preprocess(self, raw: Any, config: WaypointConfig, *, horizon: int, fps: float) -> Condition:
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ConditionError(f"waypoint: horizon must be a positive int, got {horizon!r}")
        if not (np.isfinite(fps) and fps > 0):
            raise ConditionError(f"waypoint: fps must be finite and > 0, got {fps!r}")
        features, mask = waypoint_features(Waypoints.from_raw(raw), horizon=horizon, fps=fps)  # (H, 5), (H,)
        return Condition(value=features[None], mask=mask[None])  # [H,5] -> [1,H,5], mask [1,H]

    def from_cli(self, value: str) -> Waypoints:
        # Loaded here (not as a path string) so errors name the file up front and the runtime
        # can re-anchor the waypoints at every plan (Waypoints.with_anchor).
        return load_waypoints(value)

    def from_motion(self, window: MotionWindow, config: WaypointConfig) -> Condition:
        from omg_core.motion.rotations import quat_yaw

        future = window.future_qpos.double()  # [B,H,36]
        xy = future[..., :2]  # [B,H,2] world pelvis ground position
        yaw = quat_yaw(future[..., 3:7])  # [B,H] world pelvis heading
        mask, keep_heading = derived_waypoint_mask(window.anchor_qpos, window.horizon, config.targets)
        yaw = torch.where(keep_heading[:, None], yaw, float("nan"))  # [B] -> [B,1]: free heading
        features = canonical_waypoint_features(xy, yaw, window.anchor_qpos.double()).float()  # [B,H,5]
        features = torch.where(mask[..., None], features, 0.0)  # frames without a waypoint hold zeros, like preprocess
        return Condition(value=features, mask=mask)

    def _encoder_dim(self, config: WaypointConfig, hidden_dim: int) -> int:
        return config.encoder_dim if config.encoder_dim is not None else hidden_dim

    def build_encoder(self, config: WaypointConfig, hidden_dim: int) -> nn.Module:
        return WaypointEncoder(self._encoder_dim(config, hidden_dim), config.encoder_layers)

    def build_adapter(self, config: WaypointConfig, hidden_dim: int, num_layers: int) -> nn.Module:
        return FiLMAdapter(self._encoder_dim(config, hidden_dim), hidden_dim, num_layers)

    def null_condition(self, config: WaypointConfig, batch_size: int, horizon: int) -> Condition:
        return Condition(
            value=torch.zeros(batch_size, horizon, FEATURE_DIM),
            mask=torch.zeros(batch_size, horizon, dtype=torch.bool),
        )

    def example_input(self, config: WaypointConfig, horizon: int, fps: float) -> Waypoints:
        from omg_core.motion.g1 import G1

        # A robot at (0.5, -0.2) facing 90° left; go 0.6 m forward by mid-plan, then 1 m and turn back to +x.
        anchor = np.array(G1.load().stand_qpos, dtype=np.float64)
        anchor[:2] = (0.5, -0.2)
        anchor[3:7] = (np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4))
        end = horizon / fps
        return Waypoints(
            times=np.array([end / 2, end]),
            xy=np.array([[0.5, 0.4], [0.6, 0.8]]),
            heading=np.array([np.nan, 0.0]),
            anchor_qpos=anchor,
        )
