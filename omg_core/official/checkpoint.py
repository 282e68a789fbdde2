"""Official OMG release checkpoints (Lightning ``.ckpt``) in and out of our checkpoint format.

``import_official`` reads ``checkpoints/<size>/sstep=NNNNNN.ckpt`` with ``torch.load(weights_only=True)``
(never unpickling code), works out the architecture from the key shapes, the ``omg_model_architecture``
contract and the experiment (``--exp``), maps every tensor to our backbone (:mod:`.keys`) and to the
plugins that own the release's modalities (:meth:`~omg_core.plugins.spec.ModalitySpec.official_keys`),
and checks that every key is used, expected and of the expected shape — an error names the key and the
shape. Optimizer state, loops and callbacks are ignored. ``export_official`` writes the reverse: a
checkpoint whose state dict and architecture contract the release loads strictly.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from omg_core.errors import CheckpointError, ConfigError
from omg_core.model.config import MotionDiTConfig, official_backbone
from omg_core.model.denoiser import OMGDenoiser
from omg_core.model.pretrained import CheckpointConfig
from omg_core.motion.features import FEATURE_DIM
from omg_core.motion.normalizer import Normalizer
from omg_core.official.experiments import OfficialExperiment, official_experiment
from omg_core.official.keys import backbone_from_official, backbone_to_official
from omg_core.plugins.manager import get_modality, list_modalities, resolve_modalities
from omg_core.plugins.spec import ModalitySpec, OfficialKeys

__all__ = [
    "ARCHITECTURE_KEY",
    "LEGACY_ATTENTION_CONTRACTS",
    "OfficialImport",
    "architecture_contract",
    "export_official",
    "find_official_stats",
    "import_official",
    "official_import_options",
    "read_official_checkpoint",
]

ARCHITECTURE_KEY = "omg_model_architecture"
_CONTRACT_FORMAT = "omg.model_architecture"
_DENOISER_TYPE = "omg.generation.denoisers.transformer.MotionTransformerDenoiser"
_SUPPORTED_INJECTION = "per_layer_film"
_LIGHTNING_VERSION = "2.6.6"  # what the release trained with; the loader does not check it
STATS_NAME = "g1_125d_stats.json"
# The release's --legacy-attention-contract choices for checkpoints without a contract:
# (self-attention QK norm, cross-attention QK norm).
LEGACY_ATTENTION_CONTRACTS: dict[str, tuple[bool, bool]] = {
    "none": (False, False),
    "cross-only": (False, True),
    "self-only": (True, False),
    "self-and-cross": (True, True),
}


@dataclass
class OfficialImport:
    """An imported official checkpoint: our model, the official statistics, our config and what was done."""

    model: OMGDenoiser
    normalizer: Normalizer
    config: CheckpointConfig
    report: dict[str, Any] = field(default_factory=dict)


def _modality_keys() -> list[tuple[ModalitySpec, OfficialKeys]]:
    """Every registered modality that has a place in official checkpoints, in registry order."""
    out = []
    for name in list_modalities():
        spec = get_modality(name)
        keys = spec.official_keys()
        if keys is not None:
            out.append((spec, keys))
    return out


def official_import_options() -> dict[str, str]:
    """``{option: description}`` of every modality's extra ``omg import official`` option."""
    return {option: help for _, keys in _modality_keys() for option, help in keys.options}


def read_official_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The checkpoint dict, loaded with ``weights_only=True`` on the CPU; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such official checkpoint file (.ckpt)")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a zip/pickle error, or a global weights_only refuses: never fall back to pickle
        raise CheckpointError(
            f"{path}: not readable as a weights-only torch checkpoint ({type(exc).__name__}: {exc}); "
            "omg never unpickles code from checkpoint files"
        ) from exc
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("state_dict"), Mapping):
        raise CheckpointError(f"{path}: no 'state_dict' mapping: not a Lightning checkpoint of the official release")
    state = checkpoint["state_dict"]
    bad = [key for key, value in state.items() if not isinstance(key, str) or not isinstance(value, Tensor)]
    if bad:
        raise CheckpointError(f"{path}: state_dict entry {bad[0]!r} is not a named tensor")
    return checkpoint


