"""ONNX export in the official release's step ABI (``omg export onnx --abi official``).

The release's TensorRT planner consumes one guided denoiser call as an ONNX graph with the inputs

    x [B,60,125], timesteps [B,60] int64, valid_mask [B,60] bool, history_features [B,10,125] (raw),
    text_context [B,50,768] (T5 output), text_mask [B,50] bool,
    [audio_features [B,60,35], audio_mask [B,60]], [human_motion [B,60,66], human_motion_mask [B,60]]

and one output ``pred`` [B,60,125] (normalized x0), plus its ``omg_export_metadata`` (embedded in the
file and as ``<file>.onnx.meta.json``: sampler tables, dims, which modalities). This module builds that
graph from *our* modules — the backbone's stages and each modality's module, whose input names the
plugins declare (:attr:`~omg_core.plugins.spec.OfficialKeys.onnx_inputs`) — so an imported (or
fine-tuned, official-architecture) model runs in the release's deployment stack.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from omg_core.conditioning import Condition, ContextTokens, FrameModulation
from omg_core.diffusion.scheduler import official_respaced_alphas_cumprod, official_timesteps
from omg_core.errors import ConfigError
from omg_core.fileio import atomic_path, write_json_atomic
from omg_core.logs import quiet_logger
from omg_core.model.denoiser import OMGDenoiser
from omg_core.motion.features import FEATURE_DIM
from omg_core.motion.normalizer import Normalizer
from omg_core.official.checkpoint import _check_exportable, _modality_keys

__all__ = ["EXPORT_METADATA_KEY", "OfficialStepGraph", "export_official_onnx", "official_export_metadata"]

EXPORT_METADATA_KEY = "omg_export_metadata"
_EXPORT_FORMAT = "omg.denoiser_step"
_TENSORRT_BLOCKED = frozenset({"SplitToSequence", "SequenceAt", "ConcatFromSequence"})


class OfficialStepGraph(nn.Module):
    """One denoiser call with the release's ONNX inputs, computed by our backbone and plugin modules."""

    def __init__(self, model: OMGDenoiser, normalizer: Normalizer) -> None:
        super().__init__()
        self.backbone = model.backbone
        self.modality_modules = model.modality_modules
        self.register_buffer("feature_mean", normalizer.mean.detach().float().clone(), persistent=False)
        self.register_buffer("feature_std", normalizer.std.detach().float().clone(), persistent=False)
        entries = []
        for spec, keys in _modality_keys():
            if spec.name in model.modality_modules and keys.onnx_inputs is not None:
                entries.append((spec.name, keys.onnx_inputs, keys.onnx_stage))
        # The release's order: the context (text) inputs, then the frame modalities.
        self.entries = sorted(entries, key=lambda entry: entry[2] != "adapter")

    @property
    def input_names(self) -> list[str]:
        names = ["x", "timesteps", "valid_mask", "history_features"]
        for _, (value, mask), _ in self.entries:
            names += [value, mask]
        return names

    def forward(self, x: Tensor, timesteps: Tensor, valid_mask: Tensor, history_features: Tensor, *inputs: Tensor) -> Tensor:
        history = (history_features - self.feature_mean) / self.feature_std
        context: list[ContextTokens] = []
        modulations: list[FrameModulation] = []
        for index, (name, _, stage) in enumerate(self.entries):
            value, mask = inputs[2 * index], inputs[2 * index + 1].bool()
            module = self.modality_modules[name]
            out = module.adapter(value, mask) if stage == "adapter" else module(Condition(value, mask))
            (context if isinstance(out, ContextTokens) else modulations).append(out)
        cache = self.backbone.encode_context(history, context)
        pred = self.backbone.denoise(x, timesteps, cache, modulations)
        # As in the release: valid_mask is part of the ABI (fixed full chunks) without masking anything.
        return pred + valid_mask.to(pred.dtype).sum() * 0.0


