"""The vision modality's typed config: image and patch geometry, encoder size, commands, gate."""

from __future__ import annotations

import re
from typing import Literal

from pydantic import Field, field_validator, model_validator

from omg_core.plugins.spec import ModalityConfig

__all__ = ["DEFAULT_COMMANDS", "VisionConfig"]

# The paper's perceptive-locomotion task: walk to the square of the commanded colour.
DEFAULT_COMMANDS: tuple[str, ...] = ("yellow", "blue", "red")

_COMMAND_PATTERN = re.compile(r"[a-z][a-z0-9_\-]*")


class VisionConfig(ModalityConfig):
    """Egocentric RGB patches plus one categorical command token, as cross-attention context.

    An image ``[3, image_size, image_size]`` is cut into ``(image_size / patch_size)²``
    patches of ``3·patch_size²`` values; each becomes one token (linear patch embedding +
    learned position), the command one more; ``depth`` pre-norm transformer blocks mix
    them, and a gated ContextProjector maps them to the backbone width: every block attends
    to them in a separate visual cross-attention whose output is scaled by a learnable gate
    (0.05 at init, the paper's value: visual conditioning is active from the first step).
    """

    kind: Literal["vision"] = "vision"
    # The paper gives no vision dropout; 0.1 (as for audio) keeps a null branch for CFG
    # without starving the conditional one on the small perceptive-locomotion data set.
    dropout: float = 0.1
    # The paper's default guidance scale for single-modality generation.
    guidance_scale: float = 2.5
    image_size: int = Field(64, ge=8, le=512, description="Side of the square RGB input (px); the paper uses 64.")
    patch_size: int = Field(8, ge=1, le=64, description="Side of one square patch (px); must divide image_size.")
    embed_dim: int = Field(128, ge=8, le=2048, description="Token width inside the patch encoder.")
    depth: int = Field(2, ge=0, le=12, description="Transformer blocks over the patch + command tokens (0: none).")
    num_heads: int = Field(4, ge=1, le=32, description="Attention heads per block; must divide embed_dim.")
    mlp_ratio: float = Field(2.0, gt=0.0, le=8.0, description="Hidden width of each block's MLP / embed_dim.")
    commands: tuple[str, ...] = Field(
        DEFAULT_COMMANDS, min_length=1, description="The categorical target commands, one learned embedding each."
    )
    gate_init: float = Field(
        0.05, gt=0.0, le=1.0, description="Initial gate of the visual cross-attention's output (paper: 0.05)."
    )
    resize: bool = Field(
        False,
        description="Resize inputs of another size to image_size (bilinear, antialiased) instead of rejecting them.",
    )

    @field_validator("commands")
    @classmethod
    def _commands_are_names(cls, commands: tuple[str, ...]) -> tuple[str, ...]:
        for command in commands:
            if not _COMMAND_PATTERN.fullmatch(command):
                raise ValueError(
                    f"command {command!r}: expected a lowercase name matching {_COMMAND_PATTERN.pattern}"
                )
        if len(set(commands)) != len(commands):
            raise ValueError(f"commands must be unique, got {list(commands)}")
        return commands

    @model_validator(mode="after")
    def _geometry_fits(self) -> VisionConfig:
        if self.image_size % self.patch_size != 0:
            raise ValueError(f"patch_size {self.patch_size} must divide image_size {self.image_size}")
        if self.embed_dim % self.num_heads != 0:
            raise ValueError(f"num_heads {self.num_heads} must divide embed_dim {self.embed_dim}")
        return self

    @property
    def grid_size(self) -> int:
        """Patches per image side."""
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid_size**2

    @property
    def patch_dim(self) -> int:
        """Values per patch token: 3 colour channels × patch_size²."""
        return 3 * self.patch_size**2

    @property
    def num_tokens(self) -> int:
        """Context tokens per sample: the patches plus the command token."""
        return self.num_patches + 1
