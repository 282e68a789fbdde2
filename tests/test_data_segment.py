"""Segmentation rules (paper, app. "Segmentation Details"): text boundaries, phrase cuts, uniform, sliding."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from omg_core.data.options import SegmentOptions
from omg_core.data.records import TextSpan
from omg_core.data.segment import segment_clip

FPS = 30.0


def _ranges(segments) -> list[tuple[int, int]]:
    return [(s.start, s.end) for s in segments]


def test_whole_clip_by_default() -> None:
    kept, dropped = segment_clip(300, FPS, captions=("a karate kick",), min_frames=70)
    assert _ranges(kept) == [(0, 300)]
    assert kept[0].captions == ("a karate kick",) and kept[0].kind == "clip"
    assert dropped == []


def test_text_spans_cut_the_clip_and_gaps_stay_uncaptioned() -> None:
    spans = (TextSpan(0, 100, ("walk forward",)), TextSpan(180, 400, ("turn around", "spin")))
    kept, dropped = segment_clip(500, FPS, captions=("clip level",), text_spans=spans, min_frames=70)
    assert _ranges(kept) == [(0, 100), (100, 180), (180, 400), (400, 500)]
    assert [s.captions for s in kept] == [("walk forward",), (), ("turn around", "spin"), ()]
    assert [s.kind for s in kept] == ["text", "uncaptioned", "text", "uncaptioned"]
    assert dropped == []

    without_gaps, _ = segment_clip(
        500, FPS, text_spans=spans, options=SegmentOptions(keep_uncaptioned=False), min_frames=70
    )
    assert _ranges(without_gaps) == [(0, 100), (180, 400)]


def test_short_segments_are_dropped_with_a_reason() -> None:
    spans = (TextSpan(0, 60, ("too short",)), TextSpan(60, 300, ("long enough",)))
    kept, dropped = segment_clip(300, FPS, text_spans=spans, min_frames=70)
    assert _ranges(kept) == [(60, 300)]
    assert len(dropped) == 1
    segment, reason = dropped[0]
    assert (segment.start, segment.end) == (0, 60)
    assert "60 frames" in reason and "70-frame window" in reason


def test_phrase_cuts_in_auto_mode_when_there_is_no_text() -> None:
    kept, _ = segment_clip(600, FPS, captions=("dance",), phrase_cuts=(200, 450, 0, 600, 200), min_frames=70)
    assert _ranges(kept) == [(0, 200), (200, 450), (450, 600)]
    assert all(s.kind == "audio" and s.captions == ("dance",) for s in kept)


def test_auto_prefers_text_over_phrase_cuts_and_modes_can_be_forced() -> None:
    spans = (TextSpan(0, 300, ("a",)),)
    auto, _ = segment_clip(600, FPS, text_spans=spans, phrase_cuts=(100,), min_frames=1)
    assert [s.kind for s in auto] == ["text", "uncaptioned"]
    audio, _ = segment_clip(600, FPS, text_spans=spans, phrase_cuts=(100,), options=SegmentOptions(mode="audio"))
    assert _ranges(audio) == [(0, 100), (100, 600)]
    whole, _ = segment_clip(600, FPS, text_spans=spans, options=SegmentOptions(mode="clip"))
    assert _ranges(whole) == [(0, 600)]


def test_uniform_segments_and_remainder() -> None:
    options = SegmentOptions(mode="uniform", segment_seconds=8.0)  # 240 frames
    kept, dropped = segment_clip(1000, FPS, options=options, min_frames=70)
    assert _ranges(kept) == [(0, 240), (240, 480), (480, 720), (720, 960)]
    assert [(s.start, s.end) for s, _ in dropped] == [(960, 1000)]


def test_sliding_sub_clips_cover_long_segments() -> None:
    options = SegmentOptions(max_segment_seconds=4.0, slide_seconds=2.0)  # 120 frames every 60
    kept, _ = segment_clip(330, FPS, options=options, min_frames=70)
    assert _ranges(kept) == [(0, 120), (60, 180), (120, 240), (180, 300), (210, 330)]  # last ends at the end
    default_stride, _ = segment_clip(330, FPS, options=SegmentOptions(max_segment_seconds=4.0))
    assert _ranges(default_stride)[:2] == [(0, 120), (60, 180)]
    short, _ = segment_clip(100, FPS, options=options)
    assert _ranges(short) == [(0, 100)]


def test_options_are_checked() -> None:
    with pytest.raises(ValidationError, match="segment_seconds"):
        SegmentOptions(mode="uniform")
    with pytest.raises(ValidationError, match="max_segment_seconds"):
        SegmentOptions(slide_seconds=1.0)
    with pytest.raises(ValidationError, match="Extra inputs"):
        SegmentOptions(window=3)  # type: ignore[call-arg]