def official_export_metadata(model: OMGDenoiser, *, opset: int, batch_size: int, source: str | None) -> dict[str, Any]:
    """The release's ``build_export_metadata`` fields for ``model`` (50-step DDIM, its default cfg 2.5)."""
    cfg = model.config
    timesteps = official_timesteps(1000, 50)
    alphas = official_respaced_alphas_cumprod(1000, timesteps)
    metadata: dict[str, Any] = {
        "format": _EXPORT_FORMAT,
        "format_version": 1,
        "opset": int(opset),
        "exporter": "dynamo",
        "export_target": "tensorrt",
        "tensorrt_compatible": True,
        "diffusion_type": "GuidedDiffusion",
        "diffusion_target": "future",
        "objective": "pred_x0",
        "ddim_eta": 0.0,
        "cfg_scale": 2.5,
        "sample_timestep_map": timesteps,
        "sample_alphas_cumprod": alphas,
        "sample_alphas_cumprod_prev": [1.0, *alphas[:-1]],
        "feat_dim": FEATURE_DIM,
        "rotation_representation": "rot6d",
        "sequence_length": cfg.horizon,
        "num_prev_states": cfg.history_len,
        "canonical_frame_idx": cfg.history_len - 1,
        "condition_dim": cfg.hidden_dim,
        "hidden_dim": cfg.hidden_dim,
        "frame_cond_injection": "per_layer_film",
        "batch_size": int(batch_size),
        "stats_path": source,
        "kinematics_path": None,
    }
    for spec, _ in _modality_keys():
        config = model.modality_configs.get(spec.name)
        metadata.update(spec.official_onnx_metadata(config))
    return metadata


def _example_inputs(graph: OfficialStepGraph, model: OMGDenoiser, batch: int) -> list[Tensor]:
    cfg = model.config
    generator = torch.Generator().manual_seed(0)
    inputs = [
        torch.randn(batch, cfg.horizon, cfg.feature_dim, generator=generator),
        torch.randint(0, 1000, (batch, cfg.horizon), generator=generator),
        torch.ones(batch, cfg.horizon, dtype=torch.bool),
        torch.randn(batch, cfg.history_len, cfg.feature_dim, generator=generator) * 0.1,
    ]
    for name, _, stage in graph.entries:
        config = model.modality_configs[name]
        if stage == "adapter":  # the encoder's output: [B, tokens, width]
            length = int(getattr(config, "max_length", 50))
            width = int(model.modality_modules[name].adapter.in_dim)
            inputs += [torch.randn(batch, length, width, generator=generator), torch.ones(batch, length, dtype=torch.bool)]
        else:
            dim = model.spec(name).input_dim(config)
            inputs += [torch.randn(batch, cfg.horizon, dim, generator=generator), torch.ones(batch, cfg.horizon, dtype=torch.bool)]
    return inputs


def export_official_onnx(
    model: OMGDenoiser,
    normalizer: Normalizer,
    path: str | os.PathLike,
    *,
    opset: int = 18,
    batch_size: int = 2,
    source: str | None = None,
    verify: bool = True,
) -> dict[str, Any]:
    """Write the release's step graph of ``model`` to ``path`` (+ ``.meta.json``); returns a report."""
    import onnx

    path = Path(path)
    if path.suffix.lower() != ".onnx":
        raise ConfigError(f"{path}: the export is written as a .onnx file; got suffix {path.suffix!r}")
    if opset < 18:
        raise ConfigError(f"--opset {opset}: the dynamo ONNX exporter (and the release) needs opset >= 18")
    _check_exportable(model, list(_modality_keys()))
    was_training = model.training
    graph = OfficialStepGraph(model, normalizer).eval()
    example = _example_inputs(graph, model, batch_size)
    names = graph.input_names
    try:
        with atomic_path(path) as staging:
            with torch.no_grad(), warnings.catch_warnings(), quiet_logger("torch.onnx"):
                warnings.filterwarnings("ignore", message=r".*LeafSpec.*", category=FutureWarning)
                program = torch.onnx.export(
                    graph, tuple(example), None, input_names=names, output_names=["pred"], opset_version=opset,
                    dynamo=True, external_data=False, verify=False, verbose=False,
                )
            metadata = official_export_metadata(model, opset=opset, batch_size=batch_size, source=source)
            program.model.metadata_props[EXPORT_METADATA_KEY] = json.dumps(metadata, sort_keys=True)
            program.save(str(staging), external_data=False)
    finally:
        model.train(was_training)
    sidecar = write_json_atomic(path.with_suffix(path.suffix + ".meta.json"), metadata, indent=2, sort_keys=True)
    proto = onnx.load(path)
    blocked = sorted({node.op_type for node in proto.graph.node} & _TENSORRT_BLOCKED)
    report: dict[str, Any] = {
        "path": str(path),
        "metadata": str(sidecar),
        "inputs": names,
        "size_bytes": path.stat().st_size,
        "tensorrt_blocked_ops": blocked,
    }
    if verify:
        import onnxruntime as ort

        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        feeds = {name: tensor.numpy() for name, tensor in zip(names, example)}
        got = torch.from_numpy(session.run(["pred"], feeds)[0])
        with torch.no_grad():
            reference = graph(*example)
        report["max_abs_diff_vs_torch"] = float((got - reference).abs().max())
    return report
