"""ONNX export of the per-step denoiser, and an ONNX Runtime backend for :class:`GuidedSampler`.

What is exported is the hot loop only: one denoising step on a *prepared*
context (:class:`~omg_core.runtime.acceleration.PreparedContext`). The
modality encoders (a frozen T5, an audio MLP, ...) run once per chunk in
PyTorch, and their result enters the graph as plain tensors::

    inputs   x_t [B,H,F] float32, t [B] int64,
             keys / values [layers,B,heads,N,head_dim] float32 (cross-attention K/V per layer),
             bias [B,1,1,N] float32 (0 / -inf per context token),
             last_history_frame [B,1,F] float32,
             film [B,layers,H,2D] float32     (only if the model has FiLM modalities),
             adaln [B,layers,H,6D] float32    (only if the model has AdaLN modalities),
             gated_keys / gated_values [layers,B,heads,Ng,head_dim] float32, gated_bias [B,1,1,Ng]
                                              (only if the model has gated context modalities, e.g. vision)
    outputs  x0_hat [B,H,F] float32,
             block_residual [B,H,D] float32 (what the block stack added: the DiT cache reuses it)

``B`` (the CFG-batched batch), ``N`` and ``Ng`` (context tokens) are dynamic; ``H`` is
the model's horizon. The graph traces the backbone's own step stages
(:meth:`~omg_core.model.dit.MotionDiT.embed_input`, ``run_blocks``, ``output_head``), the same code
the PyTorch sampler runs. The file carries metadata (``omg.*`` keys): format,
omg version, preset, backbone config, modality configs, dims, input names,
normalizer statistics and the source checkpoint, so a deployment needs only
the ``.onnx`` and the condition encoders.

Needs the ``onnx`` extra (``pip install "omg[onnx]"``: onnx, onnxruntime and
onnxscript, which PyTorch's exporter uses).
"""

from __future__ import annotations

import importlib.util
import json
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from omg_core._version import __version__
from omg_core.conditioning import HISTORY_KEY, Condition
from omg_core.errors import CheckpointError, ConfigError, OMGError
from omg_core.logs import quiet_logger
from omg_core.model.config import MotionDiTConfig
from omg_core.model.denoiser import OMGDenoiser
from omg_core.motion.features import FEATURE_CODEC
from omg_core.motion.normalizer import Normalizer
from omg_core.runtime.acceleration import (
    DiTCacheState,
    PreparedContext,
)

__all__ = [
    "ONNX_FORMAT",
    "DenoiseGraph",
    "ExportError",
    "OnnxDenoiser",
    "OnnxExportReport",
    "export_onnx",
    "export_pretrained_onnx",
    "modulation_kinds",
    "onnx_available",
    "quantize_onnx",
]

ONNX_FORMAT = "omg-denoiser-onnx"
ONNX_FORMAT_VERSION = 1
OUTPUT_NAME = "x0_hat"
RESIDUAL_NAME = "block_residual"
OUTPUT_NAMES = (OUTPUT_NAME, RESIDUAL_NAME)
_BASE_INPUTS = ("x_t", "t", "keys", "values", "bias", "last_history_frame")
_OPTIONAL_INPUTS = ("film", "adaln", "gated_keys", "gated_values", "gated_bias")
_INSTALL_HINT = 'install the ONNX extra: pip install "omg[onnx]" (onnx, onnxruntime, onnxscript)'


class ExportError(OMGError):
    """Exporting or loading an ONNX denoiser failed (missing package, bad file, mismatched model)."""


def onnx_available() -> tuple[bool, str]:
    """(True, "") when onnx, onnxruntime and onnxscript import; else (False, what is missing)."""
    missing = [name for name in ("onnx", "onnxruntime", "onnxscript") if importlib.util.find_spec(name) is None]
    return (not missing, ", ".join(missing))


def _require_onnx(*names: str) -> None:
    missing = [name for name in names if importlib.util.find_spec(name) is None]
    if missing:
        raise ExportError(f"missing {', '.join(missing)}: {_INSTALL_HINT}")


