"""The ``human_ref`` encoder: a per-frame MLP over the 66-D canonical joint features."""

from __future__ import annotations

from torch import Tensor, nn

from omg_core.model.conditioning import Condition, ModelInputError

__all__ = ["FrameMLPEncoder"]


class FrameMLPEncoder(nn.Module):
    """Condition value ``[B,H,in_dim]`` -> features ``[B,H,width]`` by ``layers`` Linear layers with GELU between.

    Frames are encoded independently (the FiLM adapter aligns them with the
    backbone's frames); masked frames are encoded too, and the adapter zeroes them.
    """

    def __init__(self, in_dim: int, width: int, layers: int, *, name: str) -> None:
        super().__init__()
        self.in_dim = in_dim
        self.width = width
        self.name = name
        blocks: list[nn.Module] = []
        for index in range(layers):
            blocks.append(nn.Linear(in_dim if index == 0 else width, width))
            if index < layers - 1:
                blocks.append(nn.GELU())
        self.mlp = nn.Sequential(*blocks)

    def forward(self, condition: Condition) -> Tensor:
        value = condition.value
        if value.dim() != 3 or value.shape[2] != self.in_dim:
            raise ModelInputError(
                f"{self.name} encoder: expected Condition.value [B,H,{self.in_dim}], got {list(value.shape)}"
            )
        return self.mlp(value)  # [B,H,in_dim] -> [B,H,width]
