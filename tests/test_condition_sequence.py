"""Condition sequences in the official syntax: every parse / load case of the official fixture, the Timeline."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from omg_core.runtime.condition_sequence import (
    ConditionSequenceError,
    load_condition_sequence,
    parse_condition_sequence,
)
from omg_core.runtime.streaming import Timeline

CASES = Path(os.environ.get("OMG_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "official" / "condition_sequence"


def _cases(kind: str) -> list[dict]:
    path = CASES / "condition_sequence_cases.json"
    if not path.is_file():
        return []
    return json.loads(path.read_text())[kind]


def _check_error(exc: BaseException, case: dict) -> None:
    expected = {"ValueError": ValueError, "KeyError": KeyError, "FileNotFoundError": FileNotFoundError}
    assert isinstance(exc, expected.get(case["error_type"], Exception)), (type(exc), case)
    message = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
    assert str(message) == case["error_message"]


@pytest.mark.parametrize("case", _cases("parse_cases"), ids=lambda case: repr(case["input"]))
def test_parse_case(case):
    if case["ok"]:
        assert [chunk.to_dict() for chunk in parse_condition_sequence(case["input"])] == case["chunks"]
    else:
        with pytest.raises(Exception) as caught:
            parse_condition_sequence(case["input"])
        _check_error(caught.value, case)


@pytest.mark.parametrize("case", _cases("load_cases"), ids=lambda case: repr(case["input"]))
def test_load_case(case):
    planner = case["planner"]
    kwargs = dict(case["kwargs"])
    base = CASES / case.get("cwd", "files/")

    def load():
        return load_condition_sequence(
            case["input"],
            use_audio=planner["use_audio"],
            use_human_motion=planner["use_human_motion"],
            audio_dim=planner["audio_dim"],
            human_motion_dim=planner["human_motion_dim"],
            base_dir=base,
            **kwargs,
        )

    if case["ok"]:
        assert load().describe() == case["described"]
    else:
        with pytest.raises(Exception) as caught:
            load()
        _check_error(caught.value, case)


def test_the_fixture_cases_are_there():
    if not CASES.is_dir():
        pytest.skip(f"official fixtures not found at {CASES}")
    assert len(_cases("parse_cases")) >= 10 and len(_cases("load_cases")) >= 5


def test_errors_are_omg_errors_with_bounds(tmp_path):
    from omg_core.errors import OMGError

    for raw in ("", "text[0]: x", "video: x", "text[999999999]: too many"):
        with pytest.raises(ConditionSequenceError):
            parse_condition_sequence(raw)
    with pytest.raises(ConditionSequenceError, match="must be a string"):
        parse_condition_sequence(None)  # type: ignore[arg-type]
    with pytest.raises(OMGError):  # FileNotFoundError *and* an OMGError: the CLI prints one line
        load_condition_sequence("audio: missing.wav", base_dir=tmp_path)
    with pytest.raises(ConditionSequenceError, match="Composed condition chunks must provide"):
        load_condition_sequence("text+audio: only one value", base_dir=tmp_path)
    with pytest.raises(ConditionSequenceError, match="audio_step_frames must be positive"):
        load_condition_sequence("walk", audio_step_frames=0)


def test_timeline_from_the_same_string():
    clip = CASES / "files" / "clip.wav"
    ref = CASES / "files" / "ref.npz"
    timeline = Timeline.from_condition_sequence(
        f"text[2]: walk forward | audio: {clip} | text+humanref: follow+{ref}",
        modalities=["text", "audio", "human_ref"],
    )
    segments = timeline.segments
    # 2 text plans, 2 audio plans (2.5 s clip), 1 human-reference plan: one plan (2 s) per chunk
    assert [(s.start, s.end) for s in segments] == [(0, 2), (2, 4), (4, 6), (6, 8), (8, 10)]
    assert segments[0].inputs == {"text": "walk forward"} and timeline.end == 10.0
    assert segments[2].inputs["audio"] == (str(clip), 0.0) and segments[3].inputs["audio"] == (str(clip), 2.0)
    human = segments[4].inputs["human_ref"]
    assert human["joints"].shape == (90, 22, 3) and human["start_time"] == 0.0 and human["align_to_anchor"]
    assert np.array_equal(human["joints"].reshape(90, 66), np.load(ref)["human_motion"])
    assert timeline.modalities == ["audio", "human_ref", "text"]
    with pytest.raises(ConditionSequenceError, match="audio-conditioned"):
        Timeline.from_condition_sequence(f"audio: {clip}", modalities=["text"])
