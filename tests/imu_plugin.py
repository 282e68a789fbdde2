"""A third-party modality plugin that exists only in the test suite: a 6-D left-wrist IMU.

It proves that a modality with its own *recorded* signal needs nothing from the
core but the plugin contract: it declares the signal it stores
(:class:`~omg_core.plugins.SignalSpec` ``imu``, 6 channels), so ``omg data
build`` finds ``<clip>.imu.npy`` next to each clip (or in a ``--modality-data
imu=DIR`` folder, or through a sidecar entry at another rate), stores, windows
and batches it; its eval task comes in through ``omg_register_eval_tasks``; and
``omg generate --imu FILE`` reaches :meth:`ImuSpec.from_cli`.

There is no IMU recording of g1-moves, so :func:`derived_imu` makes a *derived
stand-in* from the real motion: what an ideal IMU on ``left_wrist_yaw_link``
would read (body-frame angular velocity, rad/s, and specific force, m/s², from
the G1's forward kinematics).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from omg_core.plugins.eval_columns import Column
from omg_core.plugins.eval_task import EvalTask, TaskContext, TaskMetrics
from omg_core.model.adapters import FiLMAdapter, FrameMLPEncoder
from omg_core.conditioning import Condition
from omg_core.plugins import SignalSpec, hookimpl
from omg_core.plugins.spec import ConditionError, ModalityConfig, ModalitySpec

IMU_CHANNELS = 6
IMU_LINK = "left_wrist_yaw_link"
GRAVITY = np.array([0.0, 0.0, -9.81])
# rough per-channel scale of wrist IMU readings (rad/s, m/s^2): the encoder sees values of order 1
_SCALE = np.array([4.0, 4.0, 4.0, 10.0, 10.0, 10.0], dtype=np.float32)


def _quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Unit quaternions wxyz ``(T, 4)`` -> rotation matrices ``(T, 3, 3)``."""
    w, x, y, z = (quat[:, i] for i in range(4))
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def derived_imu(qpos: np.ndarray, fps: float, g1: Any = None) -> np.ndarray:
    """A derived IMU stand-in ``(T, 6)`` for G1 qpos ``(T, 36)`` at ``fps``: [ω_body (3), specific force_body (3)]."""
    from omg_core.motion.g1 import G1

    g1 = g1 if g1 is not None else G1.load()
    pos, quat = g1.fk_full(np.asarray(qpos, dtype=np.float64))  # (T, 30, 3), (T, 30, 4)
    link = g1.body_index(IMU_LINK)
    rotation = _quat_to_matrix(quat[:, link])  # (T, 3, 3) body -> world
    dt = 1.0 / fps
    velocity = np.gradient(pos[:, link], dt, axis=0)  # (T, 3) world
    acceleration = np.gradient(velocity, dt, axis=0)
    force = np.einsum("tji,tj->ti", rotation, acceleration - GRAVITY)  # R^T (a - g): body frame
    rate = np.gradient(rotation, dt, axis=0)  # dR/dt = R [ω]x  ->  [ω]x = R^T dR/dt
    skew = np.einsum("tji,tjk->tik", rotation, rate)
    omega = 0.5 * np.stack([skew[:, 2, 1] - skew[:, 1, 2], skew[:, 0, 2] - skew[:, 2, 0], skew[:, 1, 0] - skew[:, 0, 1]], -1)
    return np.concatenate([omega, force], axis=1).astype(np.float32)


@dataclass(frozen=True)
class ImuRecording:
    """IMU readings ``(T, 6)`` at ``fps`` (what ``--imu FILE`` loads)."""

    values: np.ndarray
    fps: float


def load_imu(path: str | Path) -> ImuRecording:
    """``.npy`` (T, 6) at 30 FPS, or ``.npz`` with ``values`` (T, 6) and ``fps``; errors name the file."""
    path = Path(path)
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as data:
                values, fps = np.asarray(data["values"]), float(data["fps"])
        else:
            values, fps = np.load(path, allow_pickle=False), 30.0
    except (OSError, KeyError, ValueError) as exc:
        raise ConditionError(f"imu: cannot read {path}: {exc}") from exc
    if values.ndim != 2 or values.shape[1] != IMU_CHANNELS or not np.isfinite(values).all():
        raise ConditionError(f"imu: {path}: expected finite (T, {IMU_CHANNELS}) readings, got {values.shape}")
    return ImuRecording(values.astype(np.float32), fps)


