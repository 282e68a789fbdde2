"""The official release's experiments (``configs/generation/exp/*.yaml``): what ``--exp`` tells an import.

Only what the checkpoint's key shapes cannot tell is needed from here: the number of attention heads
(``qkv`` is ``3H × H`` whatever the split) and, as a cross-check, the width, depth and conditioning
modalities the experiment was trained with. The released checkpoints ``checkpoints/<size>/sstep=*.ckpt``
are named by the experiment, so ``<size>`` (the checkpoint's folder) selects the row by default.
"""

from __future__ import annotations

from dataclasses import dataclass

from omg_core.errors import ConfigError

__all__ = ["OFFICIAL_EXPERIMENTS", "OfficialExperiment", "official_experiment"]


@dataclass(frozen=True)
class OfficialExperiment:
    """One ``exp=<name>`` of the release: its denoiser size and the frame modalities it trained."""

    name: str
    hidden_dim: int
    num_layers: int
    num_heads: int
    frame_modalities: bool  # use_audio and use_human_motion (both or neither in every released exp)

    @property
    def preset(self) -> str:
        """Our backbone preset of the same denoiser (official-50m, ...)."""
        return "official-" + self.name.split("_")[0]


OFFICIAL_EXPERIMENTS: dict[str, OfficialExperiment] = {
    exp.name: exp
    for exp in (
        OfficialExperiment("50m", 512, 10, 8, frame_modalities=True),
        OfficialExperiment("100m", 768, 10, 12, frame_modalities=False),
        OfficialExperiment("100m_omnimodal", 768, 10, 12, frame_modalities=True),
        OfficialExperiment("300m", 1152, 14, 18, frame_modalities=True),
        OfficialExperiment("500m", 1536, 13, 24, frame_modalities=False),
        OfficialExperiment("1b", 1792, 19, 28, frame_modalities=False),
    )
}


def official_experiment(name: str) -> OfficialExperiment:
    """The experiment ``name`` (``50m``, ``100m``, ``100m_omnimodal``, ``300m``, ``500m``, ``1b``)."""
    try:
        return OFFICIAL_EXPERIMENTS[name]
    except KeyError:
        raise ConfigError(
            f"unknown official experiment {name!r}; expected one of {', '.join(OFFICIAL_EXPERIMENTS)}"
        ) from None