def _attention_norms(checkpoint: Mapping[str, Any], path: Path, legacy: str | None) -> tuple[bool, bool]:
    contract = checkpoint.get(ARCHITECTURE_KEY)
    if contract is None:
        if legacy is None:
            raise CheckpointError(
                f"{path}: no {ARCHITECTURE_KEY!r} contract: the QK norms of its attentions change no shape, so they "
                f"cannot be detected; give --legacy-attention {{{', '.join(LEGACY_ATTENTION_CONTRACTS)}}} "
                "(what the checkpoint was trained with)"
            )
        if legacy not in LEGACY_ATTENTION_CONTRACTS:
            raise ConfigError(f"--legacy-attention: expected one of {list(LEGACY_ATTENTION_CONTRACTS)}, got {legacy!r}")
        return LEGACY_ATTENTION_CONTRACTS[legacy]
    if not isinstance(contract, Mapping) or contract.get("format") != _CONTRACT_FORMAT or contract.get("version") != 1:
        raise CheckpointError(f"{path}: {ARCHITECTURE_KEY} is not a version-1 {_CONTRACT_FORMAT!r} contract: {contract!r}")
    if contract.get("denoiser_type") != _DENOISER_TYPE:
        raise CheckpointError(
            f"{path}: {ARCHITECTURE_KEY}.denoiser_type is {contract.get('denoiser_type')!r}; omg reads {_DENOISER_TYPE}"
        )
    injection = contract.get("frame_cond_injection")
    if injection != _SUPPORTED_INJECTION:
        raise CheckpointError(
            f"{path}: {ARCHITECTURE_KEY}.frame_cond_injection is {injection!r}; this omg imports "
            f"{_SUPPORTED_INJECTION!r} checkpoints (every released experiment)"
        )
    attention = contract.get("attention")
    if not isinstance(attention, Mapping) or not {"rotary_self_attention_qk_norm", "cross_attention_qk_norm"} <= set(attention):
        raise CheckpointError(f"{path}: {ARCHITECTURE_KEY}.attention lacks the two QK-norm flags: {attention!r}")
    return bool(attention["rotary_self_attention_qk_norm"]), bool(attention["cross_attention_qk_norm"])


def _require(state: Mapping[str, Tensor], key: str, path: Path, what: str) -> Tensor:
    if key not in state:
        raise CheckpointError(f"{path}: missing key {key!r} ({what})")
    return state[key]


def _backbone_config(
    state: Mapping[str, Tensor],
    path: Path,
    *,
    experiment: OfficialExperiment | None,
    num_heads: int | None,
    qk_norms: tuple[bool, bool],
) -> tuple[MotionDiTConfig, dict[str, Any]]:
    output = _require(state, "denoiser.output.weight", path, "the denoiser's output projection [F, H]")
    hidden = int(output.shape[1])
    if int(output.shape[0]) != FEATURE_DIM:
        raise CheckpointError(f"{path}: denoiser.output.weight is {list(output.shape)}, expected [{FEATURE_DIM}, H]")
    layers = 1 + max((int(key.split(".")[2]) for key in state if key.startswith("denoiser.layers.")), default=-1)
    if layers == 0:
        raise CheckpointError(f"{path}: no denoiser.layers.* keys")
    ff = _require(state, "denoiser.layers.0.ff.0.weight", path, "the first block's MLP [mlp_ratio·H, H]")
    detected: dict[str, Any] = {"hidden_dim": hidden, "num_layers": layers, "mlp_ratio": int(ff.shape[0]) / hidden}
    if experiment is not None:
        if (experiment.hidden_dim, experiment.num_layers) != (hidden, layers):
            raise CheckpointError(
                f"{path}: --exp {experiment.name} is a {experiment.hidden_dim}-wide, {experiment.num_layers}-layer "
                f"denoiser, the checkpoint's keys give {hidden} wide (denoiser.output.weight {list(output.shape)}) "
                f"and {layers} layers; choose the experiment it was trained with"
            )
    heads = num_heads if num_heads is not None else (experiment.num_heads if experiment is not None else None)
    if heads is None:
        if hidden % 64:
            raise CheckpointError(
                f"{path}: the head count is not in the weights; every released size has 64-wide heads but {hidden} "
                "is no multiple of 64: give --exp or --num-heads"
            )
        heads = hidden // 64
        detected["num_heads_assumed"] = True
    norm = {True: "l2", False: "none"}
    try:
        config = MotionDiTConfig(
            **official_backbone(
                hidden,
                layers,
                heads,
                mlp_ratio=detected["mlp_ratio"],
                qk_norm=norm[qk_norms[0]],
                cross_qk_norm=None if qk_norms[0] == qk_norms[1] else norm[qk_norms[1]],
            )
        )
    except ValueError as exc:  # e.g. a head count that does not divide the width
        raise CheckpointError(f"{path}: {hidden} wide with {heads} heads: {exc}") from exc
    detected["num_heads"] = heads
    return config, detected


