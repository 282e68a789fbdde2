"""The contrastive text–motion evaluator behind FID / R-precision / Matching / Diversity.

Paper app/exp_details, "Details on Evaluator Training for Text-to-Motion
Evaluation": a motion encoder and a text encoder map into one embedding space
and are trained CLIP-style with symmetric InfoNCE. The evaluator is used only
for evaluation; it is not part of the generator.

Motion encoder (table "Motion Evaluator architecture")::

    p [B, T, 90]  FK body positions, canonicalized to the first frame, standardized
      -> movement encoder   Linear(90, 512) + LayerNorm + GELU + Dropout      per-frame feature
      -> hidden projection  Linear(512, hidden), or Identity when equal
      -> temporal encoder   4 pre-norm RoPE Transformer blocks, 8 heads, MLP ratio 4
      -> mean pooling over valid frames + MLP projection (Linear, GELU, Linear)
      -> L2 normalization                                                     m [B, 512]

Text encoder: a frozen Hugging Face encoder (the paper's is T5-3B; any hub id
or local directory, T5 family loaded encoder-only, BERT-style as is), mean
pooled over its valid tokens, then a trainable Linear to 512 and L2
normalization: t [B, 512]. ``sim(m, t) = m · t`` (cosine: both are unit
norm) and the temperature τ is learned (``logit_scale = log(1/τ)``, CLIP's
init τ = 0.07 and cap 1/τ <= 100).

Our choices where the paper is silent, all in :class:`EvaluatorConfig` /
:class:`EvaluatorTrainingConfig`:

* *Input frame.* World FK positions depend on where the robot stands and
  which way it faces, which no caption describes; positions are expressed in
  the first frame's canonical frame (its root position removed, its heading
  turned to +x, :func:`omg_core.motion.features.canonicalize_points`), then
  standardized with per-channel mean / std of the training set (stored in the
  checkpoint).
* *False negatives.* Samples of one *group* (one clip, or one text span)
  share their captions, and different clips can share a caption string; such
  pairs are removed from each other's InfoNCE denominators instead of being
  pushed apart. Training batches draw distinct groups when there are enough.
* Each step pairs a sample with one of its captions at random.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from torch import Tensor, nn

from omg_core._version import __version__
from omg_core.errors import CheckpointError, ConfigError, MotionFormatError
from omg_core.fileio import save_safetensors, staged_directory, write_json_atomic
from omg_core.hub import hub_kwargs, load_frozen_text_model, offline_hint, refuse_pickled_weights
from omg_core.model.layers import RotaryEmbedding, apply_rotary

__all__ = [
    "EVALUATOR_CONFIG_NAME",
    "EVALUATOR_PRESETS",
    "EVALUATOR_WEIGHTS_NAME",
    "EvaluatorConfig",
    "EvaluatorSamples",
    "EvaluatorTrainingConfig",
    "FrozenTextBackbone",
    "MotionEncoder",
    "TextMotionEvaluator",
    "TrainingResult",
    "clip_windows",
    "load_text_backbone",
    "motion_inputs",
    "retrieval_check",
    "samples_from_dataset",
    "train_evaluator",
]

EVALUATOR_CONFIG_NAME = "config.json"
EVALUATOR_WEIGHTS_NAME = "model.safetensors"
FORMAT_NAME = "omg-text-motion-evaluator"
FORMAT_VERSION = 1
NUM_BODIES = 30
MOTION_INPUT_DIM = 3 * NUM_BODIES


class EvaluatorConfig(BaseModel):
    """Architecture of the evaluator. Defaults are the paper's table (90 / 512 / 512 / 512, 4 layers, 8 heads, MLP 4)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    motion_input_dim: Literal[90] = Field(90, description="30 FK bodies x 3")
    movement_dim: int = Field(512, ge=8, description="width of the per-frame movement encoder")
    hidden_dim: int = Field(512, ge=8, description="width of the temporal Transformer")
    output_dim: int = Field(512, ge=2, description="size of the shared embedding space")
    num_layers: int = Field(4, ge=1)
    num_heads: int = Field(8, ge=1)
    mlp_ratio: float = Field(4.0, gt=0.0)
    dropout: float = Field(0.1, ge=0.0, lt=1.0)
    text_encoder: str = Field(
        "google-t5/t5-3b", min_length=1, description="frozen HF text encoder: hub id or local directory"
    )
    text_max_length: int = Field(64, ge=4, description="captions are truncated to this many tokens")
    init_temperature: float = Field(0.07, gt=0.0, le=1.0, description="initial InfoNCE temperature τ")
    max_logit_scale: float = Field(100.0, gt=1.0, description="cap on 1/τ")
    fps: float = Field(30.0, gt=0.0, description="frame rate of the motions it is trained on")

    @model_validator(mode="after")
    def _heads_divide(self) -> EvaluatorConfig:
        if self.hidden_dim % self.num_heads != 0 or (self.hidden_dim // self.num_heads) % 2 != 0:
            raise ValueError(
                f"hidden_dim {self.hidden_dim} must split into {self.num_heads} heads of an even size (RoPE)"
            )
        return self


EVALUATOR_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # A CPU-sized evaluator for tests, laptops and small datasets (≈ 0.5 M trainable parameters).
    "small": {"movement_dim": 128, "hidden_dim": 128, "output_dim": 128, "num_layers": 2, "num_heads": 4},
}


