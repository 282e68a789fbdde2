"""Carry a model trained on omg's earlier feature convention over to the official codec, as a fine-tuning start.

    git show e24f2c8:omg_core/assets/models/default/...   # the omg 0.1 default model (see run.sh)
    python experiments/default_model/migrate_codec.py OLD_CHECKPOINT DATASET OUT

omg 0.1 stored the root 6D as the rotation's first two *columns* ``[R00 R10 R20 R01 R11 R21]``; the
official codec (and this omg) stores the first two *rows* ``[R00 R01 R02 R10 R11 R12]``. Four of the six
entries are shared (R00, R10, R01, R11: a permutation). For the other two the earlier model read R20 and
R21, which the new features do not hold; the anchor-local root rotation of a humanoid is a small tilt
composed with a modest yaw, for which R is nearly antisymmetric off the diagonal (``R ≈ I + [ω]×``, so
``R20 ≈ −R02``, ``R21 ≈ −R12``) — those columns get −R02 and −R12. Every channel is then re-expressed in
the new dataset's normalization: the input columns and the output rows of the network are rescaled (and
the input biases shifted), so that the migrated network computes what the old one computed on the same
motion, exactly for 123 of the 125 channels and to first order in the tilt for the last two. A short
fine-tune on the rebuilt dataset (``openings.py --base OUT``) then removes the approximation error and
adapts the model to the official training windows (history clamped at a clip's start).

Writes a normal checkpoint directory (``config.json`` with ``feature_codec``, safetensors, the new
dataset's normalizer). Nothing here is needed for models trained with this omg.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

from omg_core.plugins import resolve_modalities

# old 6D entry j -> (new 6D entry, sign): c = [R00 R10 R20 R01 R11 R21], r = [R00 R01 R02 R10 R11 R12]
COLUMN_TO_ROW = ((0, 1.0), (3, 1.0), (2, -1.0), (1, 1.0), (4, 1.0), (5, -1.0))
ROOT_ROT6D_START = 3


def channel_map(num_channels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(new channel index, sign) per old channel: identity outside the 6D, :data:`COLUMN_TO_ROW` inside."""
    target = torch.arange(num_channels)
    sign = torch.ones(num_channels, dtype=torch.float64)
    for old, (new, s) in enumerate(COLUMN_TO_ROW):
        target[ROOT_ROT6D_START + old] = ROOT_ROT6D_START + new
        sign[ROOT_ROT6D_START + old] = s
    return target, sign


def migrate_input(weight: torch.Tensor, bias: torch.Tensor, old, new, target, sign, columns: slice):
    """A Linear reading old-normalized features in ``columns`` -> one reading new-normalized ones.

    W_j (c_j − μ_j)/σ_j with c_j = s_j r_π = s_j(σ'_π r̂_π + μ'_π): column π gets W_j s_j σ'_π/σ_j and the
    bias gains W_j (s_j μ'_π − μ_j)/σ_j.
    """
    w, b = weight.double().clone(), bias.double().clone()
    block = w[:, columns].clone()
    new_block = torch.zeros_like(block)
    for j in range(block.shape[1]):
        pi = int(target[j])
        new_block[:, pi] = block[:, j] * sign[j] * new.std[pi] / old.std[j]
        b += block[:, j] * (sign[j] * new.mean[pi] - old.mean[j]) / old.std[j]
    w[:, columns] = new_block
    return w.float(), b.float()


def migrate_output(weight: torch.Tensor, bias: torch.Tensor, old, new, target, sign, residual: bool):
    """The output projection: row π of the new one predicts r̂_π from what row j predicted (ĉ_j)."""
    w, b = weight.double(), bias.double()
    new_w, new_b = torch.zeros_like(w), torch.zeros_like(b)
    for j in range(w.shape[0]):
        pi = int(target[j])
        scale = sign[j] * old.std[j] / new.std[pi]
        new_w[pi] = w[j] * scale
        # x0 = out + last history frame: the residual's own affine part cancels (see the module docstring).
        new_b[pi] = b[j] * scale if residual else (sign[j] * (old.std[j] * b[j] + old.mean[j]) - new.mean[pi]) / new.std[pi]
    return new_w.float(), new_b.float()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("old", type=Path, help="Checkpoint directory trained on the column convention (omg 0.1).")
    parser.add_argument("data", type=Path, help="A dataset built by this omg (its normalizer is used).")
    parser.add_argument("out", type=Path, help="Checkpoint directory to write.")
    args = parser.parse_args(argv)

    from omg_core.data import DatasetStore
    from omg_core.model.denoiser import OMGDenoiser
    from omg_core.model.pretrained import CheckpointConfig, save_pretrained
    from omg_core.motion.normalizer import Normalizer

    raw = json.loads((args.old / "config.json").read_text())
    if "feature_codec" in raw:
        raise SystemExit(f"{args.old}: already uses feature_codec {raw['feature_codec']!r}; nothing to migrate")
    config = CheckpointConfig.model_validate({**raw, "feature_codec": "official-rot6d-rows"})
    old_norm = Normalizer.load(args.old / "normalizer.safetensors", num_channels=125)
    new_norm = DatasetStore.open(args.data).normalizer
    old_stats = type("S", (), {"mean": old_norm.mean.double(), "std": old_norm.std.double()})
    new_stats = type("S", (), {"mean": new_norm.mean.double(), "std": new_norm.std.double()})
    target, sign = channel_map(125)

    model = OMGDenoiser(config.backbone, resolve_modalities(config.modalities))
    backbone = load_file(args.old / "model.safetensors")
    features = config.backbone.feature_dim
    for name, columns in (("input_proj", slice(0, features)), ("history_mlp.fc1", slice(0, features))):
        backbone[f"{name}.weight"], backbone[f"{name}.bias"] = migrate_input(
            backbone[f"{name}.weight"], backbone[f"{name}.bias"], old_stats, new_stats, target, sign, columns
        )
    backbone["output_proj.weight"], backbone["output_proj.bias"] = migrate_output(
        backbone["output_proj.weight"], backbone["output_proj.bias"], old_stats, new_stats, target, sign,
        residual=config.backbone.x0_residual == "last_history",
    )
    model.backbone.load_state_dict(backbone, strict=True)
    for name, module in model.modality_modules.items():
        module.load_state_dict(load_file(args.old / "modalities" / f"{name}.safetensors"), strict=True)
    metadata = {"migrated_from": {"feature_codec": "omg-0.1-rot6d-columns", "training": raw.get("metadata", {}).get("training")}}
    save_pretrained(
        model,
        args.out,
        normalizer=new_norm,
        fps=config.fps,
        metadata=metadata,
        recommended_guidance=config.recommended_guidance,
    )
    print(json.dumps({"out": str(args.out), "parameters": model.num_parameters()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
