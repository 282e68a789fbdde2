"""Online replanning: time-varying conditions (:class:`Timeline`) and what each plan sees of them.

The runtime plans a full horizon (2 s), executes its first part (0.5 s), and
replans from the new state. Conditions can change over time: a
:class:`Timeline` holds segments ``[start, end)`` (seconds) of
``{modality: raw input}``. For the window ``[w, w + H)`` (frames) of one plan:

- a **context** modality (text, vision, ...) takes the input of its segment
  active at the window's first frame ``w`` (one condition per plan);
- a **frame** modality (audio, human_ref, pico, ...) is assembled frame by
  frame: every segment that overlaps the window fills the frames it covers
  with its input at the right offset; other frames are masked (no effect).
  An input's time runs from its segment's start: audio starts playing there.

How a raw input is moved to an offset and put in the plan's anchor frame
(:func:`window_input`):

1. a callable (a live source) is called with a :class:`PlanContext` and
   returns the raw input of this plan, already positioned at ``offset_s``;
2. an object with ``with_anchor()`` (``HumanReference``, ``PicoKeypoints``)
   gets the plan's anchor, and its ``start_time`` is advanced by the offset;
3. a mapping gets ``anchor_qpos`` set and ``start_time`` advanced (the
   mapping form of the built-in ``human_ref`` and ``pico`` inputs; a mapping
   without ``start_time`` or ``timestamps`` is taken to start at time 0 — pass
   a ``PicoKeypoints`` for a recording on its own clock);
4. anything else (an audio path, a feature array, a command vector) is
   preprocessed from its start over ``offset + n`` frames and sliced, which is
   exact for inputs that are plain per-frame sequences.

:func:`blend_plan_start` removes the jump where a new plan joins the history it
was planned from, and :func:`transition_report` measures how smooth the result
is where conditions switch and where plans join.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from omg_core.conditioning import Condition
from omg_core.errors import ConfigError
from omg_core.plugins.spec import ModalityConfig, ModalitySpec

__all__ = [
    "PlanContext",
    "Segment",
    "StreamChunk",
    "Timeline",
    "blend_plan_start",
    "describe_input",
    "ensemble_plans",
    "joint_jerk",
    "transition_report",
    "window_condition",
    "window_input",
]


# --------------------------------------------------------------------------- timeline


@dataclass(frozen=True)
class Segment:
    """Inputs active from ``start`` to ``end`` seconds (``end=None``: until the stream stops)."""

    start: float
    end: float | None
    inputs: Mapping[str, Any]

    def __post_init__(self) -> None:
        start = float(self.start)
        if not (math.isfinite(start) and start >= 0.0):
            raise ConfigError(f"timeline segment: start must be a finite number of seconds >= 0, got {self.start!r}")
        object.__setattr__(self, "start", start)
        if self.end is not None:
            end = float(self.end)
            if not (math.isfinite(end) and end > start):
                raise ConfigError(f"timeline segment starting at {start:g} s: end must be > start, got {self.end!r}")
            object.__setattr__(self, "end", end)
        if not isinstance(self.inputs, Mapping) or not self.inputs:
            raise ConfigError(
                f"timeline segment [{start:g}, {self.end if self.end is not None else '∞'}) s: inputs must be a "
                f"non-empty mapping {{modality: raw input}}, got {self.inputs!r:.80}"
            )
        for name in self.inputs:
            if not isinstance(name, str) or not name:
                raise ConfigError(f"timeline segment at {start:g} s: modality names must be strings, got {name!r}")
        object.__setattr__(self, "inputs", dict(self.inputs))

    def start_frame(self, fps: float) -> int:
        return round(self.start * fps)

    def end_frame(self, fps: float) -> int | None:
        return None if self.end is None else round(self.end * fps)

    def covers_frame(self, frame: int, fps: float) -> bool:
        end = self.end_frame(fps)
        return self.start_frame(fps) <= frame and (end is None or frame < end)

    def describe(self) -> dict[str, Any]:
        return {"start": self.start, "end": self.end, "inputs": {k: describe_input(v) for k, v in self.inputs.items()}}


SegmentLike = Segment | tuple[float, float | None, Mapping[str, Any]]


class Timeline:
    """Segments of conditions over time. A modality may appear in several segments, but not in overlapping ones.

    Build from segments or ``(start, end, {modality: raw})`` tuples, or with
    :meth:`constant` for inputs that hold for the whole stream.
    """

    def __init__(self, segments: Iterable[SegmentLike]) -> None:
        parsed: list[Segment] = []
        for index, item in enumerate(segments):
            if isinstance(item, Segment):
                parsed.append(item)
            elif isinstance(item, tuple) and len(item) == 3:
                parsed.append(Segment(*item))
            else:
                raise ConfigError(
                    f"timeline entry {index}: expected a Segment or (start, end, {{modality: raw}}), got {item!r:.80}"
                )
        parsed.sort(key=lambda segment: segment.start)
        by_modality: dict[str, list[Segment]] = {}
        for segment in parsed:
            for name in segment.inputs:
                by_modality.setdefault(name, []).append(segment)
        for name, owned in by_modality.items():
            for earlier, later in itertools.pairwise(owned):
                if earlier.end is None or earlier.end > later.start:
                    raise ConfigError(
                        f"timeline: modality {name!r} is in overlapping segments "
                        f"[{earlier.start:g}, {earlier.end if earlier.end is not None else '∞'}) and "
                        f"[{later.start:g}, ...) s; one input per modality at a time"
                    )
        self.segments: tuple[Segment, ...] = tuple(parsed)
        self._by_modality = by_modality

    @classmethod
    def constant(cls, inputs: Mapping[str, Any]) -> Timeline:
        """The same inputs for the whole stream (empty inputs: an empty timeline)."""
        inputs = {name: value for name, value in inputs.items() if value is not None}
        return cls([Segment(0.0, None, inputs)] if inputs else [])

    @classmethod
    def from_condition_sequence(
        cls,
        sequence: str | Any,
        *,
        modalities: Sequence[str] | None = None,
        fps: float = 30.0,
        frames_per_chunk: int = 60,
        audio_step_frames: int | None = None,
        audio_type: str = "audio",
        base_dir: str | Path | None = None,
    ) -> Timeline:
        """A timeline from the official condition-sequence syntax (``"text[2]: walk | audio: a.wav"``).

        Chunk ``i`` becomes the segment ``[i, i + 1)`` plans (``frames_per_chunk`` frames at ``fps``);
        see :mod:`omg_core.runtime.condition_sequence`. ``sequence`` may also be a loaded
        ``ConditionSequence``. modalities: the model's (audio / human-reference chunks are refused
        when it has none); None accepts every chunk.
        """
        from omg_core.runtime.condition_sequence import (
            OFFICIAL_MODALITIES,
            ConditionSequence,
            load_condition_sequence,
        )

        if not isinstance(sequence, ConditionSequence):
            have = None if modalities is None else set(modalities)
            sequence = load_condition_sequence(
                sequence,
                use_audio=have is None or OFFICIAL_MODALITIES["audio"] in have,
                use_human_motion=have is None or OFFICIAL_MODALITIES["humanref"] in have,
                target_fps=fps,
                num_frames_per_chunk=frames_per_chunk,
                audio_step_frames=audio_step_frames,
                audio_type=audio_type,
                base_dir=base_dir,
            )
        return cls(sequence.segments())

    @classmethod
    def coerce(cls, value: Timeline | Mapping[str, Any] | Sequence[SegmentLike] | None) -> Timeline:
        """A Timeline from a Timeline, a ``{modality: raw}`` mapping (constant), segments, or None (empty)."""
        if value is None:
            return cls([])
        if isinstance(value, Timeline):
            return value
        if isinstance(value, Mapping):
            return cls.constant(value)
        if isinstance(value, Sequence) and not isinstance(value, (str, bytes)):
            return cls(value)
        raise ConfigError(
            f"conditions: expected a Timeline, a {{modality: raw}} mapping or a list of segments, "
            f"got {type(value).__name__}"
        )

    @property
    def modalities(self) -> list[str]:
        return sorted(self._by_modality)

    @property
    def end(self) -> float | None:
        """When the last segment ends (None if one is open-ended or the timeline is empty)."""
        if not self.segments or any(segment.end is None for segment in self.segments):
            return None
        return max(segment.end for segment in self.segments if segment.end is not None)

    def segments_of(self, name: str) -> list[Segment]:
        return list(self._by_modality.get(name, []))

    def switch_frames(self, fps: float) -> list[int]:
        """Frames > 0 at which some modality's input starts, stops or changes."""
        frames = set()
        for segment in self.segments:
            frames.add(segment.start_frame(fps))
            end = segment.end_frame(fps)
            if end is not None:
                frames.add(end)
        return sorted(frame for frame in frames if frame > 0)

    def describe(self) -> list[dict[str, Any]]:
        return [segment.describe() for segment in self.segments]

    def __repr__(self) -> str:
        return f"Timeline({[segment.describe() for segment in self.segments]!r})"