class EvaluatorTrainingConfig(BaseModel):
    """Optimization of :func:`train_evaluator`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    steps: int = Field(2000, ge=1)
    batch_size: int = Field(32, ge=2)
    learning_rate: float = Field(1e-4, gt=0.0)
    weight_decay: float = Field(0.01, ge=0.0)
    warmup_steps: int = Field(100, ge=0)
    grad_clip_norm: float = Field(1.0, gt=0.0)
    seed: int = 0
    log_every: int = Field(50, ge=1)


# ----------------------------------------------------------------------------- motion inputs


def motion_inputs(qpos: Tensor | np.ndarray, g1: Any = None) -> Tensor:
    """The evaluator's input ``[N, T, 90]`` (float32) of G1 motions ``[N, T, 36]``: FK positions in frame 0's canonical frame."""
    from omg_core.motion.features import canonicalize_points
    from omg_core.motion.g1 import G1, QPOS_DIM

    qpos_t = torch.as_tensor(np.asarray(qpos) if not isinstance(qpos, Tensor) else qpos, dtype=torch.float64)
    if qpos_t.dim() != 3 or qpos_t.shape[-1] != QPOS_DIM:
        raise MotionFormatError(f"evaluator motions: expected qpos of shape (N, T, 36), got {tuple(qpos_t.shape)}")
    if not torch.isfinite(qpos_t).all():
        sample, frame = (int(i) for i in torch.nonzero(~torch.isfinite(qpos_t).all(-1))[0])
        raise MotionFormatError(f"evaluator motions: sample {sample}, frame {frame} has non-finite qpos")
    robot = g1 if g1 is not None else G1.load()
    positions = robot.fk(qpos_t)  # [N, T, 30, 3]
    canonical = canonicalize_points(positions, qpos_t[:, 0])  # [N, T, 30, 3]
    return canonical.reshape(*canonical.shape[:2], MOTION_INPUT_DIM).float()  # [N,T,30,3] -> [N,T,90]


def clip_windows(qpos: np.ndarray, frames: int, stride: int) -> np.ndarray:
    """Every window of ``frames`` frames of one clip ``(T, 36)``, starting each ``stride`` frames: ``(W, frames, 36)``."""
    qpos = np.asarray(qpos)
    if qpos.ndim != 2:
        raise MotionFormatError(f"clip_windows: expected one clip (T, 36), got shape {qpos.shape}")
    if frames < 2 or stride < 1:
        raise ConfigError(f"clip_windows: need frames >= 2 and stride >= 1, got {frames} and {stride}")
    starts = range(0, qpos.shape[0] - frames + 1, stride)
    if not starts:
        return np.empty((0, frames, qpos.shape[1]), dtype=qpos.dtype)
    return np.stack([qpos[start : start + frames] for start in starts])


@dataclass
class EvaluatorSamples:
    """Paired motions and captions to train or check the evaluator.

    motion: ``[N, T, 90]`` evaluator inputs (:func:`motion_inputs`).
    captions: every caption that describes sample i (one is drawn per step).
    groups: samples of one group (a clip or a text span) share their captions
        and are never each other's negatives.
    sources: dataset of each sample (stratifies retrieval batches).
    """

    motion: Tensor
    captions: list[tuple[str, ...]]
    groups: list[str]
    sources: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.motion.dim() != 3 or self.motion.shape[-1] != MOTION_INPUT_DIM:
            raise MotionFormatError(f"evaluator samples: motion must be [N, T, 90], got {tuple(self.motion.shape)}")
        count = self.motion.shape[0]
        if not self.sources:
            self.sources = ["default"] * count
        for name, values in (("captions", self.captions), ("groups", self.groups), ("sources", self.sources)):
            if len(values) != count:
                raise ConfigError(f"evaluator samples: {len(values)} {name} for {count} motions")
        for index, captions in enumerate(self.captions):
            if not captions or not all(isinstance(c, str) and c.strip() for c in captions):
                raise ConfigError(f"evaluator samples: sample {index} (group {self.groups[index]!r}) has no caption")

    def __len__(self) -> int:
        return int(self.motion.shape[0])

    @classmethod
    def from_qpos(
        cls,
        qpos: Tensor | np.ndarray,
        captions: Sequence[Sequence[str]],
        groups: Sequence[str],
        sources: Sequence[str] | None = None,
        g1: Any = None,
    ) -> EvaluatorSamples:
        return cls(
            motion=motion_inputs(qpos, g1),
            captions=[tuple(c) for c in captions],
            groups=list(groups),
            sources=list(sources) if sources is not None else [],
        )


def samples_from_dataset(
    data: str | os.PathLike,
    split: Literal["train", "val", "all"] = "train",
    stride: int = 15,
    g1: Any = None,
    chunk: int = 512,
) -> EvaluatorSamples:
    """The captioned windows of a built dataset (every ``stride``-th), future frames only, as evaluator samples.

    A sample's captions are its segment's caption set and its group is that
    segment, so windows of one annotation are never each other's negatives.
    """
    from omg_core.data import WindowDataset

    dataset = WindowDataset(data, split=split, normalize=False, stride=stride)
    store = dataset.store
    if len(dataset) == 0:
        raise ConfigError(f"{store.root}: the {split} split has no {store.window_length}-frame window")
    clips, _, segments = dataset.locate(np.arange(len(dataset)))
    caption_set = store.segments[segments, 3]  # (W,) -1: no caption
    keep = np.flatnonzero(caption_set >= 0)
    if keep.size == 0:
        raise ConfigError(f"{store.root}: no window of the {split} split has a caption (build it with --captions)")
    futures = [
        dataset.get_batch(keep[begin : begin + chunk])["qpos"][:, store.history :]  # [b, H, 36]
        for begin in range(0, keep.size, chunk)
    ]
    captions = [tuple(store.caption_sets[int(s)]) for s in caption_set[keep]]
    groups = [f"{store.clip_ids[int(clips[i])]}#{int(segments[i])}" for i in keep]
    sources = [store.source_names[int(store.clip_source[int(clips[i])])] for i in keep]
    return EvaluatorSamples.from_qpos(torch.cat(futures), captions, groups, sources, g1)


# ----------------------------------------------------------------------------- text backbone


class FrozenTextBackbone:
    """A frozen HF text encoder and its tokenizer, mean-pooled to one vector per caption (cached)."""

    def __init__(self, source: str, model: nn.Module, tokenizer: Any, max_length: int, device: torch.device) -> None:
        self.source = source
        self.model = model
        self.tokenizer = tokenizer
        self.max_length = max_length
        self.device = device
        width = getattr(model.config, "hidden_size", None) or getattr(model.config, "d_model", None)
        if not isinstance(width, int) or width <= 0:
            raise ConfigError(f"evaluator text encoder {source!r}: its config states no hidden size")
        self.width = width
        self._cache: dict[str, Tensor] = {}

    def to(self, device: torch.device | str) -> FrozenTextBackbone:
        self.device = torch.device(device)
        self.model.to(self.device)
        self._cache = {key: value.to(self.device) for key, value in self._cache.items()}
        return self

    @torch.no_grad()
    def features(self, captions: Sequence[str], batch_size: int = 64) -> Tensor:
        """Mean-pooled final hidden states ``[N, width]`` (float32) of ``captions``."""
        missing = [c for c in dict.fromkeys(captions) if c not in self._cache]
        for start in range(0, len(missing), batch_size):
            chunk = missing[start : start + batch_size]
            tokens = self.tokenizer(
                chunk, padding=True, truncation=True, max_length=self.max_length, return_tensors="pt"
            ).to(self.device)
            hidden = self.model(
                input_ids=tokens["input_ids"], attention_mask=tokens["attention_mask"]
            ).last_hidden_state.float()  # [n, L, width]
            mask = tokens["attention_mask"].to(hidden.dtype)[..., None]  # [n, L, 1]
            pooled = (hidden * mask).sum(1) / mask.sum(1).clamp_min(1.0)  # [n, width]
            for caption, vector in zip(chunk, pooled.unbind(0), strict=True):
                self._cache[caption] = vector.clone()
        if not captions:
            return torch.empty(0, self.width, device=self.device)
        return torch.stack([self._cache[c] for c in captions])


def load_text_backbone(
    encoder: str, max_length: int = 64, device: torch.device | str = "cpu"
) -> FrozenTextBackbone:
    """Load ``encoder`` (hub id or local directory) frozen, in eval mode; safetensors weights only.

    A hub id is looked up in the local cache only unless downloads are allowed (:mod:`omg_core.hub`).
    """
    path = Path(os.path.expanduser(encoder))
    source = str(path.resolve()) if path.is_dir() else encoder
    if path.exists() and not path.is_dir():
        raise ConfigError(f"evaluator text encoder {encoder!r}: {path} is a file, expected a model directory")
    refuse_pickled_weights(path, "evaluator text encoder")
    from transformers import AutoTokenizer

    try:
        model = load_frozen_text_model(source, device)
        tokenizer = AutoTokenizer.from_pretrained(source, **hub_kwargs())
    except Exception as exc:  # OSError (missing files), ValueError (unknown type), hub / network errors
        where = f"from the directory {source} (safetensors weights only)" if path.is_dir() else offline_hint()
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"evaluator text encoder {encoder!r}: cannot load it {where} ({reason})") from exc
    return FrozenTextBackbone(source, model, tokenizer, max_length, torch.device(device))


# ----------------------------------------------------------------------------- modules


class _TemporalBlock(nn.Module):
    """Pre-norm Transformer block: RoPE self-attention over frames (padding masked), then a GELU MLP.

    Dropout acts on the residual branches and inside the MLP, not on the
    attention probabilities (on CPU their Bernoulli mask costs more than the
    whole attention at these sizes).
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out_proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = round(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim))
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor, cos: Tensor, sin: Tensor, attend: Tensor | None) -> Tensor:
        batch, frames, dim = x.shape
        qkv = self.qkv(self.norm1(x)).view(batch, frames, 3, self.num_heads, self.head_dim)  # [B,T,3D] -> [B,T,3,h,hd]
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # 3 x [B,h,T,hd]
        q, k = apply_rotary(q, cos, sin), apply_rotary(k, cos, sin)
        attended = F.scaled_dot_product_attention(q, k, v, attn_mask=attend)
        attended = attended.transpose(1, 2).reshape(batch, frames, dim)  # [B,h,T,hd] -> [B,T,D]
        x = x + self.dropout(self.out_proj(attended))
        return x + self.dropout(self.mlp(self.norm2(x)))