def _expected_official(model: OMGDenoiser, mapped: list[tuple[ModalitySpec, OfficialKeys]]) -> dict[str, Tensor]:
    """The release's state dict of ``model`` (what export writes, and what import must find)."""
    layers = model.config.num_layers
    backbone = backbone_to_official(model.backbone.state_dict(), model.config)
    plugin_top: dict[str, Tensor] = {}
    plugin_denoiser_top: dict[str, Tensor] = {}
    per_layer: dict[int, dict[str, Tensor]] = {i: {} for i in range(layers)}
    for spec, keys in mapped:
        module_state = model.modality_modules[spec.name].state_dict() if spec.name in model.modality_modules else None
        if module_state is None:  # the release still holds its zero FiLM weights: take their shapes
            shape_source = spec.build_module(spec.official_config({}, {}), model.config.hidden_dim, layers)
            module_state = {key: torch.zeros_like(value) for key, value in shape_source.state_dict().items()}
            wanted = set(keys.expand_absent(layers))
        else:
            wanted = None
        for official, ours in keys.expand(layers):
            if wanted is not None and official not in wanted:
                continue
            if ours not in module_state:
                raise ConfigError(
                    f"modality {spec.name!r}: its module has no {ours!r} (the release's {official}): it is not built "
                    "in the release's architecture (its config's architecture='official')"
                )
            tensor = module_state[ours].detach().to("cpu").contiguous()
            if official.startswith("denoiser.layers."):
                per_layer[int(official.split(".")[2])][official] = tensor
            elif official.startswith("denoiser."):
                plugin_denoiser_top[official] = tensor
            else:
                plugin_top[official] = tensor
    # The release's module order: time embedding, input projection, the denoiser's own condition
    # projections, history tokens' projection, blocks (frame FiLMs last in each), final norm, output,
    # then the MotionGenerator's history projector and condition embedders.
    ordered: dict[str, Tensor] = {}
    for key in [k for k in backbone if k.startswith(("denoiser.time_embed.", "denoiser.input_proj."))]:
        ordered[key] = backbone[key]
    ordered.update(plugin_denoiser_top)
    for key in [k for k in backbone if k.startswith("denoiser.extra_proj.")]:
        ordered[key] = backbone[key]
    for layer in range(layers):
        prefix = f"denoiser.layers.{layer}."
        ordered.update({k: v for k, v in backbone.items() if k.startswith(prefix)})
        ordered.update(per_layer[layer])
    for key in [k for k in backbone if k.startswith(("denoiser.norm.", "denoiser.output."))]:
        ordered[key] = backbone[key]
    ordered.update({k: v for k, v in backbone.items() if k.startswith("history_projector.")})
    ordered.update(plugin_top)
    missing = set(backbone) - set(ordered)
    assert not missing, missing  # every backbone key has a place above
    return ordered


