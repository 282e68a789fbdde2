"""``omg data filter``: the sim-in-the-loop filter over a tiny dataset of real g1-moves clips and one edited to fall."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from omg_core.cli.main import main
from omg_core.data.store import DatasetStore
from omg_core.motion.io import Motion, load_motion, save_motion
from omg_core.data.filter import ExecutedTrajectories, FilterConfig, filter_dataset

REAL_CLIPS = ("B_HandsUp", "M_ShortMove14")
DROPPED = "g1-moves/B_HandsUp_dropped"
KEPT = ["g1-moves/B_HandsUp", "g1-moves/M_ShortMove14"]
FRAMES = 91  # 3 s at 30 FPS: longer than one training window (70 frames), short enough to simulate fast
ASSIST = "0.3"  # plain PD falls within 1-2 s on every real clip; 3 s clips stand with this assist


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory, g1_moves_dir: Path) -> Path:
    folder = tmp_path_factory.mktemp("src") / "g1-moves"
    folder.mkdir()
    for name in REAL_CLIPS:
        motion = load_motion(g1_moves_dir / f"{name}.csv")
        save_motion(folder / f"{name}.npz", Motion(qpos=motion.qpos[:FRAMES], fps=motion.fps, meta={}))
    # The edit: the root sinks 0.6 m between 0.5 s and 1 s and stays there (pelvis at ~0.2 m): no one stands like that.
    motion = load_motion(g1_moves_dir / "B_HandsUp.csv")
    qpos = motion.qpos[:FRAMES].copy()
    qpos[:, 2] -= 0.6 * np.clip((np.arange(FRAMES) - 15) / 15.0, 0.0, 1.0)
    save_motion(folder / "B_HandsUp_dropped.npz", Motion(qpos=qpos, fps=motion.fps, meta={}))
    out = tmp_path_factory.mktemp("data") / "tiny"
    code = main(["data", "build", str(folder), "--out", str(out), "--val-fraction", "0", "--json"])
    assert code == 0
    return out


def _run(capsys: pytest.CaptureFixture[str], args: list[str]) -> tuple[int, str, str]:
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_filter_keeps_the_real_clips_and_rejects_the_dropped_one(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "filtered"
    args = ["data", "filter", str(dataset), "--out", str(out), "--tracker", "pd", "--root-assist", ASSIST, "--workers", "1"]
    args.append("--json")
    code, stdout, stderr = _run(capsys, args)
    assert code == 0, stderr
    result = json.loads(stdout)
    assert (result["kept"], result["total"], result["reasons"]) == (2, 3, {"sim_fall": 1})
    assert result["assist"]["cap_fraction_bw"] == pytest.approx(0.3)
    assert 0.0 < result["assist"]["force_mean_pct_bw"] <= 30.0 + 1e-6
    assert result["assist_note"] and "not physics" in result["assist_note"]
    assert result["motion_seconds"] == pytest.approx(3 * (FRAMES - 1) / 30.0)
    assert result["motion_seconds_per_wall_second"] > 0
    verdicts = {clip["clip"]: clip for clip in result["clips"]}
    dropped = verdicts[DROPPED]
    assert dropped["kind"] == "sim_fall" and not dropped["kept"]
    fall = dropped["execution"]["fall_frame"]
    assert 15 < fall < FRAMES and dropped["frame"] == fall + 9  # certain after 10 fallen frames
    assert f"fell at frame {fall}" in dropped["message"] and "root assist 0.3" in dropped["message"]

    store = DatasetStore.open(out, verify="full")
    assert store.clip_ids == KEPT
    assert store.summary()["windows"] == 2 * (FRAMES - 60 + 1)  # one window per future start
    source = DatasetStore.open(dataset)
    for clip in KEPT:  # the dataset keeps the references, bit for bit
        np.testing.assert_array_equal(store.clip_array("qpos", clip), source.clip_array("qpos", clip))
        np.testing.assert_array_equal(store.clip_array("world", clip), source.clip_array("world", clip))
    rejected = store.report().rejected
    assert [(r.clip, r.kind, r.frame) for r in rejected] == [(DROPPED, "sim_fall", fall + 9)]
    derived = store.manifest["derived_from"]
    assert derived["step"] == "sim_filter" and derived["details"]["root_assist"] == pytest.approx(0.3)
    assert derived["details"]["reasons"] == {"sim_fall": 1}

    executed = ExecutedTrajectories.open(out)
    assert sorted(executed.clip_ids) == sorted([*KEPT, DROPPED])
    for clip in KEPT:
        qpos = executed.qpos(clip)
        assert qpos.shape == (FRAMES, 36) and np.isfinite(qpos).all()
        assert qpos[:, 2].min() > 0.5  # standing: the pelvis never came near the fall heights
        assert not np.array_equal(qpos, store.clip_array("qpos", clip))  # executed, not the reference
        wrench = executed.assist_wrench(clip)
        force = np.linalg.norm(wrench[:, :3], axis=1)
        assert 0 < force.max() <= 0.3 * executed.index["weight_n"] * (1 + 1e-5)  # the cap holds
    entry = executed.entries[DROPPED]
    assert entry["kind"] == "sim_fall" and entry["stopped_frame"] is not None and entry["stopped_frame"] > fall
    assert executed.qpos(DROPPED)[fall + 9, 2] < 0.35


def test_plain_pd_keeps_nothing_and_writes_nothing(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "pd"
    args = ["data", "filter", str(dataset), "--out", str(out), "--tracker", "pd", "--workers", "1"]
    code, stdout, stderr = _run(capsys, args)
    assert code == 2 and "no clip of 3 passed the filter" in stderr and "--root-assist" in stderr
    assert not out.exists() and not out.with_name("pd.partial").exists()
    for text in ("0 / 3 clips", "sim_fall", "Rejections by reason", "g1-moves/M_ShortMove14", "off"):
        assert text in stdout


def test_default_wbc_tracker_keeps_real_clips_without_assist(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The default tracker (wbc) keeps the real clips with no root assist: the filter's keep rate means something."""
    out = tmp_path / "wbc"
    code, stdout, stderr = _run(capsys, ["data", "filter", str(dataset), "--out", str(out), "--workers", "1", "--json"])
    assert code == 0, stderr
    result = json.loads(stdout)
    assert result["tracker"] == "wbc" and result["assist"]["cap_fraction_bw"] is None
    assert set(KEPT) <= set(DatasetStore.open(out).clip_ids)
    # The sunk edit keeps its joints; the controller stands it on the floor (a reference is re-anchored to the
    # robot's feet), so only the feasibility score (--feasibility-threshold) tells it apart.
    assert result["total"] == 3