# --------------------------------------------------------------------------- windows of inputs


@dataclass(frozen=True)
class PlanContext:
    """What a live (callable) input is told about the plan it feeds.

    offset_s is the time since the input's segment started at the first frame
    this input covers in the window (``time_s`` or later, when the segment
    begins inside the window).
    """

    chunk_index: int
    start_frame: int
    time_s: float
    offset_s: float
    fps: float
    horizon: int
    anchor_qpos: np.ndarray
    history_qpos: np.ndarray


def describe_input(raw: Any) -> Any:
    """A short JSON-ready description of a raw input (for motion-file metadata)."""
    if raw is None or isinstance(raw, (bool, int, float)):
        return raw
    if isinstance(raw, str):
        return raw
    if isinstance(raw, Path):
        return str(raw)
    if isinstance(raw, (np.ndarray, torch.Tensor)):
        return f"{type(raw).__name__}{tuple(raw.shape)}"
    if isinstance(raw, Mapping):
        return {str(key): describe_input(value) for key, value in raw.items() if key != "anchor_qpos"}
    if isinstance(raw, tuple):
        return [describe_input(value) for value in raw]
    if callable(raw):
        return f"live input {getattr(raw, '__name__', type(raw).__name__)}"
    return type(raw).__name__


def _base_start_time(start_time: Any, times: Any) -> float:
    if start_time is not None:
        return float(start_time)
    if times is not None and len(times):
        return float(np.asarray(times, dtype=np.float64).reshape(-1)[0])
    return 0.0