def import_official(
    path: str | os.PathLike,
    *,
    stats: str | os.PathLike,
    exp: str | None = None,
    num_heads: int | None = None,
    options: Mapping[str, str] | None = None,
    legacy_attention: str | None = None,
) -> OfficialImport:
    """An official ``.ckpt`` as our model + the official feature statistics (``g1_125d_stats.json``)."""
    path = Path(path)
    options = dict(options or {})
    known_options = official_import_options()
    unknown = sorted(set(options) - set(known_options))
    if unknown:
        raise ConfigError(
            f"unknown import option(s) {', '.join('--' + o for o in unknown)}; the installed modalities read: "
            f"{', '.join('--' + o for o in known_options) or 'none'}"
        )
    experiment = official_experiment(exp) if exp is not None else None
    checkpoint = read_official_checkpoint(path)
    state: dict[str, Tensor] = dict(checkpoint["state_dict"])
    qk_norms = _attention_norms(checkpoint, path, legacy_attention)
    backbone_config, detected = _backbone_config(
        state, path, experiment=experiment, num_heads=num_heads, qk_norms=qk_norms
    )
    shapes = {key: tuple(value.shape) for key, value in state.items()}

    mapped = _modality_keys()
    present = [(spec, keys) for spec, keys in mapped if keys.detect in state]
    configs = []
    for spec, keys in present:
        own = {option: value for option, value in options.items() if option in dict(keys.options)}
        configs.append(spec.official_config(shapes, own))
    names = [spec.name for spec, _ in present]
    if experiment is not None:
        frame = [spec.name for spec, _ in present if spec.interface == "frame"]
        if bool(frame) != experiment.frame_modalities:
            have = f"frame modalities {frame}" if frame else "no frame modality"
            raise CheckpointError(
                f"{path}: --exp {experiment.name} was trained {'with' if experiment.frame_modalities else 'without'} "
                f"audio and human reference, but the checkpoint has {have}; choose the experiment it was trained with"
            )
    model = OMGDenoiser(backbone_config, resolve_modalities(configs))
    expected = _expected_official(model, present)
    problems: list[str] = []
    for key, tensor in expected.items():
        if key not in state:
            problems.append(f"missing {key} (expected {list(tensor.shape)})")
        elif tuple(state[key].shape) != tuple(tensor.shape):
            problems.append(f"{key}: shape {list(state[key].shape)}, expected {list(tensor.shape)}")
    frozen = tuple(prefix for _, keys in present for prefix in keys.frozen)
    absent = {key for spec, keys in mapped if (spec, keys) not in present for key in keys.expand_absent(backbone_config.num_layers)}
    dropped_frozen = sorted(key for key in state if key.startswith(frozen)) if frozen else []
    ignored_absent = sorted(key for key in state if key in absent and key not in expected)
    unexpected = sorted(set(state) - set(expected) - set(dropped_frozen) - set(ignored_absent))
    problems += [f"unexpected {key} {list(state[key].shape)}" for key in unexpected]
    if problems:
        shown = "; ".join(problems[:10]) + (f"; … ({len(problems)} in all)" if len(problems) > 10 else "")
        raise CheckpointError(f"{path}: the state dict does not match the official architecture it describes: {shown}")

    backbone_state, _ = backbone_from_official(state, backbone_config)
    model.backbone.load_state_dict(backbone_state, strict=True)
    for spec, keys in present:
        module_state = {ours: state[official] for official, ours in keys.expand(backbone_config.num_layers)}
        model.modality_modules[spec.name].load_state_dict(module_state, strict=True)
    non_finite = [key for key in expected if state[key].is_floating_point() and not torch.isfinite(state[key]).all()]
    if non_finite:
        raise CheckpointError(f"{path}: non-finite values in {', '.join(non_finite[:5])}")
    model.eval()

    normalizer = Normalizer.from_official_stats(stats)
    nonzero_absent = [key for key in ignored_absent if state[key].abs().max() > 0]
    source = {
        "file": path.name,
        "sha256": _sha256(path),
        "global_step": checkpoint.get("global_step"),
        "epoch": checkpoint.get("epoch"),
        "pytorch_lightning_version": checkpoint.get("pytorch-lightning_version"),
        "exp": exp,
        ARCHITECTURE_KEY: checkpoint.get(ARCHITECTURE_KEY),
        "stats": Path(stats).name,
    }
    config = CheckpointConfig(
        preset=experiment.preset if experiment is not None else None,
        backbone=backbone_config,
        modalities=configs,
        fps=30.0,
        has_normalizer=True,
        sampling_profile="official",
        metadata={"official": source},
    )
    report = {
        "source": str(path),
        "detected": detected,
        "modalities": names,
        "parameters": model.num_parameters(),
        "tensors_imported": len(expected),
        "dropped_frozen_encoder_tensors": len(dropped_frozen),
        "ignored_unused_tensors": ignored_absent,
        "ignored_unused_nonzero": nonzero_absent,
        "ignored": ["optimizer_states", "lr_schedulers", "loops", "callbacks"],
    }
    return OfficialImport(model=model, normalizer=normalizer, config=config, report=report)