def test_feasibility_threshold_rejects_with_its_reason(dataset: Path, tmp_path: Path) -> None:
    config = FilterConfig(tracker="pd", root_assist=0.3, workers=1, max_clips=2, feasibility_threshold_pct=0.05)
    result = filter_dataset(dataset, tmp_path / "scored", config)
    assert result.out is None and not (tmp_path / "scored").exists()  # real clips score 0.2-14 %: none passes 0.05 %
    verdict = {v.clip: v for v in result.verdicts}
    assert verdict[KEPT[0]].kind == "infeasible" and verdict[KEPT[0]].execution["kept"]
    assert verdict[KEPT[0]].feasibility["score_pct_bw"] > 0.05
    assert "feasibility residual" in verdict[KEPT[0]].message
    assert verdict[DROPPED].kind == "sim_fall" and "also feasibility residual" in verdict[DROPPED].message
    assert verdict[KEPT[1]].kind == "not_simulated" and verdict[KEPT[1]].execution is None
    assert result.reason_counts() == {"infeasible": 1, "not_simulated": 1, "sim_fall": 1}


@pytest.mark.slow  # spawning the workers (each imports torch, scipy and MuJoCo) takes ~10-25 s on a loaded 2-core host
def test_process_pool_matches_in_process(dataset: Path, tmp_path: Path) -> None:
    pooled = filter_dataset(dataset, tmp_path / "pool", FilterConfig(tracker="pd", root_assist=0.3, workers=2, max_clips=2))
    assert pooled.workers == 2
    assert {v.clip: v.kind for v in pooled.verdicts} == {KEPT[0]: None, DROPPED: "sim_fall", KEPT[1]: "not_simulated"}
    store = DatasetStore.open(tmp_path / "pool")
    assert store.clip_ids == [KEPT[0]]
    assert {r.kind for r in store.report().rejected} == {"sim_fall", "not_simulated"}

    local = filter_dataset(dataset, tmp_path / "local", FilterConfig(tracker="pd", root_assist=0.3, workers=1, max_clips=2))
    assert [v.kind for v in local.verdicts] == [v.kind for v in pooled.verdicts]
    pool_executed, local_executed = (
        ExecutedTrajectories.open(tmp_path / "pool"),
        ExecutedTrajectories.open(tmp_path / "local"),
    )
    for clip in (KEPT[0], DROPPED):  # MuJoCo is deterministic: a worker's rollout is this process's, bit for bit
        np.testing.assert_array_equal(pool_executed.qpos(clip), local_executed.qpos(clip))
        np.testing.assert_array_equal(pool_executed.assist_wrench(clip), local_executed.assist_wrench(clip))


def test_usage_errors(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "exists"
    out.mkdir()
    code, _, stderr = _run(capsys, ["data", "filter", str(dataset), "--out", str(out)])
    assert code == 2 and "already exists" in stderr and "--overwrite" in stderr
    code, _, stderr = _run(
        capsys, ["data", "filter", str(dataset), "--out", str(tmp_path / "x"), "--feasibility-threshold", "0"]
    )
    assert code == 2 and "invalid option feasibility_threshold_pct" in stderr
    code, _, stderr = _run(capsys, ["data", "filter", str(tmp_path / "nope"), "--out", str(tmp_path / "y")])
    assert code == 2 and "no such dataset directory" in stderr
    code, _, stderr = _run(capsys, ["data", "filter", str(dataset), "--out", str(tmp_path / "z"), "--tracker", "nope"])
    assert code == 2 and "unknown tracker 'nope'" in stderr