def window_input(raw: Any, *, offset_s: float, anchor_qpos: np.ndarray) -> tuple[Any, bool]:
    """``raw`` placed at ``offset_s`` into its input and in the plan's anchor frame.

    Returns ``(raw_for_preprocess, positioned)``: ``positioned`` is False when the
    input has no notion of time or anchor and the caller slices frames instead
    (rule 4 of the module docs). Callables are handled by the caller.
    """
    anchor = np.asarray(anchor_qpos, dtype=np.float64)
    with_anchor = getattr(raw, "with_anchor", None)
    if callable(with_anchor):
        moved = with_anchor(anchor)
        if dataclasses.is_dataclass(moved) and any(f.name == "start_time" for f in dataclasses.fields(moved)):
            base = _base_start_time(getattr(raw, "start_time", None), getattr(raw, "times", None))
            moved = dataclasses.replace(moved, start_time=base + offset_s)
        return moved, True
    if isinstance(raw, Mapping):
        moved = {**raw, "anchor_qpos": anchor}
        # Without a start_time the input starts at its own first sample; only a later window needs one.
        if raw.get("start_time") is not None or offset_s > 0:
            moved["start_time"] = _base_start_time(raw.get("start_time"), raw.get("timestamps")) + offset_s
        return moved, True
    return raw, False


def _splice(target: torch.Tensor, piece: torch.Tensor, lo: int, count: int) -> None:
    target[:, lo : lo + count] = piece[:, :count].to(dtype=target.dtype)


