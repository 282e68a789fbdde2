"""``VisionSpec``: the egocentric-RGB + target-command modality for perceptive locomotion (context tokens)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch
from torch import nn

from omg_core.conditioning import Condition
from omg_core.model.adapters import ContextProjector
from omg_core.plugins.spec import ConditionError, ModalitySpec
from omg_modalities.vision.config import VisionConfig
from omg_modalities.vision.encoder import PatchEncoder
from omg_modalities.vision.preprocess import COMMAND_KEY, VisionInput, preprocess_vision

__all__ = ["VisionSpec", "example_image"]


def example_image(size: int) -> np.ndarray:
    """A deterministic (size, size, 3) uint8 stand-in for an egocentric frame.

    Grey floor brightening towards the bottom, three adjacent squares (yellow, blue,
    red) across the middle: the layout the task's camera sees, without needing OpenGL.
    """
    rows = np.linspace(0.45, 0.8, size, dtype=np.float32)[:, None, None]  # [S,1,1]
    image = np.broadcast_to(rows, (size, size, 3)).copy()  # [S,1,1] -> [S,S,3]
    top, bottom = size * 3 // 8, size * 5 // 8
    thirds = np.linspace(size // 8, size - size // 8, 4).round().astype(int)
    for index, rgb in enumerate(((0.95, 0.8, 0.05), (0.1, 0.25, 0.95), (0.9, 0.1, 0.1))):
        image[top:bottom, thirds[index] : thirds[index + 1]] = rgb
    return (image * 255.0).round().astype(np.uint8)


class VisionSpec(ModalitySpec):
    """Egocentric RGB frame + categorical target command, attended through a gated visual cross-attention.

    Raw input: :class:`~omg_modalities.vision.preprocess.VisionInput` ``(image, command)``
    (or a pair / ``{"image", "command"}`` mapping), the image an (S, S, 3) uint8 / [0, 1]
    float array or an image file. Condition: ``value`` [B,3,S,S] float in [0, 1], ``mask``
    [B], ``extra["command"]`` [B] ids. Encoder: :class:`PatchEncoder` -> [B,P+1,embed_dim];
    adapter: ContextProjector with a learnable gate starting at ``gate_init`` (0.05): the backbone
    gives the tokens their own cross-attention in every block, its output scaled by the gate.
    """

    name = "vision"
    interface = "context"
    config_class = VisionConfig
    cli_help = "IMAGE:COMMAND, an egocentric frame and one of the model's commands"

    def input_dim(self, config: VisionConfig) -> int:
        return config.patch_dim

    def preprocess(self, raw: Any, config: VisionConfig, *, horizon: int, fps: float) -> Condition:
        # One frame conditions the whole window (the paper's "current mounted-camera frame").
        return preprocess_vision(raw, config)

    def from_cli(self, value: str) -> VisionInput:
        # "IMAGE:COMMAND" (e.g. frame.png:red); the command is checked against the config in preprocess.
        path, sep, command = value.rpartition(":")
        if not sep or not path or not command.strip():
            raise ConditionError(
                f"vision input {value!r}: expected IMAGE:COMMAND, an image file and one of the model's commands "
                "(see `omg plugins list`), e.g. frame.png:red"
            )
        if not os.path.isfile(path):
            raise ConditionError(f"vision input {value!r}: no image file {path!r}")
        return VisionInput(image=path, command=command)

    def build_encoder(self, config: VisionConfig, hidden_dim: int) -> nn.Module:
        return PatchEncoder(config)

    def build_adapter(self, config: VisionConfig, hidden_dim: int, num_layers: int) -> nn.Module:
        return ContextProjector(config.embed_dim, hidden_dim, gate_init=config.gate_init)

    def null_condition(self, config: VisionConfig, batch_size: int, horizon: int) -> Condition:
        size = config.image_size
        return Condition(
            value=torch.zeros(batch_size, 3, size, size),
            mask=torch.zeros(batch_size, dtype=torch.bool),
            extra={COMMAND_KEY: torch.zeros(batch_size, dtype=torch.long)},
        )

    def tasks(self) -> dict[str, Any]:
        # Imported on demand: the task modules need MuJoCo and onnxruntime only when they run.
        from omg_modalities.vision.perceptive.task import PerceptiveLocomotionTask

        return {PerceptiveLocomotionTask.name: PerceptiveLocomotionTask()}

    def example_input(self, config: VisionConfig, horizon: int, fps: float) -> VisionInput:
        return VisionInput(image=example_image(config.image_size), command=config.commands[0])
