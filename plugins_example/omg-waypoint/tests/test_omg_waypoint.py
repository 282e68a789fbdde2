"""The waypoint plugin: contract, input formats and their errors, targets derived from real G1 motion."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import omg_waypoint
from omg_core.motion.g1 import G1
from omg_core.motion.io import load_motion
from omg_core.motion.rotations import quat_yaw
from omg_core.plugins import ConditionError, get_modality, plugin_report
from omg_core.plugins.spec import MotionWindow
from omg_core.runtime.streaming import window_input
from omg_core.testing import check_modality, registered_plugin
from omg_waypoint import WaypointConfig, WaypointSpec, Waypoints, load_waypoints

FPS, H, L = 30.0, 60, 10
CLIP = "B_DadDance.csv"  # a g1-moves clip that travels and turns
SPEC = WaypointSpec()


def _anchor(x: float = 0.3, y: float = -0.4, yaw: float = 0.8) -> np.ndarray:
    anchor = np.array(G1.load().stand_qpos, dtype=np.float64)
    anchor[:2] = (x, y)
    anchor[3:7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    return anchor


def _preprocess(raw, config=None):
    return SPEC.preprocess(raw, config or SPEC.default_config(), horizon=H, fps=FPS)


@pytest.mark.parametrize("targets", ["mixed", "dense", "final"])
def test_contract(targets):
    check_modality(SPEC, config=WaypointConfig(targets=targets))


def test_registered_through_the_plugin_module():
    with registered_plugin(omg_waypoint, name="omg-waypoint-test") as info:
        assert info.modalities == ("waypoint",)
        assert get_modality("waypoint").interface == "frame"
        assert any(p.name == "omg-waypoint-test" and p.status == "ok" for p in plugin_report())


def test_config_forbids_unknown_fields_and_checks_ranges():
    with pytest.raises(ValueError, match="Extra inputs are not permitted"):
        WaypointConfig(encoder_width=3)
    with pytest.raises(ValueError):
        WaypointConfig(targets="sometimes")


def test_waypoints_are_placed_in_the_anchor_frame_at_their_frames():
    # anchor facing 0.8 rad at (0.3, -0.4): a point 1 m straight ahead of it, with the same heading
    ahead = (0.3 + np.cos(0.8), -0.4 + np.sin(0.8))
    condition = _preprocess({"t": [1.0, 2.0], "xy": [[0.3, -0.4], ahead], "heading": [None, 0.8],
                             "anchor_qpos": _anchor()})
    assert condition.value.shape == (1, H, 5) and condition.mask.shape == (1, H)
    assert condition.mask[0].nonzero().flatten().tolist() == [29, 59]  # t = (frame + 1) / fps
    np.testing.assert_allclose(condition.value[0, 29].numpy(), [0, 0, 0, 0, 0], atol=1e-6)  # no heading
    np.testing.assert_allclose(condition.value[0, 59].numpy(), [1, 0, 1, 0, 1], atol=1e-6)
    assert not condition.value[0, ~condition.mask[0]].any()


def test_file_formats_and_in_memory_inputs_agree(tmp_path):
    times, xy, heading = np.array([0.5, 1.2, 2.0]), np.array([[0.4, 0.0], [0.9, 0.3], [1.2, 0.8]]), np.array(
        [np.nan, 0.3, 1.0]
    )
    (tmp_path / "w.json").write_text(json.dumps({"waypoints": [
        {"t": float(t), "xy": list(map(float, p)), **({} if np.isnan(h) else {"heading": float(h)})}
        for t, p, h in zip(times, xy, heading)
    ]}))
    np.savez(tmp_path / "w.npz", t=times, xy=xy, heading=heading)
    np.save(tmp_path / "w.npy", np.column_stack([times, xy, heading]))
    frames = np.rint(times * FPS).astype(int) - 1
    (tmp_path / "f.json").write_text(json.dumps([{"frame": int(f), "xy": list(map(float, p))} for f, p in zip(frames, xy)]))
    anchor = _anchor()
    reference = _preprocess(Waypoints(times=times, xy=xy, heading=heading, anchor_qpos=anchor))
    assert int(reference.mask.sum()) == 3
    for raw in (
        load_waypoints(tmp_path / "w.json").with_anchor(anchor),
        {"path": str(tmp_path / "w.npz"), "anchor_qpos": anchor},
        SPEC.from_cli(str(tmp_path / "w.npy")).with_anchor(anchor),
        {"t": times, "xy": xy, "heading": heading, "anchor_qpos": anchor},
    ):
        condition = _preprocess(raw)
        assert torch.equal(condition.mask, reference.mask)
        torch.testing.assert_close(condition.value, reference.value)
    by_frame = _preprocess(load_waypoints(tmp_path / "f.json").with_anchor(anchor))
    assert torch.equal(by_frame.mask, reference.mask)
    torch.testing.assert_close(by_frame.value[..., :2], reference.value[..., :2])
    assert not by_frame.value[..., 2:].any()  # no heading given


def test_later_plans_see_their_own_waypoints_in_their_own_frame():
    """The runtime re-anchors a Waypoints input per plan and advances start_time (omg_core.runtime.streaming)."""
    waypoints = Waypoints(times=np.array([1.0, 3.0]), xy=np.array([[0.5, 0.0], [1.5, 0.0]]), heading=None)
    anchor = _anchor(x=1.0, y=0.0, yaw=0.0)  # the second plan starts where the first one ended
    moved, positioned = window_input(waypoints, offset_s=2.0, anchor_qpos=anchor)
    assert positioned and moved.start_time == 2.0
    condition = _preprocess(moved)
    assert condition.mask[0].nonzero().flatten().tolist() == [29]  # only the t = 3 s waypoint, 1 s into the plan
    np.testing.assert_allclose(condition.value[0, 29, :2].numpy(), [0.5, 0.0], atol=1e-6)
    mapping, _ = window_input({"t": [1.0, 3.0], "xy": [[0.5, 0.0], [1.5, 0.0]]}, offset_s=2.0, anchor_qpos=anchor)
    assert torch.equal(_preprocess(mapping).value, condition.value)


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"t": [1.0], "xy": [1.0, 2.0, 3.0]}, r"field 'xy': expected \(N, 2\)"),
        ({"t": [1.0], "frame": [3], "xy": [[1.0, 2.0]]}, "exactly one of 't'"),
        ({"t": [-1.0], "xy": [[1.0, 2.0]]}, "field 't'"),
        ({"t": [1.0], "xy": [[1.0, 2.0]], "speed": 2}, r"unknown field\(s\) \['speed'\]"),
        ({"t": [1.0], "xy": [[1.0, 2.0]], "heading": [0.1, 0.2]}, r"field 'heading': expected \(1,\)"),
        ({"t": [1.0], "xy": [["a", 2.0]]}, "must be numbers"),
        ({"t": [1.0], "xy": [[1.0, 2.0]]}, "anchor_qpos is missing"),
        ({"t": [1.0, 1.01], "xy": [[1.0, 2.0], [1.0, 2.1]], "anchor_qpos": _anchor()}, "two waypoints fall on"),
        (np.zeros((3, 5)), r"\(N, 3\) \[t, x, y\]"),
        (3.5, "unsupported input float"),
    ],
)
def test_malformed_inputs_name_the_field(raw, message):
    with pytest.raises(ConditionError, match=message):
        _preprocess(raw)


def test_bad_files_are_named(tmp_path):
    with pytest.raises(ConditionError, match="no such file"):
        SPEC.from_cli(str(tmp_path / "missing.json"))
    bad = tmp_path / "bad.json"
    bad.write_text('{"waypoints": [{"t": 1.0, "xy": [1.0]}]}')
    with pytest.raises(ConditionError, match=r"bad\.json: waypoints\[0\]\.xy: expected \[x, y\]"):
        SPEC.from_cli(str(bad))
    (tmp_path / "w.csv").write_text("1,2,3\n")
    with pytest.raises(ConditionError, match="unsupported file type '.csv'"):
        SPEC.from_cli(str(tmp_path / "w.csv"))
    np.savez(tmp_path / "w.npz", t=np.ones(2), position=np.ones((2, 2)))
    with pytest.raises(ConditionError, match=r"w\.npz: unknown field\(s\) \['position'\]"):
        SPEC.from_cli(str(tmp_path / "w.npz"))


def _real_windows(g1_moves_dir, count: int = 16) -> MotionWindow:
    qpos = torch.from_numpy(load_motion(g1_moves_dir / CLIP).qpos.astype(np.float32))
    starts = np.linspace(0, qpos.shape[0] - (L + H), count).astype(int)
    windows = torch.stack([qpos[s : s + L + H] for s in starts])  # (B, 70, 36)
    return MotionWindow(qpos=windows, anchor_qpos=windows[:, L - 1].clone(), history_len=L, fps=FPS)


def test_targets_derived_from_motion_match_preprocessed_world_waypoints(g1_moves_dir):
    """from_motion (training) and preprocess (inference) describe the same path identically."""
    window = _real_windows(g1_moves_dir)
    derived = SPEC.from_motion(window, WaypointConfig(targets="dense"))
    assert derived.mask.all()
    for row in range(0, window.batch_size, 5):
        future = window.future_qpos[row].double().numpy()  # (H, 36)
        yaw = quat_yaw(torch.from_numpy(future[:, 3:7])).numpy()  # the pelvis heading (yaw of the root)
        raw = {"frame": np.arange(H), "xy": future[:, :2], "heading": yaw,
               "anchor_qpos": window.anchor_qpos[row].double().numpy()}
        torch.testing.assert_close(_preprocess(raw).value[0], derived.value[row], atol=1e-5, rtol=0)
    assert float(derived.value[..., 0].abs().max()) > 0.05  # the clip moves: a real path, not zeros


def test_mixed_targets_vary_per_window_and_are_reproducible(g1_moves_dir):
    window = _real_windows(g1_moves_dir, count=48)
    config = WaypointConfig()  # targets="mixed"
    derived = SPEC.from_motion(window, config)
    again = SPEC.from_motion(window, config)
    assert torch.equal(derived.mask, again.mask) and torch.equal(derived.value, again.value)
    counts = derived.mask.sum(dim=1)
    assert (counts > 0).all()
    patterns = {"dense": bool((counts == H).any()), "final_only": bool(((counts == 1) & derived.mask[:, -1]).any()),
                "keyframes": bool((counts == 4).any())}
    assert all(patterns.values()), patterns
    with_heading = derived.value[..., 4].amax(dim=1) > 0
    assert 0 < int(with_heading.sum()) < window.batch_size  # some windows give a heading, some do not
    final = SPEC.from_motion(window, WaypointConfig(targets="final"))
    assert final.mask[:, -1].all() and int(final.mask.sum()) == window.batch_size
