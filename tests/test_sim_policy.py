"""Learned trackers: the ONNX policy contract (omg_core.sim.policy) and the holosoma tracker plugin.

The contract tests build their own small ONNX policy, so they need onnx and onnxruntime but not
holosoma-inference; the tests of the shipped holosoma policies skip when that package is absent.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from omg_core.errors import ConfigError
from omg_core.motion.g1 import JOINT_NAMES
from omg_core.motion.io import load_motion
from omg_core.sim.policy import ObservationLayout, joint_permutation

onnx = pytest.importorskip("onnx", reason="the onnx extra is not installed (pip install 'omg[onnx]')")
pytest.importorskip("onnxruntime", reason="the onnx extra is not installed (pip install 'omg[onnx]')")

from onnx import TensorProto, helper  # noqa: E402

from omg_core.plugins import (  # noqa: E402
    get_tracker,
    list_trackers,
    plugin_report,
    register_plugin,
    reset_plugins,
    unregister_plugin,
)
from omg_core.sim.executor import Executor  # noqa: E402
from omg_trackers import holosoma  # noqa: E402
from omg_trackers.holosoma import WBT_LAYOUT, HolosomaWBTTracker  # noqa: E402

HAS_HOLOSOMA = importlib.util.find_spec("holosoma_inference") is not None

# Slices of holosoma's sorted WBT observation (154 values).
SLICES = {}
_start = 0
for _name in WBT_LAYOUT.names:
    SLICES[_name] = slice(_start, _start + WBT_LAYOUT.terms[_name])
    _start += WBT_LAYOUT.terms[_name]


def test_observation_layout_sorts_scales_and_keeps_history():
    layout = ObservationLayout(terms={"b": 2, "a": 1}, scales={"b": 10.0}, history=2)
    history = layout.new_history()
    first = layout.assemble({"a": np.array([1.0]), "b": np.array([2.0, 3.0])}, history)
    np.testing.assert_array_equal(first, [[0.0, 1.0, 0.0, 0.0, 20.0, 30.0]])  # a (old, new), b (old, new)
    second = layout.assemble({"a": np.array([4.0]), "b": np.array([5.0, 6.0])}, history)
    np.testing.assert_array_equal(second, [[1.0, 4.0, 20.0, 30.0, 50.0, 60.0]])
    with pytest.raises(ConfigError, match="term 'a': 2 values, expected 1"):
        layout.assemble({"a": np.array([1.0, 2.0]), "b": np.array([2.0, 3.0])}, history)


def test_holosoma_term_order_is_alphabetical():
    assert WBT_LAYOUT.names == ["actions", "base_ang_vel", "dof_pos", "dof_vel", "motion_command", "motion_ref_ori_b"]
    assert WBT_LAYOUT.size == 154


def test_joint_permutation_maps_by_name():
    reversed_names = list(reversed(JOINT_NAMES))
    perm = joint_permutation(reversed_names)
    q = np.arange(29.0)
    np.testing.assert_array_equal(q[perm], q[::-1])
    with pytest.raises(ConfigError, match="missing"):
        joint_permutation(reversed_names[:-1] + ["elbow"])


def _wbt_policy(path: Path, joint_names: list[str], kp: float = 60.0, kd: float = 3.0) -> Path:
    """A WBT-shaped ONNX policy whose action is ``motion_command[:29] − default``: with action scale 1 the
    tracker then commands exactly the reference joint angles (a PD tracker, in the policy's joint order)."""
    W = np.zeros((154, 29), dtype=np.float32)
    W[SLICES["motion_command"].start + np.arange(29), np.arange(29)] = 1.0
    bias = -holosoma.DEFAULT_DOF_ANGLES[joint_permutation(joint_names)].astype(np.float32)  # policy order
    nodes = [
        helper.make_node("MatMul", ["obs", "W"], ["mm"]),
        helper.make_node("Add", ["mm", "b"], ["actions"]),
        helper.make_node("Identity", ["time_step"], ["time_out"]),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny_wbt",
        [
            helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 154]),
            helper.make_tensor_value_info("time_step", TensorProto.FLOAT, [1, 1]),
        ],
        [
            helper.make_tensor_value_info("actions", TensorProto.FLOAT, [1, 29]),
            helper.make_tensor_value_info("time_out", TensorProto.FLOAT, [1, 1]),
        ],
        initializer=[helper.make_tensor("W", TensorProto.FLOAT, W.shape, W.ravel()),
                     helper.make_tensor("b", TensorProto.FLOAT, bias.shape, bias)],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    for key, value in {"dof_names": joint_names, "kp": [kp] * 29, "kd": [kd] * 29}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value)
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def clip(g1_moves_dir):
    motion = load_motion(g1_moves_dir / "B_HandsUp.csv")
    return motion.qpos[: int(1.0 * motion.fps) + 1].astype(np.float64), motion.fps