class MotionEncoder(nn.Module):
    """FK position sequences ``[B, T, 90]`` -> unit-norm embeddings ``[B, output_dim]``."""

    def __init__(self, config: EvaluatorConfig) -> None:
        super().__init__()
        self.movement = nn.Sequential(
            nn.Linear(config.motion_input_dim, config.movement_dim),
            nn.LayerNorm(config.movement_dim),
            nn.GELU(),
            nn.Dropout(config.dropout),
        )
        self.hidden_proj: nn.Module = (
            nn.Identity()
            if config.movement_dim == config.hidden_dim
            else nn.Linear(config.movement_dim, config.hidden_dim)
        )
        self.rope = RotaryEmbedding(config.hidden_dim // config.num_heads)
        self.blocks = nn.ModuleList(
            _TemporalBlock(config.hidden_dim, config.num_heads, config.mlp_ratio, config.dropout)
            for _ in range(config.num_layers)
        )
        self.norm = nn.LayerNorm(config.hidden_dim)
        self.head = nn.Sequential(
            nn.Linear(config.hidden_dim, config.hidden_dim), nn.GELU(), nn.Linear(config.hidden_dim, config.output_dim)
        )
        # Standardization of the 90 input channels, set from the training set by train_evaluator.
        self.register_buffer("input_mean", torch.zeros(config.motion_input_dim))
        self.register_buffer("input_std", torch.ones(config.motion_input_dim))

    def forward(self, motion: Tensor, lengths: Tensor | None = None) -> Tensor:
        frames = motion.shape[1]
        x = (motion - self.input_mean) / self.input_std
        x = self.hidden_proj(self.movement(x))  # [B, T, hidden]
        cos, sin = self.rope.cos_sin(frames, device=x.device, dtype=x.dtype)
        if lengths is None:  # every frame valid: the unmasked attention kernel
            for block in self.blocks:
                x = block(x, cos, sin, None)
            return F.normalize(self.head(self.norm(x).mean(1)), dim=-1)
        valid = torch.arange(frames, device=motion.device)[None, :] < lengths.to(motion.device)[:, None]  # [B, T]
        attend = valid[:, None, None, :]  # [B, 1, 1, T]: keys a frame may attend to
        for block in self.blocks:
            x = block(x, cos, sin, attend)
        x = self.norm(x)
        weights = valid.to(x.dtype)[..., None]  # [B, T, 1]
        pooled = (x * weights).sum(1) / weights.sum(1).clamp_min(1.0)  # [B, hidden]
        return F.normalize(self.head(pooled), dim=-1)


class TextMotionEvaluator(nn.Module):
    """Motion encoder + (frozen text backbone -> trainable projection), one unit-norm embedding space.

    The frozen backbone is held outside the module tree: checkpoints store
    only the motion encoder, the text projection and the temperature, and
    name the backbone in their config.
    """

    def __init__(self, config: EvaluatorConfig, text_backbone: FrozenTextBackbone) -> None:
        super().__init__()
        self.config = config
        self.motion_encoder = MotionEncoder(config)
        self.text_projection = nn.Linear(text_backbone.width, config.output_dim)
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1.0 / config.init_temperature)))
        self._text = text_backbone  # plain attribute: not a submodule, not in state_dict
        self.metadata: dict[str, Any] = {}  # what the checkpoint recorded about its training

    @property
    def text_backbone(self) -> FrozenTextBackbone:
        return self._text

    @property
    def device(self) -> torch.device:
        return self.logit_scale.device

    def to(self, *args: Any, **kwargs: Any) -> TextMotionEvaluator:  # type: ignore[override]
        super().to(*args, **kwargs)
        self._text.to(self.device)
        return self

    def num_trainable_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def temperature(self) -> float:
        return float(1.0 / self.logit_scale.detach().clamp(max=math.log(self.config.max_logit_scale)).exp())

    def embed_motion(self, motion: Tensor, lengths: Tensor | None = None) -> Tensor:
        """Embeddings ``[B, D]`` of evaluator inputs ``[B, T, 90]`` (keeps the autograd graph)."""
        if motion.dim() != 3 or motion.shape[-1] != MOTION_INPUT_DIM:
            raise MotionFormatError(f"evaluator: motion inputs must be [B, T, 90], got {tuple(motion.shape)}")
        return self.motion_encoder(motion.to(self.device, torch.float32), lengths)

    def embed_text(self, captions: Sequence[str]) -> Tensor:
        """Embeddings ``[B, D]`` of captions (frozen features are cached; the projection keeps its graph)."""
        if isinstance(captions, str):
            raise ConfigError("evaluator: embed_text takes a list of captions, got one string")
        features = self._text.features(list(captions)).to(self.device)  # [B, width]
        return F.normalize(self.text_projection(features), dim=-1)

    @torch.no_grad()
    def encode_motion(self, qpos: Tensor | np.ndarray, batch_size: int = 256, g1: Any = None) -> np.ndarray:
        """Embeddings ``(N, D)`` float64 of G1 motions ``(N, T, 36)`` (eval mode)."""
        inputs = motion_inputs(qpos, g1)
        return self.encode_inputs(inputs, batch_size)

    @torch.no_grad()
    def encode_inputs(self, inputs: Tensor, batch_size: int = 256) -> np.ndarray:
        """Embeddings ``(N, D)`` float64 of evaluator inputs ``[N, T, 90]`` (eval mode)."""
        was_training = self.training
        self.eval()
        try:
            chunks = [self.embed_motion(inputs[i : i + batch_size]) for i in range(0, inputs.shape[0], batch_size)]
        finally:
            self.train(was_training)
        return torch.cat(chunks).double().cpu().numpy()

    @torch.no_grad()
    def encode_text(self, captions: Sequence[str]) -> np.ndarray:
        """Embeddings ``(N, D)`` float64 of captions (eval mode)."""
        return self.embed_text(captions).double().cpu().numpy()

    def contrastive_loss(
        self, motion_embeddings: Tensor, text_embeddings: Tensor, same_positive: Tensor | None = None
    ) -> Tensor:
        """Symmetric InfoNCE ``½ (L_{m→t} + L_{t→m})`` over a batch of paired unit embeddings ``[B, D]``.

        same_positive: ``[B, B]`` bool, True where j's caption also describes
        motion i (i ≠ j); those entries leave the softmax denominators.
        """
        scale = self.logit_scale.clamp(max=math.log(self.config.max_logit_scale)).exp()
        logits = scale * motion_embeddings @ text_embeddings.T  # [B, B]
        if same_positive is not None:
            off_diagonal = same_positive & ~torch.eye(logits.shape[0], dtype=torch.bool, device=logits.device)
            logits = logits.masked_fill(off_diagonal, float("-inf"))
        targets = torch.arange(logits.shape[0], device=logits.device)
        return 0.5 * (F.cross_entropy(logits, targets) + F.cross_entropy(logits.T, targets))

    # ------------------------------------------------------------------ checkpoints

    def save_pretrained(self, directory: str | os.PathLike, metadata: dict[str, Any] | None = None) -> Path:
        """Write ``config.json`` + ``model.safetensors`` into ``directory`` atomically (staged, then renamed)."""
        target = Path(directory)
        target.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "omg_version": __version__,
            "config": self.config.model_dump(mode="json"),
            "text_width": self._text.width,
            "metadata": metadata or {},
        }
        with staged_directory(target, is_ours=lambda path: (path / EVALUATOR_CONFIG_NAME).is_file()) as staging:
            write_json_atomic(staging / EVALUATOR_CONFIG_NAME, payload, indent=2)
            state = {key: value.detach().cpu().contiguous().clone() for key, value in self.state_dict().items()}
            save_safetensors(state, staging / EVALUATOR_WEIGHTS_NAME, {"omg_version": __version__})
        return target

    @classmethod
    def from_pretrained(
        cls,
        directory: str | os.PathLike,
        *,
        device: torch.device | str = "cpu",
        text_encoder: str | None = None,
    ) -> TextMotionEvaluator:
        """Load an evaluator directory; ``text_encoder`` overrides where its frozen backbone is loaded from."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        root = Path(directory)
        config_path = root / EVALUATOR_CONFIG_NAME
        if not config_path.is_file():
            raise CheckpointError(f"{root}: missing {EVALUATOR_CONFIG_NAME} (not a text-motion evaluator directory)")
        try:
            payload = json.loads(config_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"{config_path}: unreadable JSON ({exc})") from exc
        if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
            raise CheckpointError(f"{config_path}: 'format' must be {FORMAT_NAME!r} (is this an OMG model run?)")
        if int(payload.get("format_version", 0)) > FORMAT_VERSION:
            raise CheckpointError(f"{config_path}: format_version {payload['format_version']} is newer than supported")
        try:
            config = EvaluatorConfig.model_validate(payload.get("config"))
        except ValidationError as exc:
            problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
            raise CheckpointError(f"{config_path}: invalid evaluator config: {problems}") from exc
        if text_encoder is not None:
            config = config.model_copy(update={"text_encoder": text_encoder})
        backbone = load_text_backbone(config.text_encoder, config.text_max_length, device)
        if backbone.width != payload.get("text_width"):
            raise CheckpointError(
                f"{config_path}: trained with a {payload.get('text_width')}-wide text encoder, but "
                f"{config.text_encoder!r} is {backbone.width} wide"
            )
        model = cls(config, backbone)
        weights_path = root / EVALUATOR_WEIGHTS_NAME
        if not weights_path.is_file():
            raise CheckpointError(f"{root}: missing {EVALUATOR_WEIGHTS_NAME}")
        try:
            tensors = load_file(str(weights_path))
        except (SafetensorError, OSError, ValueError) as exc:
            raise CheckpointError(f"{weights_path}: unreadable or truncated safetensors file ({exc})") from exc
        expected = model.state_dict()
        problems = sorted(set(expected) ^ set(tensors)) + [
            f"{key} {list(tensors[key].shape)} != {list(expected[key].shape)}"
            for key in sorted(set(expected) & set(tensors))
            if tensors[key].shape != expected[key].shape
        ]
        if problems:
            raise CheckpointError(f"{weights_path}: weights do not match the config ({', '.join(problems[:8])})")
        model.load_state_dict(tensors, strict=True)
        model.metadata = payload.get("metadata", {})
        return model.to(device).eval()


# ----------------------------------------------------------------------------- training


@dataclass
class TrainingResult:
    """What :func:`train_evaluator` did: the trained evaluator and its history."""

    evaluator: TextMotionEvaluator
    losses: list[float]
    retrieval: dict[str, float]
    wall_time_s: float
    steps: int

    def summary(self) -> dict[str, Any]:
        tail = self.losses[-max(1, len(self.losses) // 10) :]
        return {
            "steps": self.steps,
            "first_loss": self.losses[0],
            "final_loss": float(np.mean(tail)),
            "temperature": self.evaluator.temperature(),
            "retrieval": self.retrieval,
            "wall_time_s": self.wall_time_s,
            "trainable_parameters": self.evaluator.num_trainable_parameters(),
        }


def _group_batches(groups: Sequence[str], batch_size: int, rng: np.random.Generator) -> np.ndarray:
    """One batch of sample indices: distinct groups when there are enough, one random sample of each."""
    members: dict[str, list[int]] = {}
    for index, group in enumerate(groups):
        members.setdefault(group, []).append(index)
    names = list(members)
    if len(names) >= batch_size:
        chosen = rng.choice(len(names), batch_size, replace=False)
        return np.array([members[names[g]][rng.integers(len(members[names[g]]))] for g in chosen])
    return rng.choice(len(groups), batch_size, replace=len(groups) < batch_size)


def _false_negatives(groups: Sequence[str], captions: Sequence[str], device: torch.device) -> Tensor:
    group_ids = {g: i for i, g in enumerate(dict.fromkeys(groups))}
    caption_ids = {c: i for i, c in enumerate(dict.fromkeys(captions))}
    g = torch.tensor([group_ids[x] for x in groups], device=device)
    c = torch.tensor([caption_ids[x] for x in captions], device=device)
    return (g[:, None] == g[None, :]) | (c[:, None] == c[None, :])  # [B, B]


def retrieval_check(
    evaluator: TextMotionEvaluator,
    samples: EvaluatorSamples,
    batch_size: int = 32,
    rounds: int = 8,
    seed: int = 0,
) -> dict[str, float]:
    """R@1/2/3 and matching on batches of ``batch_size`` samples from distinct groups (first caption each).

    ``chance_r1`` is ``1 / batch_size``. With fewer groups than ``batch_size``
    the batch is all groups.
    """
    from omg_core.eval.text_metrics import matching_score, retrieval_ranks

    rng = np.random.default_rng(seed)
    distinct = len(dict.fromkeys(samples.groups))
    size = min(batch_size, distinct)
    if size < 2:
        raise ConfigError(f"retrieval check: needs samples from at least 2 groups, got {distinct}")
    ranks, matching = [], []
    for _ in range(rounds):
        batch = _group_batches(samples.groups, size, rng)
        motion = evaluator.encode_inputs(samples.motion[torch.as_tensor(batch)])
        text = evaluator.encode_text([samples.captions[i][0] for i in batch])
        ranks.append(retrieval_ranks(motion, text))
        matching.append(matching_score(motion, text))
    all_ranks = np.concatenate(ranks)
    return {
        "batch_size": float(size),
        "rounds": float(rounds),
        "r@1": float((all_ranks <= 1).mean()),
        "r@2": float((all_ranks <= 2).mean()),
        "r@3": float((all_ranks <= 3).mean()),
        "chance_r1": 1.0 / size,
        "matching": float(np.mean(matching)),
    }


def train_evaluator(
    samples: EvaluatorSamples,
    config: EvaluatorConfig,
    training: EvaluatorTrainingConfig | None = None,
    *,
    text_backbone: FrozenTextBackbone | None = None,
    device: torch.device | str = "cpu",
    log: Callable[[dict[str, Any]], None] | None = None,
) -> TrainingResult:
    """Train the evaluator on ``samples`` with symmetric InfoNCE; returns it with its loss history.

    The input standardization is fitted on ``samples`` first. ``log`` receives
    ``{"step", "loss", "temperature", "lr"}`` every ``training.log_every`` steps.
    """
    training = training or EvaluatorTrainingConfig()
    if len(samples) < 2:
        raise ConfigError(f"evaluator training needs at least 2 samples, got {len(samples)}")
    torch.manual_seed(training.seed)
    rng = np.random.default_rng(training.seed)
    backbone = text_backbone or load_text_backbone(config.text_encoder, config.text_max_length, device)
    evaluator = TextMotionEvaluator(config, backbone).to(device)
    flat = samples.motion.reshape(-1, MOTION_INPUT_DIM).double()  # [N, T, 90] -> [N*T, 90]
    evaluator.motion_encoder.input_mean.copy_(flat.mean(0).float())
    evaluator.motion_encoder.input_std.copy_(flat.std(0).clamp_min(1e-3).float())
    # Every caption through the frozen encoder once, up front.
    backbone.features([c for captions in samples.captions for c in captions])

    from omg_core.model.layers import weight_decay_groups

    optimizer = torch.optim.AdamW(
        weight_decay_groups([evaluator], training.weight_decay), lr=training.learning_rate, betas=(0.9, 0.98)
    )

    def lr_at(step: int) -> float:
        if step < training.warmup_steps:
            return training.learning_rate * (step + 1) / training.warmup_steps
        progress = (step - training.warmup_steps) / max(1, training.steps - training.warmup_steps)
        return training.learning_rate * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    batch_size = min(training.batch_size, len(samples))
    motion_all = samples.motion.to(device)
    losses: list[float] = []
    evaluator.train()
    start = time.perf_counter()
    for step in range(training.steps):
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step)
        batch = _group_batches(samples.groups, batch_size, rng)
        captions = [samples.captions[i][rng.integers(len(samples.captions[i]))] for i in batch]
        motion_emb = evaluator.embed_motion(motion_all[torch.as_tensor(batch, device=motion_all.device)])
        text_emb = evaluator.embed_text(captions)
        mask = _false_negatives([samples.groups[i] for i in batch], captions, evaluator.device)
        loss = evaluator.contrastive_loss(motion_emb, text_emb, mask)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(evaluator.parameters(), training.grad_clip_norm)
        optimizer.step()
        value = float(loss.detach())
        if not math.isfinite(value):
            raise ConfigError(f"evaluator training diverged at step {step} (loss {value}); lower the learning rate")
        losses.append(value)
        if log is not None and (step % training.log_every == 0 or step == training.steps - 1):
            log({"step": step, "loss": value, "temperature": evaluator.temperature(), "lr": lr_at(step)})
    wall = time.perf_counter() - start
    evaluator.eval()
    retrieval = retrieval_check(evaluator, samples, batch_size=32, seed=training.seed)
    return TrainingResult(evaluator, losses, retrieval, wall, training.steps)
