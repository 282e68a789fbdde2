"""The RGB patch encoder: image patches + a command token -> context tokens for cross-attention."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from omg_core.conditioning import Condition, ContextTokens, ModelInputError
from omg_core.model.layers import MLP
from omg_modalities.vision.config import VisionConfig
from omg_modalities.vision.preprocess import COMMAND_KEY

__all__ = ["PatchEncoder", "patchify"]


def _shape(tensor: Tensor) -> str:
    return "[" + ",".join(str(size) for size in tensor.shape) + "]"


def patchify(images: Tensor, patch_size: int) -> Tensor:
    """images [B,3,S,S] -> patches [B,(S/p)²,3·p²], row-major over the patch grid (top-left first)."""
    batch, channels, height, width = images.shape
    grid_h, grid_w = height // patch_size, width // patch_size
    patches = images.reshape(batch, channels, grid_h, patch_size, grid_w, patch_size)  # [B,3,S,S] -> [B,3,gh,p,gw,p]
    patches = patches.permute(0, 2, 4, 1, 3, 5)  # [B,3,gh,p,gw,p] -> [B,gh,gw,3,p,p]
    return patches.reshape(batch, grid_h * grid_w, channels * patch_size * patch_size)  # -> [B,gh·gw,3·p²]


class _EncoderBlock(nn.Module):
    """Pre-norm transformer block: LayerNorm -> self-attention -> residual, LayerNorm -> GELU MLP -> residual."""

    def __init__(self, dim: int, num_heads: int, mlp_hidden: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.attn_norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.attn_out = nn.Linear(dim, dim)
        self.mlp_norm = nn.LayerNorm(dim)
        self.mlp = MLP(dim, mlp_hidden)

    def forward(self, x: Tensor) -> Tensor:
        batch, tokens, dim = x.shape
        qkv = self.qkv(self.attn_norm(x))  # [B,N,3D]
        qkv = qkv.view(batch, tokens, 3, self.num_heads, self.head_dim)  # [B,N,3D] -> [B,N,3,h,hd]
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # 3 x [B,h,N,hd]
        attended = F.scaled_dot_product_attention(q, k, v)  # [B,h,N,hd]
        attended = attended.transpose(1, 2).reshape(batch, tokens, dim)  # [B,h,N,hd] -> [B,N,D]
        x = x + self.attn_out(attended)
        return x + self.mlp(self.mlp_norm(x))


class PatchEncoder(nn.Module):
    """Egocentric RGB + target command -> ContextTokens [B, patches + 1, embed_dim].

    Pixels in [0, 1] are centred to [-1, 1], cut into patches and linearly embedded; the
    command is a learned embedding appended as the last token; every token gets a learned
    position; ``depth`` pre-norm transformer blocks let patches and command interact; a
    final LayerNorm puts all tokens on one scale for the ContextProjector. A sample whose
    mask is False yields fully masked tokens (its pixels and command are not looked at).
    """

    def __init__(self, config: VisionConfig) -> None:
        super().__init__()
        self.image_size = config.image_size
        self.patch_size = config.patch_size
        self.num_commands = len(config.commands)
        self.patch_embed = nn.Linear(config.patch_dim, config.embed_dim)
        self.command_embed = nn.Embedding(self.num_commands, config.embed_dim)
        self.position = nn.Parameter(torch.zeros(config.num_tokens, config.embed_dim))
        mlp_hidden = max(1, round(config.mlp_ratio * config.embed_dim))
        self.blocks = nn.ModuleList(
            _EncoderBlock(config.embed_dim, config.num_heads, mlp_hidden) for _ in range(config.depth)
        )
        self.out_norm = nn.LayerNorm(config.embed_dim)
        nn.init.xavier_uniform_(self.patch_embed.weight)
        nn.init.zeros_(self.patch_embed.bias)
        nn.init.normal_(self.command_embed.weight, std=0.02)
        nn.init.trunc_normal_(self.position, std=0.02)

    def _check(self, condition: Condition) -> tuple[Tensor, Tensor, Tensor]:
        images, mask = condition.value, condition.mask
        size = self.image_size
        if images.dim() != 4 or tuple(images.shape[1:]) != (3, size, size) or not images.is_floating_point():
            raise ModelInputError(
                f"vision encoder: expected float images [B,3,{size},{size}] in [0, 1], "
                f"got {_shape(images)} {images.dtype}"
            )
        if mask.dim() != 1:
            raise ModelInputError(f"vision encoder: expected a per-sample mask [B], got {_shape(mask)}")
        commands = (condition.extra or {}).get(COMMAND_KEY)
        if commands is None:
            raise ModelInputError(f"vision encoder: the Condition has no extra[{COMMAND_KEY!r}] command ids [B]")
        if commands.dim() != 1 or commands.dtype not in (torch.int64, torch.int32):
            raise ModelInputError(
                f"vision encoder: extra[{COMMAND_KEY!r}] must be integer command ids [B], "
                f"got {_shape(commands)} {commands.dtype}"
            )
        commands = torch.where(mask, commands.long(), 0)  # masked samples may carry any id
        if bool(((commands < 0) | (commands >= self.num_commands)).any()):
            raise ModelInputError(
                f"vision encoder: command ids must lie in [0, {self.num_commands - 1}], got {commands.tolist()}"
            )
        return images, mask, commands

    def forward(self, condition: Condition) -> ContextTokens:
        images, mask, commands = self._check(condition)
        batch = images.shape[0]
        # Masked samples may hold anything (even NaN); zero them so they cannot leak into gradients.
        pixels = torch.where(mask[:, None, None, None], images, 0.0) * 2.0 - 1.0  # mask [B] -> [B,1,1,1]
        patch_tokens = self.patch_embed(patchify(pixels, self.patch_size))  # [B,P,3p²] -> [B,P,E]
        command_token = self.command_embed(commands)[:, None]  # [B] -> [B,1,E]
        tokens = torch.cat([patch_tokens, command_token], dim=1) + self.position  # [B,P+1,E]
        for block in self.blocks:
            tokens = block(tokens)
        tokens = self.out_norm(tokens)
        token_mask = mask[:, None].expand(batch, tokens.shape[1])  # [B] -> [B,P+1]
        return ContextTokens(tokens=tokens, mask=token_mask)
