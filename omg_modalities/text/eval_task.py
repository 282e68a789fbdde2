"""``omg eval --task text``: the paper's text-to-motion table (FID, Matching, R@1/2/3, Diversity) and the shared columns.

Windows qualify when they carry a caption; the model is conditioned on it. The
text-motion alignment columns need a trained text-motion evaluator
(``--evaluator DIR``, :mod:`omg_core.eval.evaluator`); without one they are
skipped and the table says so. A ``rollout`` of a model with text follows the
window's caption.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from omg_core.errors import ConfigError
from omg_core.plugins.eval_columns import Column
from omg_core.plugins.eval_task import EvalTask, TaskContext, TaskMetrics

__all__ = ["TEXT_EVALUATOR_COLUMNS", "TEXT_SKIPPED_NOTE", "TextTask"]

TEXT_SKIPPED_NOTE = (
    "no text-motion evaluator given (--evaluator DIR): FID, Matching, R@1/2/3 and Diversity are skipped; "
    "train one with `omg eval train-evaluator --data DATASET --text-encoder ID --out DIR`"
)
TEXT_EVALUATOR_COLUMNS = ("fid", "matching", "r1", "r2", "r3", "diversity")


class TextTask(EvalTask):
    name = "text"
    modality = "text"
    num_samples = 1024  # the paper's
    condition = "a caption"
    own_columns = (
        Column("fid", "FID", "lower"),
        Column("matching", "Matching", "lower"),
        Column("r1", "R@1", "higher", percent=True),
        Column("r2", "R@2", "higher", percent=True),
        Column("r3", "R@3", "higher", percent=True),
        Column("diversity", "Diversity", "higher"),
    )

    def eligible(self, batch: Mapping[str, Any]) -> np.ndarray:
        return batch["text_mask"].numpy().astype(bool)

    def inputs(self, sample: Any, context: TaskContext, future_qpos: np.ndarray) -> dict[str, Any]:
        return {"text": sample.text}

    def rollout_inputs(self, sample: Any, context: TaskContext) -> dict[str, Any]:
        return {"text": sample.text} if sample.text else {}

    def check_samples(self, samples: Sequence[Any], *, where: str) -> None:
        missing = [s.index for s in samples if not s.text]
        if missing:
            raise ConfigError(f"{where}: samples {missing[:5]} have no 'text'")

    def prepare(self, context: TaskContext) -> Any:
        from omg_core.eval.evaluator import TextMotionEvaluator

        evaluator = context.options.get("evaluator")
        if evaluator is None:
            return None
        if not isinstance(evaluator, TextMotionEvaluator):
            evaluator = TextMotionEvaluator.from_pretrained(evaluator, device=context.options.get("device", "cpu"))
        captions = [sample.text for sample in context.samples]
        return evaluator, evaluator.encode_text(captions), evaluator.encode_motion(context.truth, g1=context.g1)

    def metrics(self, motions: np.ndarray, context: TaskContext, state: Any) -> TaskMetrics:
        if state is None:
            return TaskMetrics(details={"text": {"skipped": TEXT_SKIPPED_NOTE}})
        from omg_core.eval.text_metrics import text_metrics

        evaluator, text_emb, real_emb = state
        config = context.config
        result = text_metrics(
            evaluator.encode_motion(motions, g1=context.g1),
            text_emb,
            real_emb,
            groups=[sample.source for sample in context.samples],
            batch_size=config.r_precision_batch,
            diversity_pairs=config.diversity_pairs,
            seed=config.seed,
        )
        values = {
            "fid": result.fid,
            "matching": result.matching,
            "r1": result.r_precision[1],
            "r2": result.r_precision[2],
            "r3": result.r_precision[3],
            "diversity": result.diversity,
        }
        reference = {
            "matching": result.real_matching,
            "r1": result.real_r_precision.get(1, float("nan")),
            "r2": result.real_r_precision.get(2, float("nan")),
            "r3": result.real_r_precision.get(3, float("nan")),
            "diversity": result.real_diversity,
        }
        details = {
            "r_precision_batch": result.r_precision_batch,
            "diversity_pairs": result.diversity_pairs,
            "evaluator": getattr(evaluator, "metadata", {}),
            "evaluator_text_encoder": evaluator.config.text_encoder,
        }
        return TaskMetrics(values, reference, {"text": details})

    def skipped_columns(self, details: Mapping[str, Any]) -> set[str]:
        text = details.get("text")
        return set(TEXT_EVALUATOR_COLUMNS) if isinstance(text, dict) and "skipped" in text else set()

    def notes(self, details: Mapping[str, Any]) -> list[str]:
        text = details.get("text")
        return [text["skipped"]] if isinstance(text, dict) and "skipped" in text else []
