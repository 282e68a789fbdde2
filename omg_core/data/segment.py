"""Cutting clips into training segments (paper, app. "Segmentation Details").

Text-annotated motion is sliced at the boundaries of its annotations, audio-paired
motion at music phrase cuts or into uniform windows, and very long sequences
are further decomposed into fixed-length sliding sub-clips. A segment is a
frame range of one clip; every frame-aligned modality is cut with the same
range, so motion, audio and human reference stay in sync. Training windows
never cross a segment boundary.
"""

from __future__ import annotations

from dataclasses import dataclass

from omg_core.data.options import SegmentOptions
from omg_core.data.records import TextSpan

__all__ = ["Segment", "segment_clip"]


@dataclass(frozen=True)
class Segment:
    """Frames ``[start, end)`` of a clip and the captions that describe them (empty: no text)."""

    start: int
    end: int
    captions: tuple[str, ...]
    kind: str  # clip | text | uncaptioned | audio | uniform

    @property
    def num_frames(self) -> int:
        return self.end - self.start


def _uncovered(spans: tuple[TextSpan, ...], num_frames: int) -> list[tuple[int, int]]:
    """Frame ranges covered by no span."""
    covered = sorted((s.start, s.end) for s in spans)
    gaps, cursor = [], 0
    for start, end in covered:
        if start > cursor:
            gaps.append((cursor, start))
        cursor = max(cursor, end)
    if cursor < num_frames:
        gaps.append((cursor, num_frames))
    return gaps


def _base_segments(
    num_frames: int,
    fps: float,
    captions: tuple[str, ...],
    text_spans: tuple[TextSpan, ...],
    phrase_cuts: tuple[int, ...],
    options: SegmentOptions,
) -> list[Segment]:
    mode = options.mode
    if mode == "auto":
        mode = "text" if text_spans else "audio" if phrase_cuts else "clip"
    if mode == "text" and text_spans:
        segments = [Segment(s.start, s.end, s.captions, "text") for s in text_spans]
        if options.keep_uncaptioned:
            segments += [Segment(a, b, (), "uncaptioned") for a, b in _uncovered(text_spans, num_frames)]
        return sorted(segments, key=lambda s: (s.start, s.end))
    if mode == "audio" and phrase_cuts:
        bounds = [0, *sorted(c for c in set(phrase_cuts) if 0 < c < num_frames), num_frames]
        return [Segment(a, b, captions, "audio") for a, b in zip(bounds[:-1], bounds[1:])]
    if mode == "uniform":
        assert options.segment_seconds is not None  # checked by SegmentOptions
        length = max(1, int(round(options.segment_seconds * fps)))
        return [Segment(a, min(a + length, num_frames), captions, "uniform") for a in range(0, num_frames, length)]
    return [Segment(0, num_frames, captions, "clip")]


def _slide(segment: Segment, length: int, stride: int) -> list[Segment]:
    """Sub-clips of ``length`` every ``stride`` frames; the last one ends at the segment's end."""
    if segment.num_frames <= length:
        return [segment]
    starts = list(range(segment.start, segment.end - length + 1, stride))
    if starts[-1] + length < segment.end:
        starts.append(segment.end - length)  # cover the tail
    return [Segment(s, s + length, segment.captions, segment.kind) for s in starts]


def segment_clip(
    num_frames: int,
    fps: float,
    *,
    captions: tuple[str, ...] = (),
    text_spans: tuple[TextSpan, ...] = (),
    phrase_cuts: tuple[int, ...] = (),
    options: SegmentOptions | None = None,
    min_frames: int = 1,
) -> tuple[list[Segment], list[tuple[Segment, str]]]:
    """The segments of one clip, and those dropped with the reason.

    Args:
        num_frames: clip length at ``fps``.
        captions: clip-level captions, used by segments that no text span covers.
        text_spans: text annotations (frames).
        phrase_cuts: audio phrase boundaries (frames).
        options: mode, uniform length, sliding sub-clips.
        min_frames: shorter segments are dropped (one training window).
    """
    options = options or SegmentOptions()
    segments = _base_segments(num_frames, fps, captions, text_spans, phrase_cuts, options)
    if options.max_segment_seconds is not None:
        length = max(1, int(round(options.max_segment_seconds * fps)))
        stride = length // 2 if options.slide_seconds is None else int(round(options.slide_seconds * fps))
        segments = [piece for segment in segments for piece in _slide(segment, length, max(1, stride))]
    kept = [s for s in segments if s.num_frames >= min_frames]
    dropped = [
        (s, f"{s.num_frames} frames ({s.kind} segment), shorter than one {min_frames}-frame window")
        for s in segments
        if s.num_frames < min_frames
    ]
    return kept, dropped
