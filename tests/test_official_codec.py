"""The 125-D codec equals the official OMG codec on the fixtures made by running the official code.

Every ``codec_*.npz`` in ``../shared/official/codec`` is checked (the README there documents them):
features, normalized features, decoded qpos of real windows and of non-orthonormal (model-output-like)
features, the history rule at a clip's start, and the official statistics. Tolerance 1e-5.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from omg_core.data.windows import window_frames
from omg_core.motion import G1, features
from omg_core.motion.io import load_motion
from omg_core.motion.normalizer import Normalizer

TOL = 1e-5


def _codec_files(official_dir: Path) -> list[Path]:
    files = sorted((official_dir / "codec").glob("codec_*.npz"))
    files = [f for f in files if f.name != "codec_constants.npz"]
    assert files, f"no codec_<clip>.npz in {official_dir / 'codec'}"
    return files


@pytest.fixture(scope="module")
def codec_cases(official_dir: Path) -> list[tuple[str, dict[str, np.ndarray]]]:
    cases = []
    for path in _codec_files(official_dir):
        with np.load(path, allow_pickle=False) as data:
            cases.append((path.stem.removeprefix("codec_"), {key: data[key] for key in data.files}))
    return cases


@pytest.fixture(scope="module")
def official_normalizer(g1_models_dir: Path) -> Normalizer:
    return Normalizer.from_official_stats(g1_models_dir / "stats" / "g1_125d_stats.json")


def _max_abs(a: torch.Tensor | np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(np.asarray(a, dtype=np.float64) - b.astype(np.float64)).max())


def test_official_statistics_load_exactly(official_dir: Path, official_normalizer: Normalizer) -> None:
    with np.load(official_dir / "codec" / "codec_constants.npz", allow_pickle=False) as constants:
        np.testing.assert_array_equal(official_normalizer.mean.numpy(), constants["mean"])
        np.testing.assert_array_equal(official_normalizer.std.numpy(), constants["std"])


def test_history_indices_follow_the_official_rule(codec_cases: list) -> None:
    """prev[i] = clamp(s − 10 + i, 0, T − 1): a window starting at frame 4 repeats frame 0."""
    for name, case in codec_cases:
        start = case["window_start"] - 10  # unclamped first history frame
        frames = window_frames(start, 0, 10 + 60)
        np.testing.assert_array_equal(frames[:, :10], case["prev_indices"], err_msg=name)
        np.testing.assert_array_equal(frames[:, 10:], case["window_start"][:, None] + np.arange(60), err_msg=name)


def test_clip_loader_gives_the_official_input(codec_cases: list, g1_moves_dir: Path) -> None:
    for name, case in codec_cases:
        qpos = load_motion(g1_moves_dir / f"{name}.csv").qpos  # 30 FPS, wxyz
        frames = window_frames(case["window_start"] - 10, 0, 70)
        assert _max_abs(qpos[frames], case["qpos_36_input"]) < TOL, name


def test_encode_equals_the_official_features(codec_cases: list, official_normalizer: Normalizer) -> None:
    g1 = G1.load()
    for name, case in codec_cases:
        window = torch.from_numpy(case["qpos_36_std"])  # (W, 70, 36): history then future
        x = features.encode(window, anchor=9, g1=g1)
        assert _max_abs(x[:, :10], case["history_features"]) < TOL, name
        assert _max_abs(x[:, 10:], case["motion_features"]) < TOL, name
        normalized = official_normalizer.normalize(x)
        assert _max_abs(normalized[:, :10], case["history_features_norm"]) < TOL, name
        assert _max_abs(normalized[:, 10:], case["motion_features_norm"]) < TOL, name
        # The components the codec documents.
        assert _max_abs(x[:, 10:, features.ROOT_ROT6D], case["root_rot_local_matrix"][..., :2, :].reshape(-1, 60, 6)) < TOL
        assert _max_abs(x[:, 10:, features.JOINT_POS], case["joint_dof"]) < TOL, name
        anchor_pos, heading = features.anchor_frame(window[:, 9])
        assert _max_abs(anchor_pos[:, None], case["canon_root_pos"]) < TOL, name
        assert _max_abs(heading[:, None], case["heading_quat"]) < TOL, name


def test_decode_equals_the_official_decode(codec_cases: list, official_normalizer: Normalizer) -> None:
    for name, case in codec_cases:
        anchor = torch.from_numpy(case["qpos_36_std"][:, 9])  # (W, 36)
        decoded = features.decode(torch.from_numpy(case["motion_features"]), anchor)
        assert _max_abs(decoded, case["qpos_36_decoded"]) < TOL, name
        history = features.decode(torch.from_numpy(case["history_features"]), anchor)
        assert _max_abs(history, case["history_qpos_36_decoded"]) < TOL, name
        # Model-output-like features: a 6D that is not two orthonormal rows (Gram-Schmidt over rows).
        raw = official_normalizer.denormalize(torch.from_numpy(case["random_features_norm"]))
        assert _max_abs(features.decode(raw, anchor), case["random_qpos_36_decoded"]) < TOL, name


def test_the_summary_names_our_layout(official_dir: Path) -> None:
    summary = json.loads((official_dir / "codec" / "codec_summary.json").read_text())
    constants = summary["constants"]
    assert constants["feat_dim"] == features.FEATURE_DIM
    slices = constants["feature_slices"]
    assert slice(*slices["root_pos_local"]) == features.ROOT_POS
    assert slice(*slices["root_rot_local"]) == features.ROOT_ROT6D
    assert slice(*slices["joint_dof"]) == features.JOINT_POS
    assert slice(*slices["body_link_pos_local"]) == features.BODY_POS
    assert tuple(constants["body_order"])[1:] == features.LINK_NAMES