def _preprocess(spec: ModalitySpec, raw: Any, config: ModalityConfig, *, horizon: int, fps: float) -> Condition:
    """``spec.preprocess`` with its result checked: a plugin's bug is a one-line error naming the plugin.

    A frame modality's value must be ``[1, horizon, input_dim]``; a plugin that
    raises something other than an :class:`~omg_core.errors.OMGError` is reported
    as a :class:`~omg_core.errors.PluginError` (KeyboardInterrupt passes through:
    the command stops with status 130).
    """
    from omg_core.errors import OMGError, PluginError
    from omg_core.plugins.manager import modality_provider

    def plugin() -> str:
        try:
            info = modality_provider(spec.name)
        except OMGError:
            return "an unknown plugin"
        return f"plugin {info.package or info.name}"

    try:
        condition = spec.preprocess(raw, config, horizon=horizon, fps=fps)
    except OMGError:
        raise
    except Exception as exc:
        raise PluginError(
            f"modality {spec.name!r} ({plugin()}): preprocess() failed on this input: {type(exc).__name__}: {exc}"
        ) from exc
    if not isinstance(condition, Condition):
        raise PluginError(
            f"modality {spec.name!r} ({plugin()}): preprocess() must return a Condition, got {type(condition).__name__}"
        )
    if spec.interface == "frame":
        width = spec.input_dim(config)
        value = condition.value
        if value.dim() != 3 or value.shape[0] != 1 or value.shape[1] != horizon or value.shape[2] != width:
            raise PluginError(
                f"modality {spec.name!r} ({plugin()}): preprocess() returned value {list(value.shape)}, expected "
                f"[1, {horizon}, {width}] ([batch, frames, input_dim]); the plugin's input_dim() says {width}"
            )
    if condition.value.is_floating_point() and not bool(torch.isfinite(condition.value).all()):
        raise PluginError(f"modality {spec.name!r} ({plugin()}): preprocess() returned non-finite values")
    return condition


def window_condition(
    spec: ModalitySpec,
    config: ModalityConfig,
    segments: Sequence[Segment],
    *,
    window_start: int,
    horizon: int,
    fps: float,
    context: Callable[[float], PlanContext],
) -> Condition | None:
    """The Condition [1,...] of one modality for the window ``[window_start, window_start + horizon)`` (frames).

    ``segments`` are the modality's segments; ``context(offset_s)`` builds the
    :class:`PlanContext` handed to live inputs. Returns None when no segment
    applies (the modality is absent from this plan).
    """
    name = spec.name
    window_end = window_start + horizon
    if spec.interface == "context":
        active = next((s for s in segments if s.covers_frame(window_start, fps)), None)
        if active is None:
            return None
        offset_s = (window_start - active.start_frame(fps)) / fps
        raw = active.inputs[name]
        if callable(raw) and not isinstance(raw, (str, Path)):
            raw = raw(context(offset_s))
        return _preprocess(spec, raw, config, horizon=horizon, fps=fps)

    template = spec.null_condition(config, 1, horizon)
    value, mask = template.value.clone(), template.mask.clone()
    if mask.dim() != 2 or mask.shape[1] != horizon or value.dim() < 2 or value.shape[1] != horizon:
        raise ConfigError(
            f"modality {name!r}: a frame modality's null condition must have value [B,H,...] and mask [B,H] "
            f"(H={horizon}) to be assembled per frame; got value {list(value.shape)}, mask {list(mask.shape)}"
        )
    extra = None if template.extra is None else {k: v.clone() for k, v in template.extra.items()}
    filled = False
    for segment in segments:
        seg_start = segment.start_frame(fps)
        seg_end = segment.end_frame(fps)
        lo = max(window_start, seg_start)
        hi = window_end if seg_end is None else min(window_end, seg_end)
        if hi <= lo:
            continue
        count = hi - lo
        offset_frames = lo - seg_start
        offset_s = offset_frames / fps
        raw = segment.inputs[name]
        if callable(raw) and not isinstance(raw, (str, Path)):
            piece = _preprocess(spec, raw(context(offset_s)), config, horizon=count, fps=fps)
            start_in_piece = 0
        else:
            anchored_input, positioned = window_input(raw, offset_s=offset_s, anchor_qpos=context(offset_s).anchor_qpos)
            if positioned:
                piece = _preprocess(spec, anchored_input, config, horizon=count, fps=fps)
                start_in_piece = 0
            else:
                piece = _preprocess(spec, anchored_input, config, horizon=offset_frames + count, fps=fps)
                start_in_piece = offset_frames
        if piece.mask.dim() != 2 or piece.value.dim() < 2:
            raise ConfigError(
                f"modality {name!r}: preprocess() of a frame modality must return value [1,H,...] and mask [1,H], "
                f"got value {list(piece.value.shape)}, mask {list(piece.mask.shape)}"
            )
        piece_value = piece.value[:, start_in_piece:]
        piece_mask = piece.mask[:, start_in_piece:]
        _splice(value, piece_value, lo - window_start, count)
        _splice(mask, piece_mask, lo - window_start, count)
        if piece.extra:
            if extra is None or set(extra) != set(piece.extra):
                raise ConfigError(
                    f"modality {name!r}: preprocess() returned extra {sorted(piece.extra)}, its null condition has "
                    f"{sorted(extra or {})}; per-frame assembly needs the same keys"
                )
            for key, tensor in piece.extra.items():
                _splice(extra[key], tensor[:, start_in_piece:], lo - window_start, count)
        filled = True
    if not filled:
        return None
    return Condition(value=value, mask=mask, extra=extra)