class DenoiseGraph(nn.Module):
    """The exported function: one denoising step on the prepared context, as tensors.

    Returns x0_hat and the block stack's residual (its output minus its input), so a
    DiT cache outside the graph can reuse the residual on the steps it skips.
    """

    def __init__(self, backbone: nn.Module) -> None:
        super().__init__()
        self.backbone = backbone

    def forward(
        self,
        x_t: Tensor,
        t: Tensor,
        keys: Tensor,
        values: Tensor,
        bias: Tensor,
        last_history_frame: Tensor,
        film: Tensor | None = None,
        adaln: Tensor | None = None,
        gated_keys: Tensor | None = None,
        gated_values: Tensor | None = None,
        gated_bias: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        backbone = self.backbone
        rope_cos, rope_sin = backbone.rope.cos_sin(backbone.config.horizon, device=x_t.device, dtype=x_t.dtype)
        prepared = PreparedContext(
            keys=tuple(keys.unbind(0)),  # [layers,B,h,N,hd] -> layers x [B,h,N,hd]
            values=tuple(values.unbind(0)),
            bias=bias,
            film=film,
            adaln=adaln,
            rope_cos=rope_cos,
            rope_sin=rope_sin,
            last_history_frame=last_history_frame,
        )
        h = backbone.embed_input(x_t, t)
        gated = gated_keys is not None and gated_values is not None and gated_bias is not None
        h_out = backbone.run_blocks(
            h,
            rope_cos,
            rope_sin,
            prepared.keys,
            prepared.values,
            bias,
            film,
            adaln,
            None,
            None,
            tuple(gated_keys.unbind(0)) if gated else None,  # [layers,B,h,Ng,hd] -> layers x [B,h,Ng,hd]
            tuple(gated_values.unbind(0)) if gated else None,
            gated_bias if gated else None,
        )
        return backbone.output_head(h_out, last_history_frame), h_out - h


def modulation_kinds(model: OMGDenoiser) -> tuple[bool, bool]:
    """(has FiLM, has AdaLN): which modulation inputs the model's frame modalities produce."""
    has_film, has_adaln, _ = condition_inputs(model)
    return has_film, has_adaln


def condition_inputs(model: OMGDenoiser) -> tuple[bool, bool, bool]:
    """(has FiLM, has AdaLN, has gated context): which optional inputs the model's modalities produce."""
    from omg_core.runtime.acceleration import GuidedSampler

    cfg = model.config
    conditions: dict[str, Condition] = {
        HISTORY_KEY: Condition(torch.zeros(1, cfg.history_len, cfg.feature_dim), torch.ones(1, dtype=torch.bool))
    }
    conditions.update(model.null_conditions(1))
    device = next(model.parameters()).device
    prepared = GuidedSampler(model).prepare({k: v.to(device) for k, v in conditions.items()})
    return prepared.film is not None, prepared.adaln is not None, prepared.gated_keys is not None


def _prepared_inputs(prepared: PreparedContext) -> dict[str, Tensor]:
    inputs = {
        "keys": torch.stack(prepared.keys),  # layers x [B,h,N,hd] -> [layers,B,h,N,hd]
        "values": torch.stack(prepared.values),
        "bias": prepared.bias,
        "last_history_frame": prepared.last_history_frame,
    }
    if prepared.film is not None:
        inputs["film"] = prepared.film
    if prepared.adaln is not None:
        inputs["adaln"] = prepared.adaln
    if prepared.gated_keys is not None and prepared.gated_values is not None and prepared.gated_bias is not None:
        inputs["gated_keys"] = torch.stack(prepared.gated_keys)  # layers x [B,h,Ng,hd] -> [layers,B,h,Ng,hd]
        inputs["gated_values"] = torch.stack(prepared.gated_values)
        inputs["gated_bias"] = prepared.gated_bias
    return inputs


@dataclass
class OnnxExportReport:
    """What :func:`export_onnx` wrote."""

    path: Path
    seconds: float
    size_bytes: int
    inputs: list[str]
    outputs: list[str]
    opset: int | None
    max_abs_diff: float | None
    metadata: dict[str, str] = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "seconds": self.seconds,
            "size_bytes": self.size_bytes,
            "inputs": self.inputs,
            "outputs": self.outputs,
            "opset": self.opset,
            "max_abs_diff_vs_torch": self.max_abs_diff,
            "metadata_keys": sorted(self.metadata),
        }


