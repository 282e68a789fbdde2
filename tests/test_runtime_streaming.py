"""Online replanning: Timeline, per-plan condition windows (real audio, real human mocap), stream(), smoothness."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
import torch
from plugin_fixtures import constant_plugin_module
from test_runtime_pipeline import build_checkpoint

from omg_core import OMG
from omg_core.errors import ConfigError
from omg_core.motion import G1
from omg_core.plugins import get_modality
from omg_core.runtime.streaming import (
    PlanContext,
    Segment,
    Timeline,
    blend_plan_start,
    ensemble_plans,
    joint_jerk,
    transition_report,
    window_condition,
    window_input,
)
from omg_core.testing import registered_plugin
from omg_modalities.human_ref import load_human_reference

FPS, H = 30.0, 60
STEPS = 3
MUSIC, SONG = "trumpet_loop_90bpm.ogg", "brahms_hungarian_dance_5.ogg"
MOCAP = "mocap_climb_seq_1_joint_positions_f0-2422.npy"


@pytest.fixture(scope="module")
def plugin():
    with registered_plugin(constant_plugin_module(), name="omg-constant-runtime-streaming"):
        yield


@pytest.fixture(scope="module")
def pipe(plugin, tmp_path_factory, g1_models_dir) -> OMG:
    run = build_checkpoint(tmp_path_factory.mktemp("run") / "tiny", g1_models_dir / "stats" / "g1_125d_stats.json")
    return OMG.from_pretrained(run)


@pytest.fixture(scope="module")
def stand() -> np.ndarray:
    return np.asarray(G1.load().stand_qpos, dtype=np.float64)


def _context(stand: np.ndarray, start_frame: int = 0, log: list | None = None):
    def make(offset_s: float) -> PlanContext:
        context = PlanContext(
            chunk_index=0, start_frame=start_frame, time_s=start_frame / FPS, offset_s=offset_s, fps=FPS,
            horizon=H, anchor_qpos=stand, history_qpos=np.repeat(stand[None], 10, axis=0),
        )
        if log is not None:
            log.append(context)
        return context

    return make


# --------------------------------------------------------------------------- Timeline


def test_timeline_segments_validation_and_switches():
    timeline = Timeline([(0.0, 2.0, {"tag": "walk"}), (2.0, 4.0, {"tag": "jump"}), (1.0, None, {"audio": "x.ogg"})])
    assert timeline.modalities == ["audio", "tag"]
    assert timeline.end is None  # audio runs until the stream stops
    assert timeline.switch_frames(FPS) == [30, 60, 120]
    assert [s.start for s in timeline.segments_of("tag")] == [0.0, 2.0]
    assert Timeline([(0, 1.5, {"tag": "walk"})]).end == 1.5
    assert Timeline.coerce({"tag": "walk", "audio": None}).segments[0].inputs == {"tag": "walk"}
    assert Timeline.coerce(None).modalities == [] and Timeline.coerce(timeline) is timeline
    assert timeline.describe()[0] == {"start": 0.0, "end": 2.0, "inputs": {"tag": "walk"}}

    with pytest.raises(ConfigError, match="modality 'tag' is in overlapping segments"):
        Timeline([(0, 2, {"tag": "walk"}), (1.5, 3, {"tag": "jump"})])
    with pytest.raises(ConfigError, match="overlapping"):
        Timeline([(0, None, {"tag": "walk"}), (5, 6, {"tag": "jump"})])
    with pytest.raises(ConfigError, match="end must be > start"):
        Segment(2.0, 1.0, {"tag": "walk"})
    with pytest.raises(ConfigError, match="start must be a finite number"):
        Segment(-1.0, None, {"tag": "walk"})
    with pytest.raises(ConfigError, match="non-empty mapping"):
        Segment(0.0, None, {})
    with pytest.raises(ConfigError, match="expected a Segment"):
        Timeline([(0, 1)])
    with pytest.raises(ConfigError, match="expected a Timeline"):
        Timeline.coerce(3)


# --------------------------------------------------------------------------- windows


def test_audio_window_is_the_song_at_the_right_offset(audio_dir, stand):
    spec = get_modality("audio")
    config = spec.default_config()
    song = str(audio_dir / SONG)
    # a segment that started at 1 s; the plan's window starts at 2.5 s -> 1.5 s into the song
    condition = window_condition(
        spec, config, [Segment(1.0, None, {"audio": song})], window_start=75, horizon=H, fps=FPS,
        context=_context(stand, 75),
    )
    expected = spec.preprocess((song, 1.5), config, horizon=H, fps=FPS)
    assert torch.equal(condition.value, expected.value) and torch.equal(condition.mask, expected.mask)

    # the song starts inside the window: earlier frames are masked, later ones are its beginning
    ahead = window_condition(
        spec, config, [Segment(1.0, None, {"audio": song})], window_start=0, horizon=H, fps=FPS,
        context=_context(stand),
    )
    start = spec.preprocess(song, config, horizon=30, fps=FPS)
    assert not ahead.mask[0, :30].any() and torch.equal(ahead.mask[0, 30:], start.mask[0])
    assert torch.equal(ahead.value[0, 30:], start.value[0]) and not ahead.value[0, :30].any()


def test_two_songs_are_spliced_at_the_switch(audio_dir, stand):
    spec = get_modality("audio")
    config = spec.default_config()
    first, second = str(audio_dir / SONG), str(audio_dir / MUSIC)
    segments = [Segment(0.0, 1.5, {"audio": first}), Segment(1.5, None, {"audio": second})]
    condition = window_condition(spec, config, segments, window_start=30, horizon=H, fps=FPS, context=_context(stand))
    a = spec.preprocess((first, 1.0), config, horizon=15, fps=FPS)  # frames 30..44 of the first song
    b = spec.preprocess(second, config, horizon=45, fps=FPS)  # frames 45..89 = the second song from its start
    assert torch.equal(condition.value[0, :15], a.value[0]) and torch.equal(condition.value[0, 15:], b.value[0])
    assert condition.mask.all()


def test_human_reference_is_anchored_and_advanced_per_plan(human_dir, stand):
    spec = get_modality("human_ref")
    config = spec.default_config()
    reference = load_human_reference(human_dir / MOCAP, fps=120.0)
    anchor = stand.copy()
    anchor[:2] = [0.4, -0.2]  # the robot has walked somewhere
    moved, positioned = window_input(reference, offset_s=2.0, anchor_qpos=anchor)
    assert positioned and moved.start_time == 2.0
    np.testing.assert_array_equal(moved.anchor_qpos, anchor)

    condition = window_condition(
        spec, config, [Segment(0.0, None, {"human_ref": reference})], window_start=60, horizon=H, fps=FPS,
        context=lambda offset: dataclasses.replace(_context(stand, 60)(offset), anchor_qpos=anchor),
    )
    expected = spec.preprocess(
        dataclasses.replace(reference.with_anchor(anchor), start_time=2.0), config, horizon=H, fps=FPS
    )
    assert torch.equal(condition.value, expected.value) and condition.mask.all()

    mapping, positioned = window_input({"path": "ref.npy", "fps": 120, "start_time": 0.5}, offset_s=1.0,
                                       anchor_qpos=anchor)
    assert positioned and mapping["start_time"] == 1.5 and mapping["path"] == "ref.npy"
    plain, positioned = window_input("song.ogg", offset_s=1.0, anchor_qpos=anchor)
    assert plain == "song.ogg" and not positioned


def test_context_modality_uses_the_segment_active_at_the_window_start(plugin, stand):
    spec = get_modality("tag")
    config = spec.default_config()
    segments = [Segment(0.0, 1.0, {"tag": "walk"}), Segment(2.0, 3.0, {"tag": "jump"})]
    at = lambda frame: window_condition(
        spec, config, segments, window_start=frame, horizon=H, fps=FPS, context=_context(stand, frame)
    )
    assert at(0).value.item() == config.vocabulary.index("walk")
    assert at(29).value.item() == config.vocabulary.index("walk")
    assert at(30) is None  # the gap: no tag
    assert at(60).value.item() == config.vocabulary.index("jump")
    assert at(90) is None


def test_live_inputs_are_called_with_the_plan_context(plugin, stand):
    spec = get_modality("constant")
    config = spec.default_config()
    log: list[PlanContext] = []

    def live(context: PlanContext) -> np.ndarray:
        return np.full((context.horizon, 3), context.offset_s, dtype=np.float32)

    condition = window_condition(
        spec, config, [Segment(1.0, None, {"constant": live})], window_start=45, horizon=H, fps=FPS,
        context=_context(stand, 45, log),
    )
    assert [context.offset_s for context in log] == [0.5] and log[0].time_s == 1.5
    torch.testing.assert_close(condition.value, torch.full((1, H, 3), 0.5))


# --------------------------------------------------------------------------- stream


def test_stream_replans_with_changing_conditions(pipe, audio_dir):
    music = str(audio_dir / MUSIC)
    timeline = Timeline([(0.0, 1.0, {"tag": "walk"}), (1.0, 2.0, {"tag": "jump"}), (0.5, None, {"audio": music})])
    chunks = list(pipe.stream(conditions=timeline, seconds=1.9, steps=STEPS, seed=1))
    assert [chunk.start_frame for chunk in chunks] == [0, 15, 30, 45]
    assert [chunk.num_executed for chunk in chunks] == [15, 15, 15, 12]  # 57 frames in all
    assert [chunk.conditions for chunk in chunks] == [["audio", "tag"]] * 4  # audio is seen ahead of its start
    assert chunks[0].stats["guidance"]["mode"] == "per_modality"
    for previous, chunk in itertools.pairwise(chunks):
        np.testing.assert_allclose(chunk.anchor_qpos, previous.executed_qpos[-1], atol=1e-6)  # replans from the state
        assert chunk.planned_qpos.shape == (60, 36) and chunk.features.shape == (60, 125)
    np.testing.assert_array_equal(chunks[0].executed_qpos, chunks[0].planned_qpos[:15])
    assert chunks[1].time_s == 0.5 and chunks[0].plan_seconds > 0
    assert all(chunk.sim is None for chunk in chunks)

    # an open-ended timeline streams until the caller stops
    endless = pipe.stream(conditions={"tag": "dance"}, steps=STEPS, execute_seconds=1.0)
    assert [chunk.start_frame for chunk in itertools.islice(endless, 3)] == [0, 30, 60]


def test_stream_is_a_deterministic_function_of_seed_and_timeline(pipe):
    timeline = Timeline([(0.0, 0.5, {"tag": "walk"}), (0.5, 1.0, {"tag": "run"})])
    a = np.concatenate([c.executed_qpos for c in pipe.stream(conditions=timeline, steps=STEPS, seed=4)])
    b = np.concatenate([c.executed_qpos for c in pipe.stream(conditions=timeline, steps=STEPS, seed=4)])
    np.testing.assert_array_equal(a, b)
    assert a.shape == (30, 36)


def test_closed_loop_replans_from_the_simulated_state(pipe):
    chunks = list(pipe.stream(conditions={"tag": "walk"}, seconds=1.0, steps=STEPS, closed_loop=True))
    assert len(chunks) == 2
    for chunk in chunks:
        assert chunk.sim is not None and chunk.sim["frames"] == 16 and chunk.sim["tracker"] == "wbc"  # the default closed-loop tracker
        assert not np.allclose(chunk.executed_qpos, chunk.planned_qpos[:15], atol=1e-4)  # physics, not the plan
    np.testing.assert_allclose(chunks[1].anchor_qpos, chunks[0].executed_qpos[-1], atol=1e-6)


def test_stream_validates_its_arguments(pipe):
    with pytest.raises(ConfigError, match="plan_seconds=3: must give 1..60 frames"):
        pipe.stream(conditions={"tag": "walk"}, plan_seconds=3.0)
    with pytest.raises(ConfigError, match="execute_seconds=2.5"):
        pipe.stream(conditions={"tag": "walk"}, plan_seconds=2.0, execute_seconds=2.5)
    with pytest.raises(ConfigError, match="'text' is not a modality"):
        pipe.stream(conditions=Timeline([(0, 1, {"text": "a wave"})]))
    with pytest.raises(ConfigError, match="'vision' is not a modality"):
        pipe.stream(conditions={"tag": "walk"}, guidance={"vision": 1.0})


def test_blend_plan_start_continues_the_history_and_fades_out():
    generator = torch.Generator().manual_seed(0)
    history = torch.cumsum(0.01 * torch.randn(10, 125, generator=generator, dtype=torch.float64), dim=0)
    plan = history[-1] + 0.3 + torch.cumsum(0.01 * torch.randn(60, 125, generator=generator, dtype=torch.float64), 0)
    blended = blend_plan_start(plan, history, 8)
    # the first frame is the history's constant-velocity continuation, frames 8.. are the plan's own
    torch.testing.assert_close(blended[0], 2 * history[-1] - history[-2])
    torch.testing.assert_close(blended[8:], plan[8:])
    offset = (2 * history[-1] - history[-2]) - plan[0]
    torch.testing.assert_close(blended[4] - plan[4], 0.5 * offset)  # linear decay: 1 - 4/8
    # the velocities inside the plan stay the plan's, up to the constant offset / frames
    step = (blended[1:8] - blended[:7]) - (plan[1:8] - plan[:7])
    torch.testing.assert_close(step, (-offset / 8).expand_as(step))
    assert torch.equal(blend_plan_start(plan, history, 0), plan)
    torch.testing.assert_close(blend_plan_start(plan, history[-1:], 3)[0], history[-1])  # one frame: hold it
    with pytest.raises(ConfigError, match="seam_blend_frames must be >= 0"):
        blend_plan_start(plan, history, -1)
    with pytest.raises(ConfigError, match=r"expected plan \[H, F\] and history \[L, F\]"):
        blend_plan_start(plan, history[:, :36], 4)


def test_seam_blending_removes_the_jump_where_plans_join(pipe):
    def seam_jumps(chunks) -> tuple[float, float]:
        jumps, inside = [], []
        for previous, chunk in itertools.pairwise(chunks):
            joints = np.concatenate([previous.executed_qpos[-2:, 7:], chunk.executed_qpos[:1, 7:]])  # (3, 29)
            velocity_before, velocity_after = joints[1] - joints[0], joints[2] - joints[1]
            jumps.append(np.abs(velocity_after - velocity_before).mean())  # the seam's acceleration
            inside.append(np.abs(np.diff(chunk.executed_qpos[:, 7:], n=2, axis=0)).mean())
        return float(np.mean(jumps)), float(np.mean(inside))

    alone = dict(conditions={"tag": "walk"}, seconds=2.0, steps=STEPS, seed=2, ensemble_decay=float("inf"))
    raw = list(pipe.stream(**alone, seam_blend_frames=0))  # each chunk its own plan: blending alone is tested
    blended = list(pipe.stream(**alone))
    assert pipe.seam_blend_frames == 8
    raw_jump, raw_inside = seam_jumps(raw)
    blended_jump, _ = seam_jumps(blended)
    assert raw_jump > raw_inside  # the untrained model's plans start away from their history
    assert blended_jump < 1e-4 * raw_jump  # continued at constant velocity: no acceleration at the seam
    # the first plan starts from the standing history, so it is the same up to its blended frames
    np.testing.assert_allclose(blended[0].planned_qpos[8:], raw[0].planned_qpos[8:], atol=1e-6)
    for chunk in blended:  # features, normalized features and qpos stay one motion
        np.testing.assert_allclose(
            pipe.normalizer.normalize(torch.from_numpy(chunk.features)).numpy(), chunk.features_normalized, atol=1e-4
        )
    motion = pipe.generate(tag="walk", seconds=1.0, steps=STEPS, seam_blend_frames=3)
    assert motion.meta["seam_blend_frames"] == 3
    with pytest.raises(ConfigError, match="seam_blend_frames must be an int >= 0"):
        pipe.generate(tag="walk", seconds=1.0, steps=STEPS, seam_blend_frames=-2)


def test_ensemble_plans_weights_overlapping_plans_by_age():
    def plan(value: float, yaw: float) -> np.ndarray:
        qpos = np.zeros((60, 36))
        qpos[:, 7:] = value
        qpos[:, 3], qpos[:, 6] = np.cos(yaw / 2), np.sin(yaw / 2)  # a yaw about +z
        return qpos

    old, new = plan(1.0, 0.0), plan(0.0, 0.2)
    out = ensemble_plans([(0, old), (15, new)], 15, 15, decay=0.5, step_frames=15)
    w_old = np.exp(-0.5) / (1 + np.exp(-0.5))  # the older plan replanned once ago
    np.testing.assert_allclose(out[:, 7:], w_old)
    np.testing.assert_allclose(np.linalg.norm(out[:, 3:7], axis=1), 1.0)
    yaw = 2 * np.arctan2(out[0, 6], out[0, 3])
    assert 0.0 < yaw < 0.2 and yaw == pytest.approx(0.2 * (1 - w_old), rel=0.01)
    # a sign-flipped quaternion is the same rotation and averages as one
    flipped = new.copy()
    flipped[:, 3:7] *= -1
    np.testing.assert_allclose(np.abs(ensemble_plans([(0, old), (15, flipped)], 15, 5, decay=0.5, step_frames=15)),
                               np.abs(out[:5]), atol=1e-12)
    # frames only the newest plan covers, decay inf, and bad arguments
    np.testing.assert_array_equal(ensemble_plans([(0, old), (15, new)], 60, 15, decay=0.5, step_frames=15), new[45:60])
    np.testing.assert_array_equal(ensemble_plans([(0, old), (15, new)], 15, 15, decay=np.inf, step_frames=15), new[:15])
    with pytest.raises(ConfigError, match="ensemble_decay must be >= 0"):
        ensemble_plans([(0, old)], 0, 5, decay=-1.0, step_frames=15)
    with pytest.raises(ConfigError, match="not all in the newest plan"):
        ensemble_plans([(0, old)], 50, 15, decay=0.5, step_frames=15)


def test_stream_ensembles_overlapping_plans(pipe):
    kwargs = dict(conditions={"tag": "walk"}, seconds=2.0, steps=STEPS, seed=3)
    newest = list(pipe.stream(**kwargs, ensemble_decay=float("inf")))
    ensembled = list(pipe.stream(**kwargs))
    assert pipe.ensemble_decay == 0.5
    for chunk in newest:  # without ensembling every chunk executes its own plan
        np.testing.assert_array_equal(chunk.executed_qpos, chunk.planned_qpos[:15])
    np.testing.assert_array_equal(ensembled[0].executed_qpos, ensembled[0].planned_qpos[:15])  # one plan yet
    later = ensembled[2]  # covered by the plans made at frames 0, 15 and 30
    assert not np.allclose(later.executed_qpos, later.planned_qpos[:15], atol=1e-6)
    weights = np.exp(-0.5 * np.array([2.0, 1.0, 0.0]))
    expected = sum(w * c.planned_qpos[30 - c.start_frame: 45 - c.start_frame, 7:]
                   for w, c in zip(weights, ensembled[:3])) / weights.sum()
    np.testing.assert_allclose(later.executed_qpos[:, 7:], expected, atol=1e-5)
    # plans that do not overlap (the whole plan executed) are not averaged
    whole = pipe.generate(tag="walk", seconds=4.0, steps=STEPS, seed=3)
    assert whole.meta["ensemble_decay"] == 0.5
    np.testing.assert_array_equal(
        whole.qpos, pipe.generate(tag="walk", seconds=4.0, steps=STEPS, seed=3, ensemble_decay=float("inf")).qpos
    )
    with pytest.raises(ConfigError, match="ensemble_decay must be a number >= 0"):
        pipe.generate(tag="walk", seconds=1.0, steps=STEPS, ensemble_decay=-0.1)


# --------------------------------------------------------------------------- smoothness


def test_transition_report_finds_a_kink_and_not_a_smooth_switch():
    frames = np.arange(120)
    qpos = np.zeros((120, 36))
    qpos[:, 3] = 1.0
    qpos[:, 7:] = 1e-6 * ((frames - 50.0) ** 3)[:, None]  # a cubic: the same jerk at every frame
    smooth = transition_report(qpos, FPS, switch_frames=[60], seam_frames=[30, 90])
    assert smooth["switch_ratio"] == pytest.approx(1.0) and smooth["seam_ratio"] == pytest.approx(1.0)

    kinked = qpos.copy()
    kinked[60:, 7:] += 0.02 * (frames[60:] - 59)[:, None]  # the velocity jumps at frame 60
    report = transition_report(kinked, FPS, switch_frames=[60], seam_frames=[30, 90])
    assert report["switch_ratio"] > 10 and report["seam_ratio"] == pytest.approx(1.0)
    assert report["frames"] == 120 and report["switch_frames"] == [60]
    assert joint_jerk(kinked, FPS).shape == (117,)
    with pytest.raises(ConfigError, match=r"expected qpos \(T, 36\)"):
        joint_jerk(np.zeros((10, 35)), FPS)


def test_transition_report_on_a_streamed_motion(pipe):
    timeline = Timeline([(0.0, 1.0, {"tag": "walk"}), (1.0, 2.0, {"tag": "jump"})])
    chunks = list(pipe.stream(conditions=timeline, steps=STEPS))
    qpos = np.concatenate([chunk.executed_qpos for chunk in chunks])
    report = transition_report(
        qpos, FPS, switch_frames=timeline.switch_frames(FPS), seam_frames=[c.start_frame for c in chunks[1:]]
    )
    assert report["frames"] == 60 and report["switch_frames"] == [30, 60]
    for key in ("switch_mean", "seam_mean", "inside_mean"):
        assert report[key] is not None and np.isfinite(report[key]) and report[key] >= 0