def test_onnx_policy_tracker_builds_holosoma_observation_and_maps_actions(tmp_path, clip):
    names = list(reversed(JOINT_NAMES))  # a policy with its own joint order
    path = _wbt_policy(tmp_path / "tiny.onnx", names)
    tracker = HolosomaWBTTracker(policy=str(path), effort_limits="robot")
    assert tracker.action_scale.tolist() == [1.0] * 29  # no training config in the file: raw actions
    np.testing.assert_array_equal(tracker.kp, np.full(29, 60.0))
    seen = []
    run = tracker.policy.run

    def spy(feeds, outputs=None):
        seen.append({key: value.copy() for key, value in feeds.items()})
        return run(feeds, outputs)

    tracker.policy.run = spy
    executor = Executor()
    qpos, fps = clip
    targets = []

    class Recorder:
        name = "recorder"

        def reset(self, model, data, reference):
            tracker.reset(model, data, reference)

        def act(self, model, data, reference, time):
            action = tracker.act(model, data, reference, time)
            targets.append((time, action))
            return action

    executor.run(qpos, fps, Recorder())
    first = seen[0]
    assert first["obs"].shape == (1, 154) and first["obs"].dtype == np.float32
    assert first["time_step"].tolist() == [[0.0]]
    obs = first["obs"][0]
    np.testing.assert_allclose(obs[SLICES["actions"]], 0.0)  # no previous action yet
    # At t = 0 the robot is the reference: the relative torso rotation is the identity.
    np.testing.assert_allclose(obs[SLICES["motion_ref_ori_b"]], [1, 0, 0, 1, 0, 0], atol=1e-5)
    reference_q = qpos[0, 7:]
    np.testing.assert_allclose(obs[SLICES["motion_command"]][:29], reference_q[tracker.perm], atol=1e-5)
    default_policy = holosoma.DEFAULT_DOF_ANGLES[tracker.perm]
    np.testing.assert_allclose(obs[SLICES["dof_pos"]], reference_q[tracker.perm] - default_policy, atol=1e-5)
    # The action is the reference's joints in policy order, mapped back to qpos36 order as the PD target.
    time, action = targets[0]
    assert action.kind == "impedance"
    np.testing.assert_allclose(action.values, reference_q, atol=1e-5)
    np.testing.assert_allclose(seen[1]["obs"][0][SLICES["actions"]], (reference_q - tracker.default)[tracker.perm],
                               atol=1e-5)


def test_holosoma_plugin_registers_through_the_hook(tmp_path):
    # An installed omg registers the module through its entry point; a bare checkout does not. Either way
    # the tracker must come from the plugin hook, so take it out first and register it by hand.
    installed = {info.name for info in plugin_report() if "holosoma" in info.trackers}
    for name in installed:
        unregister_plugin(name)
    try:
        assert "holosoma" not in list_trackers()
        info = register_plugin(holosoma, name="holosoma-test")
        try:
            assert info.trackers == ("holosoma", "holosoma_loco")  # the WBT and the walking policies
            factory = get_tracker("holosoma")
            path = _wbt_policy(tmp_path / "tiny.onnx", list(JOINT_NAMES))
            assert isinstance(factory(policy=str(path)), HolosomaWBTTracker)
            with pytest.raises(ConfigError, match="holosoma tracker options"):
                factory(policy=str(path), no_such_option=1)
        finally:
            unregister_plugin("holosoma-test")
    finally:
        if installed:
            reset_plugins()  # the next load_plugins() finds the entry point again


def test_missing_policy_files_are_named(tmp_path):
    with pytest.raises(ConfigError, match="expected one of"):
        HolosomaWBTTracker(policy=str(tmp_path / "absent.onnx"))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not onnx")
    with pytest.raises(ConfigError, match="not a readable ONNX model"):
        HolosomaWBTTracker(policy=str(bad))


@pytest.mark.skipif(not HAS_HOLOSOMA, reason="holosoma-inference is not installed (pip install 'omg[holosoma]')")
def test_shipped_ppo_policy_keeps_a_real_clip_that_pd_drops(g1_moves_dir):
    motion = load_motion(g1_moves_dir / "B_HandsUp.csv")
    qpos = motion.qpos[: int(4.0 * motion.fps) + 1]
    executor = Executor()
    tracker = HolosomaWBTTracker(policy="ppo")
    assert tracker.effort_limits is not None and tracker.effort_limits[1] == 139.0  # hip roll, as trained
    assert executor.run(qpos, motion.fps, tracker).kept
    assert not executor.run(qpos, motion.fps, "pd").kept


def test_without_the_package_the_error_names_the_extra(monkeypatch):
    monkeypatch.setattr(holosoma.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ConfigError, match=r'pip install "omg\[holosoma\]"'):
        holosoma.package_model_path("ppo")