def _metadata(
    model: OMGDenoiser,
    normalizer: Normalizer | None,
    input_names: list[str],
    *,
    preset: str | None,
    fps: float,
    source: str | None,
) -> dict[str, str]:
    cfg = model.config
    dims = {
        "feature_dim": cfg.feature_dim,
        "horizon": cfg.horizon,
        "history_len": cfg.history_len,
        "hidden_dim": cfg.hidden_dim,
        "num_layers": cfg.num_layers,
        "num_heads": cfg.num_heads,
        "head_dim": cfg.head_dim,
    }
    metadata = {
        "omg.format": ONNX_FORMAT,
        "omg.format_version": str(ONNX_FORMAT_VERSION),
        "omg.version": __version__,
        "omg.preset": preset or "",
        "omg.backbone": cfg.model_dump_json(),
        "omg.modalities": json.dumps([config.model_dump(mode="json") for config in model.modality_configs.values()]),
        "omg.dims": json.dumps(dims),
        "omg.inputs": json.dumps(input_names),
        "omg.outputs": json.dumps(list(OUTPUT_NAMES)),
        "omg.fps": repr(float(fps)),
        "omg.source": source or "",
        "omg.feature_codec": FEATURE_CODEC,
    }
    if normalizer is not None:
        metadata["omg.normalizer"] = json.dumps(
            {
                "mean": normalizer.mean.detach().cpu().double().tolist(),
                "std": normalizer.std.detach().cpu().double().tolist(),
                "std_floor": normalizer.std_floor,
                **(
                    {
                        "low": normalizer.low.detach().cpu().double().tolist(),
                        "high": normalizer.high.detach().cpu().double().tolist(),
                    }
                    if normalizer.low is not None and normalizer.high is not None
                    else {}
                ),
            }
        )
    return metadata


