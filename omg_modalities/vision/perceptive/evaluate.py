"""``omg eval --task perceptive-locomotion``: closed-loop success rate of a vision model, with its controls.

One rollout (the paper's protocol, app. "Perceptive Locomotion"):

1. The G1 starts standing in the policies' default pose at the origin, facing
   the layout's start heading (history: that pose repeated).
2. Every replan renders the torso camera from the *current* state, samples a
   2 s plan from the history, the image and the command, and executes its
   first 0.5 s (15 frames): with the default tracker (``wbc``) in MuJoCo —
   one continuous simulation across replans — or kinematically (the plan's
   own frames, ``simulate=False``).
3. After 210 frames (7 s) the rollout stops. **Success**: the pelvis's
   horizontal position lies inside the commanded square (edges included)
   at some frame.

``tracker`` defaults to ``wbc``, the project's default tracker. It cannot
keep a walking G1 up: executing the *demonstrations themselves* in 0.5 s
chunks, ``wbc`` and ``pd`` fall within 2–3 s. ``tracker="holosoma_loco"``
(the holosoma walking policy following each plan's root path,
:mod:`omg_trackers.holosoma_loco`) executes them to within a few centimetres;
the experiment reports both.

Rows, on the same held-out layouts (``layout_seeds(seed, ·, split="eval")``,
disjoint from the demonstrations'):

- ``physics``: as above; ``kinematic``: no physics.
- ``wrong_command``: the model is given another colour than the one success
  is measured toward (the next colour in the layout's colour list), with the
  true image. If the model follows its command, success toward the
  commanded square falls to about the rate at which a walk to another square
  happens to cross it.
- ``blank_image``: the true command with an all-black image (vision removed,
  command kept): if success does not fall, the image is not used.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from omg_core.errors import ConfigError
from omg_modalities.vision.perceptive.controller import pelvis_reached
from omg_modalities.vision.perceptive.layout import Layout, LayoutConfig, layout_seeds, sample_layout

__all__ = ["CONTROLS", "PerceptiveEvalConfig", "evaluate_perceptive", "perceptive_rollout"]

CONTROLS = ("physics", "kinematic", "wrong_command", "blank_image")


class PerceptiveEvalConfig(BaseModel):
    """Options of the perceptive-locomotion evaluation."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    layouts_per_color: int = Field(30, ge=1, le=10_000, description="Held-out layouts per colour (paper: 30).")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="Base seed of the held-out layouts and of sampling.")
    budget_frames: int = Field(210, ge=1, le=3000, description="Frames per rollout at 30 Hz (paper: 210).")
    plan_seconds: float = Field(2.0, gt=0.0, le=10.0, description="Length of every plan (s).")
    execute_seconds: float = Field(0.5, gt=0.0, le=10.0, description="Executed part of every plan before replanning (s).")
    tracker: str = Field("wbc", description="Tracker executing the plans in MuJoCo (physics rows).")
    rows: tuple[str, ...] = Field(CONTROLS, min_length=1, description=f"Rows to run, of {list(CONTROLS)}.")
    steps: int | None = Field(None, ge=1, le=1000, description="Sampler steps (default: the model's).")
    guidance: float | None = Field(None, ge=0.0, le=20.0, description="Vision guidance scale (default: the model's).")
    layout: LayoutConfig = Field(default_factory=LayoutConfig)

    def model_post_init(self, __context: Any) -> None:
        unknown = [row for row in self.rows if row not in CONTROLS]
        if unknown:
            raise ConfigError(f"perceptive-locomotion rows: unknown {unknown}; expected some of {list(CONTROLS)}")


def _standing_history(heading: float, length: int) -> np.ndarray:
    from omg_trackers.holosoma_loco import standing_qpos

    return np.repeat(standing_qpos(heading=heading)[None], length, axis=0)  # (L, 36)