# --------------------------------------------------------------------------- chunks


@dataclass
class StreamChunk:
    """One replanning step of :meth:`omg_core.runtime.pipeline.OMG.stream`.

    index:          0, 1, 2, ...
    start_frame:    global frame index of the first executed frame (frame 0 = the first planned frame).
    planned_qpos:   (P, 36) float32 world-frame plan (P = plan frames).
    executed_qpos:  (E, 36) float32 what was executed: the plan's first E frames, or their
                    MuJoCo execution with ``closed_loop=True``.
    features:       (P, 125) raw canonical features of the plan (relative to ``anchor_qpos``).
    features_normalized: (P, 125) the model's normalized output.
    anchor_qpos:    (36,) the last history frame the plan was made from.
    conditions:     modality names that conditioned this plan.
    plan_seconds:   wall time of planning (preprocess + sampling + decode).
    stats:          the sampler's stats for this plan.
    sim:            the execution summary (closed loop only).
    """

    index: int
    start_frame: int
    fps: float
    planned_qpos: np.ndarray
    executed_qpos: np.ndarray
    features: np.ndarray
    features_normalized: np.ndarray
    anchor_qpos: np.ndarray
    conditions: list[str]
    plan_seconds: float
    stats: dict[str, Any] = field(default_factory=dict)
    sim: dict[str, Any] | None = None

    @property
    def time_s(self) -> float:
        return self.start_frame / self.fps

    @property
    def num_executed(self) -> int:
        return int(self.executed_qpos.shape[0])

    @property
    def fallen(self) -> bool:
        return bool(self.sim and self.sim.get("fallen"))


# --------------------------------------------------------------------------- smoothness


def blend_plan_start(plan: torch.Tensor, history: torch.Tensor, frames: int) -> torch.Tensor:
    """Join a plan to its history without a jump: the start offset decays linearly over ``frames`` frames.

    plan: [H, F] canonical features of the new plan; history: [L, F] the history it
    was planned from, in the same anchor frame (its last frame is the anchor).
    The frame that continues the history is its constant-velocity extrapolation
    ``h[-1] + (h[-1] - h[-2])``; the plan's first frame is moved there and the
    correction fades out, ``plan[i] += (1 - i / frames) * offset`` for ``i < frames``.
    Sampled plans start up to several times farther from the history than real
    motion moves in a frame (at 0.5 s replanning such jumps are most of the
    motion's jerk); past ``frames`` the plan is unchanged. ``frames=0``: as is.
    """
    if frames < 0:
        raise ConfigError(f"seam_blend_frames must be >= 0, got {frames}")
    if frames == 0 or plan.shape[0] == 0:
        return plan
    if plan.ndim != 2 or history.ndim != 2 or plan.shape[1] != history.shape[1]:
        raise ConfigError(
            f"blend_plan_start: expected plan [H, F] and history [L, F], got {list(plan.shape)} and {list(history.shape)}"
        )
    last = history[-1]
    expected = last + (last - history[-2]) if history.shape[0] >= 2 else last
    count = min(frames, plan.shape[0])
    weights = 1.0 - torch.arange(count, dtype=plan.dtype, device=plan.device) / frames  # [count]: 1 ... 1/frames
    out = plan.clone()
    out[:count] += weights[:, None] * (expected - plan[0])  # [count,1] x [F] -> [count,F]
    return out