def architecture_contract(config: MotionDiTConfig) -> dict[str, Any]:
    """The ``omg_model_architecture`` the release writes for a denoiser of this config."""
    return {
        "format": _CONTRACT_FORMAT,
        "version": 1,
        "denoiser_type": _DENOISER_TYPE,
        "frame_cond_injection": _SUPPORTED_INJECTION,
        "attention": {
            "rotary_self_attention_qk_norm": config.qk_norm == "l2",
            "cross_attention_qk_norm": config.cross_attention_qk_norm == "l2",
        },
    }


def _check_exportable(model: OMGDenoiser, mapped: list[tuple[ModalitySpec, OfficialKeys]]) -> None:
    cfg = model.config
    wanted = MotionDiTConfig(**official_backbone(cfg.hidden_dim, cfg.num_layers, cfg.num_heads, mlp_ratio=cfg.mlp_ratio))
    differs = [
        name
        for name in ("timestep_embedding", "history_encoder", "block_order", "film_injection", "x0_residual",
                     "feature_dim", "horizon", "history_len", "rope_base")
        if getattr(cfg, name) != getattr(wanted, name)
    ]
    if cfg.timestep_embed_dim != cfg.hidden_dim:
        differs.append("timestep_embed_dim")
    if cfg.qk_norm == "rms" or cfg.cross_attention_qk_norm == "rms":
        differs.append("qk_norm")
    if differs:
        raise ConfigError(
            f"the model's backbone is not the official architecture ({', '.join(differs)} differ from the "
            "official-* presets); only models imported from, or built like, the release can be exported to it"
        )
    owned = {spec.name for spec, _ in mapped}
    extra = [name for name in model.modality_names if name not in owned]
    if extra:
        raise ConfigError(
            f"modalities {extra} have no place in the official checkpoint format (it holds "
            f"{sorted(owned & set(model.modality_names)) or 'none'}); export a model without them"
        )


def export_official(
    model: OMGDenoiser, out: str | os.PathLike, *, global_step: int = 0, epoch: int = 0
) -> Path:
    """Write ``model`` as an official release ``.ckpt`` (state dict + architecture contract), atomically."""
    out = Path(out)
    if out.suffix != ".ckpt":
        raise ConfigError(f"{out}: an official checkpoint is written as a .ckpt file; got suffix {out.suffix!r}")
    mapped = [(spec, keys) for spec, keys in _modality_keys()]
    _check_exportable(model, mapped)
    state = _expected_official(model, mapped)
    checkpoint = {
        "state_dict": state,
        "epoch": int(epoch),
        "global_step": int(global_step),
        "pytorch-lightning_version": _LIGHTNING_VERSION,
        ARCHITECTURE_KEY: architecture_contract(model.config),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, staging = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent)
    os.close(fd)
    try:
        torch.save(checkpoint, staging)
        os.replace(staging, out)
    except BaseException:
        Path(staging).unlink(missing_ok=True)
        raise
    return out


def find_official_stats(checkpoint: str | os.PathLike | None = None) -> Path | None:
    """``g1_125d_stats.json``: ``$OMG_OFFICIAL_STATS``, else next to the checkpoint or in a parent folder
    (also as ``assets/stats/`` of an official repository clone); None when there is none."""
    env = os.environ.get("OMG_OFFICIAL_STATS")
    if env:
        return Path(env)
    if checkpoint is None:
        return None
    folder = Path(checkpoint).resolve().parent
    for parent in [folder, *folder.parents][:5]:
        for candidate in (parent / STATS_NAME, parent / "assets" / "stats" / STATS_NAME, parent / "stats" / STATS_NAME):
            if candidate.is_file():
                return candidate
    return None


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
