"""Perceptive locomotion end to end: layouts, the holosoma walking driver, demonstrations, training, closed-loop eval.

Physics and rendering are real (MuJoCo, the holosoma-inference ONNX walking policy, headless
EGL/OSMesa); the tests needing them skip when the package or an OpenGL backend is missing.
Sizes are small: 1 episode per colour, a tiny model, a few steps, rollouts of a few plans.
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from omg_core.errors import ConfigError
from omg_modalities.vision.perceptive.controller import pelvis_reached
from omg_modalities.vision.perceptive.layout import (
    LayoutConfig,
    layout_seeds,
    sample_layout,
    squares_overlap,
)
from omg_modalities.vision.scene import TARGET_COLORS, TargetSquare

HAS_HOLOSOMA = importlib.util.find_spec("holosoma_inference") is not None and importlib.util.find_spec("onnxruntime")
needs_holosoma = pytest.mark.skipif(not HAS_HOLOSOMA, reason="holosoma-inference / onnxruntime not installed")


def _require_opengl() -> None:
    from omg_modalities.vision.camera import VisionRenderError, available_backend

    try:
        available_backend()
    except VisionRenderError as exc:
        pytest.skip(f"no headless OpenGL backend: {exc}")


# --------------------------------------------------------------------------- layouts


def test_layouts_are_seeded_and_vary() -> None:
    assert sample_layout(7) == sample_layout(7)
    layouts = [sample_layout(seed) for seed in range(120)]
    orders = {tuple(square.name for square in layout.targets) for layout in layouts}
    assert orders == set(itertools.permutations(("yellow", "blue", "red")))  # every colour order occurs
    distances = [layout.targets[0].center[0] for layout in layouts]
    headings = [math.degrees(layout.start_heading) for layout in layouts]
    config = LayoutConfig()
    assert config.distance_m[0] <= min(distances) < max(distances) <= config.distance_m[1]
    assert config.start_heading_deg[0] <= min(headings) < 0 < max(headings) <= config.start_heading_deg[1]
    for layout in layouts:
        ys = [square.center[1] for square in layout.targets]
        gaps = -np.diff(ys) - config.square_size_m  # left (+y) to right (-y)
        assert np.all(gaps >= config.gap_m[0] - 1e-9) and np.all(gaps <= config.gap_m[1] + 1e-9)
        middle = (ys[0] + ys[-1]) / 2
        assert config.lateral_offset_m[0] - 1e-9 <= middle <= config.lateral_offset_m[1] + 1e-9
    # the commanded square's position relative to the robot is not fixed by its colour
    for color in ("yellow", "blue", "red"):
        slots = {[s.name for s in layout.targets].index(color) for layout in layouts}
        assert slots == {0, 1, 2}


def test_layouts_never_overlap_and_the_overlap_check_works() -> None:
    config = LayoutConfig(gap_m=(0.0, 0.0))  # adjacent squares: touching edges, still no overlap
    for seed in range(300):
        assert not squares_overlap(sample_layout(seed).targets)
        assert not squares_overlap(sample_layout(seed, config).targets)
    a = TargetSquare("red", TARGET_COLORS["red"], (2.0, 0.0), 0.5)
    assert squares_overlap((a, TargetSquare("blue", TARGET_COLORS["blue"], (2.0, 0.49), 0.5)))
    assert not squares_overlap((a, TargetSquare("blue", TARGET_COLORS["blue"], (2.0, 0.5), 0.5)))  # touching


def test_layout_config_and_seeds_are_checked() -> None:
    with pytest.raises(ValueError, match="gap_m"):
        LayoutConfig(gap_m=(-0.1, 0.2))
    with pytest.raises(ValueError, match="distance_m"):
        LayoutConfig(distance_m=(0.3, 0.5))
    with pytest.raises(ConfigError, match="seed"):
        sample_layout(-1)
    train, held_out = layout_seeds(3, 50, split="train"), layout_seeds(3, 50, split="eval")
    assert len(set(train)) == 50 and not set(train) & set(held_out)
    assert layout_seeds(3, 10) == train[:10]  # more episodes extend, never reshuffle


# --------------------------------------------------------------------------- success rule


@pytest.mark.parametrize(
    ("path", "inside"),
    [
        ([(0.0, 0.0), (1.0, 0.1), (2.0, 0.05)], True),  # ends at the centre region
        ([(0.0, 0.0), (1.0, 0.6), (2.0, 0.6)], False),  # beside the square, never in it
        ([(0.0, 0.0), (1.75, 0.0)], True),  # exactly on the near edge (x = 2 - 0.25) counts
        ([(0.0, 0.0), (1.749, 0.0)], False),  # a millimetre short
        ([(2.25, 0.25)], True),  # a corner
        ([(0.0, 0.0), (2.0, 0.0), (3.0, 0.0)], True),  # passes through: inside *at some time*
    ],
)
def test_success_rule_on_hand_made_trajectories(path: list[tuple[float, float]], inside: bool) -> None:
    square = TargetSquare("red", TARGET_COLORS["red"], (2.0, 0.0), 0.5)
    assert pelvis_reached(np.array(path), square) is inside
    qpos = np.zeros((len(path), 36))
    qpos[:, :2] = path
    assert pelvis_reached(qpos, square) is inside  # (T, 36) qpos: columns 0:2
    with pytest.raises(ConfigError, match="expected"):
        pelvis_reached(np.zeros((3, 3)), square)


# --------------------------------------------------------------------------- walking policy


@needs_holosoma
def test_holosoma_walking_policy_stands_and_walks() -> None:
    import mujoco

    from omg_modalities.vision.scene import build_vision_scene
    from omg_trackers.holosoma_loco import HolosomaLocomotion, standing_qpos

    scene = build_vision_scene()
    model = scene.model
    data = mujoco.MjData(model)
    scene.write_qpos(data, standing_qpos())
    mujoco.mj_forward(model, data)
    walker = HolosomaLocomotion(model)
    for _ in range(50):  # 1 s of a zero command: stands
        walker.step(data, (0.0, 0.0, 0.0))
    assert data.qpos[2] > 0.7 and np.linalg.norm(data.qpos[:2]) < 0.1
    for _ in range(100):  # 2 s at 0.5 m/s forward
        walker.step(data, (0.5, 0.0, 0.0))
    assert data.qpos[2] > 0.7 and data.qpos[0] > 0.5 and abs(data.qpos[1]) < 0.3
    with pytest.raises(ConfigError, match="expected one of"):
        HolosomaLocomotion(model, policy="nope")


# --------------------------------------------------------------------------- demonstrations


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not HAS_HOLOSOMA:
        pytest.skip("holosoma-inference / onnxruntime not installed")
    _require_opengl()
    from omg_modalities.vision.perceptive.demos import DemoConfig, generate_demos

    out = tmp_path_factory.mktemp("perceptive") / "demos"
    report = generate_demos(out, DemoConfig(episodes_per_color=1, seed=5))
    assert report["attempted"] == 3 and report["complete"]
    return out


def test_demo_episodes_satisfy_the_rule_they_were_kept_for(demos: Path) -> None:
    from omg_modalities.vision.perceptive.demos import load_demo_index
    from omg_modalities.vision.perceptive.layout import Layout

    report = json.loads((demos / "demos.json").read_text())
    assert report["kept"] + report["discarded"] == report["attempted"] == 3
    assert report["discard_rate"] == report["discarded"] / 3
    assert report["episodes_per_minute"] > 0
    index = load_demo_index(demos)
    assert len(index) == report["kept"] >= 1
    for name, entry in index.items():
        record = json.loads((demos / "episodes" / f"{name}.json").read_text())
        qpos = np.load(demos / "motions" / f"{name}.qpos.npy")
        images = np.load(demos / "vision" / f"{name}.npy")
        assert qpos.shape == (210, 36) and images.shape == (210, 64, 64, 3) and images.dtype == np.uint8
        squares = tuple(
            TargetSquare(s["color"], TARGET_COLORS[s["color"]], tuple(s["center"]), s["size"])
            for s in entry["layout"]["squares"]
        )
        layout = Layout(entry["layout"]["seed"], squares, entry["layout"]["start_heading_rad"])
        target = layout.target(entry["command"])
        assert target.contains(qpos[-1, :2])  # the pelvis ends inside the commanded square
        assert pelvis_reached(qpos, target) and record["kept"] and not record["fell"]
        assert np.linalg.norm(qpos[0, :2]) < 0.05 and qpos[:, 2].min() > 0.6  # starts at the origin, never falls
        assert abs(math.atan2(2 * qpos[0, 3] * qpos[0, 6], 1 - 2 * qpos[0, 6] ** 2) - layout.start_heading) < 0.05
        # the camera follows the executed state: the view changes as the robot walks up to the square
        assert np.abs(images[0].astype(int) - images[-1].astype(int)).mean() > 5
    for name in (r for r in (p.stem for p in (demos / "episodes").glob("*.json")) if r not in index):
        assert not json.loads((demos / "episodes" / f"{name}.json").read_text())["kept"]


def test_demos_resume_and_refuse_other_options(demos: Path) -> None:
    from omg_modalities.vision.perceptive.demos import DemoConfig, generate_demos

    again = generate_demos(demos, DemoConfig(episodes_per_color=1, seed=5))
    assert again["generated_this_run"] == 0 and again["attempted"] == 3
    with pytest.raises(ConfigError, match="seed"):
        generate_demos(demos, DemoConfig(episodes_per_color=1, seed=6))


def test_demos_are_a_normal_dataset_with_vision_frames(demos: Path) -> None:
    from omg_core.data import WindowDataset
    from omg_modalities.vision.perceptive.demos import DemoVision, load_demo_index

    dataset = WindowDataset(demos / "dataset", split="all")
    batch = dataset.get_batch([0, len(dataset) - 1])
    out = DemoVision(demos)(batch)
    index = load_demo_index(demos)
    assert "text" not in out and len(out["vision"]) == 2
    for clip, start, vision in zip(batch["clip"], batch["start"].tolist(), out["vision"]):
        episode = clip.rsplit("/", 1)[-1]
        frames = np.load(demos / "vision" / f"{episode}.npy")
        anchor = min(max(start + 9, 0), frames.shape[0] - 1)
        assert np.array_equal(vision["image"], frames[anchor]) and vision["command"] == index[episode]["command"]
    blank = DemoVision(demos, blank_images=True)(batch)
    assert all(not v["image"].any() for v in blank["vision"])


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def trained(demos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from omg_modalities.vision.perceptive.finetune import train_perceptive

    run = tmp_path_factory.mktemp("perceptive-run") / "run"
    result = train_perceptive(
        demos, run, steps=3, preset="tiny", batch_size=4, vision={"embed_dim": 32, "depth": 1}, validate=False
    )
    assert result["steps"] == 3 and math.isfinite(result["final_loss"])
    return Path(result["export_dir"])


def test_end_to_end_demos_train_eval(trained: Path) -> None:
    from omg_modalities.vision.perceptive.evaluate import CONTROLS, PerceptiveEvalConfig, evaluate_perceptive

    config = PerceptiveEvalConfig(layouts_per_color=1, budget_frames=20, steps=2, seed=1)
    report = evaluate_perceptive(trained, config)
    assert set(report["rows"]) == set(CONTROLS)
    assert len(report["rollouts"]) == 4 * 3
    held_out = set(report["layout_seeds"])
    assert not held_out & set(layout_seeds(1, 3, split="train"))
    for row in report["rows"].values():
        assert row["rollouts"] == 3 and 0 <= row["successes"] <= 3
        assert row["success_rate"] == row["successes"] / 3
    for rollout in report["rollouts"]:
        assert rollout["frames"] == 20 or rollout["fell"] or rollout["diverged"]
        assert rollout["plans"] == 2 or rollout["fell"] or rollout["diverged"]  # 20 frames = 15 + 5
        if rollout["row"] == "wrong_command":
            assert rollout["model_command"] != rollout["command"]
        assert rollout["simulated"] is (rollout["row"] != "kinematic")
    json.dumps(report)


def test_eval_cli_runs_the_plugin_task(trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from omg_core.cli.main import main

    args = [
        "eval", "--task", "perceptive-locomotion", "--model", str(trained), "--steps", "2", "--no-sim",
        "--task-option", "layouts_per_color=1", "--task-option", "budget_frames=10", "--out", str(tmp_path), "--json",
    ]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert list(report["rows"]) == ["kinematic"] and report["rows"]["kinematic"]["rollouts"] == 3
    assert json.loads((tmp_path / "results.json").read_text())["rows"] == report["rows"]
    assert main([*args[:-1], "--task-option", "nope=1"]) == 2
    assert "unknown --task-option 'nope'" in capsys.readouterr().err


def test_eval_cli_names_unknown_tasks(capsys: pytest.CaptureFixture[str]) -> None:
    from omg_core.cli.main import main

    assert main(["eval", "--task", "perceptive-locomotoin", "--model", "x"]) == 2
    error = capsys.readouterr().err
    assert "unknown eval task" in error and "human_ref" in error and "perceptive-locomotion" in error  # both kinds


def test_task_options_are_parsed_strictly() -> None:
    from omg_core.eval.experiment_tasks import parse_task_options

    assert parse_task_options(["a=1", " b = x,y "]) == {"a": "1", "b": "x,y"}
    for bad in (["a"], ["=1"], ["a=1", "a=2"]):
        with pytest.raises(ConfigError):
            parse_task_options(bad)


@needs_holosoma
def test_data_cli_makes_demos(tmp_path: Path, capsys: pytest.CaptureFixture[str], demos: Path) -> None:
    from omg_core.cli.main import main

    # Resuming through the CLI: the module fixture's folder is complete, so nothing is generated again.
    assert main(["data", "perceptive-demos", "--out", str(demos), "--episodes-per-color", "1", "--seed", "5", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["generated_this_run"] == 0 and report["attempted"] == 3
    assert main(["data", "perceptive-demos", "--out", str(demos), "--episodes-per-color", "1", "--seed", "9"]) == 2
    assert "seed" in capsys.readouterr().err


def test_holosoma_loco_tracker_executes_a_demonstration(demos: Path) -> None:
    """The walking-policy tracker follows a demonstration's root path in chunks, as the closed loop runs it."""
    from omg_core.plugins.manager import get_tracker
    from omg_core.sim.executor import Executor, ExecutorConfig
    from omg_modalities.vision.perceptive.demos import load_demo_index

    episode = sorted(load_demo_index(demos))[0]
    qpos = np.load(demos / "motions" / f"{episode}.qpos.npy").astype(np.float64)
    executor = Executor(None, ExecutorConfig(ground_offset="none"))
    tracker = get_tracker("holosoma_loco")()
    state, executed = None, [qpos[0]]
    for start in range(0, qpos.shape[0] - 1, 15):
        result = executor.run(qpos[start : start + 16], 30.0, tracker, initial_state=state)
        assert not result.fallen
        state = result.extra["final_state"]
        executed.extend(result.qpos[1:])
    executed = np.asarray(executed)
    assert executed.shape == qpos.shape
    assert np.linalg.norm(executed[-1, :2] - qpos[-1, :2]) < 0.15  # ends where the demonstration ends
    assert np.abs(executed[:, :2] - qpos[:, :2]).max() < 0.3
    with pytest.raises(ConfigError, match="position_gain"):
        get_tracker("holosoma_loco")(position_gain=-1.0)
    with pytest.raises(ConfigError, match="options"):
        get_tracker("holosoma_loco")(nope=1)