class ImuConfig(ModalityConfig):
    kind: Literal["imu"] = "imu"
    width: int = 64


class ImuSpec(ModalitySpec):
    """Left-wrist IMU readings per future frame, fed through a per-frame MLP and a zero-initialized FiLM adapter."""

    name = "imu"
    interface = "frame"
    config_class = ImuConfig
    signals = (
        SignalSpec(
            "imu",
            IMU_CHANNELS,
            description="left-wrist IMU: body-frame angular velocity (rad/s, 3) and specific force (m/s^2, 3)",
        ),
    )
    cli_help = "IMU readings (.npy (T, 6) at 30 FPS, or .npz with values and fps)"

    def input_dim(self, config: ImuConfig) -> int:
        return IMU_CHANNELS

    def preprocess(self, raw: Any, config: ImuConfig, *, horizon: int, fps: float) -> Condition:
        if isinstance(raw, (str, Path)):
            raw = load_imu(raw)
        if isinstance(raw, np.ndarray):
            raw = ImuRecording(np.asarray(raw, dtype=np.float32), fps)
        if not isinstance(raw, ImuRecording):
            raise ConditionError(f"imu: expected a path, an array (T, 6) or an ImuRecording, got {type(raw).__name__}")
        source = raw.values
        times = np.arange(horizon) / fps * raw.fps  # motion frame -> recording frame
        mask = times <= source.shape[0] - 1
        index = np.clip(np.round(times).astype(np.int64), 0, source.shape[0] - 1)
        values = np.where(mask[:, None], source[index] / _SCALE, 0.0).astype(np.float32)
        return Condition(value=torch.from_numpy(values)[None], mask=torch.from_numpy(mask)[None])

    def from_signals(self, signals: Any, window: Any, config: ImuConfig) -> Condition:
        stored = signals["imu"]  # [B,H,6] as stored, mask [B,H]
        scale = torch.from_numpy(_SCALE).to(stored.value.device)
        return Condition(value=stored.value / scale, mask=stored.mask)

    def from_cli(self, value: str) -> ImuRecording:
        return load_imu(value)

    def build_encoder(self, config: ImuConfig, hidden_dim: int) -> nn.Module:
        return FrameMLPEncoder(IMU_CHANNELS, config.width, 2, name="imu")

    def build_adapter(self, config: ImuConfig, hidden_dim: int, num_layers: int) -> nn.Module:
        return FiLMAdapter(config.width, hidden_dim, num_layers)

    def null_condition(self, config: ImuConfig, batch_size: int, horizon: int) -> Condition:
        return Condition(
            value=torch.zeros(batch_size, horizon, IMU_CHANNELS), mask=torch.zeros(batch_size, horizon, dtype=torch.bool)
        )

    def example_input(self, config: ImuConfig, horizon: int, fps: float) -> np.ndarray:
        return np.random.default_rng(0).normal(size=(horizon, IMU_CHANNELS)).astype(np.float32)


class ImuTask(EvalTask):
    """``omg eval --task imu``: windows with an IMU recording over their whole future; the model is conditioned
    on it (the default :meth:`EvalTask.inputs`: the stored signal), and ``imu_error`` compares what an IMU on
    the generated motion would read with the recording (in units of the per-channel scale)."""

    name = "imu"
    modality = "imu"
    num_samples = 64
    condition = "an IMU recording over the whole future"
    own_columns = (Column("imu_error", "IMU error", "lower"),)

    def _error(self, motions: np.ndarray, context: TaskContext) -> float:
        errors = []
        for motion, sample in zip(motions, context.samples):
            recorded, mask = context.signal(sample, "imu")
            readings = derived_imu(motion, context.fps, context.g1)
            errors.append(np.abs((readings - recorded) / _SCALE)[mask].mean())
        return float(np.mean(errors))

    def metrics(self, motions: np.ndarray, context: TaskContext, state: Any) -> TaskMetrics:
        return TaskMetrics({"imu_error": self._error(motions, context)})

    def reference_metrics(self, context: TaskContext, state: Any) -> dict[str, float | None]:
        return {"imu_error": self._error(context.truth, context)}


@hookimpl
def omg_register_modalities(register):
    register(ImuSpec())


@hookimpl
def omg_register_eval_tasks(register):
    register(ImuTask())