def ensemble_plans(
    plans: Sequence[tuple[int, np.ndarray]], start: int, count: int, *, decay: float, step_frames: int
) -> np.ndarray:
    """Temporal ensembling of overlapping plans (as ACT does for action chunks): ``(count, 36)`` frames from ``start``.

    plans: ``(start_frame, qpos (H, 36))`` of the plans made so far, the newest last;
    frame ``f`` is the weighted mean of every plan's frame ``f`` that covers it, a
    plan ``a`` replans old (``a = (newest_start - its_start) / step_frames``) weighing
    ``exp(-decay * a)``: positions and joints linearly, root quaternions (wxyz) by the
    normalized weighted sum after aligning their signs with the newest plan's.
    With replanning every 0.5 s only the first quarter of each 2 s plan is ever
    executed, so a plan's intent (bend down, then come back up) is lost when its
    successors each execute only their own first part; averaging keeps it.
    ``decay=inf``: the newest plan only.
    """
    if not plans:
        raise ConfigError("ensemble_plans: no plans")
    if not decay >= 0:
        raise ConfigError(f"ensemble_decay must be >= 0 (inf: the newest plan only), got {decay}")
    newest_start, newest = plans[-1]
    if start < newest_start or start + count > newest_start + newest.shape[0]:
        raise ConfigError(f"ensemble_plans: frames {start}..{start + count} are not all in the newest plan")
    out = np.empty((count, newest.shape[1]), dtype=np.float64)
    for row, frame in enumerate(range(start, start + count)):
        covering = [(begin, qpos[frame - begin]) for begin, qpos in plans if 0 <= frame - begin < qpos.shape[0]]
        ages = np.array([(newest_start - begin) / step_frames for begin, _ in covering])
        weights = np.exp(-decay * ages) if math.isfinite(decay) else (ages == 0).astype(np.float64)
        weights = weights / weights.sum()
        frames = np.stack([qpos for _, qpos in covering]).astype(np.float64)  # (P, 36)
        out[row] = weights @ frames
        quats = frames[:, 3:7] * np.where(frames[:, 3:7] @ frames[-1, 3:7] < 0, -1.0, 1.0)[:, None]
        mean = weights @ quats
        out[row, 3:7] = mean / np.linalg.norm(mean)
    return out


def joint_jerk(qpos: np.ndarray, fps: float) -> np.ndarray:
    """(T-3,) mean absolute third finite difference of the 29 joint angles (rad/s³); entry k uses frames k..k+3."""
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != 36:
        raise ConfigError(f"joint_jerk: expected qpos (T, 36), got {qpos.shape}")
    if qpos.shape[0] < 4:
        return np.zeros(0)
    third = np.diff(qpos[:, 7:], n=3, axis=0) * fps**3  # (T-3, 29)
    return np.abs(third).mean(axis=1)


def _near(frames: Iterable[int], count: int, radius: int) -> np.ndarray:
    """(count,) bool: jerk entries whose stencil spans a change at one of ``frames`` (the step f-1 -> f), ± radius."""
    near = np.zeros(count, dtype=bool)
    for frame in frames:
        lo, hi = frame - 3 - radius, frame - 1 + radius  # entries k with k < f <= k+3
        lo, hi = max(lo, 0), min(hi, count - 1)
        if lo <= hi:
            near[lo : hi + 1] = True
    return near


def transition_report(
    qpos: np.ndarray,
    fps: float,
    *,
    switch_frames: Sequence[int] = (),
    seam_frames: Sequence[int] = (),
    radius: int = 1,
) -> dict[str, Any]:
    """Joint jerk near condition switches and plan seams vs everywhere else (rad/s³, mean over entries).

    switch_frames: first frames of a new condition; seam_frames: first frames of
    each new plan (replanning). ``ratio`` = switch / inside: ≈ 1 means the switches
    are as smooth as the rest of the motion.
    """
    jerk = joint_jerk(qpos, fps)
    count = jerk.shape[0]
    switches = _near(switch_frames, count, radius)
    seams = _near(seam_frames, count, radius)
    inside = ~(switches | seams)

    def mean(selection: np.ndarray) -> float | None:
        return float(jerk[selection].mean()) if selection.any() else None

    report = {
        "frames": int(np.asarray(qpos).shape[0]),
        "jerk_mean": float(jerk.mean()) if count else None,
        "switch_mean": mean(switches),
        "seam_mean": mean(seams & ~switches),
        "inside_mean": mean(inside),
        "switch_frames": list(map(int, switch_frames)),
        "seam_frames": list(map(int, seam_frames)),
    }
    inside_mean = report["inside_mean"]
    for key in ("switch", "seam"):
        value = report[f"{key}_mean"]
        report[f"{key}_ratio"] = None if value is None or not inside_mean else value / inside_mean
    return report
