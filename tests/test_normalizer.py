"""Normalizer: streaming statistics, σ floor, (de)normalization, safetensors files, official stats."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from omg_core.errors import CheckpointError, ConfigError, MotionFormatError
from omg_core.motion.io import load_motion
from omg_core.motion.normalizer import (
    DEFAULT_STD_FLOOR,
    OFFICIAL_FEATURE_DIM,
    OFFICIAL_FEATURE_LAYOUT,
    FeatureStatsAccumulator,
    Normalizer,
)


@pytest.fixture(scope="module")
def clip_frames(g1_moves_csvs: list[Path]) -> np.ndarray:
    """Root height and joint angles of four real clips at 30 FPS: (N, 30) float64."""
    motions = [load_motion(path) for path in g1_moves_csvs[::13]]
    per_clip = [np.concatenate([m.qpos[:, 2:3], m.joint_pos], axis=1) for m in motions]  # (T, 1 + 29) each
    return np.concatenate(per_clip).astype(np.float64)


@pytest.fixture(scope="module")
def official_stats_path(g1_models_dir: Path) -> Path:
    return g1_models_dir / "stats" / "g1_125d_stats.json"


# --------------------------------------------------------------------------- statistics


def test_streaming_equals_one_pass_on_real_data(clip_frames: np.ndarray) -> None:
    accumulator = FeatureStatsAccumulator()
    for chunk in np.array_split(clip_frames, 17):
        accumulator.update(torch.from_numpy(chunk).float() if chunk.shape[0] % 2 else chunk)
    reference_mean = clip_frames.mean(axis=0)
    # Chunks fed as float32 tensors lose float32 precision only in their values.
    np.testing.assert_allclose(accumulator.mean, reference_mean, atol=1e-7)
    np.testing.assert_allclose(accumulator.std, clip_frames.std(axis=0), atol=1e-7)
    assert accumulator.count == clip_frames.shape[0]


def test_merge_of_shards_equals_the_whole(clip_frames: np.ndarray) -> None:
    shards = [FeatureStatsAccumulator().update(part) for part in np.array_split(clip_frames, 3)]
    merged = FeatureStatsAccumulator()
    for shard in shards:
        merged.merge(shard)
    merged.merge(FeatureStatsAccumulator())  # an empty shard changes nothing
    np.testing.assert_allclose(merged.mean, clip_frames.mean(axis=0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(merged.var, clip_frames.var(axis=0), rtol=0, atol=1e-12)


def test_streaming_is_stable_with_a_large_offset() -> None:
    # Σx² − (Σx)²/N in float64 loses all digits here; the pairwise update does not.
    rng = np.random.default_rng(0)
    data = 1e8 + rng.normal(scale=0.05, size=(20000, 3))
    accumulator = FeatureStatsAccumulator()
    for chunk in np.array_split(data, 50):
        accumulator.update(chunk)
    np.testing.assert_allclose(accumulator.std, (data - 1e8).std(axis=0), rtol=1e-6)
    naive = np.sqrt(np.maximum((data**2).mean(axis=0) - data.mean(axis=0) ** 2, 0))
    assert np.abs(naive - 0.05).max() > 0.01  # the naive formula really is broken here


def test_any_batch_shape_is_flattened_over_leading_dims(clip_frames: np.ndarray) -> None:
    frames = clip_frames[: 8 * 60]
    windows = frames.reshape(8, 60, frames.shape[1])  # (N, C) -> (B, H, C)
    a = FeatureStatsAccumulator().update(windows)
    b = FeatureStatsAccumulator().update(frames)
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.var, b.var)


def test_accumulator_errors() -> None:
    accumulator = FeatureStatsAccumulator(num_channels=4)
    with pytest.raises(MotionFormatError, match="undefined"):
        _ = accumulator.mean
    with pytest.raises(MotionFormatError, match=r"4 channels, got shape \(2, 5\)"):
        accumulator.update(np.zeros((2, 5)))
    bad = np.zeros((3, 4))
    bad[2, 1] = np.nan
    with pytest.raises(MotionFormatError, match="row 2 .*channel 1"):
        accumulator.update(bad)
    with pytest.raises(MotionFormatError, match="cannot merge"):
        accumulator.merge(FeatureStatsAccumulator().update(np.zeros((2, 3))))


# --------------------------------------------------------------------------- normalizer maths


def test_normalized_real_data_has_zero_mean_unit_std(clip_frames: np.ndarray) -> None:
    normalizer = Normalizer.from_data(torch.from_numpy(clip_frames))
    z = normalizer.normalize(torch.from_numpy(clip_frames))
    assert z.dtype == torch.float64
    moving = normalizer.raw_std.numpy() >= DEFAULT_STD_FLOOR
    assert moving.sum() >= 25  # almost every channel of real dance moves more than the floor
    np.testing.assert_allclose(z.mean(0).numpy(), 0.0, atol=1e-6)
    np.testing.assert_allclose(z.std(0, unbiased=False).numpy()[moving], 1.0, atol=1e-6)
    # Channels below the floor come out with std < 1 instead of being blown up.
    assert (z.std(0, unbiased=False).numpy()[~moving] < 1.0).all()


def test_std_floor_keeps_constant_channels_finite() -> None:
    data = torch.randn(1000, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    data[:, 2] = 0.7  # a joint that never moves in this dataset
    data[:, 3] *= 1e-4
    normalizer = Normalizer.from_data(data, std_floor=0.05)
    assert normalizer.floored_channels == [2, 3]
    assert normalizer.std[2].item() == pytest.approx(0.05, rel=1e-6) and normalizer.raw_std[2].item() < 1e-12
    z = normalizer.normalize(data)
    assert torch.isfinite(z).all()
    assert z[:, 2].abs().max().item() < 1e-6
    assert z[:, 3].abs().max().item() < 0.05  # noise is not amplified by 1/σ
    with pytest.raises(ConfigError, match="std_floor"):
        Normalizer(torch.zeros(3), torch.ones(3), std_floor=0.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_round_trip_follows_input_dtype_and_shape(dtype: torch.dtype) -> None:
    generator = torch.Generator().manual_seed(0)
    normalizer = Normalizer(torch.randn(125, generator=generator), torch.rand(125, generator=generator) + 0.1)
    x = torch.randn(2, 3, 60, 125, generator=generator).to(dtype)
    z = normalizer.normalize(x)
    assert z.shape == x.shape and z.dtype == dtype and z.device == x.device
    back = normalizer.denormalize(z)
    tolerance = {torch.float32: 1e-5, torch.float64: 1e-12, torch.bfloat16: 0.1}[dtype]
    torch.testing.assert_close(back.float(), x.float(), atol=tolerance, rtol=tolerance)
    torch.testing.assert_close(normalizer(x), z)
    # Single frame, no batch dims.
    assert normalizer.normalize(x[0, 0, 0]).shape == (125,)


def test_normalize_rejects_wrong_inputs() -> None:
    normalizer = Normalizer(torch.zeros(125), torch.ones(125))
    with pytest.raises(MotionFormatError, match=r"\(\.\.\., 125\), got \(4, 124\)"):
        normalizer.normalize(torch.zeros(4, 124))
    with pytest.raises(MotionFormatError, match="floating point"):
        normalizer.denormalize(torch.zeros(4, 125, dtype=torch.int64))


def test_buffers_travel_with_a_parent_module(tmp_path: Path) -> None:
    parent = torch.nn.Module()
    parent.normalizer = Normalizer(torch.arange(5.0), torch.full((5,), 2.0))
    state = parent.state_dict()
    assert set(state) == {"normalizer.mean", "normalizer.raw_std", "normalizer.std"}
    other = torch.nn.Module()
    other.normalizer = Normalizer(torch.zeros(5), torch.ones(5))
    other.load_state_dict(state)
    torch.testing.assert_close(other.normalizer.mean, torch.arange(5.0))
    parent.to(torch.float64)
    assert parent.normalizer.normalize(torch.ones(1, 5)).dtype == torch.float32


# --------------------------------------------------------------------------- files


def test_save_load_round_trip(tmp_path: Path, clip_frames: np.ndarray) -> None:
    normalizer = Normalizer.from_data(clip_frames, std_floor=0.02)
    path = normalizer.save(tmp_path / "ckpt" / "normalizer.safetensors")
    assert [p.name for p in path.parent.iterdir()] == ["normalizer.safetensors"]
    loaded = Normalizer.load(path, num_channels=clip_frames.shape[1])
    for name in ("mean", "std", "raw_std"):
        torch.testing.assert_close(getattr(loaded, name), getattr(normalizer, name), rtol=0, atol=0)
    assert loaded.std_floor == 0.02 and loaded.count == clip_frames.shape[0]
    with pytest.raises(CheckpointError, match=r"'mean' has shape \(30,\), expected \(125,\)"):
        Normalizer.load(path, num_channels=125)


def test_data_range_is_tracked_merged_saved_and_normalized(tmp_path: Path, clip_frames: np.ndarray) -> None:
    half = len(clip_frames) // 2
    shards = FeatureStatsAccumulator().update(clip_frames[:half]).merge(FeatureStatsAccumulator().update(clip_frames[half:]))
    np.testing.assert_array_equal(shards.low, clip_frames.min(axis=0))
    np.testing.assert_array_equal(shards.high, clip_frames.max(axis=0))
    normalizer = shards.to_normalizer()
    assert normalizer.has_range
    low, high = normalizer.normalized_range()
    normalized = normalizer.normalize(torch.as_tensor(clip_frames, dtype=torch.float32))
    torch.testing.assert_close(normalized.min(dim=0).values, low, rtol=0, atol=1e-5)
    torch.testing.assert_close(normalized.max(dim=0).values, high, rtol=0, atol=1e-5)

    loaded = Normalizer.load(normalizer.save(tmp_path / "ranged.safetensors"))
    assert loaded.has_range and "range=yes" in repr(loaded)
    for name in ("low", "high"):
        torch.testing.assert_close(getattr(loaded, name), getattr(normalizer, name), rtol=0, atol=0)
    # A file without the range (an older one, the official statistics) loads without one.
    plain = Normalizer(normalizer.mean, normalizer.raw_std)
    assert not Normalizer.load(plain.save(tmp_path / "plain.safetensors")).has_range
    with pytest.raises(ConfigError, match="no data range"):
        plain.normalized_range()
    again = plain.with_range(clip_frames.min(axis=0), clip_frames.max(axis=0))
    torch.testing.assert_close(again.normalized_range()[1], high)
    torch.testing.assert_close(again.std, normalizer.std, rtol=0, atol=0)


def test_data_range_errors(tmp_path: Path) -> None:
    mean, std = torch.zeros(3), torch.ones(3)
    with pytest.raises(ConfigError, match="given together"):
        Normalizer(mean, std, low=torch.zeros(3))
    with pytest.raises(ConfigError, match=r"low\[1\] = 1.0 > high\[1\] = 0.0"):
        Normalizer(mean, std, low=torch.tensor([0.0, 1.0, 0.0]), high=torch.zeros(3))
    with pytest.raises(ConfigError, match=r"the mean's shape \(3,\)"):
        Normalizer(mean, std, low=torch.zeros(2), high=torch.zeros(2))
    good = Normalizer(mean, std).save(tmp_path / "n.safetensors")
    tensors, metadata = _tensors_and_metadata(good)
    one_sided = _write_normalizer_file(tmp_path / "one.safetensors", {**tensors, "low": torch.zeros(3)}, metadata)
    crossed = _write_normalizer_file(
        tmp_path / "crossed.safetensors", {**tensors, "low": torch.ones(3), "high": torch.zeros(3)}, metadata
    )
    with pytest.raises(CheckpointError, match=r"one\.safetensors: has only one of the tensors 'low' and 'high'"):
        Normalizer.load(one_sided)
    with pytest.raises(CheckpointError, match=r"crossed\.safetensors: tensor 'low'\[0\] is above 'high'\[0\]"):
        Normalizer.load(crossed)


def _tensors_and_metadata(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Every tensor and the metadata of a safetensors file (to write edited copies of it)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as handle:
        return {key: handle.get_tensor(key) for key in handle.keys()}, dict(handle.metadata())


def _write_normalizer_file(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> Path:
    save_file({key: value.clone() for key, value in tensors.items()}, str(path), metadata=metadata)
    return path


def test_load_errors_name_the_file(tmp_path: Path) -> None:
    ok_meta = {"format": "omg-normalizer", "std_floor": "0.01"}
    ones = torch.ones(4)
    with pytest.raises(CheckpointError, match="missing.safetensors: normalizer file not found"):
        Normalizer.load(tmp_path / "missing.safetensors")
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match="garbage.safetensors: not a readable safetensors"):
        Normalizer.load(garbage)
    model_file = _write_normalizer_file(tmp_path / "model.safetensors", {"w": ones}, {})
    with pytest.raises(CheckpointError, match="model.safetensors: metadata 'format'"):
        Normalizer.load(model_file)
    partial = _write_normalizer_file(tmp_path / "partial.safetensors", {"mean": ones, "std": ones}, ok_meta)
    with pytest.raises(CheckpointError, match=r"missing tensors \['raw_std'\]"):
        Normalizer.load(partial)
    nan = torch.ones(4)
    nan[3] = float("nan")
    nan_file = _write_normalizer_file(
        tmp_path / "nan.safetensors", {"mean": nan, "std": ones, "raw_std": ones}, ok_meta
    )
    with pytest.raises(CheckpointError, match=r"nan.safetensors: tensor 'mean'\[3\] is nan"):
        Normalizer.load(nan_file)
    ragged = _write_normalizer_file(
        tmp_path / "ragged.safetensors", {"mean": ones, "std": torch.ones(5), "raw_std": ones}, ok_meta
    )
    with pytest.raises(CheckpointError, match=r"'std' has shape \(5,\), expected \(4,\)"):
        Normalizer.load(ragged)
    edited = _write_normalizer_file(
        tmp_path / "edited.safetensors", {"mean": ones, "std": ones * 3, "raw_std": ones}, ok_meta
    )
    with pytest.raises(CheckpointError, match="not raw_std floored"):
        Normalizer.load(edited)


# --------------------------------------------------------------------------- official stats


def test_official_stats_load(official_stats_path: Path) -> None:
    raw = json.loads(official_stats_path.read_text())
    normalizer = Normalizer.from_official_stats(official_stats_path)
    assert normalizer.num_channels == OFFICIAL_FEATURE_DIM == 125
    assert normalizer.count == raw["count"]
    np.testing.assert_allclose(normalizer.mean.numpy(), raw["mean"], rtol=1e-6)
    np.testing.assert_allclose(normalizer.std.numpy(), raw["std"], rtol=1e-6)
    # The default floor sits below every official σ, so it never alters them.
    assert normalizer.floored_channels == []
    assert min(raw["std"]) > DEFAULT_STD_FLOOR


def test_official_stats_errors(tmp_path: Path, official_stats_path: Path) -> None:
    raw = json.loads(official_stats_path.read_text())

    def write(name: str, content: object) -> Path:
        path = tmp_path / name
        path.write_text(json.dumps(content) if not isinstance(content, str) else content)
        return path

    with pytest.raises(CheckpointError, match=r"wrong_feature.json: field 'feature' is 'joint_dof_29'"):
        Normalizer.from_official_stats(write("wrong_feature.json", {**raw, "feature": "joint_dof_29"}))
    with pytest.raises(CheckpointError, match="field 'feature' is None") as info:
        Normalizer.from_official_stats(write("no_feature.json", {"mean": []}))
    assert OFFICIAL_FEATURE_LAYOUT in str(info.value)
    short_message = r"short.json: field 'std' must be a list of 125 numbers, got shape \(124,\)"
    with pytest.raises(CheckpointError, match=short_message):
        Normalizer.from_official_stats(write("short.json", {**raw, "std": raw["std"][:-1]}))
    with pytest.raises(CheckpointError, match="field 'mean' must be a list of 125 numbers, got shape missing"):
        Normalizer.from_official_stats(write("nomean.json", {k: v for k, v in raw.items() if k != "mean"}))
    std = list(raw["std"])
    std[7] = float("nan")
    with pytest.raises(CheckpointError, match=r"field 'std'\[7\] is nan"):
        Normalizer.from_official_stats(write("nan.json", {**raw, "std": std}))
    std[7] = 0.0
    with pytest.raises(CheckpointError, match=r"field 'std'\[7\] is 0.0, expected > 0"):
        Normalizer.from_official_stats(write("zero.json", {**raw, "std": std}))
    with pytest.raises(CheckpointError, match="broken.json: not a JSON file"):
        Normalizer.from_official_stats(write("broken.json", "{not json"))
    with pytest.raises(CheckpointError, match="absent.json: cannot read"):
        Normalizer.from_official_stats(tmp_path / "absent.json")