def perceptive_rollout(
    pipe: Any,
    layout: Layout,
    command: str,
    *,
    model_command: str | None = None,
    blank_image: bool = False,
    simulate: bool = True,
    config: PerceptiveEvalConfig | None = None,
    seed: int = 0,
    keep_images: bool = False,
) -> dict[str, Any]:
    """One closed-loop rollout toward ``command``'s square (the model is told ``model_command``, default the same)."""
    from omg_modalities.vision.preprocess import VisionInput
    from omg_modalities.vision.scene import build_vision_scene

    config = config or PerceptiveEvalConfig()
    square = layout.target(command)
    told = model_command or command
    fps, history_len = float(pipe.fps), int(pipe.history_len)
    execute = max(1, round(config.execute_seconds * fps))
    history = _standing_history(layout.start_heading, history_len)
    executor = None
    if simulate:
        from omg_core.sim.executor import Executor, ExecutorConfig

        executor = Executor(pipe.robot, ExecutorConfig(ground_offset="none"))
    frames: list[np.ndarray] = []
    images: list[np.ndarray] = []
    sim_state = None
    fell = diverged = False
    begin = time.perf_counter()
    guidance = None if config.guidance is None else {"vision": config.guidance}
    from omg_modalities.vision.camera import EgocentricRenderer

    scene = build_vision_scene(pipe.robot, targets=layout.targets)
    renderer = None
    try:
        renderer = EgocentricRenderer(scene)
        plan_index = 0
        while len(frames) < config.budget_frames:
            image = renderer.render(history[-1])  # the camera sees the current (executed) state
            if blank_image:
                image = np.zeros_like(image)
            if keep_images:
                images.append(image)
            motion = pipe.generate(
                history=history,
                seconds=config.plan_seconds,
                seed=seed * 1009 + plan_index,
                steps=config.steps,
                guidance=guidance,
                vision=VisionInput(image=image, command=told),
            )
            chunk = np.asarray(motion.qpos[:execute], dtype=np.float64)
            if executor is not None:
                reference = np.concatenate([history[-1:], chunk], axis=0)  # (n+1, 36)
                result = executor.run(reference, fps, config.tracker, initial_state=sim_state)
                chunk = np.asarray(result.qpos[1:], dtype=np.float64)
                sim_state = result.extra["final_state"]
                fell = fell or bool(result.fallen)
            if not np.isfinite(chunk).all():
                diverged = True
                break
            frames.extend(chunk)
            history = np.concatenate([history, chunk], axis=0)[-history_len:]
            plan_index += 1
            if fell:
                break
    finally:
        if renderer is not None:
            renderer.close()
        scene.close()
    qpos = np.asarray(frames[: config.budget_frames]).reshape(-1, 36)
    success = bool(qpos.shape[0] > 0 and pelvis_reached(qpos, square))
    out: dict[str, Any] = {
        "layout": layout.seed,
        "command": command,
        "model_command": told,
        "blank_image": blank_image,
        "simulated": simulate,
        "success": success,
        "fell": fell,
        "diverged": diverged,
        "frames": int(qpos.shape[0]),
        "plans": plan_index,
        "final_pelvis_xy": [float(v) for v in qpos[-1, :2]] if qpos.shape[0] else None,
        "min_distance_to_square_center_m": (
            float(np.min(np.linalg.norm(qpos[:, :2] - np.asarray(square.center), axis=1))) if qpos.shape[0] else None
        ),
        "seconds": round(time.perf_counter() - begin, 3),
        "qpos": qpos,
    }
    if keep_images:
        out["images"] = np.stack(images)
    return out


def _wrong(command: str, colors: tuple[str, ...]) -> str:
    return colors[(colors.index(command) + 1) % len(colors)]


def evaluate_perceptive(
    model: Any,
    config: PerceptiveEvalConfig | None = None,
    *,
    device: str = "cpu",
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """All rows of the evaluation for ``model`` (an OMG pipeline, or a run / model directory) -> JSON-able report."""
    from omg_core.runtime import OMG

    config = config or PerceptiveEvalConfig()
    pipe = model if isinstance(model, OMG) else OMG.from_pretrained(model, device=device)
    if "vision" not in pipe.modalities:
        raise ConfigError(f"perceptive-locomotion: the model has no vision modality (it has: {pipe.modalities})")
    colors = config.layout.colors
    count = config.layouts_per_color * len(colors)
    seeds = layout_seeds(config.seed, count, split="eval")
    episodes = [(sample_layout(seed, config.layout), colors[i % len(colors)]) for i, seed in enumerate(seeds)]
    settings = {
        "physics": {"simulate": True},
        "kinematic": {"simulate": False},
        "wrong_command": {"simulate": True, "wrong": True},
        "blank_image": {"simulate": True, "blank_image": True},
    }
    rows: dict[str, Any] = {}
    rollouts: list[dict[str, Any]] = []
    begin = time.perf_counter()
    total = len(config.rows) * len(episodes)
    done = 0
    for row in config.rows:
        setting = settings[row]
        results = []
        for index, (layout, command) in enumerate(episodes):
            if progress:
                progress(row, done, total)
            result = perceptive_rollout(
                pipe,
                layout,
                command,
                model_command=_wrong(command, colors) if setting.get("wrong") else None,
                blank_image=bool(setting.get("blank_image")),
                simulate=bool(setting["simulate"]),
                config=config,
                seed=config.seed * 100_003 + index,
            )
            result.pop("qpos")
            result["row"] = row
            results.append(result)
            done += 1
        successes = sum(r["success"] for r in results)
        rows[row] = {
            "successes": successes,
            "rollouts": len(results),
            "success_rate": successes / len(results),
            "per_color": {
                c: {
                    "successes": sum(r["success"] for r in results if r["command"] == c),
                    "rollouts": sum(1 for r in results if r["command"] == c),
                }
                for c in colors
            },
            "fell": sum(r["fell"] for r in results),
            "diverged": sum(r["diverged"] for r in results),
        }
        rollouts.extend(results)
    if progress:
        progress("done", total, total)
    return {
        "task": "perceptive-locomotion",
        "config": config.model_dump(mode="json"),
        "layout_seeds": seeds,
        "rows": rows,
        "rollouts": rollouts,
        "seconds": round(time.perf_counter() - begin, 2),
        "success_rule": "pelvis (x, y) inside the commanded square, edges included, at some frame of the budget",
    }


def success_rate_interval(successes: int, total: int) -> tuple[float, float]:
    """95 % Wilson interval of a success rate (small evaluations are noisy: report it with the rate)."""
    if total <= 0:
        return (math.nan, math.nan)
    z = 1.96
    p = successes / total
    centre = (p + z * z / (2 * total)) / (1 + z * z / total)
    half = z * math.sqrt(p * (1 - p) / total + z * z / (4 * total * total)) / (1 + z * z / total)
    return (max(0.0, centre - half), min(1.0, centre + half))
