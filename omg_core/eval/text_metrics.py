"""Text-to-motion metrics on evaluator embeddings (paper app/exp_details, "Text-to-Motion Metrics").

With motion embeddings ``m_i`` and text embeddings ``t_i`` of the same N
samples (from :class:`omg_core.eval.evaluator.TextMotionEvaluator`, L2-normalized):

- **Matching score** ``1/N Σ ‖m_i − t_i‖``.
- **R-precision@K** ``1/N Σ 1[rank_i(i) <= K]``: the samples are put in a
  (seeded, dataset-stratified) order and cut into retrieval batches of 32
  (the last incomplete batch is dropped, as in the HumanML3D protocol);
  within a batch every text ``j`` is ranked for motion ``i`` by
  ``D_ij = ‖m_i − t_j‖²``. The paired text's rank is ``1 + #{j: D_ij < D_ii}``,
  so a text identical to the paired one (the same caption twice in a batch)
  never pushes it down.
- **FID** between Gaussians of real and generated motion embeddings.
- **Diversity** ``1/|P| Σ_{(a,b)∈P} ‖m_a − m_b‖`` over 300 random pairs of
  generated embeddings: as in HumanML3D, two index sets of 300 drawn without
  replacement; with fewer than 300 samples the pairs are drawn with
  replacement (``a ≠ b``) and the result records how many there were.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from omg_core.errors import ConfigError, MotionFormatError
from omg_core.eval.metrics import frechet_distance

__all__ = [
    "DIVERSITY_PAIRS",
    "R_PRECISION_BATCH",
    "TextMetrics",
    "diversity",
    "matching_score",
    "r_precision",
    "retrieval_ranks",
    "stratified_order",
    "text_metrics",
]

R_PRECISION_BATCH = 32
DIVERSITY_PAIRS = 300


def _embeddings(values: object, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 2 or array.shape[0] == 0:
        raise MotionFormatError(f"{name}: expected embeddings of shape (N, D) with N >= 1, got {tuple(array.shape)}")
    if not np.isfinite(array).all():
        row = int(np.flatnonzero(~np.isfinite(array).all(axis=1))[0])
        raise MotionFormatError(f"{name}: embedding {row} is not finite")
    return array


def _paired(motion: object, text: object) -> tuple[np.ndarray, np.ndarray]:
    motion_emb = _embeddings(motion, "motion embeddings")
    text_emb = _embeddings(text, "text embeddings")
    if motion_emb.shape != text_emb.shape:
        raise MotionFormatError(
            f"motion and text embeddings must pair up one to one, got {motion_emb.shape} and {text_emb.shape}"
        )
    return motion_emb, text_emb


def matching_score(motion_embeddings: np.ndarray, text_embeddings: np.ndarray) -> float:
    """Mean distance ``‖m_i − t_i‖`` between paired embeddings."""
    motion, text = _paired(motion_embeddings, text_embeddings)
    return float(np.linalg.norm(motion - text, axis=1).mean())


def retrieval_ranks(motion_embeddings: np.ndarray, text_embeddings: np.ndarray) -> np.ndarray:
    """1-based rank ``(N,)`` of each motion's paired text among all N texts, by ``‖m_i − t_j‖²``."""
    motion, text = _paired(motion_embeddings, text_embeddings)
    # ‖m‖² + ‖t‖² − 2 m·t, exact enough for ranking and one matmul instead of N² differences.
    distances = (motion**2).sum(1)[:, None] + (text**2).sum(1)[None, :] - 2.0 * motion @ text.T  # (N, N)
    paired = np.diag(distances)[:, None]  # (N, 1)
    return 1 + (distances < paired).sum(axis=1)


def stratified_order(groups: Sequence[object] | None, num_samples: int, seed: int = 0) -> np.ndarray:
    """A seeded order of ``num_samples`` indices in which every group is spread evenly.

    Each group is shuffled, its k-th of n members is placed at fractional
    position ``(k + u) / n`` (u uniform, one per group), and all samples are
    sorted by position: any contiguous retrieval batch then holds each dataset
    in proportion. Without groups this is a plain permutation.
    """
    rng = np.random.default_rng(seed)
    if groups is None:
        return rng.permutation(num_samples)
    labels = list(groups)
    if len(labels) != num_samples:
        raise ConfigError(f"stratified order: {len(labels)} group labels for {num_samples} samples")
    positions = np.empty(num_samples)
    for label in dict.fromkeys(labels):
        members = np.flatnonzero([item == label for item in labels])
        members = rng.permutation(members)
        positions[members] = (np.arange(members.size) + rng.uniform()) / members.size
    return np.argsort(positions, kind="stable")