def export_onnx(
    model: OMGDenoiser,
    path: str | os.PathLike,
    *,
    normalizer: Normalizer | None = None,
    preset: str | None = None,
    fps: float = 30.0,
    source: str | None = None,
    opset: int | None = None,
    verify: bool = True,
    optimize: bool = True,
    example_tokens: int = 16,
) -> OnnxExportReport:
    """Export ``model``'s denoising step to ``path`` (.onnx, one self-contained file, written atomically).

    example_tokens: context tokens (besides the history) of the example used for
        tracing; the exported graph accepts any number.
    verify: run the written file in ONNX Runtime on the example and report the
        largest absolute difference to PyTorch.
    optimize: let the exporter simplify the graph (constant folding, fusions);
        ONNX Runtime optimizes again at load time, so False only costs load time.
    """
    _require_onnx("onnx", "onnxscript")
    path = Path(path)
    if path.suffix.lower() != ".onnx":
        raise ConfigError(f"{path}: the export is written as a .onnx file; got suffix {path.suffix!r}")
    if not isinstance(model, OMGDenoiser):
        raise ConfigError(f"export_onnx expects an OMGDenoiser, got {type(model).__name__}")
    start = time.perf_counter()
    cfg = model.config
    backbone = model.backbone
    if next(backbone.parameters()).dtype != torch.float32:
        raise ConfigError(
            f"export_onnx exports the fp32 denoiser; the model is {next(backbone.parameters()).dtype} "
            "(load it in fp32: the ONNX graph is fp32, precision is the runtime's choice)"
        )
    device = next(backbone.parameters()).device
    has_film, has_adaln, has_gated = condition_inputs(model)
    batch, tokens = 2, cfg.history_len + max(int(example_tokens), 1)
    gated_tokens = max(int(example_tokens), 1) + 1
    generator = torch.Generator().manual_seed(0)
    heads, head_dim, layers, dim = cfg.num_heads, cfg.head_dim, cfg.num_layers, cfg.hidden_dim
    example: dict[str, Tensor | None] = {
        "x_t": torch.randn(batch, cfg.horizon, cfg.feature_dim, generator=generator),
        "t": torch.tensor([999, 20]),
        "keys": torch.randn(layers, batch, heads, tokens, head_dim, generator=generator),
        "values": torch.randn(layers, batch, heads, tokens, head_dim, generator=generator),
        "bias": torch.zeros(batch, 1, 1, tokens),
        "last_history_frame": torch.randn(batch, 1, cfg.feature_dim, generator=generator),
        "film": 0.1 * torch.randn(batch, layers, cfg.horizon, 2 * dim, generator=generator) if has_film else None,
        "adaln": 0.1 * torch.randn(batch, layers, cfg.horizon, 6 * dim, generator=generator) if has_adaln else None,
    }
    if has_gated:
        gated_shape = (layers, batch, heads, gated_tokens, head_dim)
        example["gated_keys"] = torch.randn(gated_shape, generator=generator)
        example["gated_values"] = 0.05 * torch.randn(gated_shape, generator=generator)
        example["gated_bias"] = torch.zeros(batch, 1, 1, gated_tokens)
        example["gated_bias"][0, ..., -2:] = float("-inf")
    example["bias"][1, ..., -3:] = float("-inf")  # a masked token in the example, as real batches have
    example = {k: None if v is None else v.to(device) for k, v in example.items()}
    input_names = [*_BASE_INPUTS] + [name for name in _OPTIONAL_INPUTS if example.get(name) is not None]

    batch_dim = torch.export.Dim("batch", min=1, max=65536)
    token_dim = torch.export.Dim("tokens", min=1, max=65536)
    gated_dim = torch.export.Dim("gated_tokens", min=1, max=65536)
    axes = {
        "x_t": {0: batch_dim},
        "t": {0: batch_dim},
        "keys": {1: batch_dim, 3: token_dim},
        "values": {1: batch_dim, 3: token_dim},
        "bias": {0: batch_dim, 3: token_dim},
        "last_history_frame": {0: batch_dim},
        "film": {0: batch_dim},
        "adaln": {0: batch_dim},
        "gated_keys": {1: batch_dim, 3: gated_dim},
        "gated_values": {1: batch_dim, 3: gated_dim},
        "gated_bias": {0: batch_dim, 3: gated_dim},
    }
    was_training = backbone.training
    graph = DenoiseGraph(backbone).eval()  # no dropout in the graph; the model's mode is restored below
    # Only the inputs this model uses are passed (as keywords), so the graph has exactly those inputs.
    kwargs = {name: example[name] for name in input_names}
    try:
        with torch.no_grad(), warnings.catch_warnings(), quiet_logger("torch.onnx"):
            # Exporter-internal notices that say nothing about the user's model.
            warnings.filterwarnings("ignore", message=r".*LeafSpec.*", category=FutureWarning)
            warnings.filterwarnings("ignore", message=r".*(axis name|dynamic axes will not be renamed).*")
            program = torch.onnx.export(
                graph,
                (),
                None,
                kwargs=kwargs,
                dynamo=True,
                dynamic_shapes={name: axes[name] for name in input_names},
                input_names=input_names,
                output_names=list(OUTPUT_NAMES),
                opset_version=opset,
                external_data=False,
                verify=False,
                verbose=False,
                optimize=optimize,
            )
    except Exception as exc:  # exporter failures come as many types; report them as one
        raise ExportError(f"ONNX export of the denoiser failed: {type(exc).__name__}: {exc}") from exc
    finally:
        backbone.train(was_training)
    metadata = _metadata(model, normalizer, input_names, preset=preset, fps=fps, source=source)
    program.model.metadata_props.update(metadata)
    from omg_core.fileio import atomic_path

    with atomic_path(path) as staging:
        program.save(str(staging), external_data=False)
    opset_used = program.model.opset_imports.get("")

    max_abs_diff = None
    if verify:
        backbone.eval()
        try:
            with torch.no_grad():
                reference = graph(**kwargs)[0].float().cpu()
        finally:
            backbone.train(was_training)
        session = OnnxDenoiser(path)
        feeds = {name: example[name] for name in input_names}
        outputs = session.run_raw({name: value.detach().cpu().numpy() for name, value in feeds.items()})
        max_abs_diff = float(np.abs(outputs - reference.numpy()).max())
    return OnnxExportReport(
        path=path,
        seconds=time.perf_counter() - start,
        size_bytes=path.stat().st_size,
        inputs=input_names,
        outputs=list(OUTPUT_NAMES),
        opset=None if opset_used is None else int(opset_used),
        max_abs_diff=max_abs_diff,
        metadata=metadata,
    )


WEIGHTS_KEY = "omg.weights"


def quantize_onnx(source: str | os.PathLike, out: str | os.PathLike) -> Path:
    """An int8 copy of the export ``source`` (ONNX Runtime dynamic quantization of its MatMul / Gemm weights).

    Weights are stored int8 (per tensor, signed), activations are quantized per call by the
    ``DynamicQuantizeLinear`` nodes the quantizer inserts; the ``omg.*`` metadata is kept and
    ``omg.weights`` records ``int8``. Written atomically. ONNX Runtime's int8 kernels use AVX2 /
    AVX-512 VNNI on x86 and NEON dot products on ARM.
    """
    _require_onnx("onnx", "onnxruntime")
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    source, out = Path(source), Path(out)
    metadata = {prop.key: prop.value for prop in onnx.load(str(source), load_external_data=False).metadata_props}
    if metadata.get("omg.format") != ONNX_FORMAT:
        raise ExportError(f"{source}: not an OMG denoiser export (omg.format is {metadata.get('omg.format')!r})")
    if metadata.get(WEIGHTS_KEY, "fp32") != "fp32":
        raise ExportError(f"{source}: already quantized ({WEIGHTS_KEY} = {metadata[WEIGHTS_KEY]})")
    from omg_core.fileio import atomic_path

    with atomic_path(out) as staging:
        with quiet_logger(""):
            quantize_dynamic(str(source), str(staging), weight_type=QuantType.QInt8)
        model = onnx.load(str(staging))
        del model.metadata_props[:]
        for key, value in {**metadata, WEIGHTS_KEY: "int8"}.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = key, value
        onnx.save(model, str(staging))
    return out


