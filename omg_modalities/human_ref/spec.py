"""``HumanRefSpec``: human reference motion (22 joints, 66-D per frame) as a frame-aligned FiLM condition."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from omg_core.conditioning import Condition
from omg_core.model.adapters import AdaLNAdapter, FiLMAdapter, FrameEmbedder, PerLayerFiLMAdapter
from omg_core.plugins.signals import SignalSpec
from omg_core.plugins.spec import ConditionError, ModalitySpec, OfficialKeys
from omg_modalities.human_ref.canonical import FEATURE_DIM, human_anchor_qpos, human_ref_features
from omg_modalities.human_ref.config import HumanRefConfig
from omg_modalities.human_ref.encoder import FrameMLPEncoder
from omg_modalities.human_ref.reference import HumanReference

__all__ = ["HumanRefSpec", "example_reference"]


def _check_window(horizon: int, fps: float) -> None:
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise ConditionError(f"human_ref: horizon must be a positive int, got {horizon!r}")
    if not (np.isfinite(fps) and fps > 0):
        raise ConditionError(f"human_ref: fps must be finite and > 0, got {fps!r}")


def preprocess_human_ref(raw: Any, *, horizon: int, fps: float) -> Condition:
    """One human reference -> Condition(value [1,H,66] canonical joints, mask [1,H] frames it covers).

    The reference is sampled at ``start_time + k / fps`` (linear interpolation),
    optionally aligned to the anchor, then canonicalized by the anchor.
    """
    _check_window(horizon, fps)
    reference = HumanReference.from_raw(raw)
    if reference.anchor_qpos is None:
        raise ConditionError(
            "human_ref: anchor_qpos is missing: the joints are in the world frame and are canonicalized by the "
            "robot's last history frame; pass it, e.g. reference.with_anchor(history_qpos[-1]) or "
            "{'joints': ..., 'fps': ..., 'anchor_qpos': (36,)}"
        )
    window, valid = reference.window(horizon, fps)  # (H, 22, 3), (H,)
    if not valid.any():
        raise ConditionError(
            f"human_ref: start_time {reference.start_time:.3f} s is past the end of the reference "
            f"({reference.duration:.3f} s, {reference.num_frames} frames at {reference.fps:g} fps)"
        )
    joints = torch.from_numpy(window.astype(np.float64))
    anchor = torch.tensor(reference.anchor_qpos)  # (36,) float64
    if reference.align_to_anchor:
        anchor = human_anchor_qpos(joints[0], anchor)
    features = human_ref_features(joints, anchor)  # (H, 66)
    features = torch.where(torch.from_numpy(valid)[:, None], features, 0.0).to(torch.float32)
    return Condition(value=features[None], mask=torch.from_numpy(valid)[None])  # [H,66] -> [1,H,66], mask [1,H]


def example_reference(horizon: int, fps: float) -> HumanReference:
    """A short, deterministic reference: the G1 proxy of a standing robot waving its right arm, with its anchor."""
    from omg_core.motion.g1 import G1
    from omg_modalities.human_ref.proxy import g1_proxy_human_joints

    g1 = G1.load()
    frames = max(horizon, 2)
    qpos = np.repeat(np.asarray(g1.stand_qpos)[None], frames, axis=0)  # (36,) -> (T, 36)
    phase = np.linspace(0.0, 2.0 * np.pi, frames)
    shoulder_roll = 7 + g1.joint_index("right_shoulder_roll_joint")
    qpos[:, shoulder_roll] = -0.2 - 0.8 * (1.0 - np.cos(phase)) / 2.0  # raise the arm sideways and back
    joints = g1_proxy_human_joints(qpos, g1)
    return HumanReference(joints=joints, fps=fps, anchor_qpos=np.asarray(g1.stand_qpos))


class HumanRefSpec(ModalitySpec):
    """Human reference motion: 22 SMPL body joints per future frame, canonicalized by the motion's anchor.

    Raw input: a :class:`~omg_modalities.human_ref.reference.HumanReference`
    (joints ``(T, 22, 3)`` in the robot's world frame, their fps, the anchor qpos)
    or a mapping ``{"joints" | "points" | "path", "fps", "anchor_qpos", ...}``.
    Condition: ``value`` [B,H,66] canonical joint positions (m), ``mask`` [B,H].
    Encoder: per-frame MLP; adapter: zero-init per-layer FiLM (paper) or AdaLN.
    """

    name = "human_ref"
    interface = "frame"
    config_class = HumanRefConfig
    cli_help = "Human reference joints (.npy/.npz); placed at the robot (align_to_anchor) at every plan"
    cli_options = (("fps", "Frame rate of a --human-ref .npy file"),)
    # World-frame joints recorded with the motion: a sidecar's human_ref entry, <clip>.human.npy, or the
    # OMG-Data LeRobot column; from_signals makes them canonical by each window's anchor.
    signals = (
        SignalSpec(
            "human",
            FEATURE_DIM,
            frame_shape=(FEATURE_DIM // 3, 3),
            description="22 world-frame human joints (SMPL order, m), z up",
            lerobot_column="omg.humanref.motion",
            lerobot_mask_column="omg.condition.has_humanref",
        ),
    )

    def from_signals(self, signals: Mapping[str, Condition], window: Any, config: HumanRefConfig) -> Condition:
        stored = signals["human"]  # value [B,H,66] world-frame joints, mask [B,H]
        if window is None:
            raise ConditionError("human_ref: the stored joints are world-frame; the batch needs qpos/anchor_qpos")
        joints = stored.value.reshape(stored.value.shape[:2] + (FEATURE_DIM // 3, 3))  # [B,H,66] -> [B,H,22,3]
        features = human_ref_features(joints, window.anchor_qpos.to(joints.dtype))  # [B,H,66] canonical
        return Condition(value=features * stored.mask[..., None], mask=stored.mask)  # zeros where absent

    def from_cli(self, value: str) -> dict[str, Any]:
        return self.from_cli_options(value, {})

    def from_cli_options(self, value: str, options: Mapping[str, str]) -> dict[str, Any]:
        # A recording comes from another world frame: align it to the robot at every plan.
        raw: dict[str, Any] = {"path": value, "align_to_anchor": True}
        unknown = sorted(set(options) - {"fps"})
        if unknown:
            raise ConditionError(f"human_ref: unknown option(s) {unknown}; it takes fps")
        if "fps" in options:
            try:
                fps = float(options["fps"])
            except ValueError:
                raise ConditionError(f"--human-ref-fps: expected a frame rate, got {options['fps']!r}") from None
            if not (np.isfinite(fps) and fps > 0):
                raise ConditionError(f"--human-ref-fps: expected a finite frame rate > 0, got {options['fps']!r}")
            raw["fps"] = fps
        return raw

    def input_dim(self, config: HumanRefConfig) -> int:
        return FEATURE_DIM

    def preprocess(self, raw: Any, config: HumanRefConfig, *, horizon: int, fps: float) -> Condition:
        return preprocess_human_ref(raw, horizon=horizon, fps=fps)

    def _encoder_dim(self, config: HumanRefConfig, hidden_dim: int) -> int:
        return config.encoder_dim if config.encoder_dim is not None else hidden_dim

    def build_encoder(self, config: HumanRefConfig, hidden_dim: int) -> nn.Module:
        if config.architecture == "official":
            return FrameEmbedder(FEATURE_DIM, hidden_dim, dropout=0.1, name=self.name)
        return FrameMLPEncoder(
            FEATURE_DIM, self._encoder_dim(config, hidden_dim), config.encoder_layers, name=self.name
        )

    def build_adapter(self, config: HumanRefConfig, hidden_dim: int, num_layers: int) -> nn.Module:
        if config.architecture == "official":
            return PerLayerFiLMAdapter(hidden_dim, num_layers)
        adapter = FiLMAdapter if config.adapter == "film" else AdaLNAdapter
        return adapter(self._encoder_dim(config, hidden_dim), hidden_dim, num_layers)

    def official_keys(self) -> OfficialKeys:
        # The release calls this modality "human_motion" (66-D: 22 joints x xyz).
        return OfficialKeys(
            keys=(
                *(
                    (f"human_motion_embedder.{i}.{p}", f"encoder.net.{i}.{p}")
                    for i in (0, 1, 4)
                    for p in ("weight", "bias")
                ),
                *(
                    (f"denoiser.layers.{{layer}}.human_motion_film.{i}.{p}", f"adapter.layers.{{layer}}.{i}.{p}")
                    for i in (0, 1)
                    for p in ("weight", "bias")
                ),
            ),
            detect="human_motion_embedder.1.weight",
            onnx_inputs=("human_motion", "human_motion_mask"),
            absent_keys=tuple(
                f"denoiser.layers.{{layer}}.human_motion_film.{i}.{p}" for i in (0, 1) for p in ("weight", "bias")
            ),
        )

    def official_onnx_metadata(self, config: HumanRefConfig | None) -> dict[str, Any]:
        return {"use_human_motion": config is not None, "human_motion_dim": FEATURE_DIM if config is not None else 0}

    def official_config(self, shapes: dict[str, tuple[int, ...]], options: dict[str, str]) -> HumanRefConfig:
        # The release: human_motion_mask_prob 0.5, and a per-modality guidance default of 1.0.
        return HumanRefConfig(architecture="official", dropout=0.5, guidance_scale=1.0)

    def null_condition(self, config: HumanRefConfig, batch_size: int, horizon: int) -> Condition:
        return Condition(
            value=torch.zeros(batch_size, horizon, FEATURE_DIM),
            mask=torch.zeros(batch_size, horizon, dtype=torch.bool),
        )

    def example_input(self, config: HumanRefConfig, horizon: int, fps: float) -> HumanReference:
        return example_reference(horizon, fps)
