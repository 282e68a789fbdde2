"""``PicoSpec``: Pico VR keypoints (headset + two controllers, 18-D per frame) as a zero-init FiLM condition."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from omg_core.conditioning import Condition
from omg_core.model.adapters import AdaLNAdapter, FiLMAdapter, FrameMLPEncoder
from omg_core.plugins.spec import ConditionError, ModalitySpec, MotionWindow
from omg_modalities.pico.canonical import FEATURE_DIM, pico_features
from omg_modalities.pico.config import PicoConfig
from omg_modalities.pico.keypoints import PicoKeypoints

__all__ = ["PicoEncoder", "PicoSpec", "example_keypoints", "preprocess_pico"]


class PicoEncoder(FrameMLPEncoder):
    """Condition value ``[B,H,18]`` -> ``[B,H,width]``: a per-frame MLP (the adapter zeroes masked frames)."""

    def __init__(self, width: int, layers: int) -> None:
        super().__init__(FEATURE_DIM, width, layers, name="pico")


def preprocess_pico(raw: Any, *, horizon: int, fps: float) -> Condition:
    """One Pico recording -> Condition(value [1,H,18] canonical device poses, mask [1,H] frames it covers)."""
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ConditionError(f"pico: horizon must be a positive int, got {horizon!r}")
    if not (np.isfinite(fps) and fps > 0):
        raise ConditionError(f"pico: fps must be finite and > 0, got {fps!r}")
    keypoints = PicoKeypoints.from_raw(raw)
    if keypoints.anchor_qpos is None:
        raise ConditionError(
            "pico: anchor_qpos is missing: device poses are in the world frame and are canonicalized by the "
            "robot's last history frame; pass it, e.g. keypoints.with_anchor(history_qpos[-1]) or "
            "{'keypoints': ..., 'fps': ..., 'anchor_qpos': (36,)}"
        )
    positions, quaternions, valid = keypoints.window(horizon, fps)  # (H, 3, 3), (H, 3, 4), (H,)
    if not valid.any():
        start = keypoints.times[0] if keypoints.start_time is None else keypoints.start_time
        raise ConditionError(f"pico: start_time {start:.3f} s is after the last sample ({keypoints.times[-1]:.3f} s)")
    features = pico_features(
        torch.from_numpy(positions), torch.from_numpy(quaternions), torch.tensor(keypoints.anchor_qpos)
    )  # (H, 18)
    valid_mask = torch.from_numpy(valid)
    features = torch.where(valid_mask[:, None], features, 0.0).to(torch.float32)
    return Condition(value=features[None], mask=valid_mask[None])  # [H,18] -> [1,H,18], mask [1,H]


def example_keypoints(horizon: int, fps: float) -> PicoKeypoints:
    """A short, deterministic recording: the G1 proxy devices of a standing robot waving its right arm."""
    from omg_core.motion.g1 import G1
    from omg_modalities.pico.proxy import g1_proxy_pico_keypoints

    g1 = G1.load()
    frames = max(horizon, 2)
    qpos = np.repeat(np.asarray(g1.stand_qpos)[None], frames, axis=0)  # (36,) -> (T, 36)
    phase = np.linspace(0.0, 2.0 * np.pi, frames)
    qpos[:, 7 + g1.joint_index("right_shoulder_roll_joint")] = -0.2 - 0.8 * (1.0 - np.cos(phase)) / 2.0
    qpos[:, 7 + g1.joint_index("waist_yaw_joint")] = 0.3 * np.sin(phase)  # turn the head with the torso
    positions, quaternions = g1_proxy_pico_keypoints(qpos, g1)
    return PicoKeypoints(positions, quaternions, np.arange(frames) / fps, anchor_qpos=np.asarray(g1.stand_qpos))


class PicoSpec(ModalitySpec):
    """Pico teleoperation keypoints: headset + two controllers per future frame, canonicalized by the anchor.

    Raw input: :class:`~omg_modalities.pico.keypoints.PicoKeypoints` (world-frame
    device poses, their clock, the anchor qpos) or a mapping
    ``{"keypoints" (T, 3, 7) | "path", "fps" | "timestamps", "anchor_qpos", ...}``.
    Condition: ``value`` [B,H,18] (per device canonical position, yaw, tilt), ``mask`` [B,H].
    Encoder: per-frame MLP; adapter: zero-init per-layer FiLM (the paper's) or AdaLN.
    From motion (training on plain G1 motion): the G1 proxy devices of the future frames
    (:func:`~omg_modalities.pico.proxy.g1_proxy_pico_keypoints`), every frame valid.
    """

    name = "pico"
    interface = "frame"
    config_class = PicoConfig
    cli_help = "Pico VR keypoints recording (.npz)"

    def from_cli(self, value: str) -> dict[str, Any]:
        return {"path": value}

    def input_dim(self, config: PicoConfig) -> int:
        return FEATURE_DIM

    def preprocess(self, raw: Any, config: PicoConfig, *, horizon: int, fps: float) -> Condition:
        return preprocess_pico(raw, horizon=horizon, fps=fps)

    def _encoder_dim(self, config: PicoConfig, hidden_dim: int) -> int:
        return config.encoder_dim if config.encoder_dim is not None else hidden_dim

    def build_encoder(self, config: PicoConfig, hidden_dim: int) -> nn.Module:
        return PicoEncoder(self._encoder_dim(config, hidden_dim), config.encoder_layers)

    def build_adapter(self, config: PicoConfig, hidden_dim: int, num_layers: int) -> nn.Module:
        adapter = FiLMAdapter if config.adapter == "film" else AdaLNAdapter
        return adapter(self._encoder_dim(config, hidden_dim), hidden_dim, num_layers)

    def null_condition(self, config: PicoConfig, batch_size: int, horizon: int) -> Condition:
        return Condition(
            value=torch.zeros(batch_size, horizon, FEATURE_DIM),
            mask=torch.zeros(batch_size, horizon, dtype=torch.bool),
        )

    def from_motion(self, window: MotionWindow, config: PicoConfig) -> Condition:
        from omg_modalities.pico.proxy import g1_proxy_pico_keypoints

        # float64 FK and canonicalization, as preprocess does for recorded devices; the model trains in float32
        positions, quaternions = g1_proxy_pico_keypoints(window.future_qpos.double())  # [B,H,3,3], [B,H,3,4]
        features = pico_features(positions, quaternions, window.anchor_qpos.double()).float()  # [B,H,18]
        return Condition(value=features, mask=torch.ones(features.shape[:2], dtype=torch.bool))

    def example_input(self, config: PicoConfig, horizon: int, fps: float) -> PicoKeypoints:
        return example_keypoints(horizon, fps)