def r_precision(
    motion_embeddings: np.ndarray,
    text_embeddings: np.ndarray,
    batch_size: int = R_PRECISION_BATCH,
    top_k: Sequence[int] = (1, 2, 3),
    groups: Sequence[object] | None = None,
    seed: int = 0,
) -> dict[int, float]:
    """R-precision@K for each K in ``top_k``, over retrieval batches of ``batch_size`` (see the module docstring).

    groups: a dataset label per sample for the stratified order (None: one dataset).
    Raises ConfigError when there are fewer samples than one batch.
    """
    motion, text = _paired(motion_embeddings, text_embeddings)
    if batch_size < 2:
        raise ConfigError(f"R-precision: batch size must be >= 2, got {batch_size}")
    num_batches = motion.shape[0] // batch_size
    if num_batches == 0:
        raise ConfigError(
            f"R-precision: {motion.shape[0]} samples do not fill one retrieval batch of {batch_size}; "
            "evaluate more samples or use a smaller batch"
        )
    if not top_k or min(top_k) < 1 or max(top_k) > batch_size:
        raise ConfigError(f"R-precision: every K must be in 1..{batch_size}, got {list(top_k)}")
    order = stratified_order(groups, motion.shape[0], seed)[: num_batches * batch_size]
    ranks = np.concatenate(
        [
            retrieval_ranks(motion[batch], text[batch])
            for batch in order.reshape(num_batches, batch_size)  # (num_batches * bs,) -> (num_batches, bs)
        ]
    )
    return {int(k): float((ranks <= k).mean()) for k in top_k}


def diversity(embeddings: np.ndarray, num_pairs: int = DIVERSITY_PAIRS, seed: int = 0) -> tuple[float, int]:
    """``(diversity, pairs used)``: mean ``‖m_a − m_b‖`` over ``num_pairs`` random pairs of distinct samples."""
    emb = _embeddings(embeddings, "embeddings")
    count = emb.shape[0]
    if count < 2:
        raise ConfigError(f"diversity needs at least 2 samples, got {count}")
    if num_pairs < 1:
        raise ConfigError(f"diversity: num_pairs must be >= 1, got {num_pairs}")
    rng = np.random.default_rng(seed)
    if count >= num_pairs:
        first = rng.choice(count, num_pairs, replace=False)
        second = rng.choice(count, num_pairs, replace=False)
    else:
        first = rng.integers(0, count, num_pairs)
        # A uniform other sample: shift by 1..count-1 so a == b never happens.
        second = (first + rng.integers(1, count, num_pairs)) % count
    return float(np.linalg.norm(emb[first] - emb[second], axis=1).mean()), int(num_pairs)


@dataclass(frozen=True)
class TextMetrics:
    """The text columns of the paper's table (raw values: R@K as fractions, FID unscaled)."""

    fid: float
    matching: float
    r_precision: dict[int, float]
    diversity: float
    real_diversity: float
    real_matching: float
    real_r_precision: dict[int, float]
    num_samples: int
    r_precision_batch: int
    diversity_pairs: int

    def to_dict(self) -> dict[str, object]:
        data = asdict(self)
        data["r_precision"] = {f"r@{k}": v for k, v in self.r_precision.items()}
        data["real_r_precision"] = {f"r@{k}": v for k, v in self.real_r_precision.items()}
        return data


def text_metrics(
    generated_motion: np.ndarray,
    text: np.ndarray,
    real_motion: np.ndarray,
    *,
    groups: Sequence[object] | None = None,
    batch_size: int = R_PRECISION_BATCH,
    diversity_pairs: int = DIVERSITY_PAIRS,
    seed: int = 0,
) -> TextMetrics:
    """FID, Matching, R@1/2/3 and Diversity of generated motions, plus the same for the real motions.

    generated_motion, text: ``(N, D)`` paired embeddings of the generated
    motions and their captions; real_motion: ``(M, D)`` embeddings of real
    motions (the FID reference; when ``M == N`` and paired with the same
    captions, their matching / R-precision are the "real" reference row).
    """
    generated, captions = _paired(generated_motion, text)
    real = _embeddings(real_motion, "real motion embeddings")
    if real.shape[1] != generated.shape[1]:
        raise MotionFormatError(f"real motion embeddings are {real.shape[1]}-D, generated {generated.shape[1]}-D")
    batch = min(batch_size, generated.shape[0])
    gen_diversity, pairs = diversity(generated, diversity_pairs, seed)
    real_diversity, _ = diversity(real, diversity_pairs, seed)
    if real.shape[0] == generated.shape[0]:
        real_matching = matching_score(real, captions)
        real_precision = r_precision(real, captions, batch, groups=groups, seed=seed)
    else:
        real_matching, real_precision = float("nan"), {}
    return TextMetrics(
        fid=frechet_distance(real, generated),
        matching=matching_score(generated, captions),
        r_precision=r_precision(generated, captions, batch, groups=groups, seed=seed),
        diversity=gen_diversity,
        real_diversity=real_diversity,
        real_matching=real_matching,
        real_r_precision=real_precision,
        num_samples=int(generated.shape[0]),
        r_precision_batch=int(batch),
        diversity_pairs=pairs,
    )
