"""The waypoint modality's typed config: stored in checkpoints, overridable from ``omg finetune --set``."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from omg_core.plugins.spec import ModalityConfig

__all__ = ["WaypointConfig"]


class WaypointConfig(ModalityConfig):
    """Config of ``waypoint``. ``extra="forbid"`` is inherited from ModalityConfig (a typo is an error, not a no-op)."""

    # The registry finds this class by ``kind``, so it must be Literal[<modality name>] with that default.
    kind: Literal["waypoint"] = "waypoint"
    dropout: float = Field(0.1, description="Training-time probability of dropping the waypoints of a sample (CFG).")
    guidance_scale: float = Field(2.0, description="Default CFG scale of the waypoint branch at inference.")
    encoder_dim: int | None = Field(
        None, ge=1, description="Width of the per-frame encoder (default: the backbone width)."
    )
    encoder_layers: int = Field(2, ge=1, le=8, description="Linear layers of the per-frame encoder MLP.")
    targets: Literal["mixed", "dense", "final"] = Field(
        "mixed",
        description="Which future frames carry a waypoint when targets are derived from training motion: "
        "'mixed' (per window: every frame, every 0.5 s, the final frame, or 1-4 random frames; heading given "
        "for half of the windows), 'dense' (every frame, with heading) or 'final' (the last frame, with heading).",
    )