def export_pretrained_onnx(
    path_or_id: str | os.PathLike, out: str | os.PathLike, **kwargs: Any
) -> OnnxExportReport:
    """Export the checkpoint directory (or hub id) ``path_or_id`` with its normalizer and preset as metadata."""
    from omg_core.model.pretrained import load_pretrained

    model, normalizer, config = load_pretrained(path_or_id)
    return export_onnx(
        model, out, normalizer=normalizer, preset=config.preset, fps=config.fps, source=str(path_or_id), **kwargs
    )


class OnnxDenoiser:
    """An exported denoiser step run by ONNX Runtime; plugs into :class:`GuidedSampler` as its step backend.

    Args:
        path: the ``.onnx`` written by :func:`export_onnx`.
        providers: ONNX Runtime execution providers (default: CUDA if available, else CPU).
        threads: intra-op threads (default: ``torch.get_num_threads()``).

    ``precision`` is the export's weights: ``"fp32"``, or ``"int8"`` for a :func:`quantize_onnx` copy.
    """

    def __init__(self, path: str | os.PathLike, *, providers: list[str] | None = None, threads: int | None = None):
        _require_onnx("onnxruntime")
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise ExportError(f"{self.path}: no such ONNX file")
        options = ort.SessionOptions()
        options.intra_op_num_threads = int(threads if threads is not None else torch.get_num_threads())
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if providers is None:
            available = ort.get_available_providers()
            providers = [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=options, providers=providers)
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable models
            raise ExportError(f"{self.path}: ONNX Runtime cannot load it ({type(exc).__name__}: {exc})") from exc
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        if self.metadata.get("omg.format") != ONNX_FORMAT:
            raise ExportError(
                f"{self.path}: metadata 'omg.format' is {self.metadata.get('omg.format')!r}, expected "
                f"{ONNX_FORMAT!r} (not an OMG denoiser export)"
            )
        codec = self.metadata.get("omg.feature_codec")
        if codec != FEATURE_CODEC:
            raise ExportError(
                f"{self.path}: omg.feature_codec is {codec!r}, this omg reads {FEATURE_CODEC!r} (the official codec); "
                "an export without it was made from a model trained on omg's earlier convention (root 6D as "
                "columns): export a model trained with this omg again"
            )
        try:
            self.config = MotionDiTConfig.model_validate_json(self.metadata["omg.backbone"])
            self.input_names: list[str] = json.loads(self.metadata["omg.inputs"])
        except (KeyError, ValueError) as exc:
            raise ExportError(f"{self.path}: malformed omg.* metadata ({exc})") from exc
        session_inputs = [item.name for item in self.session.get_inputs()]
        if session_inputs != self.input_names:
            raise ExportError(
                f"{self.path}: graph inputs {session_inputs} do not match the recorded omg.inputs {self.input_names}"
            )
        session_outputs = [item.name for item in self.session.get_outputs()]
        if session_outputs != list(OUTPUT_NAMES):
            raise ExportError(f"{self.path}: graph outputs {session_outputs}, expected {list(OUTPUT_NAMES)}")
        self.providers = self.session.get_providers()
        self.threads = options.intra_op_num_threads
        self.precision: str = self.metadata.get(WEIGHTS_KEY, "fp32")
        if self.precision not in ("fp32", "int8"):
            raise ExportError(f"{self.path}: {WEIGHTS_KEY} is {self.precision!r}, expected 'fp32' or 'int8'")

    @property
    def modalities(self) -> list[dict[str, Any]]:
        return json.loads(self.metadata.get("omg.modalities", "[]"))

    def normalizer(self) -> Normalizer:
        """The feature normalizer recorded at export time."""
        text = self.metadata.get("omg.normalizer")
        if text is None:
            raise CheckpointError(f"{self.path}: exported without normalizer statistics (no omg.normalizer)")
        stats = json.loads(text)
        return Normalizer(
            stats["mean"], stats["std"], std_floor=stats["std_floor"], low=stats.get("low"), high=stats.get("high")
        )

    def check_compatible(self, model: OMGDenoiser) -> None:
        """Raise ExportError unless ``model`` has the exported backbone config and modulation inputs."""
        if model.config != self.config:
            raise ExportError(
                f"{self.path}: exported for backbone {self.config.model_dump()}, the model has {model.config.model_dump()}"
            )
        has_film, has_adaln, has_gated = condition_inputs(model)
        flags = {"film": has_film, "adaln": has_adaln, **dict.fromkeys(("gated_keys", "gated_values", "gated_bias"), has_gated)}
        expected = [*_BASE_INPUTS] + [name for name in _OPTIONAL_INPUTS if flags[name]]
        if expected != self.input_names:
            raise ExportError(
                f"{self.path}: exported with inputs {self.input_names}, but this model's modalities need {expected}"
            )

    def run_raw(self, feeds: dict[str, np.ndarray]) -> np.ndarray:
        """Run the graph on numpy inputs named as in ``input_names``; returns x0_hat as numpy."""
        return self._run(feeds)[0]

    def _run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        missing = [name for name in self.input_names if name not in feeds]
        if missing:
            raise ExportError(f"{self.path}: missing inputs {missing} (the graph takes {self.input_names})")
        return self.session.run(list(OUTPUT_NAMES), {name: feeds[name] for name in self.input_names})

    def denoise(
        self,
        x_t: Tensor,
        t: Tensor,
        prepared: PreparedContext,
        *,
        cache: DiTCacheState | None = None,
        backbone: nn.Module | None = None,
    ) -> Tensor:
        """x0_hat [B,H,F] float32 (on x_t's device) for x_t [B,H,F], t [B], a fp32 prepared context.

        With a DiT ``cache`` the step is decided in PyTorch (``backbone``: the exported
        model's backbone computes the blocks' input): a computed step runs the graph
        and keeps its ``block_residual``; a skipped one only runs the input and output
        projections.
        """
        if cache is not None:
            if backbone is None:
                raise ExportError("the DiT cache with the ONNX backend needs the model's backbone for the projections")
            h = backbone.embed_input(x_t.float(), t)
            if not cache.should_compute(backbone.cache_signal(h, prepared.film)):
                return backbone.output_head(cache.reuse(h), prepared.last_history_frame).float()
        tensors = {"x_t": x_t, "t": t.to(torch.int64), **_prepared_inputs(prepared)}
        chunks = {"film": 2, "adaln": 6}
        for name in ("film", "adaln"):
            if name in self.input_names and name not in tensors:
                # No frame modality in this plan (e.g. text only with a model that also has audio): all-zero
                # params are the exact identity of both modulations.
                cfg = self.config
                shape = (x_t.shape[0], cfg.num_layers, x_t.shape[1], chunks[name] * cfg.hidden_dim)
                tensors[name] = torch.zeros(shape, dtype=torch.float32)
            if name in tensors and name not in self.input_names:
                raise ExportError(f"{self.path}: the prepared context has {name!r}, the graph takes none")
        if "gated_keys" in self.input_names and "gated_keys" not in tensors:
            # No gated modality in this plan: one zero-valued token attended by every row adds exactly nothing.
            cfg = self.config
            shape = (cfg.num_layers, x_t.shape[0], cfg.num_heads, 1, cfg.head_dim)
            tensors["gated_keys"] = torch.zeros(shape, dtype=torch.float32)
            tensors["gated_values"] = torch.zeros(shape, dtype=torch.float32)
            tensors["gated_bias"] = torch.zeros(x_t.shape[0], 1, 1, 1, dtype=torch.float32)
        elif "gated_keys" in tensors and "gated_keys" not in self.input_names:
            raise ExportError(f"{self.path}: the prepared context has a gated context, the graph takes none")
        feeds = {}
        for name in self.input_names:
            dtype = torch.int64 if name == "t" else torch.float32
            feeds[name] = tensors[name].detach().to("cpu", dtype).numpy()
        x0_hat, residual = self._run(feeds)
        if cache is not None:
            cache.store_residual(torch.from_numpy(residual).to(x_t.device))
        return torch.from_numpy(x0_hat).to(x_t.device)
